"""The EDA arousal interpreter: SCR peaks and one arousal state per window.

A thin adapter over :class:`emobot.perception.scr.ScrCounter` (the method is documented
there). It consumes ``EdaSamples`` packets (every sample at its own time, in order; a packet
with ``gap_before`` breaks the detector first) and emits

* ``ScrPeak`` as soon as a response is confirmed (``cause_id``: the packet that confirmed it);
* ``ArousalState`` once per window, when every peak in it is settled (``confirm_s`` plus the
  filter's half-span after the window's end): ``n_scr``, ``present = n_scr >= min_peaks`` and
  ``signal`` (``ok``, ``no_signal``, ``short`` or ``stale``).

Stale detection runs off the clock: ``run()`` polls the counter every ``poll_interval_s``, so a
dead stream is flagged even though no sample arrives to trigger anything. The log says so as a
warning while a session runs (or where no session was ever seen: a monitor without the step
machine); between sessions a silent wristband is expected (it comes off when a subject leaves),
so it is logged at info, and a session that starts on a stream still stale warns then.

A stream silent for longer than ``restart_after_s`` is over: polling pauses until the next
sample, and a sample that far from the previous one starts a fresh counter instead of closing
every window in between one by one (issue 12: one sample stamped 10**18 ns hung a replay).
"""

from __future__ import annotations

import asyncio
from typing import ClassVar

from pydantic import Field, model_validator

from emobot.events import ArousalState, EdaSamples, Event, ScrPeak, SessionEnded, SessionStarted
from emobot.perception.scr import Scr, ScrCounter, ScrParams, WindowResult
from emobot.plugin import Component, Context, PluginConfig


class EdaArousalConfig(PluginConfig, ScrParams):
    """``[interpreters.eda_arousal]``: the SCR method's constants plus the windowing."""

    window_s: float = Field(default=10.0, gt=0, le=3600, description="length of one arousal window")
    min_peaks: int = Field(
        default=1, ge=1, le=1000, description="SCRs per window that mean 'present'"
    )
    stale_timeout_s: float = Field(
        default=5.0, gt=0, le=3600, description="no sample for this long (clock time): stream stale"
    )
    poll_interval_s: float = Field(
        default=1.0, gt=0, le=3600, description="how often staleness is checked"
    )
    restart_after_s: float = Field(
        default=3600.0, gt=0, le=7 * 86400,
        description="silence after which the stream restarts (no windows are closed across it)",
    )

    @model_validator(mode="after")
    def _check_window(self) -> EdaArousalConfig:
        if self.window_s < self.min_window_s:
            raise ValueError(
                f"window_s ({self.window_s}) is shorter than min_window_s ({self.min_window_s})"
            )
        return self

    def scr_params(self) -> ScrParams:
        """The method's constants alone."""
        return ScrParams.model_validate(self.model_dump(include=set(ScrParams.model_fields)))


class EdaArousal(Component[EdaArousalConfig]):
    """Counts SCRs in the EDA stream and reports arousal per window."""

    Config: ClassVar[type[PluginConfig]] = EdaArousalConfig
    consumes: ClassVar[tuple[type[Event], ...]] = (EdaSamples, SessionStarted, SessionEnded)
    emits: ClassVar[tuple[type[Event], ...]] = (ScrPeak, ArousalState)
    # A sensor stream: losing the oldest samples under overload beats blocking the bus.
    overflow = "drop_oldest"

    def __init__(self, config: EdaArousalConfig, ctx: Context) -> None:
        super().__init__(config, ctx)
        if not isinstance(config, EdaArousalConfig):
            raise TypeError(f"EdaArousal needs an EdaArousalConfig, got {type(config).__name__}")
        self.cfg = config
        self.counter = self._new_counter()
        self._stale = False
        #: None until a session event is seen; then whether a session is running
        self._in_session: bool | None = None
        self._last_t_ns: int | None = None
        self._last_arrival_ns: int | None = None
        self._sample = asyncio.Event()

    def _new_counter(self) -> ScrCounter:
        cfg = self.cfg
        return ScrCounter(
            cfg.scr_params(), window_s=cfg.window_s, stale_timeout_s=cfg.stale_timeout_s
        )

    async def run(self) -> None:
        """Check for a stale stream every ``poll_interval_s`` of clock time."""
        restart_ns = int(self.cfg.restart_after_s * 1e9)
        while True:
            now = self.ctx.clock.now_ns()
            if self._last_arrival_ns is not None and now - self._last_arrival_ns > restart_ns:
                # Silent for so long that the stream is over: wait for it to come back rather
                # than waking every poll_interval_s for as long as it stays away.
                self._sample.clear()
                await self._sample.wait()
                continue
            self._publish(self.counter.poll(now), cause_id=None)
            stale = self.counter.stale(now)
            if stale and not self._stale:
                say = self.ctx.log.info if self._in_session is False else self.ctx.log.warning
                say("eda_arousal.stale", timeout_s=self.cfg.stale_timeout_s, t_ns=now,
                    between_sessions=self._in_session is False)
            self._stale = stale
            await self.ctx.clock.sleep(self.cfg.poll_interval_s)

    async def handle(self, event: Event) -> None:
        """Feed one packet of EDA samples to the counter and publish what it settles."""
        if isinstance(event, SessionStarted):
            self._in_session = True
            if self._stale:
                self.ctx.log.warning("eda_arousal.stale_at_session_start", subject=event.subject,
                                     timeout_s=self.cfg.stale_timeout_s, t_ns=event.t_ns)
            return
        if isinstance(event, SessionEnded):
            self._in_session = False
            return
        if not isinstance(event, EdaSamples):
            return
        if self._stale:
            self.ctx.log.info("eda_arousal.resumed", t_ns=event.t_ns)
            self._stale = False
        now = self.ctx.clock.now_ns()
        last = self._last_t_ns
        if last is not None and abs(event.t0_ns - last) > self.cfg.restart_after_s * 1e9:
            self.ctx.log.warning("eda_arousal.stream_restarted", gap_s=(event.t0_ns - last) / 1e9)
            self.counter = self._new_counter()
        # A packet's few sample times, without building numpy arrays for them.
        times = event.sample_times_list()
        self._last_t_ns = times[-1]
        self._last_arrival_ns = now
        self._sample.set()
        out = self.counter.push_packet(
            times, event.values_us, arrival_ns=now, gap_before=event.gap_before
        )
        self._publish(out, cause_id=event.event_id)

    def _publish(self, items: list[Scr | WindowResult], *, cause_id: str | None) -> None:
        for item in items:
            if isinstance(item, Scr):
                self.ctx.emit(
                    ScrPeak,
                    cause_id=cause_id,
                    peak_t_ns=item.peak_t_ns,
                    onset_t_ns=item.onset_t_ns,
                    amplitude_us=item.amplitude_us,
                )
            else:
                self.ctx.emit(
                    ArousalState,
                    cause_id=cause_id,
                    window_start_ns=item.start_ns,
                    window_end_ns=item.end_ns,
                    n_scr=item.n_scr,
                    present=item.present(self.cfg.min_peaks),
                    signal=item.signal,
                )
