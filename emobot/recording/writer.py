"""Append-only JSONL recording writer (header + one event per line, 0600, flushed per line)."""

from __future__ import annotations

import json
import os
from pathlib import Path

from emobot.events import Event, to_json
from emobot.recording.header import RecordingHeader
from emobot.recording.io import open_write

SCHEMA = "emobot.recording"
SCHEMA_VERSION = 1


class RecordingWriter:
    """Writes one recording file. Every line is flushed as written; ``close`` fsyncs."""

    def __init__(self, path: str | os.PathLike[str], header: RecordingHeader, *,
                 raw_frames: bool = False) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.raw_frames = raw_frames
        self._file = open_write(self.path)  # 0600, O_EXCL; gzip for a *.gz name
        self.lines = 0
        full: RecordingHeader = {"schema": SCHEMA, "schema_version": SCHEMA_VERSION, **header}
        self._write_line(json.dumps(full, sort_keys=True, default=str))

    def _write_line(self, line: str) -> None:
        self._file.write(line + "\n")
        self._file.flush()
        self.lines += 1

    def write(self, event: Event) -> None:
        self._write_line(to_json(event, raw_frames=self.raw_frames))

    def close(self) -> None:
        if self._file.closed:
            return
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()

    @property
    def closed(self) -> bool:
        return self._file.closed

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
