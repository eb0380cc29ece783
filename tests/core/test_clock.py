"""The virtual clock jumps over idle time and is deterministic."""

import asyncio
import time

from emobot.clock import RealClock, new_event_loop, run
from emobot.testing import WAIT_S


def test_virtual_clock_skips_idle_time():
    async def main(clock):
        t0 = clock.now_ns()
        await clock.sleep(3600)
        return clock.now_ns() - t0

    wall = time.perf_counter()
    elapsed = run(main, "virtual")
    assert elapsed == 3600 * 10**9
    assert time.perf_counter() - wall < WAIT_S  # an hour of clock time


def test_virtual_clock_orders_concurrent_sleepers_deterministically():
    async def main(clock):
        log = []

        async def sleeper(name, delays):
            for d in delays:
                await clock.sleep(d)
                log.append((clock.now_ns(), name))

        await asyncio.gather(sleeper("a", [0.5, 1.0, 0.25]), sleeper("b", [0.75, 0.75]),
                             sleeper("c", [2.0]))
        return log

    first = run(main, "virtual")
    assert first == run(main, "virtual")
    assert [t for t, _ in first] == sorted(t for t, _ in first)
    assert first[-1][0] == 2 * 10**9


def test_virtual_clock_waits_for_real_threads_without_advancing():
    async def main(clock):
        t0 = clock.now_ns()
        result = await clock.in_thread(lambda: (time.sleep(0.05), 42)[1])
        return result, clock.now_ns() - t0

    result, advanced = run(main, "virtual")
    assert result == 42 and advanced == 0


def test_virtual_timeouts_fire_in_virtual_time():
    async def main(clock):
        try:
            async with asyncio.timeout(10):
                await asyncio.Event().wait()
        except TimeoutError:
            return clock.now_s()
        return None

    assert run(main, "virtual") == 10.0


def test_real_clock_is_monotonic():
    loop, clock = new_event_loop("real")
    loop.close()
    assert isinstance(clock, RealClock)
    a = clock.now_ns()
    assert clock.now_ns() >= a
    assert abs(clock.wall_ns() - time.time_ns()) < 10**9


def test_a_busy_virtual_loop_still_serves_its_sockets():
    """With callbacks always ready the loop polls its descriptors only every few iterations;
    a ready socket is still served within that many, and virtual time does not move."""
    import socket

    from emobot.clock import _VirtualSelector

    loop, clock = new_event_loop("virtual")
    a, b = socket.socketpair()
    a.setblocking(False)
    spins = 0
    served: list[int] = []

    def spin() -> None:
        nonlocal spins
        spins += 1
        if not served and spins < 10_000:
            loop.call_soon(spin)

    def readable() -> None:
        served.append(spins)
        a.recv(16)
        loop.remove_reader(a)

    async def main() -> None:
        loop.add_reader(a, readable)
        await asyncio.sleep(0)
        b.send(b"x")
        loop.call_soon(spin)
        while not served and spins < 10_000:
            await asyncio.sleep(0)

    try:
        loop.run_until_complete(main())
    finally:
        loop.close()
        a.close()
        b.close()
    assert served and served[0] <= _VirtualSelector.POLL_EVERY + 2
    assert clock.now_ns() == 0
