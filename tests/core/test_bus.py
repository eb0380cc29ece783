"""Bus: routing, overflow policies, order, thread-safe publish, contained handler errors."""

import asyncio
import threading

import pytest
import structlog

from emobot.bus import Bus, dispatch
from emobot.errors import QueueFull
from emobot.events import EdaSamples, Event, Fault, ShowFace, TempSamples
from emobot.testing import WAIT_S, until


def eda(i: int, source: str = "drivers.e4") -> EdaSamples:
    return EdaSamples(t_ns=i, t0_ns=i, rate_hz=4.0, source=source, event_id=f"{source}#{i}",
                      values_us=(float(i),))


def face(i: int) -> ShowFace:
    return ShowFace(t_ns=i, source="plugins.policy", event_id=f"plugins.policy#{i}", face="happy")


async def test_typed_subscription_gets_only_its_types_and_subclasses():
    bus = Bus()
    only_eda = bus.subscribe(EdaSamples)
    several = bus.subscribe((EdaSamples, ShowFace))
    everything = bus.subscribe(Event)
    bus.publish(eda(1))
    bus.publish(face(2))
    bus.publish(
        TempSamples(t_ns=3, t0_ns=3, rate_hz=4.0, source="x", event_id="x#3", values_c=(33.0,))
    )
    assert [e.kind for e in [only_eda.get_nowait()]] == ["eda_samples"]
    assert only_eda.get_nowait() is None
    assert [several.get_nowait().kind, several.get_nowait().kind] == ["eda_samples", "show_face"]
    assert len(everything) == 3


async def test_drop_oldest_counts_drops_and_keeps_newest():
    bus = Bus()
    sub = bus.subscribe(EdaSamples, maxsize=3, overflow="drop_oldest")
    for i in range(10):
        bus.publish(eda(i))
    assert sub.drops == 7
    assert [sub.get_nowait().t_ns for _ in range(3)] == [7, 8, 9]
    assert bus.stats()[sub.name]["drops"] == 7


async def test_never_queue_overflow_raises_and_publishes_a_fault():
    bus = Bus()
    commands = bus.subscribe(ShowFace, maxsize=2, overflow="never", name="driver:baxter")
    faults = bus.subscribe(Fault)
    other = bus.subscribe(ShowFace, maxsize=10)
    bus.publish(face(1))
    bus.publish(face(2))
    with pytest.raises(QueueFull, match="driver:baxter"):
        bus.publish(face(3))
    # the full queue kept what it had; nobody else lost the event; the loss is reported
    assert [commands.get_nowait().t_ns, commands.get_nowait().t_ns] == [1, 2]
    assert len(other) == 3
    fault = faults.get_nowait()
    assert fault.code == "queue_full" and fault.cause_id == "plugins.policy#3"
    assert commands.drops == 1


async def test_order_is_preserved_per_publisher_across_subscribers():
    bus = Bus()
    subs = [bus.subscribe(EdaSamples, maxsize=10_000) for _ in range(4)]
    for i in range(1000):
        bus.publish(eda(i, "a"))
        bus.publish(eda(i, "b"))
    for sub in subs:
        got = [sub.get_nowait() for _ in range(2000)]
        for src in ("a", "b"):
            ts = [e.t_ns for e in got if e.source == src]
            assert ts == list(range(1000))


async def test_async_iteration_wakes_on_publish_and_ends_on_close():
    bus = Bus()
    sub = bus.subscribe(EdaSamples)
    got = []

    async def consume():
        async for e in sub:
            got.append(e.t_ns)

    task = asyncio.create_task(consume())
    await asyncio.sleep(0)
    bus.publish(eda(1))
    bus.publish(eda(2))
    await asyncio.sleep(0)
    bus.close()
    await asyncio.wait_for(task, WAIT_S)
    assert got == [1, 2]


async def test_publish_threadsafe_from_other_threads():
    bus = Bus()
    bus.bind_loop()
    sub = bus.subscribe(EdaSamples, maxsize=10_000)

    def worker(name):
        for i in range(500):
            bus.publish_threadsafe(eda(i, name))

    threads = [threading.Thread(target=worker, args=(f"t{k}",)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    await until(lambda: len(sub) == 2000, what="every thread's events on the loop")
    got = [sub.get_nowait() for _ in range(2000)]
    for k in range(4):
        assert [e.t_ns for e in got if e.source == f"t{k}"] == list(range(500))


async def test_handler_exceptions_are_contained_and_logged_with_event_id():
    bus = Bus()
    sub = bus.subscribe(EdaSamples)
    seen = []

    async def handler(e):
        seen.append(e.t_ns)
        if e.t_ns == 2:
            raise RuntimeError("boom")

    for i in range(1, 4):
        bus.publish(eda(i))
    bus.close()
    with structlog.testing.capture_logs() as logs:
        await dispatch(sub, handler, component="test")
    assert seen == [1, 2, 3]
    errors = [entry for entry in logs if entry["event"] == "bus.handler_error"]
    assert len(errors) == 1 and errors[0]["event_id"] == "drivers.e4#2"


def test_subscribe_validates_arguments():
    bus = Bus()
    with pytest.raises(ValueError):
        bus.subscribe(EdaSamples, maxsize=0)
    with pytest.raises(ValueError):
        bus.subscribe(())


def test_tap_sees_every_event_in_publish_order_and_contains_errors():
    from emobot.bus import Bus
    from emobot.events import Fault

    bus = Bus()
    seen, faults = [], []
    t = bus.tap(seen.append)
    bus.tap(faults.append, Fault)

    def boom(event):
        raise RuntimeError("tap bug")

    bus.tap(boom, name="boom")
    for i in range(3):
        bus.publish(eda(i, source="s"))
    bus.publish(Fault(t_ns=9, source="s", event_id="s#9", code="x", message="m"))
    assert [e.event_id for e in seen] == ["s#0", "s#1", "s#2", "s#9"]
    assert [e.event_id for e in faults] == ["s#9"]
    t.close()
    bus.publish(eda(10, source="s"))
    assert len(seen) == 4
    assert "publish" not in vars(bus)  # nothing patched
