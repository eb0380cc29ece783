"""The JSON files of a study directory, as typed dictionaries (``emobot.learning.study``).

``manifest.json`` is a :class:`StudyManifest`; every ``runs/ALGO/CONFIG/fold*.json`` (and
``fold*/seed*.json``) a :class:`RunRecord`. They are TypedDicts, not models: the files are read
and written as plain JSON, and these types say what each key holds.
"""

from __future__ import annotations

from typing import Any, TypedDict


class StudyProtocol(TypedDict, total=False):
    """What a study is run under; a resumed study must match it exactly."""

    schedule: dict[str, Any]
    n_folds: int
    seed: int
    dataset_sha256: str
    #: absent for one-hot (studies made before the key stay resumable)
    encoding: str


class StudyManifest(TypedDict, total=False):
    """``manifest.json``: the protocol, the folds, the grid and algorithms run so far."""

    schema: str
    version: int
    protocol: StudyProtocol
    #: ``Fold.to_json()`` of every fold
    folds: list[dict[str, Any]]
    spaces_version: int
    dataset_sources: list[str]
    emobot_version: str
    algos: list[str]
    #: every configuration run so far: ``{"id": ..., **HyperParams.to_json()}``
    grid: list[dict[str, Any]]
    engine_last: str
    #: repetitions per member (absent: 1)
    seeds: int


class BestPoint(TypedDict):
    """The evaluation point a run is scored at (lowest squared error to the ground truth)."""

    index: int
    step: int
    v_hat: float
    sq_error: float
    abs_error: float


class RunRecord(TypedDict):
    """One finished run (non-finite numbers stored as null)."""

    schema: str
    version: int
    run_id: str
    algo: str
    config_id: str
    config: dict[str, Any]
    fold: int
    seed: int
    seed_index: int
    engine: str
    schedule: dict[str, Any]
    ground_truth: float
    n_test_episodes: int
    steps: list[int]
    v_hat: list[float | None]
    losses: dict[str, list[float | None]]
    primary_loss: str | None
    best: BestPoint | None
    wall_s: float
    extra: dict[str, Any]
    emobot_version: str
