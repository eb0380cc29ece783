"""Fakes and harnesses shipped for tests (like ``structlog.testing``).

* :class:`EventProbe` — records every event of some types published on a bus.
* :func:`make_context` — a :class:`~emobot.plugin.Context` on a fresh bus and a virtual clock.
* :func:`until` — a bounded wait for a condition; :meth:`EventProbe.wait_for` for events; both
  wait up to :data:`WAIT_S` (generous: they return as soon as the condition holds).
* :func:`pytest_asyncio_loop_factories` — import it in a ``conftest.py`` to run the async tests
  below it on the virtual clock (``@pytest.mark.real_clock`` opts a test out).
* :class:`ScriptedDriver` — a driver that publishes a scripted list of events at given times.
* :mod:`emobot.testing.conformance` — the checks every driver and handler must pass.

Fakes of external systems (rosbridge, the E4 streaming server, mosquitto) live in sibling
modules and are imported directly.
"""

from emobot.testing.probe import (
    WAIT_S,
    EventProbe,
    ScriptedDriver,
    make_context,
    pytest_asyncio_loop_factories,
    run_virtual,
    until,
    virtual_loop,
)

__all__ = ["WAIT_S", "EventProbe", "ScriptedDriver", "make_context",
           "pytest_asyncio_loop_factories",
           "run_virtual", "until", "virtual_loop"]
