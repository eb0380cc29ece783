"""Recordings: JSONL files of every event of a session, and their replay.

A recording is a header line (a JSON object with ``"schema": "emobot.recording"`` and the schema
version, software version, config digest and effective config, subject pseudonym, seeds and a
wall/monotonic time anchor) followed by one event per line (``emobot.events.to_json``), flushed
per line, file mode 0600. Readers report a torn or corrupt line with its number and skip it.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from emobot.recording.reader import LineProblem, Recording, read_recording
    from emobot.recording.writer import SCHEMA, SCHEMA_VERSION, RecordingWriter

#: The package's names and their modules, imported at first use (PEP 562): importing one
#: submodule (``emobot.recording.transitions``'s columns, in the study's workers) does not
#: import the reader and writer, and with them pydantic's event models.
_LAZY = {
    "LineProblem": "reader", "Recording": "reader", "read_recording": "reader",
    "SCHEMA": "writer", "SCHEMA_VERSION": "writer", "RecordingWriter": "writer",
}  # fmt: skip

__all__ = [
    "SCHEMA",
    "SCHEMA_VERSION",
    "LineProblem",
    "Recording",
    "RecordingWriter",
    "read_recording",
]


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value
