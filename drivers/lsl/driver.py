"""LSL inlet driver: ``LslInlet``, entry point ``lsl_inlet``.

A lab that already streams its devices to the Lab Streaming Layer (an E4 through another tool, a
face tracker, the experimenter's marker buttons) needs no second connection to them: one
instance of this driver per stream, e.g.::

    [drivers.lsl_eda]
    plugin = "lsl_inlet"
    kind = "eda"
    stream_type = "EDA"          # and/or stream_name, source_id

It resolves the stream (an XPath predicate over name/type/source_id, as liblsl's
``resolve_bypred``), opens an inlet and publishes

* ``kind = "eda"``: ``EdaSamples`` packets (one per pulled chunk) of channel ``channel`` times
  ``scale`` (to µS), at the stream's nominal rate; a gap between chunks larger than 1.5 sample
  periods is reported in ``gap_before``; non-finite values become NaN (invalid);
* ``kind = "face"``: ``FaceEmotion`` per sample — three float channels read as the
  probabilities of ``face_labels`` order, or one string channel holding the label;
* ``kind = "markers"``: ``ExternalMarker`` per sample (string streams);
* ``DriverStatus``: ``starting``, ``running`` (stream name, rate, host), and ``restarting`` when
  no stream matches (the runtime retries with backoff).

Time: LSL stamps are corrected by the inlet's ``time_correction()`` (refreshed every
``time_correction_s``) into this machine's LSL clock, then mapped onto emobot's clock by
:class:`emobot.lsl.ClockMap`. ``pull_chunk`` blocks in liblsl, so it runs in a worker thread
with a short timeout, which also bounds how long a stop waits.
"""

from __future__ import annotations

import asyncio
import math
from typing import Any, ClassVar, Literal

from pydantic import Field, model_validator

from emobot import lsl
from emobot.errors import DeviceUnavailable
from emobot.events import DriverStatus, EdaSamples, Event, ExternalMarker, FaceEmotion
from emobot.plugin import Component, Context, PluginConfig

_LABELS = ("angry", "happy", "neutral")


def _quote(value: str) -> str:
    if "'" in value:
        raise ValueError(f"{value!r}: a quote cannot appear in an LSL predicate value")
    return f"'{value}'"


class LslInletConfig(PluginConfig):
    """``[drivers.<x>]`` with ``plugin = "lsl_inlet"``."""

    kind: Literal["eda", "face", "markers"]
    stream_name: str | None = Field(default=None, min_length=1, max_length=200)
    stream_type: str | None = Field(default=None, min_length=1, max_length=200)
    source_id: str | None = Field(default=None, min_length=1, max_length=200)
    channel: int = Field(default=0, ge=0, le=1023, description="EDA: which channel holds µS")
    scale: float = Field(
        default=1.0, gt=0, le=1e6, allow_inf_nan=False, description="EDA: multiply to get µS"
    )
    face_labels: tuple[str, str, str] = Field(
        default=_LABELS, description="face: the order of the three probability channels"
    )
    resolve_timeout_s: float = Field(default=5.0, gt=0, le=600, allow_inf_nan=False)
    pull_timeout_s: float = Field(default=0.2, gt=0, le=10, allow_inf_nan=False)
    time_correction_s: float = Field(default=5.0, gt=0, le=3600, allow_inf_nan=False)
    time_correction_timeout_s: float = Field(
        default=1.0, gt=0, le=600, allow_inf_nan=False,
        description="wait this long for each periodic time-correction round trip",
    )
    max_chunk: int = Field(default=1024, ge=1, le=4096)

    @model_validator(mode="after")
    def _check(self) -> LslInletConfig:
        if not (self.stream_name or self.stream_type or self.source_id):
            raise ValueError("name the stream: set stream_name, stream_type and/or source_id")
        if sorted(self.face_labels) != sorted(_LABELS):
            raise ValueError(f"face_labels must be a permutation of {list(_LABELS)}")
        self.predicate()  # a quote in a value is refused here, not at connect time
        return self

    def predicate(self) -> str:
        parts = [
            f"{key}={_quote(value)}"
            for key, value in (
                ("name", self.stream_name),
                ("type", self.stream_type),
                ("source_id", self.source_id),
            )
            if value
        ]
        return " and ".join(parts)


class LslInlet(Component[LslInletConfig]):
    """Reads one LSL stream and publishes it as emobot events."""

    Config: ClassVar[type[PluginConfig]] = LslInletConfig
    emits: ClassVar[tuple[type[Event], ...]] = (
        EdaSamples, FaceEmotion, ExternalMarker, DriverStatus,
    )
    role = "sensor"

    def __init__(self, config: LslInletConfig, ctx: Context) -> None:
        super().__init__(config, ctx)
        assert isinstance(config, LslInletConfig)
        self.cfg = config
        self._frame_seq = 0
        self._next_t_s: float | None = None

    def _status(self, status: str, detail: str = "") -> None:
        self.ctx.emit(DriverStatus, driver=self.ctx.name, status=status, detail=detail)

    async def run(self) -> None:
        import pylsl

        cfg = self.cfg
        self._status("starting", cfg.predicate())
        found = await asyncio.to_thread(
            pylsl.resolve_bypred, cfg.predicate(), 1, cfg.resolve_timeout_s
        )
        if not found:
            self._status("restarting", f"no LSL stream matches {cfg.predicate()}")
            raise DeviceUnavailable(f"no LSL stream matches {cfg.predicate()}")
        info = found[0]
        inlet = pylsl.StreamInlet(info, max_chunklen=0, recover=True)
        try:
            await asyncio.to_thread(inlet.open_stream, cfg.resolve_timeout_s)
            cmap = lsl.ClockMap.now(self.ctx.clock.now_ns(), pylsl.local_clock())
            rate = float(info.nominal_srate())
            self._status(
                "running",
                f"{info.name()} ({info.type()}, {rate:g} Hz, {info.channel_count()} ch) "
                f"from {info.hostname()}",
            )
            correction = await asyncio.to_thread(inlet.time_correction, cfg.resolve_timeout_s)
            corrected_at = self.ctx.clock.now_ns()
            while True:
                samples, stamps = await asyncio.to_thread(
                    inlet.pull_chunk, cfg.pull_timeout_s, cfg.max_chunk
                )
                now = self.ctx.clock.now_ns()
                if (now - corrected_at) / 1e9 >= cfg.time_correction_s:
                    correction = await asyncio.to_thread(
                        inlet.time_correction, cfg.time_correction_timeout_s
                    )
                    corrected_at = now
                if samples:
                    local = [ts + correction for ts in stamps]
                    self._publish(info, samples, local, cmap, rate)
        finally:
            inlet.close_stream()

    def _publish(
        self, info: Any, samples: list[Any], stamps: list[float], cmap: lsl.ClockMap, rate: float
    ) -> None:
        kind = self.cfg.kind
        if kind == "eda":
            self._publish_eda(samples, stamps, cmap, rate)
        elif kind == "face":
            for sample, ts in zip(samples, stamps, strict=True):
                self._publish_face(sample, cmap.to_emobot(ts))
        else:
            for sample, ts in zip(samples, stamps, strict=True):
                self.ctx.emit(
                    ExternalMarker,
                    stream=str(info.name())[:200],
                    value=str(sample[0])[:10_000],
                    device_t_s=ts,
                )

    def _publish_eda(
        self, samples: list[Any], stamps: list[float], cmap: lsl.ClockMap, rate: float
    ) -> None:
        ch = self.cfg.channel
        values: list[float] = []
        for sample in samples:
            try:
                v = float(sample[ch]) * self.cfg.scale
            except (IndexError, TypeError, ValueError):
                v = math.nan
            values.append(v if math.isfinite(v) else math.nan)
        if rate <= 0:  # an irregular stream: estimate the rate from the chunk itself
            span = stamps[-1] - stamps[0]
            rate = (len(stamps) - 1) / span if len(stamps) > 1 and span > 0 else 4.0
        gap = 0
        if self._next_t_s is not None:
            missing = (stamps[0] - self._next_t_s) * rate
            gap = max(0, round(missing)) if missing > 0.5 else 0
        self._next_t_s = stamps[0] + len(values) / rate
        for start in range(0, len(values), 4096):  # one packet holds at most 4096 samples
            part = values[start : start + 4096]
            self.ctx.emit(
                EdaSamples,
                t0_ns=cmap.to_emobot(stamps[start]),
                rate_hz=rate,
                device_t0_s=stamps[start],
                values_us=tuple(part),
                gap_before=gap if start == 0 else 0,
            )

    def _publish_face(self, sample: list[Any], t_ns: int) -> None:
        self._frame_seq += 1
        label: Any = None
        probs: tuple[float, float, float] | None = None
        if len(sample) >= 3 and not isinstance(sample[0], str):
            try:
                by_label = dict(zip(self.cfg.face_labels, map(float, sample[:3]), strict=True))
            except (TypeError, ValueError):
                by_label = {}
            vals = [by_label.get(lbl, math.nan) for lbl in _LABELS]
            total = sum(vals)
            if all(math.isfinite(v) and v >= 0 for v in vals) and total > 0:
                probs = (vals[0] / total, vals[1] / total, vals[2] / total)
                label = _LABELS[max(range(3), key=lambda i: probs[i])]
        elif sample and isinstance(sample[0], str) and sample[0].strip().lower() in _LABELS:
            label = sample[0].strip().lower()
        self.ctx.emit(FaceEmotion, t_ns=t_ns, frame_seq=self._frame_seq, label=label, probs=probs)
