"""The EDA arousal plugin: conformance, a full run through the runtime, staleness off the clock,
packets of samples (``EdaSamples``) counted exactly as the same samples one at a time."""

from __future__ import annotations

import asyncio
from typing import ClassVar

import pytest
import structlog

from emobot.bus import Bus, dispatch
from emobot.clock import Clock, run
from emobot.config import parse
from emobot.errors import PluginError
from emobot.events import ArousalState, EdaSamples, Event, ScrPeak, SessionEnded, SessionStarted
from emobot.perception.eda_synth import EdaStream, peak_delay_s
from emobot.perception.scr import Scr, ScrCounter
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
    #: samples per packet: 6 is what one BLE notification of the E4 holds
    packet: int = 6


class FakeE4(Component):
    """A 4 Hz wristband built on EdaStream: SCRs at ONSETS_S, then silence, then it returns.

    Samples arrive in packets of ``packet`` (as the E4's BLE notifications: 6 EDA samples),
    each published once its last sample has been taken."""

    Config: ClassVar[type[PluginConfig]] = FakeE4Config
    emits: ClassVar[tuple[type[Event], ...]] = (EdaSamples,)
    role = "sensor"

    async def run(self) -> None:
        cfg = self.config
        assert isinstance(cfg, FakeE4Config)
        stream = EdaStream(seed=self.ctx.seed, noise_us=0.002, wander_us=0.03,
                           off_wrist=cfg.off_wrist)  # fmt: skip
        for onset in ONSETS_S:
            stream.trigger(onset, 0.25)
        while stream.next_t_s < cfg.seconds:
            t0_s = stream.next_t_s
            values = [stream.next_sample()[1] for _ in range(cfg.packet)
                      if stream.next_t_s < cfg.seconds]  # fmt: skip
            last_s = t0_s + (len(values) - 1) / stream.sampling_rate_hz
            await self.ctx.clock.sleep(last_s - self.ctx.clock.now_s())
            self.ctx.emit(EdaSamples, t0_ns=round(t0_s * NS), rate_hz=stream.sampling_rate_hz,
                          device_t0_s=t0_s, values_us=tuple(values))
        await self.ctx.clock.sleep(cfg.silence_s)


@pytest.fixture
def fake_e4():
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
    for _ in range(20):
        t_s = stream.next_t_s
        values = tuple(stream.next_sample()[1] for _ in range(4))
        feed.append(ctx.make(EdaSamples, t_ns=round((t_s + 0.75) * NS), t0_ns=round(t_s * NS),
                             rate_hz=4.0, values_us=values))  # fmt: skip
    probe = await check_component(EdaArousal, {"window_s": 5.0, "amplitude_min_us": 0.04},
                                  feed=feed, ctx=ctx)  # fmt: skip
    assert len(probe.of(ScrPeak)) == 1
    assert [s.n_scr for s in probe.of(ArousalState)] == [1, 0, 0]


def test_full_run_through_the_runtime(fake_e4: None) -> None:
    """Peaks at the right times, one state per window, the boundary SCR once, then stale."""
    events = _run_app()
    packets = [e for e in events if isinstance(e, EdaSamples)]
    peaks = [e for e in events if isinstance(e, ScrPeak)]
    states = [e for e in events if isinstance(e, ArousalState)]
    assert sum(len(p) for p in packets) == STREAM_S * 4 and len(packets) == STREAM_S * 4 / 6

    # Every response once, its peak near the truth, caused by the packet that confirmed it.
    truth = [o + peak_delay_s() for o in ONSETS_S]
    assert [
        round(p.peak_t_ns / NS - t, 1) for p, t in zip(peaks, truth, strict=True)
    ] == pytest.approx([0.0] * 4, abs=0.5)
    packet_ids = {s.event_id for s in packets}
    assert all(p.cause_id in packet_ids for p in peaks)
    assert all(p.amplitude_us == pytest.approx(0.25, rel=0.25) for p in peaks)
    # Published as soon as confirmed: within a few seconds of the peak (plus the packet's span).
    assert all(0 < p.t_ns - p.peak_t_ns < 3 * NS + 1.5 * NS for p in peaks)

    by_start = {s.window_start_ns // NS: s for s in states}
    assert [by_start[k].n_scr for k in range(0, 60, 10)] == [1, 0, 1, 1, 1, 0]
    assert [by_start[k].present for k in range(0, 60, 10)] == [True, False, True, True, True, False]
    assert all(by_start[k].signal == "ok" for k in range(0, 60, 10))
    # A window is published once its peaks are settled (confirm_s + filter delay after it ends).
    assert all(s.t_ns >= s.window_end_ns + 3 * NS for s in states)

    # The stream stops at 60 s; the clock alone flags the later windows as stale.
    last_sample = int(packets[-1].sample_times_ns()[-1])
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
            bus.publish(ctx.make(EdaSamples, t0_ns=clock.now_ns(), rate_hz=4.0,
                                 values_us=(stream.next_sample()[1],)))  # fmt: skip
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


def test_a_silent_wristband_warns_in_a_session_and_not_between_sessions() -> None:
    """Stale in a session: a warning; stale after the session ended (the band came off): info;
    the next session starting on a stream still silent: a warning naming the subject."""

    async def main(clock: Clock) -> None:
        bus = Bus()
        ctx = make_context("eda", bus=bus, clock=clock)
        comp = EdaArousal(EdaArousalConfig(window_s=5.0, stale_timeout_s=2.0), ctx)
        sub = bus.subscribe(EdaArousal.consumes, overflow=EdaArousal.overflow)
        tasks = [asyncio.create_task(dispatch(sub, comp.handle, component="eda")),
                 asyncio.create_task(comp.run())]  # fmt: skip
        stream = EdaStream(seed=2)

        async def samples(seconds: float) -> None:
            for _ in range(int(seconds * 4)):
                await clock.sleep(0.25)
                bus.publish(ctx.make(EdaSamples, t0_ns=clock.now_ns(), rate_hz=4.0,
                                     values_us=(stream.next_sample()[1],)))  # fmt: skip

        for subject in ("S01", "S02"):
            bus.publish(ctx.make(SessionStarted, subject=subject, session_id=subject))
            await clock.sleep(1)
            await samples(6)
            await clock.sleep(10)  # the band goes quiet in the session
            await samples(3)
            bus.publish(ctx.make(SessionEnded, subject=subject, session_id=subject))
            await clock.sleep(10)  # the band comes off between subjects
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)

    with structlog.testing.capture_logs() as logs:
        run(main, "virtual")
    said = [(e["log_level"], e["event"], e.get("subject")) for e in logs
            if e["event"].startswith("eda_arousal.stale")]
    assert said == [
        ("warning", "eda_arousal.stale", None),  # S01, in the session
        ("info", "eda_arousal.stale", None),  # after S01 left
        ("warning", "eda_arousal.stale_at_session_start", "S02"),
        ("warning", "eda_arousal.stale", None),  # S02, in the session
        ("info", "eda_arousal.stale", None),
    ]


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


def _scr_stream(seconds: float = 120.0, seed: int = 5) -> tuple[list[int], list[float]]:
    stream = EdaStream(seed=seed, noise_us=0.002, wander_us=0.03)
    for onset in (5.0, 21.0, 33.5, 47.0, 52.0, 80.0, 99.0):
        stream.trigger(onset, 0.2)
    times, values = [], []
    while stream.next_t_s < seconds:
        t_s, v = stream.next_sample()
        times.append(round(t_s * NS))
        values.append(v)
    return times, values


@pytest.mark.parametrize("size", [1, 4, 6, 11, 64])
def test_packets_count_exactly_as_single_samples(size: int) -> None:
    """Any packet size: the same SCRs and windows, in the same order, as sample by sample."""
    times, values = _scr_stream()
    one = ScrCounter(window_s=10.0)
    single = [item for t, v in zip(times, values, strict=True) for item in one.push(t, v)]
    many = ScrCounter(window_s=10.0)
    packed = []
    for i in range(0, len(times), size):
        packed += many.push_packet(times[i:i + size], values[i:i + size],
                                   arrival_ns=times[min(i + size, len(times)) - 1])  # fmt: skip
    assert packed == single
    assert sum(isinstance(x, Scr) for x in single) == 7


def test_a_packet_after_lost_samples_breaks_the_detector() -> None:
    """gap_before > 0: no response is measured across the loss, even a short one."""
    times, values = _scr_stream()
    # A rise in progress: the response at 47 s peaks near 49 s; lose nothing, but say so.
    cut = times.index(round(48.0 * NS))
    plain, gapped = ScrCounter(window_s=10.0), ScrCounter(window_s=10.0)
    a = plain.push_packet(times[:cut], values[:cut]) + plain.push_packet(times[cut:], values[cut:])
    b = gapped.push_packet(times[:cut], values[:cut]) + gapped.push_packet(
        times[cut:], values[cut:], gap_before=3)
    peaks_a = [x.peak_t_ns for x in a if isinstance(x, Scr)]
    peaks_b = [x.peak_t_ns for x in b if isinstance(x, Scr)]
    assert len(peaks_b) == len(peaks_a) - 1
    assert not any(46 * NS < t < 51 * NS for t in peaks_b)
    assert any(46 * NS < t < 51 * NS for t in peaks_a)


def test_a_packet_with_mismatched_lengths_is_refused() -> None:
    with pytest.raises(ValueError, match="2 entries for 3 values"):
        ScrCounter().push_packet([0, 250_000_000], [1.0, 1.0, 1.0])
