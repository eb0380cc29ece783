"""The EDA arousal plugin: conformance, a full run through the runtime, staleness off the clock."""

from __future__ import annotations

import asyncio
from typing import ClassVar

import pytest

from emobot.bus import Bus, dispatch
from emobot.clock import Clock, run
from emobot.config import parse
from emobot.errors import PluginError
from emobot.events import ArousalState, EdaSample, Event, ScrPeak
from emobot.perception.eda_synth import EdaStream, peak_delay_s
from emobot.plugin import Component, PluginConfig, load, register, unregister, validate_config
from emobot.runtime import App
from emobot.testing import EventProbe, make_context
from emobot.testing.conformance import check_component
from plugins.eda_arousal.handler import EdaArousal, EdaArousalConfig

NS = 1_000_000_000
#: onsets (s) of the responses the fake wristband produces; the third straddles t = 30 s
ONSETS_S = (4.0, 23.0, 29.2, 46.0)
STREAM_S = 60.0
SILENCE_S = 30.0


class FakeE4Config(PluginConfig):
    seconds: float = STREAM_S
    silence_s: float = SILENCE_S
    off_wrist: bool = False


class FakeE4(Component):
    """A 4 Hz wristband built on EdaStream: SCRs at ONSETS_S, then silence, then it returns."""

    Config: ClassVar[type[PluginConfig]] = FakeE4Config
    emits: ClassVar[tuple[type[Event], ...]] = (EdaSample,)
    role = "sensor"

    async def run(self) -> None:
        cfg = self.config
        assert isinstance(cfg, FakeE4Config)
        stream = EdaStream(seed=self.ctx.seed, noise_us=0.002, wander_us=0.03,
                           off_wrist=cfg.off_wrist)  # fmt: skip
        for onset in ONSETS_S:
            stream.trigger(onset, 0.25)
        while stream.next_t_s < cfg.seconds:
            t_s, value = stream.next_sample()
            await self.ctx.clock.sleep(t_s - self.ctx.clock.now_s())
            self.ctx.emit(EdaSample, value_us=value, device_t_s=t_s)
        await self.ctx.clock.sleep(cfg.silence_s)


@pytest.fixture
def fake_e4():  # noqa: ANN201 - fixture
    register("emobot.drivers", "fake_e4", FakeE4)
    yield
    unregister("emobot.drivers", "fake_e4")


def _run_app(extra: str = "", driver: str = "") -> list[Event]:
    loaded = parse(f"""
seed = 3
[drivers.fake_e4]
{driver}
[interpreters.eda_arousal]
window_s = 10.0
{extra}
""", environ={})  # fmt: skip

    probes: list[EventProbe] = []

    async def main(clock: Clock) -> list[Event]:
        app = App(loaded, clock, record=False, on_bus=lambda bus: probes.append(EventProbe(bus)))
        await app.run()
        return probes[0].events

    return run(main, "virtual")


def test_entry_point_loads_the_plugin() -> None:
    """``eda_arousal`` resolves, through its entry point, to this class."""
    assert load("emobot.handlers", "eda_arousal") is EdaArousal


async def test_conformance() -> None:
    """Starts, stops on cancel, emits only ScrPeak/ArousalState, config round-trips."""
    ctx = make_context("eda_arousal")
    stream = EdaStream(seed=1)
    stream.trigger(2.0, 0.3)
    feed = []
    for _ in range(80):
        t_s, v = stream.next_sample()
        feed.append(ctx.make(EdaSample, t_ns=round(t_s * NS), value_us=v))
    probe = await check_component(EdaArousal, {"window_s": 5.0, "amplitude_min_us": 0.04},
                                  feed=feed, ctx=ctx)  # fmt: skip
    assert len(probe.of(ScrPeak)) == 1
    assert [s.n_scr for s in probe.of(ArousalState)] == [1, 0, 0]


def test_full_run_through_the_runtime(fake_e4: None) -> None:
    """Peaks at the right times, one state per window, the boundary SCR once, then stale."""
    events = _run_app()
    samples = [e for e in events if isinstance(e, EdaSample)]
    peaks = [e for e in events if isinstance(e, ScrPeak)]
    states = [e for e in events if isinstance(e, ArousalState)]
    assert len(samples) == STREAM_S * 4

    # Every response once, its peak near the truth, caused by the sample that confirmed it.
    truth = [o + peak_delay_s() for o in ONSETS_S]
    assert [round(p.peak_t_ns / NS - t, 1) for p, t in zip(peaks, truth, strict=True)] == pytest.approx(
        [0.0] * 4, abs=0.5
    )
    sample_ids = {s.event_id for s in samples}
    assert all(p.cause_id in sample_ids for p in peaks)
    assert all(p.amplitude_us == pytest.approx(0.25, rel=0.25) for p in peaks)
    # Published as soon as confirmed: within a few seconds of the peak.
    assert all(0 < p.t_ns - p.peak_t_ns < 3 * NS for p in peaks)

    by_start = {s.window_start_ns // NS: s for s in states}
    assert [by_start[k].n_scr for k in range(0, 60, 10)] == [1, 0, 1, 1, 1, 0]
    assert [by_start[k].present for k in range(0, 60, 10)] == [True, False, True, True, True, False]
    assert all(by_start[k].signal == "ok" for k in range(0, 60, 10))
    # A window is published once its peaks are settled (confirm_s + filter delay after it ends).
    assert all(s.t_ns >= s.window_end_ns + 3 * NS for s in states)

    # The stream stops at 60 s; the clock alone flags the later windows as stale.
    last_sample = samples[-1].t_ns
    stale = [s for s in states if s.signal == "stale"]
    assert [s.window_start_ns // NS for s in stale] == [60, 70]
    assert all(s.t_ns > last_sample + 5 * NS and s.cause_id is None for s in stale)
    assert all(not s.present for s in stale)


def test_off_wrist_stream_reports_no_signal(fake_e4: None) -> None:
    """A wristband off the skin reads ~0 µS: every window is 'no_signal', no SCR."""
    events = _run_app(driver="off_wrist = true\nseconds = 30.0\nsilence_s = 0.0")
    states = [e for e in events if isinstance(e, ArousalState)]
    assert not [e for e in events if isinstance(e, ScrPeak)]
    assert [s.signal for s in states[:2]] == ["no_signal", "no_signal"]
    assert all(s.n_scr == 0 and not s.present for s in states)


def test_dead_stream_flagged_on_a_plain_bus_with_a_virtual_clock() -> None:
    """Wired by hand: a real Bus, dispatch and run(); samples stop, stale states still come."""

    async def main(clock: Clock) -> tuple[list[ArousalState], int]:
        bus = Bus()
        ctx = make_context("eda", bus=bus, clock=clock)
        comp = EdaArousal(EdaArousalConfig(window_s=5.0, stale_timeout_s=2.0), ctx)
        probe = EventProbe(bus, ArousalState)
        sub = bus.subscribe(EdaArousal.consumes, overflow=EdaArousal.overflow)
        tasks = [asyncio.create_task(dispatch(sub, comp.handle, component="eda")),
                 asyncio.create_task(comp.run())]  # fmt: skip
        stream = EdaStream(seed=2)
        for _ in range(24):  # 6 s of samples, then nothing
            await clock.sleep(0.25)
            bus.publish(ctx.make(EdaSample, value_us=stream.next_sample()[1]))
        last = clock.now_ns()
        await clock.sleep(30)
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        return probe.of(ArousalState), last

    states, last = run(main, "virtual")
    assert [(s.window_start_ns // NS, s.signal) for s in states[:2]] == [(0, "ok"), (5, "stale")]
    assert len(states) >= 6
    assert all(s.signal == "stale" and s.t_ns > last + 2 * NS for s in states[1:])


def test_bad_config_is_refused_with_the_key_named() -> None:
    """Unknown keys, impossible filters and windows shorter than min_window_s are refused."""
    with pytest.raises(PluginError, match="treshold"):
        validate_config(EdaArousal, {"treshold": 0.05}, where="interpreters.eda_arousal")
    with pytest.raises(PluginError, match="Nyquist"):
        validate_config(EdaArousal, {"lowpass_hz": 2.0}, where="interpreters.eda_arousal")
    with pytest.raises(PluginError, match="window_s"):
        validate_config(EdaArousal, {"window_s": 2.0}, where="interpreters.eda_arousal")
    cfg = validate_config(EdaArousal, {"amplitude_min_us": 0.1, "window_s": 20},
                          where="interpreters.eda_arousal")  # fmt: skip
    assert isinstance(cfg, EdaArousalConfig)
    assert cfg.scr_params().amplitude_min_us == 0.1
