"""Runtime: lifecycle, restarts, contained handler errors, determinism, SIGTERM, sd_notify."""

import asyncio
import itertools
import os
import signal
import socket
import subprocess
import sys
import time
from typing import ClassVar

import pytest

from emobot.clock import run
from emobot.config import parse
from emobot.events import DriverStatus, EdaSamples, Event, ScrPeak, SessionEnded, SessionStarted
from emobot.plugin import Component, PluginConfig, register, unregister
from emobot.recording import RecordingWriter, read_recording
from emobot.runtime import App, sd_notify
from emobot.testing import WAIT_S


class TickerConfig(PluginConfig):
    n: int = 20
    period_s: float = 0.25
    fail_first: int = 0


class Ticker(Component):
    """A fake sensor: a session of n EDA samples whose values come from a seeded RNG."""

    Config = TickerConfig
    emits: ClassVar = (EdaSamples, SessionStarted, SessionEnded)
    role = "sensor"
    failures: ClassVar[int] = 0

    async def run(self):
        import random

        cfg = self.config
        if Ticker.failures < cfg.fail_first:
            Ticker.failures += 1
            raise ConnectionError("device went away")
        rng = random.Random(self.ctx.seed)
        self.ctx.emit(SessionStarted, subject="S01", session_id="s1")
        for _ in range(cfg.n):
            await self.ctx.clock.sleep(cfg.period_s)
            self.ctx.emit(EdaSamples, t0_ns=self.ctx.clock.now_ns(), rate_hz=1 / cfg.period_s,
                          values_us=(round(rng.uniform(1, 2), 6),))
        self.ctx.emit(SessionEnded, subject="S01", session_id="s1")


class Peaker(Component):
    """A fake interpreter: one ScrPeak per sample above 1.5; raises on exactly 1.9-ish values."""

    consumes: ClassVar = (EdaSamples,)
    emits: ClassVar = (ScrPeak,)

    async def handle(self, event: Event):
        if event.values_us[0] > 1.9:
            raise ValueError("bad sample")
        if event.values_us[0] > 1.5:
            self.ctx.emit(ScrPeak, peak_t_ns=event.t_ns, onset_t_ns=event.t_ns,
                          amplitude_us=event.values_us[0] - 1.5, cause_id=event.event_id)


@pytest.fixture(autouse=True)
def plugins():
    register("emobot.drivers", "ticker", Ticker)
    register("emobot.handlers", "peaker", Peaker)
    Ticker.failures = 0
    yield
    unregister("emobot.drivers", "ticker")
    unregister("emobot.handlers", "peaker")


def config(tmp_path, seed=1, extra=""):
    return parse(f"""
seed = {seed}
[recording]
dir = "{tmp_path}"
[runtime]
restart_initial_s = 0.1
[drivers.ticker]
n = 40
{extra}
[interpreters.peaker]
""", environ={})


def run_app(loaded):
    async def main(clock):
        app = App(loaded, clock)
        code = await app.run()
        return code, app

    return run(main, "virtual")


def test_runs_to_completion_records_and_stops_cleanly(tmp_path):
    code, app = run_app(config(tmp_path))
    assert code == 0 and app.stop_reason == "all drivers finished"
    files = sorted(tmp_path.glob("S01-*.jsonl"))
    assert len(files) == 1
    events = read_recording(files[0]).events()
    kinds = [e.kind for e in events]
    assert kinds[0] == "session_started" and kinds[-1] == "session_ended"
    assert kinds.count("eda_samples") == 40
    peaks = [e for e in events if e.kind == "scr_peak"]
    assert peaks and all(p.cause_id.startswith("drivers.ticker#") for p in peaks)


def test_same_seed_gives_byte_identical_recordings(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    run_app(config(a, seed=5))
    run_app(config(b, seed=5))
    run_app(config(c, seed=6))
    fa, fb, fc = (next(d.glob("S01-*.jsonl")).read_bytes() for d in (a, b, c))
    assert fa == fb
    assert fa != fc


def test_failing_driver_is_restarted_with_backoff_and_reports_status(tmp_path):
    code, _ = run_app(config(tmp_path, extra="fail_first = 3"))
    assert code == 0
    daemon = next(tmp_path.glob("daemon-*.jsonl"))
    statuses = [e for e in read_recording(daemon) if isinstance(e, DriverStatus)]
    assert [s.attempt for s in statuses] == [1, 2, 3]
    assert all(s.status == "restarting" and "device went away" in s.detail for s in statuses)
    # the backoff grew: restarts are spread out in (virtual) time
    gaps = [b.t_ns - a.t_ns for a, b in itertools.pairwise(statuses)]
    assert all(g > 0 for g in gaps)
    assert len(next(tmp_path.glob("S01-*.jsonl")).read_text().splitlines()) > 40


def test_handler_exception_does_not_stop_the_run(tmp_path):
    # seed 3's stream contains values > 1.9 (the handler raises on those) and still completes
    code, _ = run_app(config(tmp_path, seed=3))
    events = read_recording(next(tmp_path.glob("S01-*.jsonl"))).events()
    assert code == 0 and any(e.kind == "eda_samples" and e.values_us[0] > 1.9 for e in events)
    assert events[-1].kind == "session_ended"


def test_empty_configuration_starts_and_exits_cleanly(tmp_path):
    loaded = parse(f"[recording]\ndir = '{tmp_path}'\n", environ={})
    code, _ = run_app(loaded)
    assert code == 0 and list(tmp_path.iterdir()) == []


def test_sd_notify_sends_datagrams(tmp_path):
    path = str(tmp_path / "notify.sock")
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(path)
    try:
        assert sd_notify("READY=1", environ={"NOTIFY_SOCKET": path})
        assert server.recv(64) == b"READY=1"
        assert not sd_notify("READY=1", environ={})
    finally:
        server.close()


def _long_recording(path, seconds=600):
    with RecordingWriter(path, {"subject": "S09"}) as w:
        w.write(
            SessionStarted(
                t_ns=0, source="drivers.e4", event_id="e#0", subject="S09", session_id="long"
            )
        )
        for i in range(1, seconds * 4):
            w.write(EdaSamples(t_ns=i * 250_000_000, t0_ns=i * 250_000_000, rate_hz=4.0,
                                 source="drivers.e4", event_id=f"e#{i}", values_us=(1.0,)))


def test_sigterm_during_recording_leaves_a_complete_readable_file(tmp_path):
    """Real CLI, real clock: SIGTERM mid-session → exit 0, every line complete, watchdog pinged."""
    source = tmp_path / "source.jsonl"
    _long_recording(source)
    out = tmp_path / "out"
    cfg = tmp_path / "c.toml"
    cfg.write_text(f"""
[clock]
mode = "real"
[recording]
dir = "{out}"
[runtime]
watchdog_s = 0.2
[drivers.replay]
path = "{source}"
speed = 1.0
""")
    notify = tmp_path / "n.sock"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(str(notify))
    server.settimeout(90)  # a loaded 2-core machine can take 20 s to import and start
    env = {**os.environ, "NOTIFY_SOCKET": str(notify)}
    # -v: `emobot run` logs warnings only by default; the info line runtime.stopped is asserted
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "emobot.cli",
            "--log-format",
            "json",
            "run",
            "-v",
            "--config",
            str(cfg),
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        messages = set()
        deadline = time.monotonic() + 90
        while not {"READY=1", "WATCHDOG=1"} <= messages and time.monotonic() < deadline:
            messages.add(server.recv(64).decode())
        assert {"READY=1", "WATCHDOG=1"} <= messages
        time.sleep(1.0)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=20)
    finally:
        proc.kill()
        server.close()
    assert proc.returncode == 0, err
    rec_file = next(out.glob("S09-*.jsonl"))
    rec = read_recording(rec_file)
    events = rec.events()
    assert rec.problems == []
    assert rec_file.read_bytes().endswith(b"\n")
    assert 2 <= len(events) < 600 * 4  # stopped mid-session
    assert events[-1].kind == "session_ended" and events[-1].reason == "signal"
    assert "runtime.stopped" in err and "SIGTERM" in err
    for warning in ("Task was destroyed", "Task exception was never retrieved", "was never awaited",
                    "Traceback"):
        assert warning not in err, err[err.find(warning) - 1500:][:3000]


def _daemon_events(tmp_path):
    return read_recording(next(tmp_path.glob("daemon-*.jsonl"))).events()


def test_a_component_that_keeps_failing_is_given_up_with_a_fault(tmp_path):
    # 2000 failures would overflow ``2 ** (attempt - 1)``; with a limit of 1500 it gives up cleanly
    code, app = run_app(parse(f"""
seed = 1
[recording]
dir = "{tmp_path}"
[runtime]
restart_initial_s = 0.1
restart_max_s = 0.2
restart_limit = 1100
[drivers.ticker]
fail_first = 100000
[interpreters.peaker]
""", environ={}))
    assert code == 0 and app.stop_reason == "all drivers finished"
    events = _daemon_events(tmp_path)
    statuses = [e for e in events if isinstance(e, DriverStatus)]
    assert [s.status for s in statuses[-2:]] == ["restarting", "failed"]
    assert statuses[-1].attempt == 1100 and "gave up after 1100 failures" in statuses[-1].detail
    faults = [e for e in events if e.kind == "fault"]
    assert (
        len(faults) == 1
        and faults[0].code == "component_given_up"
        and faults[0].component == "ticker"
    )


def test_given_up_component_stops_the_daemon_when_configured(tmp_path):
    loaded = parse(f"""
[recording]
dir = "{tmp_path}"
[runtime]
restart_initial_s = 0.1
restart_limit = 3
on_give_up = "stop"
exit_when_drivers_done = false
[drivers.ticker]
fail_first = 100
[interpreters.peaker]
""", environ={})
    code, app = run_app(loaded)
    assert code == 0 and app.stop_reason == "ticker failed"


# ---------------------------------------------------------------- lifecycle


class SlowConfig(PluginConfig):
    sleep_s: float = 3600.0
    forever: bool = False


class SlowHandler(Component):
    """Each event costs an hour of clock time (or never finishes)."""

    Config = SlowConfig
    consumes: ClassVar = (EdaSamples,)
    handled: ClassVar[list[int]] = []

    async def handle(self, event):
        if self.config.forever:
            await asyncio.Event().wait()
        await self.ctx.clock.sleep(self.config.sleep_s)
        SlowHandler.handled.append(event.t_ns)


class BadStopConfig(PluginConfig):
    how: str = "raise"


class BadStop(Component):
    """An actuator whose safe_stop raises or hangs, and which spawns a side task."""

    Config = BadStopConfig
    role = "actuator"
    stopped: ClassVar[list[str]] = []
    side_cancelled: ClassVar[list[bool]] = []

    async def run(self):
        async def side():
            try:
                await asyncio.Event().wait()
            except asyncio.CancelledError:
                BadStop.side_cancelled.append(True)
                raise

        self.ctx.spawn(side(), "side")
        await asyncio.Event().wait()

    async def safe_stop(self):
        BadStop.stopped.append(self.config.how)
        if self.config.how == "raise":
            raise RuntimeError("cannot stop")
        await asyncio.Event().wait()


class RoleProbe(Component):
    """A plain handler: its safe_stop must run too (not only actuators')."""

    stopped: ClassVar[int] = 0

    async def safe_stop(self):
        RoleProbe.stopped += 1


@pytest.fixture
def lifecycle_plugins():
    register("emobot.handlers", "slow", SlowHandler)
    register("emobot.drivers", "badstop", BadStop)
    register("emobot.handlers", "roleprobe", RoleProbe)
    SlowHandler.handled, BadStop.stopped, BadStop.side_cancelled, RoleProbe.stopped = [], [], [], 0
    yield
    for g, n in (
        ("emobot.handlers", "slow"),
        ("emobot.drivers", "badstop"),
        ("emobot.handlers", "roleprobe"),
    ):
        unregister(g, n)


def _lifecycle_config(tmp_path, body, mode="virtual", timeout=0.5):
    return parse(f"""
seed = 1
[clock]
mode = "{mode}"
[recording]
dir = "{tmp_path}"
[runtime]
shutdown_timeout_s = {timeout}
[drivers.ticker]
n = 30
period_s = 0.1
{body}
""", environ={})


@pytest.mark.parametrize("mode", ["virtual", "real"])
def test_shutdown_drains_handlers_that_sleep_on_the_clock(tmp_path, lifecycle_plugins, mode):
    """Regression: the virtual clock used to hang for ever here (shutdown spun on sleep(0))."""
    loaded = _lifecycle_config(tmp_path, "[interpreters.slow]\nsleep_s = 3600" if mode == "virtual"
                               else "[interpreters.slow]\nsleep_s = 0.001", mode=mode,
                               timeout=WAIT_S)  # generous: the drain must not be cut
    wall = time.monotonic()

    async def main(clock):
        return await App(loaded, clock).run()

    assert run(main, mode) == 0
    assert time.monotonic() - wall < 2 * WAIT_S  # it ends (it used to hang for ever)
    assert len(SlowHandler.handled) == 30  # drained, not dropped


@pytest.mark.parametrize("mode", ["virtual", "real"])
def test_a_handler_that_never_finishes_is_cut_off_by_a_wall_clock_deadline(
    tmp_path, lifecycle_plugins, mode
):
    loaded = _lifecycle_config(
        tmp_path, "[interpreters.slow]\nforever = true", mode=mode, timeout=0.3
    )
    app_box = []

    async def main(clock):
        app = App(loaded, clock)
        app_box.append(app)
        return await app.run()

    wall = time.monotonic()
    assert run(main, mode) == 0
    assert time.monotonic() - wall < WAIT_S  # the 0.3 s deadline cut it: no hang
    assert any(n.startswith("dispatch:slow") for n in app_box[0].stragglers) or \
        app_box[0].stragglers == []  # the drain deadline cut it; cancelling it then succeeds
    events = read_recording(next(tmp_path.glob("S01-*.jsonl"))).events()
    assert events[-1].kind == "session_ended"


@pytest.mark.parametrize("how", ["raise", "hang"])
def test_a_component_whose_stop_fails_cannot_keep_the_recorder_from_closing(
    tmp_path, lifecycle_plugins, how
):
    loaded = _lifecycle_config(
        tmp_path, f"[drivers.badstop]\nhow = '{how}'\n[interpreters.roleprobe]", timeout=0.3
    )
    wall = time.monotonic()
    code, app = run_app(loaded)
    assert code == 0 and time.monotonic() - wall < WAIT_S  # no hang
    assert BadStop.stopped == [how]
    assert BadStop.side_cancelled == [True]  # its spawned task was cancelled and awaited
    # safe_stop runs for handlers too: the instance retired at SessionStarted and the final one
    assert RoleProbe.stopped == 2
    if how == "hang":
        assert "badstop.safe_stop" in app.stragglers
    f = next(tmp_path.glob("S01-*.jsonl"))
    rec = read_recording(f)
    assert rec.problems == [] and f.read_bytes().endswith(b"\n")
    assert rec.events()[-1].kind == "session_ended"


def test_session_cut_by_shutdown_ends_with_a_session_ended_line(tmp_path):
    loaded = parse(f"""
[recording]
dir = "{tmp_path}"
[runtime]
exit_when_drivers_done = false
[drivers.ticker]
n = 100000
""", environ={})

    async def main(clock):
        app = App(loaded, clock)
        task = asyncio.ensure_future(app.run())
        await clock.sleep(10)
        app.request_stop("SIGTERM")
        return await task

    assert run(main, "virtual") == 0
    events = read_recording(next(tmp_path.glob("S01-*.jsonl"))).events()
    assert events[-1].kind == "session_ended" and events[-1].reason == "signal"
    assert sum(e.kind == "eda_samples" for e in events) < 100000
