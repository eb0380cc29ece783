"""EventProbe, make_context, ScriptedDriver: the small fakes most tests need."""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Coroutine, Iterable, Sequence
from typing import Any, ClassVar, TypeVar, Unpack

from emobot.bus import Bus
from emobot.clock import Clock, RealClock, VirtualClock, new_event_loop, run, wall_timeout
from emobot.events import Event
from emobot.plugin import Component, Context, PluginConfig, RunInfo

E = TypeVar("E", bound=Event)
T = TypeVar("T")

#: How long a test waits for something that should happen (wall seconds). Generous on purpose:
#: a test waits on the event itself, so a quick machine never waits this long, and a saturated
#: one (a CPU hog beside the suite) does not fail a test that would pass; the limit only bounds a
#: hang. Tests that assert a deadline *fires* configure that deadline short instead.
WAIT_S = 30.0


class EventProbe:
    """Collects every event of ``types`` published on ``bus`` (synchronously, never drops).

    The probe is a :meth:`Bus.tap`, so it sees events in publish order even when nobody yields
    to the loop.
    """

    def __init__(self, bus: Bus, types: type[Event] | Iterable[type[Event]] = Event) -> None:
        self.types = (types,) if isinstance(types, type) else tuple(types)
        self.events: list[Event] = []
        self._bus = bus
        self._changed: asyncio.Event | None = None
        self._tap = bus.tap(self._seen, self.types, name="EventProbe")

    def _seen(self, event: Event) -> None:
        self.events.append(event)
        if self._changed is not None:
            self._changed.set()

    def of(self, cls: type[E]) -> list[E]:
        """The recorded events of class ``cls``."""
        return [e for e in self.events if isinstance(e, cls)]

    def kinds(self) -> list[str]:
        return [e.kind for e in self.events]

    def clear(self) -> None:
        self.events.clear()

    def close(self) -> None:
        self._tap.close()

    async def wait_for(self, cls: type[E], n: int = 1, *, timeout_s: float = WAIT_S,
                       where: Callable[[E], bool] | None = None) -> list[E]:
        """Wait until ``n`` events of ``cls`` (matching ``where``) were seen.

        Woken by the events themselves (no polling); bounded by ``timeout_s`` of **wall** time
        on either clock, so a virtual clock racing ahead cannot time it out early.
        """
        if self._changed is None:
            self._changed = asyncio.Event()
        async with wall_timeout(timeout_s):
            while True:
                got = [e for e in self.of(cls) if where is None or where(e)]
                if len(got) >= n:
                    return got
                self._changed.clear()
                await self._changed.wait()


async def until(predicate: Callable[[], Any], *, timeout_s: float = WAIT_S, what: str = "",
                poll_s: float = 0.001) -> Any:
    """Wait until ``predicate()`` is truthy; returns its value.

    For state that no event announces (a socket's peer, a counter in a fake). Checks after
    every ``poll_s`` of loop time (virtual time on a virtual loop, so it costs nothing), and
    fails with ``TimeoutError`` naming ``what`` after ``timeout_s`` **wall** seconds.
    """
    try:
        async with wall_timeout(timeout_s):
            while not (value := predicate()):
                await asyncio.sleep(poll_s)
            return value
    except TimeoutError:
        raise TimeoutError(f"until: {what or getattr(predicate, '__name__', 'condition')} "
                           f"not true after {timeout_s} s") from None


def make_context(name: str = "test", *, bus: Bus | None = None, clock: Clock | None = None,
                 seed: int = 0, source: str | None = None,
                 **run_info: Unpack[RunInfo]) -> Context:
    """A Context for unit-testing one component.

    Defaults: a fresh bus; the clock of the running loop when it is a virtual-clock loop (see
    :func:`run_virtual`), else a real clock.
    """
    if clock is None:
        clock = current_clock()
    return Context(bus=bus or Bus(), clock=clock, name=name,
                   source=source or f"test.{name}", seed=seed, run_info=run_info)


def current_clock() -> Clock:
    """The clock driving the running loop (virtual if it is a virtual loop, else real)."""
    try:
        loop = asyncio.get_running_loop()
    except RuntimeError:
        return RealClock()
    vclock = getattr(loop, "_virtual_clock", None)
    return vclock if isinstance(vclock, VirtualClock) else RealClock()


def virtual_loop() -> asyncio.AbstractEventLoop:
    """A fresh virtual-clock event loop (a pytest-asyncio loop factory)."""
    return new_event_loop("virtual")[0]


def pytest_asyncio_loop_factories(config: Any, item: Any) -> dict[str, Callable[[], Any]] | None:
    """pytest-asyncio hook: run async tests on the virtual loop unless marked ``real_clock``.

    Put ``from emobot.testing import pytest_asyncio_loop_factories`` in a ``conftest.py`` to
    make the virtual clock the default for the tests below it (the handler tests do); mark a
    test ``@pytest.mark.real_clock`` where a real socket or process is on the other side.
    """
    if item.get_closest_marker("real_clock") is not None:
        return {"real": asyncio.new_event_loop}
    return {"virtual": virtual_loop}


def run_virtual(main: Callable[[Clock], Coroutine[Any, Any, T]]) -> T:
    """Run ``main(clock)`` on a fresh virtual-clock loop (for sync tests)."""
    return run(main, "virtual")


class ScriptedConfig(PluginConfig):
    pass


class ScriptedDriver(Component[ScriptedConfig]):
    """Publishes ``script`` — (delay_s, event-factory) pairs — then returns.

    Each factory gets the Context and returns the event (use ``ctx.make``).
    """

    Config: ClassVar[type[PluginConfig]] = ScriptedConfig
    role = "sensor"

    def __init__(self, config: ScriptedConfig, ctx: Context,
                 script: Sequence[tuple[float, Callable[[Context], Event]]] = ()) -> None:
        super().__init__(config, ctx)
        self.script = list(script)

    async def run(self) -> None:
        for delay_s, factory in self.script:
            if delay_s > 0:
                await self.ctx.clock.sleep(delay_s)
            self.ctx.bus.publish(factory(self.ctx))
