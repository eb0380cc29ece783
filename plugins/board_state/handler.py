"""Board-state interpreter: arm-camera ``Frame`` -> ``BoardObserved`` once a reading is stable.

A thin adapter over :class:`emobot.perception.board.BoardReader`. It consumes the frames of one
camera (``camera``, default ``"arm"``) from a small drop-oldest queue (a stale frame is worth
less than the next one) and reads each off the event loop through ``ctx.clock.run_blocking``.

Stability, so that a hand over the board never produces a move: a reading counts only when
every one of the 32 squares reaches ``confidence_threshold``. ``BoardObserved`` is emitted when
``stable_frames`` consecutive frames gave the same confident reading *and* it differs from the
last one emitted; an unconfident frame (a hand, the robot's arm, no board in view, an
unreadable image) restarts the count. The emitted confidence is, per square, the lowest seen
over the stable run.

Config (``[interpreters.board_state]``): ``camera``, ``stable_frames`` and every key of
:class:`~emobot.perception.board.BoardReaderConfig` (``method`` aruco | chessboard | yolo,
``fallback``, ``marker_dictionary``, ``marker_ids``, ``marker_size_sq``, ``marker_offset_sq``,
``min_markers``, ``min_markers_confirmed``, ``refine_grid``, ``square_mm``, ``black_edge``,
``confidence_threshold``, ``calibration`` (colours, measured ``marker_corners`` and learned
piece looks, written by ``emobot board calibrate [--kings]``; docs/perception.md),
``yolo_model``, ...).
"""

from __future__ import annotations

import zlib
from collections import OrderedDict
from typing import Any, ClassVar

import numpy as np
from pydantic import Field

from emobot.errors import PluginError
from emobot.events import BoardObserved, Event, Frame
from emobot.perception.board import (
    BoardImageError,
    BoardReader,
    BoardReaderConfig,
    BoardReading,
)
from emobot.perception.yolo import ModelError
from emobot.plugin import Component, Context, PluginConfig


class BoardStateConfig(PluginConfig, BoardReaderConfig):
    """``[interpreters.board_state]``: the reader's keys plus the camera and stability."""

    camera: str = "arm"
    #: consecutive identical confident readings before a position is reported
    stable_frames: int = Field(default=3, ge=1, le=100)
    #: readings kept with their frames: a frame byte-identical to one read before (a fixed
    #: camera over a still scene, as the simulator's pooled frames are) gets that reading
    #: again without reading it afresh (0: read every frame)
    read_cache: int = Field(default=32, ge=0, le=4096)

    def reader_config(self) -> BoardReaderConfig:
        return BoardReaderConfig.model_validate(
            self.model_dump(include=set(BoardReaderConfig.model_fields)))


def frame_key(image: np.ndarray) -> tuple[tuple[int, ...], str, int]:
    """A cheap key of a frame for the reading cache: its shape, type and the CRC-32 of every
    8th pixel of every 8th row. Equal keys do not prove equal frames: a hit is confirmed by
    comparing all the bytes (a memory compare costs a fraction of hashing them all)."""
    return image.shape, image.dtype.str, zlib.crc32(np.ascontiguousarray(image[::8, ::8]).data)


def _same_bytes(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two frames hold the same bytes: compared as 64-bit words where the layout
    allows (an eighth of the elements to compare; about half of ``array_equal``'s time on a
    512x384 frame), else element by element."""
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    if a.flags.c_contiguous and b.flags.c_contiguous and a.nbytes % 8 == 0:
        return bool(np.array_equal(a.reshape(-1).view(np.uint64), b.reshape(-1).view(np.uint64)))
    return bool(np.array_equal(a, b))


class BoardState(Component[BoardStateConfig]):
    """Arm-camera frames in, stable board positions out (see the module docstring)."""

    Config: ClassVar[type[PluginConfig]] = BoardStateConfig
    consumes: ClassVar[tuple[type[Event], ...]] = (Frame,)
    emits: ClassVar[tuple[type[Event], ...]] = (BoardObserved,)
    queue_size: ClassVar[int] = 2
    overflow = "drop_oldest"

    def __init__(self, config: BoardStateConfig, ctx: Context) -> None:
        super().__init__(config, ctx)
        assert isinstance(config, BoardStateConfig)
        self.cfg = config
        try:
            self._reader = BoardReader(config.reader_config())
        except ModelError as err:
            raise PluginError(f"interpreters.board_state: {err}") from None
        self._candidate: str | None = None
        self._count = 0
        self._run_conf: list[float] = []
        self._last_emitted: str | None = None
        self._errors_seen: set[str] = set()
        self.frames_read = 0
        self.frames_unconfident = 0
        self.frames_cached = 0  # of frames_read: answered by the cache
        #: frame key -> (the frame, its reading)
        self._cache: OrderedDict[tuple[tuple[int, ...], str, int],
                                 tuple[np.ndarray, BoardReading]] = OrderedDict()

    def _reset(self) -> None:
        self._candidate = None
        self._count = 0
        self._run_conf = []

    async def handle(self, event: Event) -> None:
        if not isinstance(event, Frame) or event.camera != self.cfg.camera:
            return
        if event.image is None:
            self._reset()
            return
        image = event.image
        key = frame_key(image) if self.cfg.read_cache else None
        try:
            reading = self._cached(key, image)
            if reading is None:
                reading = await self.ctx.clock.run_blocking(self._reader.read, image)
                if key is not None:
                    # a copy: a later change to the sender's array cannot alter the entry
                    self._cache[key] = (image.copy(), reading)
                    self._cache.move_to_end(key)
                    if len(self._cache) > self.cfg.read_cache:
                        self._cache.popitem(last=False)
        except BoardImageError as err:
            # A bad frame is not worth a crash, nor a log line per frame: once per kind.
            self._reset()
            if str(err) not in self._errors_seen:
                self._errors_seen.add(str(err))
                self.ctx.log.warning("board_state.unreadable_frame", error=str(err),
                                     frame_seq=event.seq)
            return
        self.frames_read += 1
        if not reading.confident or reading.pieces is None or reading.method is None:
            self.frames_unconfident += 1
            self._reset()
            return
        if reading.pieces != self._candidate:
            self._candidate = reading.pieces
            self._count = 0
            self._run_conf = list(reading.confidence)
        self._count += 1
        self._run_conf = [min(a, b) for a, b in
                          zip(self._run_conf, reading.confidence, strict=True)]
        if self._count >= self.cfg.stable_frames and reading.pieces != self._last_emitted:
            self._last_emitted = reading.pieces
            self.ctx.emit(BoardObserved, pieces=reading.pieces, confidence=tuple(self._run_conf),
                          method=reading.method, cause_id=event.event_id)
            self.ctx.log.debug("board_state.observed", pieces=reading.pieces,
                               method=reading.method, frame_seq=event.seq)

    def _cached(self, key: tuple[tuple[int, ...], str, int] | None,
                image: np.ndarray) -> BoardReading | None:
        """The reading of a byte-identical frame read before, or None."""
        hit = self._cache.get(key) if key is not None else None
        if key is None or hit is None or not _same_bytes(hit[0], image):
            return None
        self._cache.move_to_end(key)
        self.frames_cached += 1
        return hit[1]

    def status(self) -> dict[str, Any]:
        """Counters for diagnostics."""
        return {"frames_read": self.frames_read, "frames_unconfident": self.frames_unconfident,
                "frames_cached": self.frames_cached, "last_emitted": self._last_emitted}
