"""``emobot policy export``: a study's chosen run as an ONNX greedy Q network + JSON sidecar.

The study scores runs and keeps their curves, not their networks, so export *re-trains* the
chosen run: same engine, same seed, same fold's training subjects, for exactly the number of
steps at which the run was scored (its step of lowest squared error). Training is
deterministic on the CPU for a seed, so this reproduces the scored network; the sidecar
records the V̂(s0) the study logged and the one the exported network gives on the fold's test
games, and export refuses a mismatch beyond float32 noise. ``--full-data`` instead trains the
chosen configuration on every subject (for deployment; there is then no held-out V̂ to check).

Choice: ``--algo`` (required), ``--config`` (default: Table III's configuration of the
algorithm), ``--fold`` (default: the fold of that configuration whose run has the lowest
absolute error).

The ONNX model (:mod:`emobot.learning.qnet`): input ``obs`` float32 [N, 8] (the one-hot observation
of :func:`emobot.spaces.observation`, or with a study of ``encoding = "belief"`` the belief
observation of :func:`emobot.belief.observation`; the sidecar's ``encoding`` says which, and
``emobot run`` refuses a model whose encoding differs from ``state.encoding``), outputs ``q``
float32 [N, 9] (action order of :mod:`emobot.spaces`) and ``action`` int64 [N], the algorithm's
greedy action. For NFQ, DQN, DoubleDQN and CQL ``action == argmax(q)``; BCQ masks actions its
imitator finds unlikely and SAC acts by its actor, so a consumer should use ``action`` (the
sidecar's ``greedy`` says which).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from emobot import __version__, spaces
from emobot.errors import UserInputError
from emobot.learning.engines import SHORT_NAMES, HyperParams, Member, TrainedModel, get_engine
from emobot.learning.records import RunRecord
from emobot.learning.report import best_config, config_scores
from emobot.learning.study import ResultsStore, resolve_algo

_LOGGER = structlog.get_logger("emobot.learning.export")

SIDECAR_SCHEMA = "emobot.policy"
SIDECAR_VERSION = 1


_INPUTS = {
    "onehot": "float32 [N, 8] one-hot [GS(3), FE(3), PA(2)] (emobot.spaces.observation)",
    "belief": "float32 [N, 8] belief [GS one-hot(3), P(angry, happy, neutral), P(calm), "
    "P(aroused)] (emobot.belief.observation)",
}


def choose_run(
    store: ResultsStore, algo: str, config_id: str | None, fold: int | None
) -> RunRecord:
    """The run record to export (see the module docstring for the defaults).

    Raises:
        UserInputError: unknown algorithm/config/fold, or the run has no finite V̂.
    """
    manifest = store.manifest()
    runs = [r for r in store.runs() if r["algo"] == algo]
    if not runs:
        raise UserInputError(f"{store.root}: no runs of {algo}")
    if config_id is None:
        scores, _ = config_scores(runs, manifest["protocol"]["n_folds"])
        config_id = best_config(scores, algo).config_id
    cand = [r for r in runs if r["config_id"] == config_id]
    if not cand:
        ids = sorted({r["config_id"] for r in runs})
        raise UserInputError(
            f"--config {config_id}: no such configuration of {algo} (have: {', '.join(ids)})"
        )
    if fold is not None:
        cand = [r for r in cand if r["fold"] == fold]
        if not cand:
            raise UserInputError(
                f"--fold {fold}: no finished run of {algo}/{config_id} on that fold"
            )
    scored = [r for r in cand if r["best"] is not None]
    if not scored:
        raise UserInputError(f"{algo}/{config_id}: no run with a finite V̂(s0) to export")
    return min(scored, key=lambda r: (_abs_error(r), r["fold"]))


def _abs_error(rec: RunRecord) -> float:
    assert rec["best"] is not None  # only scored runs are compared
    return rec["best"]["abs_error"]


def export_policy(
    study_dir: str | Path,
    algo_name: str,
    out: str | Path,
    *,
    config_id: str | None = None,
    fold: int | None = None,
    full_data: bool = False,
    tolerance: float = 1e-4,
) -> tuple[Path, dict[str, Any], TrainedModel]:
    """Retrain the chosen run and write ``out`` (ONNX) and ``out.json`` (sidecar).

    Returns:
        The ONNX path, the sidecar dict and the trained model (engine object included).

    Raises:
        UserInputError: a bad choice, or a retrained network whose V̂ differs from the record.
    """
    import onnx

    store = ResultsStore(study_dir)
    manifest = store.manifest()
    algo = resolve_algo(algo_name)
    rec = choose_run(store, algo, config_id, fold)
    best = rec["best"]
    assert best is not None  # choose_run returns only a run with a finite V̂
    data = store.dataset()
    folds = {f.index: f for f in store.folds()}
    f = folds[rec["fold"]]
    hp = HyperParams.from_json(rec["config"])
    member = Member(algo, hp, rec["fold"], rec["seed"])
    n_steps = int(best["step"])
    gamma = float(rec["schedule"]["gamma"])
    engine = get_engine(rec["engine"])
    train = data if full_data else data.subset(f.train_subjects)
    _LOGGER.info(
        "export.retrain", run=rec["run_id"], seed=rec["seed"], steps=n_steps, full_data=full_data
    )
    model = engine.train_model(member, train, n_steps, gamma)

    check: dict[str, Any] = {"recorded_v_hat": best["v_hat"], "ground_truth": f.ground_truth}
    if not full_data:
        s0 = data.subset(f.test_subjects).initial_observations()
        v = float(np.mean(model.qnet.q(s0)[np.arange(len(s0)), model.qnet.action(s0)]))
        check["reproduced_v_hat"] = v
        scale = max(1.0, abs(best["v_hat"]))
        if abs(v - best["v_hat"]) > tolerance * scale:
            raise UserInputError(
                f"retraining {rec['run_id']} (seed {rec['seed']}, {n_steps} steps) gave V̂ "
                f"{v:.6g}, the study "
                f"recorded {best['v_hat']:.6g}: different software versions or hardware?"
            )
    out_path = Path(out)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    proto = model.qnet.to_onnx()
    onnx.save(proto, str(out_path))
    sidecar = {
        "schema": SIDECAR_SCHEMA,
        "version": SIDECAR_VERSION,
        "spaces_version": spaces.SPACES_VERSION,
        "algorithm": algo,
        "algorithm_short": SHORT_NAMES[algo],
        "config_id": hp.id,
        "hyper_parameters": hp.to_json(),
        "seed": rec["seed"],
        "fold": rec["fold"],
        "n_steps": n_steps,
        "gamma": gamma,
        "trained_on": "all subjects" if full_data else f"fold {rec['fold']} training subjects",
        "train_subjects": train.subjects,
        "dataset_sha256": manifest["protocol"]["dataset_sha256"],
        "engine": rec["engine"],
        "run_id": rec["run_id"],
        "check": check,
        "greedy": model.qnet.greedy,
        "encoding": data.encoding,
        "inputs": {"obs": _INPUTS[data.encoding]},
        "outputs": {
            "q": "float32 [N, 9] Q(s, a), a = FD*3 + DA",
            "action": "int64 [N] the greedy action",
        },
        "onnx_sha256": hashlib.sha256(out_path.read_bytes()).hexdigest(),
        "emobot_version": __version__,
    }
    out_path.with_name(out_path.name + ".json").write_text(json.dumps(sidecar, indent=2) + "\n")
    return out_path, sidecar, model
