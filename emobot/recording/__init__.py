"""Recordings: JSONL files of every event of a session, and their replay.

A recording is a header line (a JSON object with ``"schema": "emobot.recording"`` and the schema
version, software version, config digest and effective config, subject pseudonym, seeds and a
wall/monotonic time anchor) followed by one event per line (``emobot.events.to_json``), flushed
per line, file mode 0600. Readers report a torn or corrupt line with its number and skip it.
"""

from emobot.recording.reader import LineProblem, Recording, read_recording
from emobot.recording.writer import SCHEMA, SCHEMA_VERSION, RecordingWriter

__all__ = [
    "SCHEMA",
    "SCHEMA_VERSION",
    "LineProblem",
    "Recording",
    "RecordingWriter",
    "read_recording",
]
