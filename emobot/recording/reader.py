"""Typed reading of recordings; torn or corrupt lines are reported by number, never fatal.

What a line must be to count as an event (anything else is a :class:`LineProblem`, reported as
``FILE:LINE: problem`` by the CLI, logged, and skipped):

* at most :data:`MAX_LINE_BYTES` long (a file without newlines, e.g. ``/dev/zero``, costs at most
  that much memory, never all of it);
* one JSON event of a known kind with valid fields (``emobot.events.from_json``; pydantic's JSON
  parser has its own nesting limit, so no line can make it recurse); a kind of an older emobot
  (the one-sample ``eda_sample`` & co.) is reported as such, naming the packet event after it;
* a timestamp within the session: not negative (no clock of ours starts below 0; events queued
  before the file was opened, or stamped by a device, may precede the header's anchor), not
  later than ``max_span_s`` after the header's ``mono_anchor_ns``;
* monotonic per stream: no earlier than the previous event of the same ``(kind, source)``.

The header (line 1) is parsed under :mod:`emobot.wirejson`'s limits and its fields are type
checked; a header that fails is a :class:`~emobot.errors.RecordingError` (the file is unusable).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, cast

import structlog
from pydantic import ValidationError

from emobot import wirejson
from emobot.errors import RecordingError
from emobot.events import RETIRED_KINDS, Event, from_json
from emobot.recording.header import RecordingHeader
from emobot.recording.io import open_read
from emobot.recording.writer import SCHEMA, SCHEMA_VERSION

_LOGGER = structlog.get_logger("emobot.recording")
_WARNED: set[tuple[str, int]] = set()

#: longest event line read (a raw 1024x600 PNG frame in base64 is ~2 MB)
MAX_LINE_BYTES = 32 << 20
#: longest header line (it holds the whole configuration)
MAX_HEADER_BYTES = 4 << 20
#: how long a session file may span (a lab session is ~40 min); a daemon file (no session_id)
#: may span :data:`DAEMON_SPAN_S`
SESSION_SPAN_S = 24 * 3600
DAEMON_SPAN_S = 366 * 24 * 3600

_HEADER_TYPES: dict[str, type | tuple[type, ...]] = {
    "config": dict,
    "config_digest": str,
    "subject": str,
    "session_id": str,
    "software_version": str,
    "clock": str,
    "seed": int,
    "seeds": dict,
    "wall_anchor_ns": int,
    "mono_anchor_ns": int,
}


@dataclass(frozen=True)
class LineProblem:
    line: int
    message: str

    def __str__(self) -> str:
        return f"line {self.line}: {self.message}"


def _read_line(f: IO[bytes], limit: int, *, skip: bool = True) -> tuple[bytes, bool]:
    """One line of at most ``limit`` bytes; (data, too_long). A longer line is skipped whole
    when ``skip`` (an endless stream without newlines is only ever read ``limit`` bytes into
    when not)."""
    raw = f.readline(limit + 1)  # plain files and the gzip reader alike: bounded
    if len(raw) <= limit or (raw.endswith(b"\n") and len(raw) == limit + 1):
        return raw, False
    if raw.endswith(b"\n"):
        return b"", True
    while (
        skip and raw and not raw.endswith(b"\n")
    ):  # discard the rest of it, a bounded chunk at a time
        raw = f.readline(1 << 20)
    return b"", True


@dataclass
class Recording:
    """An opened recording: its header, and its events through iteration."""

    path: Path
    header: RecordingHeader
    problems: list[LineProblem] = field(default_factory=list)
    #: events read by the last complete pass
    lines_read: int = 0
    max_span_s: float | None = None

    def __iter__(self) -> Iterator[Event]:
        for _, event in self.numbered():
            yield event

    @property
    def span_ns(self) -> int:
        if self.max_span_s is not None:
            return int(self.max_span_s * 1e9)
        return (SESSION_SPAN_S if "session_id" in self.header else DAEMON_SPAN_S) * 10**9

    def numbered(self) -> Iterator[tuple[int, Event]]:
        """(line number, event) pairs; bad lines are reported in ``problems`` and skipped."""
        self.problems.clear()
        anchor = self.header.get("mono_anchor_ns")
        earliest = latest = None
        if isinstance(anchor, int):
            earliest, latest = 0, anchor + self.span_ns
        last: dict[tuple[str, str], int] = {}
        lineno = 1
        with open_read(self.path) as f:
            _read_line(f, MAX_HEADER_BYTES)  # the header, already parsed
            while True:
                raw, too_long = _read_line(f, MAX_LINE_BYTES)
                lineno += 1
                if too_long:
                    self._problem(lineno, f"line longer than {MAX_LINE_BYTES} bytes (skipped)")
                    continue
                if not raw:
                    break
                if not raw.strip():
                    continue
                torn = not raw.endswith(b"\n")
                try:
                    event = from_json(raw)
                except ValidationError as err:
                    first = err.errors()[0]
                    tag = (first.get("ctx") or {}).get("tag")
                    if first["type"] == "union_tag_invalid" and tag in RETIRED_KINDS:
                        what = (f"{tag} is a one-sample event of an older emobot; this version "
                                f"reads {RETIRED_KINDS[tag]} packets (re-record the session)")
                    elif first["type"].startswith("json_") or first["type"] == "recursion_loop":
                        what = (
                            "torn last line (incomplete write)"
                            if torn
                            else f"not JSON: {first['msg']}"
                        )
                    else:
                        loc = ".".join(str(p) for p in first["loc"])
                        what = (
                            "torn last line (incomplete write)"
                            if torn
                            else f"corrupt event: {loc}: {first['msg']}"
                        )
                    self._problem(lineno, what)
                    continue
                except ValueError as err:  # not JSON at all
                    self._problem(lineno, f"not JSON: {err}")
                    continue
                t = event.t_ns
                if earliest is not None and latest is not None and not earliest <= t <= latest:
                    self._problem(
                        lineno,
                        f"{event.kind} t_ns={t} is outside the session "
                        f"(header mono_anchor_ns={anchor}, at most {self.span_ns // 10**9} s "
                        "later)",
                    )
                    continue
                stream = (event.kind, event.source)
                before = last.get(stream)
                if before is not None and t < before:
                    self._problem(
                        lineno,
                        f"{event.kind} from {event.source} goes back in time "
                        f"(t_ns={t} after {before})",
                    )
                    continue
                last[stream] = t
                yield lineno, event
        self.lines_read = lineno - 1

    def check(self) -> list[LineProblem]:
        """Read the whole file once; the problems found (also kept in ``problems``)."""
        for _ in self.numbered():
            pass
        return list(self.problems)

    def _problem(self, lineno: int, message: str) -> None:
        p = LineProblem(lineno, message)
        self.problems.append(p)
        key = (str(self.path.resolve()), lineno)
        if key not in _WARNED:  # once per line, however often (and by whom) the file is read
            _WARNED.add(key)
            _LOGGER.warning("recording.bad_line", file=str(self.path), line=lineno, problem=message)

    def events(self) -> list[Event]:
        return list(self)


def read_recording(path: str | Path, *, max_span_s: float | None = None) -> Recording:
    """Open a recording and check its header.

    Args:
        max_span_s: how long after the header's anchor an event may be stamped (default
            :data:`SESSION_SPAN_S` for a session file, :data:`DAEMON_SPAN_S` for a daemon file).

    Raises:
        RecordingError: missing file, no header, a header field of the wrong type, or a schema
            version this software cannot read.
    """
    p = Path(path)
    try:
        if p.is_dir():
            raise RecordingError(f"{p}: is a directory, not a recording")
        with open_read(p) as f:
            first, too_long = _read_line(f, MAX_HEADER_BYTES, skip=False)
    except FileNotFoundError:
        raise RecordingError(f"{p}: no such recording") from None
    except OSError as err:
        raise RecordingError(f"{p}: cannot read: {err.strerror or err}") from None
    if too_long:
        raise RecordingError(
            f"{p}:1: not an emobot recording (first line over {MAX_HEADER_BYTES} bytes)"
        )
    try:
        header = wirejson.loads(first, max_bytes=MAX_HEADER_BYTES, max_depth=64,
                                allow_nonfinite=True, what="header")
    except wirejson.WireFormatError:
        header = None
    if not isinstance(header, dict) or header.get("schema") != SCHEMA:
        raise RecordingError(f"{p}:1: not an emobot recording (no '{SCHEMA}' header line)")
    version = header.get("schema_version")
    if version != SCHEMA_VERSION or isinstance(version, bool):
        raise RecordingError(
            f"{p}:1: recording schema version {version!r}, this emobot reads version "
            f"{SCHEMA_VERSION}"
        )
    for key, typ in _HEADER_TYPES.items():
        value = header.get(key)
        if value is None:
            continue
        if not isinstance(value, typ) or (typ is int and isinstance(value, bool)):
            names: dict[type | tuple[type, ...], str] = {
                dict: "a table", str: "a string", int: "an integer"}
            name = names.get(typ, str(typ))
            raise RecordingError(
                f"{p}:1: header field {key!r} must be {name}, got {type(value).__name__} "
                f"{value!r:.60}"
            )
    # the fields read above are checked; the rest is kept as the file has it
    return Recording(path=p, header=cast(RecordingHeader, header), max_span_s=max_span_s)
