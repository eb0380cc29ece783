"""Fakes and harnesses shipped for tests (like ``structlog.testing``).

* :class:`EventProbe` — records every event of some types published on a bus.
* :func:`make_context` — a :class:`~emobot.plugin.Context` on a fresh bus and a virtual clock.
* :class:`ScriptedDriver` — a driver that publishes a scripted list of events at given times.
* :mod:`emobot.testing.conformance` — the checks every driver and handler must pass.

Fakes of external systems (rosbridge, the E4 streaming server, mosquitto) live in sibling
modules and are imported directly.
"""

from emobot.testing.probe import EventProbe, ScriptedDriver, make_context, run_virtual

__all__ = ["EventProbe", "ScriptedDriver", "make_context", "run_virtual"]
