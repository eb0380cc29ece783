"""The conformance suite every driver and handler must pass.

:func:`check_component` instantiates a component from raw config the way the runtime does,
starts it on a bus, feeds it events, cancels it, and checks that

* its ``Config`` validates ``raw_config`` and round-trips through ``model_dump``/JSON;
* ``run()`` starts and stops promptly on cancellation (no swallowed ``CancelledError``);
* ``handle()`` accepts every fed event of its ``consumes`` types without raising;
* it publishes only kinds it declared in ``emits``;
* ``safe_stop()`` completes: it is bounded by the component's own configured deadlines (an
  actuator may have to reconnect to make its robot safe), so the check waits
  :data:`~emobot.testing.WAIT_S` by default, a hang guard that a saturated machine does not
  trip; pass ``stop_timeout_s`` to check a tighter bound.

``until(probe)`` (optional) is what the test will assert about the running component (say, a
first frame): the check waits for it, bounded by ``WAIT_S``, instead of hoping that ``run_for_s``
was long enough.

It returns the :class:`~emobot.testing.EventProbe` so a test can assert more.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Callable, Sequence
from typing import Any

from emobot.bus import Bus
from emobot.events import Event
from emobot.plugin import Component, Context
from emobot.testing.probe import WAIT_S, EventProbe, make_context
from emobot.testing.probe import until as _until


class ConformanceError(AssertionError):
    """A component broke the runtime's contract."""


async def check_component(
    cls: type[Component[Any]],
    raw_config: dict[str, Any] | None = None,
    *,
    feed: Sequence[Event | Callable[[Context], Event]] = (),
    run_for_s: float = 0.05,
    stop_timeout_s: float | None = None,
    ctx: Context | None = None,
    factory: Callable[[Any, Context], Component[Any]] | None = None,
    until: Callable[[EventProbe], object] | None = None,
) -> EventProbe:
    """Run the conformance checks on ``cls`` (see the module docstring)."""
    if stop_timeout_s is None:
        stop_timeout_s = WAIT_S
    for attr in ("Config", "consumes", "emits"):
        if not hasattr(cls, attr):
            raise ConformanceError(f"{cls.__name__} has no {attr}")
    config = cls.Config.model_validate(raw_config or {})
    dumped = config.model_dump(mode="json")
    again = cls.Config.model_validate(json.loads(json.dumps(dumped)))
    if again != config:
        raise ConformanceError(
            f"{cls.__name__}.Config does not round-trip: {config!r} != {again!r}"
        )

    ctx = ctx or make_context(cls.__name__.lower(), bus=Bus())
    probe = EventProbe(ctx.bus)
    component = factory(config, ctx) if factory else cls(config, ctx)

    fed_ids: set[str] = set()
    run_task = asyncio.create_task(component.run(), name=f"conformance:{cls.__name__}")
    for item in feed:
        event = item(ctx) if callable(item) else item
        fed_ids.add(event.event_id)
        if cls.consumes and isinstance(event, cls.consumes):
            await component.handle(event)
        else:
            ctx.bus.publish(event)
        await asyncio.sleep(0)
    await asyncio.sleep(run_for_s)
    if until is not None:
        await _until(
            lambda: until(probe) or run_task.done(), what=f"{cls.__name__}: the awaited events"
        )

    if run_task.done() and run_task.exception() is not None:
        raise ConformanceError(f"{cls.__name__}.run() failed: {run_task.exception()!r}")
    run_task.cancel()
    try:
        async with asyncio.timeout(stop_timeout_s):
            await asyncio.gather(run_task, return_exceptions=True)
    except TimeoutError:
        raise ConformanceError(
            f"{cls.__name__}.run() ignored cancellation for {stop_timeout_s}s"
        ) from None
    if not run_task.cancelled() and not run_task.done():
        raise ConformanceError(f"{cls.__name__}.run() still running after cancel")
    try:
        async with asyncio.timeout(stop_timeout_s):
            await component.safe_stop()
    except TimeoutError:
        raise ConformanceError(f"{cls.__name__}.safe_stop() took over {stop_timeout_s}s") from None

    own = [e for e in probe.events if e.event_id not in fed_ids]
    allowed = tuple(cls.emits)
    bad = sorted({e.kind for e in own if not isinstance(e, allowed)})
    if bad:
        raise ConformanceError(f"{cls.__name__} emitted undeclared kinds: {', '.join(bad)}")
    return probe
