"""The recorder: the runtime's own subscriber that writes every event to disk.

One file per subject session (opened on ``SessionStarted``, closed on ``SessionEnded``), named
``<subject>-<session_id>.jsonl``; events outside any session go to a ``daemon-<time>.jsonl``
file created only when such an event arrives. ``Transition`` events are also appended to
``transitions.csv``. Nothing is dropped: the subscription never overflows silently.

A session file is self-contained: its header holds what the session starts from — the
config and its digest, the master seed and the session's seeds, the counters it resumes
(``ids``, e.g. the first game id), the clock origin (``clock_origin_ns``: the session's first
``t_ns``; ``wall_origin_ns``: the wall time then) and every model file by path and sha256
(``models``) — so ``emobot replay`` can re-run that one session exactly. A session still open
when the daemon stops gets a closing ``session_ended`` line (reason ``signal`` after
SIGTERM/SIGINT, else ``shutdown``), so a file always says how it ended.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Unpack

import structlog

from emobot import __version__
from emobot.bus import Bus, Subscription
from emobot.clock import Clock
from emobot.events import Event, SessionControl, SessionEnded, SessionStarted, Transition
from emobot.recording import io as recio
from emobot.recording.header import RecordingHeader
from emobot.recording.transitions import TransitionsCsv
from emobot.recording.writer import RecordingWriter

_LOGGER = structlog.get_logger("emobot.recording")
_SAFE = re.compile(r"[^A-Za-z0-9_.-]+")


def _safe(name: str) -> str:
    return _SAFE.sub("_", name)[:80] or "unnamed"


class Recorder:
    """Writes the events of ``bus`` under ``directory``."""

    def __init__(self, bus: Bus, clock: Clock, directory: Path, *, config_digest: str,
                 config: dict[str, Any], seed: int, raw_frames: bool = False,
                 transitions_csv: bool = True, exclude_kinds: tuple[str, ...] = (),
                 header_extra: RecordingHeader | None = None, compress: str = "none",
                 transitions_path: Path | None = None) -> None:
        self.directory = Path(directory)
        self.clock = clock
        self.config_digest = config_digest
        self.config = config
        self.seed = seed
        self.raw_frames = raw_frames
        self.exclude = frozenset(exclude_kinds)
        self.want_csv = transitions_csv
        #: where the Transition rows go (default ``directory/transitions.csv``; a subject's run
        #: of a split study writes a part that ``emobot run`` joins)
        self.transitions_path = transitions_path or self.directory / "transitions.csv"
        self.header_extra: RecordingHeader = (
            header_extra.copy() if header_extra is not None else {})
        self.suffix = recio.suffix(compress)
        self.subscription: Subscription[Event] = bus.subscribe(
            Event, maxsize=1_000_000, overflow="never", name="recorder"
        )
        self._session: RecordingWriter | None = None
        self._daemon: RecordingWriter | None = None
        self._csv: TransitionsCsv | None = None
        self.files: list[Path] = []
        self._pending: list[Event] = []
        self._session_started: SessionStarted | None = None
        self._closed = False
        self.events_written = 0

    def _header(self, **extra: Unpack[RecordingHeader]) -> RecordingHeader:
        return {
            "software_version": __version__,
            "config_digest": self.config_digest,
            "config": self.config,
            "seed": self.seed,
            "clock": "virtual" if self.clock.virtual else "real",
            "wall_anchor_ns": self.clock.wall_ns(),
            "mono_anchor_ns": self.clock.now_ns(),
            **self.header_extra,
            **extra,
        }

    def _open(self, name: str, **extra: Unpack[RecordingHeader]) -> RecordingWriter:
        stem = name.removesuffix(".jsonl")
        path = self.directory / (stem + self.suffix)
        n = 1
        while path.exists():  # never clobber an earlier recording
            n += 1
            path = self.directory / f"{stem}-{n}{self.suffix}"
        writer = RecordingWriter(path, self._header(**extra), raw_frames=self.raw_frames)
        self.files.append(path)
        _LOGGER.info("recording.opened", file=str(path))
        return writer

    def write(self, event: Event) -> None:
        if (
            isinstance(event, SessionControl)
            and event.action == "set_subject"
            and self._session is None
        ):
            # The command that starts a session belongs to that session's file (replay needs
            # it); hold it until the session starts.
            self._pending.append(event)
            return
        if isinstance(event, SessionStarted):
            self._close_session()
            self._session = self._open(
                f"{_safe(event.subject)}-{_safe(event.session_id)}.jsonl",
                subject=event.subject, session_id=event.session_id, seeds=event.seeds,
                ids=event.ids, clock_origin_ns=event.t_ns,
                wall_origin_ns=self.clock.wall_ns() - (self.clock.now_ns() - event.t_ns),
            )
            self._session_started = event
            held, self._pending = self._pending, []
            for cause in held:
                if cause.event_id == event.cause_id:
                    self._write_to(self._session, cause)
                else:
                    self._write_daemon(cause)
        if isinstance(event, Transition) and self.want_csv:
            if self._csv is None:
                self._csv = TransitionsCsv(self.transitions_path)
                self.files.append(self._csv.path)
            self._csv.write(event)
        if self._session is not None:
            self._write_to(self._session, event)
        else:
            self._write_daemon(event)
        if isinstance(event, SessionEnded):
            self._close_session()

    def _write_to(self, writer: RecordingWriter, event: Event) -> None:
        if event.kind not in self.exclude:
            writer.write(event)
            self.events_written += 1

    def _write_daemon(self, event: Event) -> None:
        if event.kind in self.exclude:
            return
        if self._daemon is None:
            stamp = self.clock.wall_ns() // 1_000_000_000
            self._daemon = self._open(f"daemon-{stamp}.jsonl", subject=None)
        self._write_to(self._daemon, event)

    def _close_session(self) -> None:
        if self._session is not None:
            self._session.close()
            _LOGGER.info(
                "recording.closed", file=str(self._session.path), lines=self._session.lines
            )
            self._session = None
            self._session_started = None

    def drain(self) -> int:
        """Write everything queued now (without waiting); returns the count."""
        n = 0
        while (event := self.subscription.get_nowait()) is not None:
            self.write(event)
            n += 1
        return n

    async def run(self) -> None:
        async for event in self.subscription:
            try:
                self.write(event)
            except OSError:
                _LOGGER.exception("recording.write_failed", event_id=event.event_id)
                raise

    def close(self, reason: str = "shutdown") -> None:
        """Write what is queued, end a session left open (``reason``), flush, fsync (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self.drain()
        except Exception:
            _LOGGER.exception("recording.drain_failed")
        self.subscription.close()
        for held in self._pending:
            self._write_daemon(held)
        self._pending = []
        started = self._session_started
        if self._session is not None and started is not None:
            self._write_to(
                self._session,
                SessionEnded(
                    t_ns=self.clock.now_ns(),
                    source="emobot.recording",
                    event_id="emobot.recording#end",
                    subject=started.subject,
                    session_id=started.session_id,
                    reason=reason,
                ),
            )
            _LOGGER.info("recording.session_cut", file=str(self._session.path), reason=reason)
        self._close_session()
        if self._daemon is not None:
            self._daemon.close()
            self._daemon = None
        if self._csv is not None:
            self._csv.close()
            self._csv = None
