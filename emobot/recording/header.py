"""The first line of a recording: what the session (or the daemon file) starts from.

:class:`RecordingHeader` names every key the recorder writes; all are optional to a reader (a
daemon file has no session keys, an old file may lack newer ones). The reader type-checks the
scalar fields it depends on (``emobot.recording.reader``) and keeps unknown keys as they are.
"""

from __future__ import annotations

from typing import Any, TypedDict


class ModelFile(TypedDict):
    """A model file the configuration names (``emobot.runtime.model_files``)."""

    key: str
    path: str
    resolved: str
    sha256: str


class RecordingHeader(TypedDict, total=False):
    """Line 1 of every recording (``emobot.recording.recorder`` writes it)."""

    #: always ``emobot.recording`` and the reader's :data:`~emobot.recording.SCHEMA_VERSION`
    schema: str
    schema_version: int
    software_version: str
    #: the effective configuration (minus output paths) and its digest
    config_digest: str
    config: dict[str, Any]
    seed: int
    #: "virtual" or "real"
    clock: str
    #: the clocks when the file was opened
    wall_anchor_ns: int
    mono_anchor_ns: int
    #: session files only (a daemon file has ``subject: None`` and none of the rest)
    subject: str | None
    session_id: str
    seeds: dict[str, int]
    ids: dict[str, int]
    #: the session's first ``t_ns`` and the wall time then
    clock_origin_ns: int
    wall_origin_ns: int
    #: every model file the configuration names, by path and sha256
    models: list[ModelFile]
