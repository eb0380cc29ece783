"""The in-process event bus: typed subscriptions over bounded queues.

* ``subscribe(types, maxsize=..., overflow=...)`` returns a :class:`Subscription`, an async
  iterator over a bounded queue of the events whose class is (a subclass of) one of ``types``.
* ``publish`` never blocks the publisher. Per subscription, a full queue either drops its oldest
  event (``drop_oldest``: sensor streams; drops are counted and exposed) or refuses the new one
  (``never``: decisions and commands) — then :class:`~emobot.errors.QueueFull` is raised to the
  publisher *and* a ``Fault`` is published, so a loss is never silent.
* Events from one publisher reach every subscriber in publish order.
* ``publish_threadsafe`` is the twin for callbacks running in other threads.

Overload is visible: the first drop of a subscription logs a warning naming it; a ``never``
subscription that refuses reports it once (one ``Fault``, one error log) per episode of being
full, then refuses further events quickly (``QueueFull`` still raised, each one counted) until it
has room again; :func:`report_stats` publishes a :class:`~emobot.events.BusStats` event
periodically (the runtime runs it; it is recorded like any event).
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
from collections import deque
from collections.abc import AsyncIterator, Awaitable, Callable, Iterable
from typing import TYPE_CHECKING, Any, Generic, Literal, TypeVar, overload

import structlog

from emobot.errors import QueueFull
from emobot.events import BusStats, Event, Fault, QueueStats

if TYPE_CHECKING:
    from emobot.clock import Clock

Overflow = Literal["drop_oldest", "never"]
E = TypeVar("E", bound=Event)
E2 = TypeVar("E2", bound=Event)
E3 = TypeVar("E3", bound=Event)

_LOGGER = structlog.get_logger("emobot.bus")


class Subscription(Generic[E]):
    """A bounded queue of events for one consumer. Iterate it with ``async for``.

    Generic over the events it yields: ``bus.subscribe(Fault)`` is a ``Subscription[Fault]``,
    ``bus.subscribe((Fault, BusStats))`` a ``Subscription[Fault | BusStats]``.
    """

    __slots__ = (
        "_bus",
        "_closed",
        "_idle",
        "_items",
        "_refusing",
        "_reported_drops",
        "_unfinished",
        "_waiter",
        "delivered",
        "drops",
        "joinable",
        "maxsize",
        "name",
        "overflow",
        "types",
    )

    def __init__(
        self,
        bus: Bus,
        types: tuple[type[Event], ...],
        maxsize: int,
        overflow: Overflow,
        name: str,
    ) -> None:
        if maxsize < 1:
            raise ValueError(f"subscription {name!r}: maxsize must be >= 1, got {maxsize}")
        self._bus = bus
        self.types = types
        self.maxsize = maxsize
        self.overflow = overflow
        self.name = name
        self._items: deque[E] = deque()
        self._waiter: asyncio.Future[None] | None = None
        self._closed = False
        #: events dropped because the queue was full (``drop_oldest``) or refused (``never``)
        self.drops = 0
        self.delivered = 0
        #: a ``never`` queue that refused and has not accepted an event since
        self._refusing = False
        self._reported_drops = 0
        # events queued or being handled (asyncio.Queue's join()/task_done() contract)
        self._unfinished = 0
        self._idle: asyncio.Future[None] | None = None
        #: set by a consumer that calls ``task_done()`` (the runtime's dispatch): ``Bus.join``
        #: waits on it
        self.joinable = False

    # -- producer side (called by the bus, on the loop thread)

    def _offer(self, event: E) -> bool:
        items = self._items
        if len(items) >= self.maxsize:
            self.drops += 1
            if self.drops == 1:
                _LOGGER.warning("bus.first_drop", subscription=self.name, overflow=self.overflow,
                                maxsize=self.maxsize, kind=event.kind)
            if self.overflow == "never":
                return False
            items.popleft()
            self._unfinished -= 1  # the dropped one will never be handled
        elif self._refusing:
            self._refusing = False
            _LOGGER.warning("bus.queue_recovered", subscription=self.name, refused=self.drops)
        items.append(event)
        self._unfinished += 1
        waiter = self._waiter
        if waiter is not None:
            self._waiter = None
            if not waiter.done():
                waiter.set_result(None)
        return True

    # -- consumer side

    def __len__(self) -> int:
        return len(self._items)

    def __aiter__(self) -> Subscription[E]:
        return self

    async def __anext__(self) -> E:
        while True:
            if self._items:
                self.delivered += 1
                return self._items.popleft()
            if self._closed:
                raise StopAsyncIteration
            waiter = asyncio.get_running_loop().create_future()
            self._waiter = waiter
            try:
                await waiter
            finally:
                if self._waiter is waiter:
                    self._waiter = None

    def get_nowait(self) -> E | None:
        """The next queued event, or None when the queue is empty."""
        if self._items:
            self.delivered += 1
            return self._items.popleft()
        return None

    def task_done(self) -> None:
        """The consumer finished one event it took (as ``asyncio.Queue.task_done``)."""
        self._unfinished = max(0, self._unfinished - 1)
        self._wake_joiners()

    def clear(self) -> int:
        """Discard every queued event (not counted as drops); returns how many."""
        n = len(self._items)
        self._items.clear()
        self._unfinished = max(0, self._unfinished - n)
        self._wake_joiners()
        return n

    def _wake_joiners(self) -> None:
        if self._unfinished == 0 and self._idle is not None:
            idle, self._idle = self._idle, None
            if not idle.done():
                idle.set_result(None)

    async def join(self) -> None:
        """Wait until every event offered so far was taken and marked ``task_done()``.

        Only meaningful for a consumer that calls :meth:`task_done` (the runtime's dispatch
        does). Waits on a future, never spins, so a virtual clock can advance meanwhile.
        """
        while self._unfinished > 0:
            if self._idle is None:
                self._idle = asyncio.get_running_loop().create_future()
            await asyncio.shield(self._idle)

    @property
    def unfinished(self) -> int:
        """Events queued or being handled."""
        return self._unfinished

    def close(self) -> None:
        """Stop receiving; iteration ends once the queued events are consumed."""
        if self._closed:
            return
        self._closed = True
        self._bus._remove(self)
        waiter = self._waiter
        if waiter is not None and not waiter.done():
            waiter.set_result(None)

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> Subscription[E]:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Tap:
    """An observer of every published event of ``types``; see :meth:`Bus.tap`."""

    __slots__ = ("_bus", "callback", "name", "types")

    def __init__(self, bus: Bus, callback: Callable[[Event], None],
                 types: tuple[type[Event], ...], name: str) -> None:
        self._bus = bus
        self.callback = callback
        self.types = types
        self.name = name

    def close(self) -> None:
        """Stop observing (idempotent)."""
        self._bus._untap(self)

    def __enter__(self) -> Tap:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Bus:
    """Publish/subscribe over typed events, single event loop, non-blocking publishers."""

    def __init__(self) -> None:
        self._subs: list[Subscription[Any]] = []
        # concrete event class -> subscriptions that want it (rebuilt on (un)subscribe)
        self._routes: dict[type[Event], tuple[Subscription[Any], ...]] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._fault_seq = itertools.count(1)
        self._stats_seq = itertools.count(1)
        self._closed = False
        self._taps: tuple[Tap, ...] = ()
        self.published = 0

    @overload
    def subscribe(
        self, types: type[E], *, maxsize: int = ..., overflow: Overflow = ..., name: str = ...
    ) -> Subscription[E]: ...
    @overload
    def subscribe(
        self, types: tuple[type[E], type[E2]], *, maxsize: int = ..., overflow: Overflow = ...,
        name: str = ...,
    ) -> Subscription[E | E2]: ...
    @overload
    def subscribe(
        self, types: tuple[type[E], type[E2], type[E3]], *, maxsize: int = ...,
        overflow: Overflow = ..., name: str = ...,
    ) -> Subscription[E | E2 | E3]: ...
    @overload
    def subscribe(
        self, types: Iterable[type[Event]], *, maxsize: int = ..., overflow: Overflow = ...,
        name: str = ...,
    ) -> Subscription[Event]: ...
    def subscribe(
        self,
        types: type[Event] | Iterable[type[Event]],
        *,
        maxsize: int = 1024,
        overflow: Overflow = "drop_oldest",
        name: str = "",
    ) -> Subscription[Any]:
        """Subscribe to events of ``types`` (and their subclasses)."""
        wanted = (types,) if isinstance(types, type) else tuple(types)
        if not wanted:
            raise ValueError("subscribe() needs at least one event type")
        sub: Subscription[Any] = Subscription(
            self, wanted, maxsize, overflow, name or "+".join(t.__name__ for t in wanted))
        if self._closed:
            sub._closed = True
            return sub
        self._subs.append(sub)
        self._routes.clear()
        return sub

    def tap(self, callback: Callable[[Event], None],
            types: type[Event] | Iterable[type[Event]] = Event, *, name: str = "") -> Tap:
        """Call ``callback(event)`` synchronously for every published event of ``types``.

        A tap sees events in publish order, before any subscriber, without a queue (it never
        drops and never blocks the publisher, so it must be quick: tests' probes, replay's
        comparison). An exception in a tap is logged and contained. ``close()`` the returned
        :class:`Tap` (or use it as a context manager) to stop.
        """
        wanted = (types,) if isinstance(types, type) else tuple(types)
        t = Tap(self, callback, wanted, name or getattr(callback, "__qualname__", "tap"))
        self._taps = (*self._taps, t)
        return t

    def _untap(self, t: Tap) -> None:
        self._taps = tuple(x for x in self._taps if x is not t)

    def _remove(self, sub: Subscription[Any]) -> None:
        if sub in self._subs:
            self._subs.remove(sub)
            self._routes.clear()

    def _route(self, cls: type[Event]) -> tuple[Subscription[Any], ...]:
        subs = tuple(s for s in self._subs if issubclass(cls, s.types))
        self._routes[cls] = subs
        return subs

    def bind_loop(self, loop: asyncio.AbstractEventLoop | None = None) -> None:
        """Remember the loop that ``publish_threadsafe`` hands events to."""
        self._loop = loop or asyncio.get_running_loop()

    def publish(self, event: Event) -> None:
        """Deliver ``event`` to every matching subscription without blocking.

        Raises:
            QueueFull: a ``never`` subscription had no room. Every other subscriber still got
                the event, and a ``Fault`` (code ``queue_full``) was published.
        """
        self.published += 1
        for t in self._taps:
            if isinstance(event, t.types):
                try:
                    t.callback(event)
                except Exception:
                    _LOGGER.exception("bus.tap_error", tap=t.name, event_id=event.event_id)
        cls = type(event)
        subs = self._routes.get(cls)
        if subs is None:
            subs = self._route(cls)
        refused: list[Subscription[Any]] | None = None
        for sub in subs:
            if not sub._offer(event) and sub.overflow == "never":
                if refused is None:
                    refused = []
                refused.append(sub)
        if refused:
            names = ", ".join(s.name for s in refused)
            fresh = [s for s in refused if not s._refusing]
            if not fresh:  # already reported: fail fast, count, no flood of Faults and logs
                raise QueueFull(
                    f"{event.kind} {event.event_id} refused by full subscription(s) {names}"
                )
            for s in fresh:
                s._refusing = True
            names_new = ", ".join(s.name for s in fresh)
            _LOGGER.error("bus.queue_full", subscriptions=names_new, event_id=event.event_id,
                          kind=event.kind)
            if not isinstance(event, Fault):
                self.publish(
                    Fault(
                        t_ns=event.t_ns,
                        source="emobot.bus",
                        event_id=f"emobot.bus#{next(self._fault_seq)}",
                        cause_id=event.event_id,
                        code="queue_full",
                        message=f"subscription(s) {names_new} full: {event.kind} {event.event_id} "
                        "refused (further refusals are counted in bus_stats until it has room)",
                        severity="critical",
                        component="bus",
                    )
                )
            raise QueueFull(
                f"{event.kind} {event.event_id} refused by full subscription(s) {names}"
            )

    def publish_threadsafe(self, event: Event) -> None:
        """``publish`` from another thread (OpenCV capture, BLE backends, rospy callbacks)."""
        if self._loop is None:
            raise RuntimeError("Bus.bind_loop() was not called before publish_threadsafe()")
        self._loop.call_soon_threadsafe(self._publish_logged, event)

    def _publish_logged(self, event: Event) -> None:
        try:
            self.publish(event)
        except QueueFull:
            pass  # already reported as a Fault and logged

    def close(self) -> None:
        """Close every subscription: consumers finish what is queued, then stop."""
        self._closed = True
        for sub in list(self._subs):
            sub.close()

    def idle(self) -> bool:
        """True when no joinable subscription has an event queued or being handled."""
        return not any(s.joinable and s._unfinished > 0 for s in self._subs)

    async def join(self) -> None:
        """Wait until every joinable subscription (see :meth:`Subscription.join`) is idle.

        Handling one event may publish more, so this loops until all are idle at once. A replay
        uses it to publish the next recorded event only after the handlers dealt with the last.
        """
        while True:
            busy = [s for s in self._subs if s.joinable and s._unfinished > 0]
            if not busy:
                return
            await busy[0].join()

    def stats(self) -> dict[str, dict[str, int]]:
        """Per-subscription queue length, delivered and dropped counts."""
        return {
            s.name: {"queued": len(s), "delivered": s.delivered, "drops": s.drops}
            for s in self._subs
        }

    def stats_event(self, *, t_ns: int, source: str = "emobot.bus") -> BusStats:
        """A :class:`BusStats` of now; ``new_drops`` counts since the previous call."""
        queues = []
        for s in self._subs:
            queues.append(QueueStats(
                name=s.name, overflow=s.overflow, maxsize=s.maxsize, queued=len(s),
                delivered=s.delivered, drops=s.drops, new_drops=s.drops - s._reported_drops,
            ))
            s._reported_drops = s.drops
        return BusStats(t_ns=t_ns, source=source, event_id=f"{source}#stats{next(self._stats_seq)}",
                        published=self.published, queues=tuple(queues))


async def report_stats(bus: Bus, clock: Clock, interval_s: float) -> None:
    """Publish ``bus.stats_event()`` every ``interval_s`` of clock time (until cancelled).

    A period in which nothing but the reports themselves was published, nothing was dropped
    and no queue changed is skipped: an idle daemon (or a virtual clock jumping over a long
    wait) does not fill its recording with identical reports.
    """
    last: tuple[int, tuple[tuple[str, int, int], ...]] | None = None
    own = 0
    while True:
        await clock.sleep(interval_s)
        state = (bus.published - own,
                 tuple((s.name, len(s), s.drops) for s in bus._subs))
        if state == last:
            continue
        last = state
        event = bus.stats_event(t_ns=clock.now_ns())
        if any(q.new_drops for q in event.queues):
            _LOGGER.warning(
                "bus.drops", **{q.name: q.new_drops for q in event.queues if q.new_drops}
            )
        own += 1
        with contextlib.suppress(QueueFull):  # already counted and reported by publish
            bus.publish(event)


async def dispatch(
    sub: AsyncIterator[Event],
    handler: Callable[[Event], Awaitable[None]],
    *,
    component: str,
) -> None:
    """Feed every event of ``sub`` to ``handler``, containing and logging its exceptions."""
    log = _LOGGER.bind(component=component)
    done = None
    if isinstance(sub, Subscription):
        sub.joinable = True
        done = sub.task_done
    async for event in sub:
        try:
            await handler(event)
        except asyncio.CancelledError:
            raise
        except Exception:
            log.exception("bus.handler_error", event_id=event.event_id, kind=event.kind)
        finally:
            if done is not None:
                done()
