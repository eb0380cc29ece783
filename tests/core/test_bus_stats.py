"""Overload is visible (issue 12): first-drop warnings, a ``never`` queue that reports once, and a
periodic ``BusStats`` event that the recording keeps."""

from __future__ import annotations

import asyncio

import pytest
import structlog

from emobot.bus import Bus, report_stats
from emobot.clock import Clock
from emobot.errors import QueueFull
from emobot.events import BusStats, EdaSamples, Fault, ShowFace, from_json, to_json
from emobot.testing import run_virtual


def eda(i: int) -> EdaSamples:
    return EdaSamples(t_ns=i, t0_ns=i, rate_hz=4.0, source="drivers.e4", event_id=f"drivers.e4#{i}",
                      values_us=(1.0,))


def face(i: int) -> ShowFace:
    return ShowFace(t_ns=i, source="plugins.policy", event_id=f"plugins.policy#{i}", face="happy")


def test_the_first_drop_warns_once_naming_the_subscriber() -> None:
    bus = Bus()
    bus.subscribe(EdaSamples, maxsize=2, overflow="drop_oldest", name="handler:eda_arousal")
    with structlog.testing.capture_logs() as logs:
        for i in range(50):
            bus.publish(eda(i))
    warnings = [e for e in logs if e["event"] == "bus.first_drop"]
    assert len(warnings) == 1 and warnings[0]["subscription"] == "handler:eda_arousal"
    assert warnings[0]["log_level"] == "warning"


def test_a_full_never_queue_reports_once_per_episode_and_refuses_fast() -> None:
    bus = Bus()
    commands = bus.subscribe(ShowFace, maxsize=2, overflow="never", name="driver:baxter")
    faults = bus.subscribe(Fault, maxsize=100)
    bus.publish(face(0))
    bus.publish(face(1))
    with structlog.testing.capture_logs() as logs:
        for i in range(2, 1002):
            with pytest.raises(QueueFull):
                bus.publish(face(i))
    assert commands.drops == 1000
    assert len(faults) == 1 and faults.get_nowait().code == "queue_full"
    assert sum(e["event"] == "bus.queue_full" for e in logs) == 1
    # it drains, recovers, and a new episode is reported again
    commands.get_nowait()
    bus.publish(face(2000))
    with pytest.raises(QueueFull):
        bus.publish(face(2001))
    assert len(faults) == 1


def test_refusing_is_not_much_slower_than_accepting() -> None:
    """Not a timing assertion on the machine: refusals must not each build a Fault."""
    bus = Bus()
    bus.subscribe(ShowFace, maxsize=1, overflow="never", name="full")
    faults = bus.subscribe(Fault, maxsize=100_000)
    bus.publish(face(0))
    for i in range(1, 2001):
        with pytest.raises(QueueFull):
            bus.publish(face(i))
    assert len(faults) == 1 and bus.published == 2002  # 2001 commands + 1 Fault


def test_bus_stats_are_published_periodically_with_new_drops() -> None:
    async def main(clock: Clock) -> list[BusStats]:
        bus = Bus()
        stats = bus.subscribe(BusStats, maxsize=100, name="observer")
        bus.subscribe(EdaSamples, maxsize=3, overflow="drop_oldest", name="slow")
        task = asyncio.create_task(report_stats(bus, clock, 10.0))
        for i in range(10):
            bus.publish(eda(i))
        await clock.sleep(25)
        task.cancel()
        return [stats.get_nowait() for _ in range(len(stats))]

    got = run_virtual(main)
    assert [s.t_ns for s in got] == [10_000_000_000, 20_000_000_000]
    slow = next(q for q in got[0].queues if q.name == "slow")
    assert (slow.queued, slow.drops, slow.new_drops, slow.maxsize) == (3, 7, 7, 3)
    assert next(q for q in got[1].queues if q.name == "slow").new_drops == 0
    assert from_json(to_json(got[0])) == got[0]  # recordable


def test_bus_stats_reach_the_recording_of_a_run_and_idle_periods_are_skipped(tmp_path) -> None:
    from emobot.config import parse
    from emobot.recording import read_recording
    from emobot.runtime import App

    cfg = parse(
        f"[recording]\ndir = '{tmp_path}'\n[runtime]\nbus_stats_s = 1.0\nexit_when_drivers_done "
        "= false\n",
        environ={},
    )

    async def main(clock: Clock) -> int:
        app = App(cfg, clock)

        async def stop_later() -> None:
            await clock.sleep(3.5)
            app.request_stop("test")

        stopper = asyncio.create_task(stop_later())
        code = await app.run()
        await stopper
        return code

    assert run_virtual(main) == 0
    files = sorted(tmp_path.glob("*.jsonl"))
    kinds = [e.kind for f in files for e in read_recording(f)]
    # reported once, then the idle periods are skipped (nothing changed), not three times
    assert kinds.count("bus_stats") == 1
