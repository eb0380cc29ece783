"""Plugins: drivers, handlers and policies, found by entry point and validated before start.

A **component** (driver or handler) is a class with

* ``Config`` — a pydantic model (extra keys forbidden) of its own options;
* ``consumes`` — the event types the runtime feeds to :meth:`Component.handle`;
* ``emits`` — the event types it may publish (checked by the conformance suite);
* ``async run()`` — its own long-running work (a driver's read loop); the default waits forever;
* ``async handle(event)`` — one consumed event; exceptions are contained and logged;
* ``async safe_stop()`` — called once on shutdown for **every** role, under a wall-clock deadline:
  actuators make themselves safe here (while their ``run()`` still serves them), sensors and
  handlers release what they hold (after their tasks were cancelled).

Components publish through their :class:`Context`: ``ctx.emit(EventCls, **fields)`` stamps the
clock time, the source and a per-component event id. Side tasks are started with
``ctx.spawn(coro, "what")``: named ``<component>:<what>``, owned by the component, cancelled and
awaited when it stops (never a bare ``create_task``).

Sessions: a handler is ``session_scoped`` by default — when a ``SessionStarted`` is published the
runtime rebuilds it from its config with a seed derived from the session, so every session (and
its recording) starts from the same state whatever ran before; a handler that must outlive
sessions (an operator console, a bridge) sets ``session_scoped = False``.

A **policy** (group ``emobot.policies``) is a class with ``Config`` and
``act(state) -> (action, behaviour_prob)``; see :class:`Policy`.

Entry-point groups: ``emobot.drivers``, ``emobot.handlers``, ``emobot.policies``. Tests register
fakes with :func:`register` (no installation needed).
"""

from __future__ import annotations

import asyncio
import functools
import itertools
from collections.abc import Coroutine, Mapping, Sequence
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import TYPE_CHECKING, Any, ClassVar, Generic, Literal, Protocol, TypedDict, TypeVar

import structlog
from pydantic import ValidationError
from structlog.typing import FilteringBoundLogger

from emobot.bus import Bus, Overflow
from emobot.clock import Clock
from emobot.config import TomlModel
from emobot.errors import PluginError
from emobot.events import Event
from emobot.retry import Backoff, derive_rng

if TYPE_CHECKING:
    from emobot.checks import Check, DoctorContext

Group = Literal["emobot.drivers", "emobot.handlers", "emobot.policies"]
GROUPS: tuple[Group, ...] = ("emobot.drivers", "emobot.handlers", "emobot.policies")
E = TypeVar("E", bound=Event)
T = TypeVar("T")


class PluginConfig(TomlModel):
    """Base of every plugin's own configuration model (TOML types, finite floats: TomlModel)."""

    enabled: bool = True


class RunInfo(TypedDict, total=False):
    """Run-level facts the runtime hands every component (``ctx.run_info``); all optional."""

    #: where recordings go (``[recording] dir``): drivers that log raw data write next to them
    recording_dir: str
    #: ``[recording] raw_frames``: whether camera pixels may be recorded
    raw_frames: bool
    #: the run's master seed (``[runtime] seed``), from which per-session seeds derive
    master_seed: int
    #: counters to start from (a recording header's ``ids``: ``first_game_id``): a replay
    #: resumes the recorded ones, a simulated subject run on its own starts at its slot's
    resume_ids: dict[str, int]
    #: the simulated subjects (0-based indices) this run simulates, when it is one subject's
    #: share of a study split into one run per subject (absent: all of them)
    subject_indices: list[int]
    #: ``[state] encoding``: what a learned policy observes (``onehot`` or ``belief``)
    state_encoding: str


@dataclass
class Context:
    """What a component gets from the runtime: bus, clock, its name and a seed."""

    bus: Bus
    clock: Clock
    name: str
    source: str
    seed: int = 0
    #: paths and other run-level facts a component may need (output dir, raw-frame flag, ...)
    run_info: RunInfo = field(default_factory=lambda: RunInfo())
    _seq: itertools.count[int] = field(default_factory=lambda: itertools.count(1))
    _tasks: set[asyncio.Task[Any]] = field(default_factory=set)

    def spawn(self, coro: Coroutine[Any, Any, T], name: str) -> asyncio.Task[T]:
        """Start a side task owned by this component, named ``<component>:<name>``.

        The runtime cancels and awaits every such task when the component stops (and at a
        session reset); an exception nobody awaited is logged, never lost. Not an
        ``asyncio.TaskGroup`` member on purpose: a failing side task (one move of the arm) must
        not cancel the component's ``run()``, which awaits and handles it.
        """
        task = asyncio.get_running_loop().create_task(coro, name=f"{self.name}:{name}")
        self._tasks.add(task)
        task.add_done_callback(self._task_done)
        return task

    def _task_done(self, task: asyncio.Task[Any]) -> None:
        self._tasks.discard(task)
        if not task.cancelled() and (err := task.exception()) is not None:
            self.log.warning("component.task_failed", task=task.get_name(), error=repr(err))

    @property
    def tasks(self) -> tuple[asyncio.Task[Any], ...]:
        """The side tasks still running."""
        return tuple(self._tasks)

    async def cancel_tasks(self) -> list[str]:
        """Cancel every side task and wait for them; returns the names of those that failed."""
        tasks = list(self._tasks)
        for t in tasks:
            t.cancel()
        failed: list[str] = []
        if tasks:
            for t, res in zip(tasks, await asyncio.gather(*tasks, return_exceptions=True),
                              strict=True):
                if isinstance(res, Exception):
                    failed.append(t.get_name())
        return failed

    @property
    def log(self) -> FilteringBoundLogger:
        """The structlog logger of this component (named by its source)."""
        logger: FilteringBoundLogger = structlog.get_logger(self.source)
        return logger

    def backoff(self, initial_s: float, maximum_s: float, *, limit: int = 0,
                multiplier: float = 2.0) -> Backoff:
        """A :class:`~emobot.retry.Backoff` for this component, jitter seeded from its seed."""
        return Backoff(initial_s, maximum_s, rng=derive_rng(self.seed, self.name),
                       multiplier=multiplier, limit=limit)

    def next_id(self) -> str:
        return f"{self.source}#{next(self._seq)}"

    def make(self, cls: type[E], /, **fields: Any) -> E:
        """Build an event stamped with the clock time, this source and a fresh id."""
        fields.setdefault("t_ns", self.clock.now_ns())
        return cls(source=self.source, event_id=self.next_id(), **fields)

    def emit(self, cls: type[E], /, **fields: Any) -> E:
        """Build and publish an event; returns it (e.g. to use its id as a cause)."""
        event = self.make(cls, **fields)
        self.bus.publish(event)
        return event


ConfigT = TypeVar("ConfigT", bound=PluginConfig)


class Component(Generic[ConfigT]):
    """Base of drivers and handlers (see the module docstring).

    Generic over its configuration model: ``class Sim(Component[SimConfig])`` with
    ``Config = SimConfig`` gets ``self.config: SimConfig`` (the runtime builds it from
    ``Config``; a ``ClassVar`` cannot name the type variable, so the two are kept in step by
    hand).
    """

    Config: ClassVar[type[PluginConfig]] = PluginConfig
    consumes: ClassVar[tuple[type[Event], ...]] = ()
    emits: ClassVar[tuple[type[Event], ...]] = ()
    #: how the runtime subscribes this component to ``consumes``
    queue_size: ClassVar[int] = 1024
    overflow: ClassVar[Overflow] = "never"
    #: "sensor" components stop first on shutdown, "actuator" ones last (after the bus drains)
    role: ClassVar[Literal["sensor", "handler", "actuator"]] = "handler"
    #: handlers only: rebuilt (fresh state, per-session seed) at every ``SessionStarted``
    session_scoped: ClassVar[bool] = True
    #: drivers only: talks to real devices, so ``emobot doctor`` wants the real clock when it is
    #: enabled (the simulator and replay set False)
    hardware: ClassVar[bool] = True

    @classmethod
    def doctor_checks(cls, doctor: DoctorContext) -> Sequence[Check]:
        """The checks ``emobot doctor`` runs for this component, built without starting it.

        ``doctor.config`` is the validated ``Config`` (``None`` when the section is invalid:
        return ``doctor.invalid(kind)`` rows so the table shows what was not checked); build each
        check with ``doctor.check(kind, target, probe, device=...)``. Default: none.
        """
        return ()

    def __init__(self, config: ConfigT, ctx: Context) -> None:
        self.config: ConfigT = config
        self.ctx = ctx

    async def run(self) -> None:
        """Long-running work. Returning ends it; raising restarts a driver with backoff."""
        await asyncio.Event().wait()

    async def handle(self, event: Event) -> None:
        """Process one consumed event."""

    async def safe_stop(self) -> None:
        """Called once on shutdown (every role) under a wall-clock deadline; see the module doc."""


class Policy(Protocol):
    """A decision rule over the 18 states (``emobot.spaces``) and 9 actions."""

    Config: ClassVar[type[PluginConfig]]

    def __init__(self, config: PluginConfig, *, seed: int) -> None: ...

    def act(self, state: int) -> tuple[int, float]:
        """The action index for ``state`` and the probability the policy gave it."""


_REGISTRY: dict[tuple[str, str], type[Any]] = {}


def register(group: Group, name: str, cls: type[Any]) -> None:
    """Make ``cls`` loadable as ``name`` in ``group`` without installing an entry point."""
    _REGISTRY[(group, name)] = cls


def unregister(group: Group, name: str) -> None:
    _REGISTRY.pop((group, name), None)


@functools.cache
def _installed(group: str) -> tuple[Any, ...]:
    """The installed entry points of ``group``, scanned once per process.

    ``importlib.metadata.entry_points`` reads every installed distribution's metadata on each call
    (~60 ms here); what is installed does not change while the process runs, and configuration
    validation looks plugins up per section (the policy model once per validation).
    """
    return tuple(entry_points(group=group))


def available(group: Group) -> list[str]:
    """Names loadable in ``group`` (installed entry points and registered fakes)."""
    names = {ep.name for ep in _installed(group)}
    names |= {n for g, n in _REGISTRY if g == group}
    return sorted(names)


def load(group: Group, name: str) -> type[Any]:
    """The plugin class registered as ``name`` in ``group``.

    Raises:
        PluginError: no such plugin, or importing it failed.
    """
    if (group, name) in _REGISTRY:
        return _REGISTRY[(group, name)]
    matches = [ep for ep in _installed(group) if ep.name == name]
    if not matches:
        known = ", ".join(available(group)) or "none"
        raise PluginError(f"no plugin named {name!r} in {group} (available: {known})")
    try:
        cls: type[Any] = matches[0].load()
    except Exception as err:  # an import error inside a plugin is the plugin's fault
        raise PluginError(f"plugin {name!r} ({matches[0].value}) failed to import: {err}") from err
    if not hasattr(cls, "Config"):
        raise PluginError(f"plugin {name!r} ({matches[0].value}) has no Config model")
    return cls


def validate_config(
    cls: type[Any], raw: dict[str, Any], *, where: str, file: str = "", text: str = "",
    sources: Mapping[str, str] | None = None,
) -> PluginConfig:
    """Validate ``raw`` against ``cls.Config``; errors name the file and the key path (or the
    environment variable / option of ``sources`` that set the key)."""
    try:
        config: PluginConfig = cls.Config.model_validate(raw)
        return config
    except ValidationError as err:
        from emobot.config import format_validation_error

        raise PluginError(format_validation_error(
            err, prefix=where, file=file, text=text, sources=sources)) from None
