"""LSL outlets: what emobot receives and decides, offered to a lab's LabRecorder.

Configured by ``[lsl]`` (off unless the section is there; ``enabled = false`` turns it off):

* one outlet per E4 stream it receives (EDA, BVP, ACC, TEMP) with the E4's nominal rates and
  units in the stream metadata; SCR peaks; facial emotion (three probabilities); board readings
  (the 32-square pieces string); all listed in :data:`emobot.lsl.STREAMS`;
* ``emobot-markers``: one string sample per step-machine milestone (session and game start and
  end, decision points with state, action and reward, transitions, faults) holding the event's
  own JSON, so an XDF file rebuilds the dataset exactly (``emobot dataset build --from-xdf``).

Every sample is stamped on the LSL clock, mapped from emobot's clock by
:class:`emobot.lsl.ClockMap` (one reading of both when the first outlet opens): sample ``i`` of
a packet at ``t0_ns + i / rate_hz``, an event at its ``t_ns`` (a peak at its ``peak_t_ns``).

Outlets open when the component starts, so LabRecorder sees them before the first sample.
``pylsl`` pushes are non-blocking copies into liblsl's buffer, so they run on the loop.
"""

from __future__ import annotations

import asyncio
from typing import Any, ClassVar, Literal

from pydantic import Field

from emobot import lsl
from emobot.events import (
    AccSamples,
    BoardObserved,
    BvpSamples,
    EdaSamples,
    Event,
    FaceEmotion,
    Fault,
    GameStarted,
    RobotAction,
    ScrPeak,
    SessionEnded,
    SessionStarted,
    StepStarted,
    TempSamples,
    Transition,
)
from emobot.plugin import Component, Context, PluginConfig

StreamName = Literal[
    "eda_samples", "bvp_samples", "acc_samples", "temp_samples", "scr_peak", "face_emotion",
    "board_observed", "markers",
]
ALL_STREAMS: tuple[StreamName, ...] = (
    "eda_samples", "bvp_samples", "acc_samples", "temp_samples", "scr_peak", "face_emotion",
    "board_observed", "markers",
)


class LslConfig(PluginConfig):
    """``[lsl]``: which outlets to offer and how they identify themselves."""

    streams: tuple[StreamName, ...] = Field(default=ALL_STREAMS, min_length=1)
    source_id: str = Field(
        default="emobot",
        min_length=1,
        max_length=200,
        description=(
            "prefix of every outlet's source_id: lets LabRecorder re-find a restarted daemon"
        ),
    )
    max_buffered_s: int = Field(
        default=360, gt=0, le=3600, description="seconds liblsl keeps for a slow consumer"
    )


class LslOutlets(Component[LslConfig]):
    """Pushes emobot's streams and markers to LSL outlets."""

    Config: ClassVar[type[PluginConfig]] = LslConfig
    consumes: ClassVar[tuple[type[Event], ...]] = (
        EdaSamples, BvpSamples, AccSamples, TempSamples, ScrPeak, FaceEmotion, BoardObserved,
        SessionStarted, SessionEnded, GameStarted, StepStarted, RobotAction, Transition, Fault,
    )
    emits: ClassVar[tuple[type[Event], ...]] = ()
    queue_size = 4096
    # Outlives sessions: one server/outlet set for the daemon's whole life.
    session_scoped = False
    # Sensor packets dominate this queue; under overload an old packet is the thing to lose.
    overflow = "drop_oldest"

    def __init__(self, config: LslConfig, ctx: Context) -> None:
        super().__init__(config, ctx)
        assert isinstance(config, LslConfig)
        self.cfg = config
        self._outlets: dict[str, Any] = {}
        self._clock_map: lsl.ClockMap | None = None
        self.pushed: dict[str, int] = {}

    async def run(self) -> None:
        self._open()
        await asyncio.Event().wait()

    def _open(self) -> None:
        if self._outlets:
            return
        import pylsl

        self._clock_map = lsl.ClockMap.now(self.ctx.clock.now_ns(), pylsl.local_clock())
        for name in self.cfg.streams:
            spec = lsl.spec_of(name)
            info = lsl.stream_info(spec, source_id=f"{self.cfg.source_id}-{spec.name}")
            self._outlets[name] = pylsl.StreamOutlet(info, max_buffered=self.cfg.max_buffered_s)
            self.pushed[name] = 0
        self.ctx.log.info("lsl.outlets_open", streams=list(self._outlets))

    @property
    def clock_map(self) -> lsl.ClockMap:
        self._open()
        assert self._clock_map is not None
        return self._clock_map

    async def handle(self, event: Event) -> None:
        self._open()
        mapped = lsl.samples_of(event)
        if mapped is not None:
            self._push(*mapped)

    def _push(self, name: str, samples: Any, times_ns: list[int]) -> None:
        outlet = self._outlets.get(name)
        if outlet is None:  # a stream this config does not offer
            return
        cmap = self.clock_map
        stamps = [cmap.to_lsl(t) for t in times_ns]
        if len(stamps) == 1:
            outlet.push_sample(list(samples[0]), stamps[0])
        else:
            outlet.push_chunk(samples, stamps)
        self.pushed[name] += len(stamps)

    async def safe_stop(self) -> None:
        # Dropping the outlets unregisters them; liblsl flushes what inlets have not pulled.
        self._outlets.clear()
