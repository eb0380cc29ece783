"""Time, injected: every timestamp and every wait in emobot goes through a :class:`Clock`.

Two implementations:

* :class:`RealClock` — the event loop's monotonic time.
* :class:`VirtualClock` — an event loop whose time jumps to the next scheduled wake-up as soon
  as every task is idle (the approach of ``looptime``), so a 36-minute simulated session runs
  as fast as the CPU allows and is deterministic for a seed. It never jumps while real I/O is
  ready or while work handed to :meth:`Clock.run_blocking` is still running in a thread.

Use :func:`run` (or :func:`new_event_loop`) to get a loop driven by the wanted clock.
"""

from __future__ import annotations

import asyncio
import contextlib
import selectors
import threading
import time
from collections.abc import Callable, Coroutine, Iterator
from typing import Any, Literal, Protocol, TypeVar, runtime_checkable

T = TypeVar("T")

ClockMode = Literal["real", "virtual"]


@runtime_checkable
class Clock(Protocol):
    """What components may ask of time."""

    virtual: bool

    def now_ns(self) -> int:
        """Current clock time in nanoseconds (monotonic or virtual)."""

    def now_s(self) -> float:
        """Current clock time in seconds."""

    def wall_ns(self) -> int:
        """Wall-clock time (Unix epoch ns) matching ``now_ns`` — for headers and file names."""

    async def sleep(self, seconds: float) -> None:
        """Wait ``seconds`` of clock time."""

    async def run_blocking(self, fn: Callable[..., T], *args: Any) -> T:
        """Run CPU-heavy or blocking ``fn`` off the loop (inline, deterministically, if virtual)."""

    def hold(self) -> contextlib.AbstractContextManager[None]:
        """Stand virtual time still during a real wait for a person (no-op on the real clock)."""


class RealClock:
    """Monotonic time of the running loop; blocking work goes to a thread."""

    virtual = False

    def __init__(self) -> None:
        self._wall_anchor_ns = time.time_ns() - time.monotonic_ns()

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def now_s(self) -> float:
        return time.monotonic()

    def wall_ns(self) -> int:
        return self._wall_anchor_ns + time.monotonic_ns()

    async def sleep(self, seconds: float) -> None:
        await asyncio.sleep(seconds)

    async def run_blocking(self, fn: Callable[..., T], *args: Any) -> T:
        return await asyncio.to_thread(fn, *args)

    @contextlib.contextmanager
    def hold(self) -> Iterator[None]:
        """Nothing to hold: real time runs on (see :meth:`VirtualClock.hold`)."""
        yield


class _VirtualSelector(selectors.DefaultSelector):
    """A selector that, instead of sleeping, advances the virtual time by the timeout."""

    #: with callbacks ready, look at the file descriptors only every this many iterations: a
    #: poll costs ~5 us, and a simulated run is mostly callbacks (a thread's result or a
    #: signal's handler is queued without the poll; the poll only wakes an idle loop)
    POLL_EVERY = 16

    def __init__(self, clock: VirtualClock) -> None:
        super().__init__()
        self._clock = clock
        self._busy = 0

    def select(self, timeout: float | None = None) -> list[Any]:
        if timeout == 0:
            self._busy += 1
            if self._busy < self.POLL_EVERY:
                return []
        self._busy = 0
        ready = super().select(0)
        if ready or timeout == 0:
            return ready
        if self._clock._pending_threads:
            # Something real is still working; wait for it in real time, frozen virtual time.
            return super().select(0.05 if timeout is None else min(timeout, 0.05))
        if timeout is None:
            # Nothing scheduled and nothing ready: a real wait (e.g. for a signal or a socket).
            return super().select(0.05)
        self._clock._advance_ns(max(0, round(timeout * 1e9)))
        return []


class VirtualClock:
    """Virtual time owned by one event loop (see :func:`new_event_loop`)."""

    virtual = True

    def __init__(self, *, start_ns: int = 0, wall_anchor_ns: int | None = None) -> None:
        self._now_ns = start_ns
        self._wall_anchor_ns = (
            1_700_000_000_000_000_000 if wall_anchor_ns is None else wall_anchor_ns
        )
        self._pending_threads = 0
        self._lock = threading.Lock()

    def _advance_ns(self, delta_ns: int) -> None:
        self._now_ns += delta_ns

    def loop_time(self) -> float:
        return self._now_ns / 1e9

    def now_ns(self) -> int:
        return self._now_ns

    def now_s(self) -> float:
        return self._now_ns / 1e9

    def wall_ns(self) -> int:
        return self._wall_anchor_ns + self._now_ns

    async def sleep(self, seconds: float) -> None:
        await asyncio.sleep(seconds)

    async def run_blocking(self, fn: Callable[..., T], *args: Any) -> T:
        # Inline: a thread would finish at an unpredictable virtual time.
        return fn(*args)

    @contextlib.contextmanager
    def hold(self) -> Iterator[None]:
        """Stand virtual time still while a person is asked something (a real wait).

        Wizard-of-Oz decisions use it: the simulated world must not run on while the operator
        reads the proposal. Waits inside must use wall-clock timeouts.
        """
        with self._lock:
            self._pending_threads += 1
        try:
            yield
        finally:
            with self._lock:
                self._pending_threads -= 1

    async def in_thread(self, fn: Callable[..., T], *args: Any) -> T:
        """Run truly blocking I/O in a thread; virtual time stands still until it returns."""
        with self._lock:
            self._pending_threads += 1
        try:
            return await asyncio.to_thread(fn, *args)
        finally:
            with self._lock:
                self._pending_threads -= 1


class _VirtualLoop(asyncio.SelectorEventLoop):
    def __init__(self, clock: VirtualClock) -> None:
        super().__init__(selector=_VirtualSelector(clock))
        self._virtual_clock = clock
        # Timers due within this slack fire together; keep it tight for determinism.
        self._clock_resolution = 1e-9

    def time(self) -> float:
        return self._virtual_clock.loop_time()


def new_event_loop(mode: ClockMode, *, start_ns: int = 0,
                   wall_anchor_ns: int | None = None) -> tuple[asyncio.AbstractEventLoop, Clock]:
    """A fresh event loop and the clock that drives it.

    ``start_ns`` and ``wall_anchor_ns`` set a virtual clock's origin (a replay starts where the
    recorded session started); a real clock ignores them.
    """
    if mode == "virtual":
        vclock = VirtualClock(start_ns=start_ns, wall_anchor_ns=wall_anchor_ns)
        return _VirtualLoop(vclock), vclock
    return asyncio.new_event_loop(), RealClock()


def run(main: Callable[[Clock], Coroutine[Any, Any, T]], mode: ClockMode = "real", *,
        start_ns: int = 0, wall_anchor_ns: int | None = None) -> T:
    """Run ``main(clock)`` to completion on a new loop driven by a ``mode`` clock."""
    loop, clock = new_event_loop(mode, start_ns=start_ns, wall_anchor_ns=wall_anchor_ns)
    try:
        asyncio.set_event_loop(loop)
        return loop.run_until_complete(main(clock))
    finally:
        with contextlib.suppress(Exception):
            loop.run_until_complete(loop.shutdown_asyncgens())
            loop.run_until_complete(loop.shutdown_default_executor())
        asyncio.set_event_loop(None)
        loop.close()


@contextlib.asynccontextmanager
async def wall_timeout(seconds: float) -> Any:
    """Like ``asyncio.timeout(seconds)`` but in **wall-clock** time, on either clock.

    On a virtual-clock loop ``asyncio.timeout`` is virtual: while any timer is pending the
    loop's time jumps and a virtual deadline may never be reached (or is reached at once). A
    thread timer reschedules the timeout to "now" when the real seconds have passed; the
    thread-safe call wakes the selector, so it fires even while virtual time is frozen or
    racing. Raises ``TimeoutError`` like ``asyncio.timeout``.
    """
    loop = asyncio.get_running_loop()
    async with asyncio.timeout(None) as cm:

        def expire() -> None:
            if cm.expired() or cm.when() is not None:
                return
            cm.reschedule(loop.time())

        timer = threading.Timer(seconds, loop.call_soon_threadsafe, args=(expire,))
        timer.daemon = True
        timer.start()
        try:
            yield cm
        finally:
            timer.cancel()
