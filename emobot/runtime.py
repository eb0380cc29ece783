"""The composition root: load plugins from config, run them under one TaskGroup, stop safely.

* Every configured plugin is loaded by entry point and its config validated **before** any task
  starts; all problems are reported together (``PluginError``, CLI exit 2).
* One root ``asyncio.TaskGroup`` of named tasks: ``driver:NAME`` / ``handler:NAME`` (the
  component's ``run()``, restarted with full-jitter backoff (:mod:`emobot.retry`) when it raises,
  each restart reported as ``DriverStatus``; after ``runtime.restart_limit`` failures in a row it
  is given up with a ``Fault`` and the daemon carries on or stops, per ``runtime.on_give_up``),
  ``dispatch:NAME`` (its subscription → ``handle()``, exceptions contained), ``recorder``,
  ``watchdog``. A component's side tasks (``ctx.spawn``) are named ``NAME:what`` and owned by it.
* Sessions: at every ``SessionStarted`` each session-scoped handler is rebuilt with a seed derived
  from the session (see :mod:`emobot.plugin`), so one subject's recording replays on its own.
* Stop (SIGTERM/SIGINT, :meth:`App.request_stop`, or every driver finished when
  ``runtime.exit_when_drivers_done``), in this order, each step under a **wall-clock** deadline of
  ``runtime.shutdown_timeout_s`` on either clock: sensors stop (tasks cancelled and awaited, then
  ``safe_stop()``); the bus drains (joining the handlers' subscriptions, not spinning); handlers
  stop; actuators ``safe_stop()`` and then stop; the recordings are flushed and fsynced. A step
  that raises or overruns is logged (stragglers by task name) and the next step runs anyway: no
  component can keep the recorder from closing its files.
* Under systemd (``NOTIFY_SOCKET`` set): READY=1 once running, WATCHDOG=1 from the loop,
  STOPPING=1 on the way out.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import hashlib
import os
import signal
import socket
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import structlog

from emobot.bus import Bus, Subscription, dispatch, report_stats
from emobot.clock import Clock, wall_timeout
from emobot.config import ComponentSpec, LoadedConfig
from emobot.config import where as config_where
from emobot.errors import PluginError
from emobot.events import DriverStatus, Event, Fault, Frame, SessionStarted
from emobot.plugin import Component, Context, PluginConfig, RunInfo, load, validate_config
from emobot.recording.header import ModelFile, RecordingHeader
from emobot.recording.recorder import Recorder
from emobot.retry import Backoff, derive_rng
from emobot.threads import one_blas_thread

_LOGGER = structlog.get_logger("emobot.runtime")


def sd_notify(message: str, *, environ: dict[str, str] | None = None) -> bool:
    """Send ``message`` (e.g. ``READY=1``) to systemd's ``NOTIFY_SOCKET``; False if not set."""
    env = os.environ if environ is None else environ
    address = env.get("NOTIFY_SOCKET")
    if not address:
        return False
    if address.startswith("@"):  # abstract namespace
        address = "\0" + address[1:]
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
        sock.connect(address)
        sock.sendall(message.encode())
    return True


@dataclass
class Prepared:
    """A plugin loaded and validated, not yet started."""

    spec: ComponentSpec
    cls: type[Component[Any]]
    config: PluginConfig


def prepare(loaded: LoadedConfig) -> list[Prepared]:
    """Load and validate every configured plugin; raise one ``PluginError`` listing all problems."""
    out: list[Prepared] = []
    problems: list[str] = []
    file = loaded.file
    for spec in loaded.components():
        try:
            cls = load(spec.group, spec.plugin)
        except PluginError as err:
            line = loaded.locate(spec.where)
            at = f"{file}:{line}: " if file and line else (f"{file}: " if file else "")
            problems.append(f"{at}{spec.where}: {err}")
            continue
        try:
            config = validate_config(cls, spec.raw, where=spec.where, file=file, text=loaded.text,
                                     sources=loaded.sources)
        except PluginError as err:
            problems.append(str(err))
            continue
        out.append(Prepared(spec, cls, config))
    problems += _camera_problems(out, loaded)
    if problems:
        raise PluginError("\n".join(problems))
    return out


def _cameras_of(p: Prepared) -> set[str] | None:
    """The camera names a driver's frames carry; None when it emits frames of unknown names."""
    if not any(issubclass(Frame, e) and e is not Event for e in p.cls.emits):
        return set()
    declared = getattr(p.cls, "cameras", None)
    if declared:
        return set(declared)
    name = getattr(p.config, "name", None)
    return {name} if isinstance(name, str) else None


def _camera_problems(prepared: list[Prepared], loaded: LoadedConfig) -> list[str]:
    """Cross-reference: a camera named by an interpreter must be one a configured driver has.

    Skipped where no driver is configured at all (replay feeds recorded frames) or where a
    driver emits frames under names it does not declare.
    """
    drivers = [p for p in prepared if p.spec.group == "emobot.drivers"]
    if not drivers:
        return []
    known: set[str] = set()
    for p in drivers:
        names = _cameras_of(p)
        if names is None:
            return []
        known |= names
    problems = []
    for p in prepared:
        camera = getattr(p.config, "camera", None)
        if p.spec.group != "emobot.handlers" or Frame not in p.cls.consumes:
            continue
        if isinstance(camera, str) and camera not in known:
            key = f"{p.spec.where}.camera"
            problems.append(
                f"{config_where(loaded.file, loaded.text, key, loaded.sources)}no camera named "
                f"{camera!r} (configured cameras: {', '.join(sorted(known)) or 'none'})"
            )
    return problems


@dataclass
class _Running:
    name: str
    kind: str  # "driver" or "handler"
    component: Component[Any]
    subscription: Subscription[Any] | None
    prepared: Prepared | None = None
    run_task: asyncio.Task[Any] | None = None
    dispatch_task: asyncio.Task[Any] | None = None
    resets: int = 0

    @property
    def tasks(self) -> list[asyncio.Task[Any]]:
        return [t for t in (self.run_task, self.dispatch_task) if t is not None]


_MODEL_KEYS = ("model", "model_path")


def model_files(behaviour: dict[str, Any], *, base: Path | None = None) -> list[ModelFile]:
    """Every model file the configuration names (keys ``model``, ``model_path``, ``*_model``).

    Each entry: ``key`` (dotted config path), ``path`` (as configured), ``resolved`` (absolute)
    and ``sha256`` — what a replay needs to find the very same file elsewhere.
    """
    out: list[ModelFile] = []

    def walk(node: Any, prefix: str) -> None:
        if not isinstance(node, dict):
            return
        for key, value in node.items():
            where = f"{prefix}.{key}" if prefix else str(key)
            if isinstance(value, dict):
                walk(value, where)
            elif (
                isinstance(value, str)
                and value
                and (key in _MODEL_KEYS or str(key).endswith("_model"))
            ):
                path = Path(value).expanduser()
                if not path.is_absolute() and base is not None:
                    path = base / path
                if path.is_file():
                    out.append({"key": where, "path": value, "resolved": str(path.resolve()),
                                "sha256": sha256_file(path)})

    walk(behaviour, "")
    return out


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class App:
    """One run of the daemon (or of the simulator) over a loaded configuration."""

    def __init__(
        self,
        loaded: LoadedConfig,
        clock: Clock,
        *,
        prepared: list[Prepared] | None = None,
        extra: Sequence[tuple[str, Callable[[Context], Component[Any]]]] = (),
        record: bool | None = None,
        run_info: RunInfo | None = None,
        on_bus: Callable[[Bus], object] | None = None,
        transitions_path: Path | None = None,
    ) -> None:
        self.loaded = loaded
        self.settings = loaded.settings
        self.clock = clock
        self.prepared = prepare(loaded) if prepared is None else prepared
        self.extra = list(extra)
        self.record = self.settings.recording.enabled if record is None else record
        self.run_info: RunInfo = run_info.copy() if run_info is not None else {}
        self.bus = Bus()
        if on_bus is not None:
            on_bus(self.bus)
        self.recorder: Recorder | None = None
        #: where the recorder writes transitions.csv (default: in the recording directory)
        self.transitions_path = transitions_path
        self._stop = asyncio.Event()
        self.stop_reason = ""
        self.running: list[_Running] = []
        # live root tasks only (done ones drop out: a year of session resets must not pile up)
        self._tasks: set[asyncio.Task[Any]] = set()
        self._tg: asyncio.TaskGroup | None = None
        #: task names still running when their stop deadline passed (also logged)
        self.stragglers: list[str] = []

    # -- control

    def request_stop(self, reason: str = "requested") -> None:
        if not self._stop.is_set():
            self.stop_reason = reason
            _LOGGER.info("runtime.stop_requested", reason=reason)
            self._stop.set()

    # -- construction

    def _seed(self, name: str) -> int:
        # Derived from the component's name, not its position, so a replay that runs only the
        # handlers gives each of them the seed it had in the recorded run.
        return (self.settings.seed * 1_000_003 + zlib.crc32(name.encode())) % (2**31)

    def _context(self, name: str, source: str) -> Context:
        return Context(
            bus=self.bus,
            clock=self.clock,
            name=name,
            source=source,
            seed=self._seed(name),
            run_info={
                "recording_dir": str(self.settings.recording.dir),
                "raw_frames": self.settings.recording.raw_frames,
                "master_seed": self.settings.seed,
                "state_encoding": self.settings.state.encoding,
                **self.run_info,
            },
        )

    def _build(self) -> None:
        for p in self.prepared:
            kind = "driver" if p.spec.group == "emobot.drivers" else "handler"
            source = f"{'drivers' if kind == 'driver' else 'plugins'}.{p.spec.name}"
            ctx = self._context(p.spec.name, source)
            comp = p.cls(p.config, ctx)
            self._add(p.spec.name, kind, comp, p)
        for name, factory in self.extra:
            comp = factory(self._context(name, f"extra.{name}"))
            self._add(name, "driver" if comp.role == "sensor" else "handler", comp, None)

    def _add(self, name: str, kind: str, comp: Component[Any], prepared: Prepared | None) -> None:
        sub = None
        if comp.consumes:
            # Subscribe before any task starts so no early event is missed.
            sub = self.bus.subscribe(comp.consumes, maxsize=comp.queue_size, overflow=comp.overflow,
                                     name=f"{kind}:{name}")
        self.running.append(_Running(name, kind, comp, sub, prepared))

    def _spawn(self, coro: Any, name: str) -> asyncio.Task[Any]:
        assert self._tg is not None
        task = self._tg.create_task(coro, name=name)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    def _start(self, r: _Running) -> None:
        if r.subscription is not None:
            r.dispatch_task = self._spawn(self._dispatch(r), f"dispatch:{r.name}")
        r.run_task = self._spawn(self._supervise(r), f"{r.kind}:{r.name}")

    async def _dispatch(self, r: _Running) -> None:
        assert r.subscription is not None
        # Looked up per event: a session reset swaps the component under the same subscription.
        await dispatch(r.subscription, lambda event: r.component.handle(event), component=r.name)

    # -- sessions

    def _on_session_started(self, event: Event) -> None:
        """Rebuild every session-scoped handler as the session starts (called from a bus tap)."""
        assert isinstance(event, SessionStarted)
        if self._tg is None or self._stop.is_set():
            return
        for r in self.running:
            comp = r.component
            if (r.kind != "handler" or r.prepared is None or not comp.session_scoped
                    or comp.ctx.source == event.source):
                continue
            base = self._seed(r.name)
            ctx = dataclasses.replace(
                comp.ctx,
                seed=zlib.crc32(f"{base}:{event.subject}:{event.session_id}".encode()) % (2**31),
                _tasks=set(),
            )
            try:
                fresh = r.prepared.cls(r.prepared.config, ctx)
            except Exception:
                _LOGGER.exception("runtime.session_reset_failed", component=r.name)
                continue
            old_tasks = r.tasks
            for t in old_tasks:
                t.cancel()
            if r.subscription is not None:
                r.subscription.clear()  # what came before the session is not part of it
            r.component = fresh
            r.resets += 1
            self._spawn(self._retire(r.name, comp, old_tasks), f"retire:{r.name}")
            self._start(r)

    async def _retire(
        self, name: str, comp: Component[Any], tasks: list[asyncio.Task[Any]]
    ) -> None:
        timeout = self.settings.runtime.shutdown_timeout_s
        await self._stop_tasks(name, [*tasks, *comp.ctx.tasks], timeout)
        await self._call_safe_stop(name, comp, timeout)

    # -- supervision

    async def _supervise(self, r: _Running) -> None:
        rt = self.settings.runtime
        backoff = Backoff(rt.restart_initial_s, rt.restart_max_s, limit=rt.restart_limit,
                          rng=derive_rng(self.settings.seed, f"restart:{r.name}"))
        while True:
            comp = r.component
            started = self.clock.now_s()
            try:
                await comp.run()
                return
            except asyncio.CancelledError:
                raise
            except Exception as err:
                if self.clock.now_s() - started > rt.restart_max_s:
                    backoff.reset()  # it ran fine for a while: start the backoff over
                attempt = backoff.attempt + 1
                # The traceback once per streak: a crash loop must not flood the journal.
                _LOGGER.warning("runtime.component_failed", component=r.name, attempt=attempt,
                                error=repr(err), exc_info=attempt == 1)
                if backoff.limit and attempt >= backoff.limit:
                    self._give_up(r, err, attempt)
                    return
                self._status(
                    comp.ctx, r.name, "restarting", str(err) or type(err).__name__, attempt
                )
                await backoff.wait(self.clock)

    def _give_up(self, r: _Running, err: BaseException, attempt: int) -> None:
        rt = self.settings.runtime
        ctx = r.component.ctx
        detail = f"gave up after {attempt} failures in a row: {type(err).__name__}: {err}"
        _LOGGER.error("runtime.component_given_up", component=r.name, attempts=attempt,
                      error=repr(err), then=rt.on_give_up)
        self._status(ctx, r.name, "failed", detail, attempt)
        with contextlib.suppress(Exception):
            self.bus.publish(
                ctx.make(
                    Fault,
                    code="component_given_up",
                    message=f"{r.name}: {detail}",
                    severity="critical",
                    component=r.name,
                )
            )
        if rt.on_give_up == "stop":
            self.request_stop(f"{r.name} failed")

    def _status(self, ctx: Context, name: str, status: str, detail: str, attempt: int = 0) -> None:
        with contextlib.suppress(Exception):
            self.bus.publish(ctx.make(DriverStatus, driver=name, status=status, detail=detail,
                                      attempt=attempt))

    async def _watch_drivers(self, driver_tasks: list[asyncio.Task[Any]]) -> None:
        if driver_tasks:
            await asyncio.wait(driver_tasks)
        # Let handlers finish what the last driver events caused (bounded: the shutdown drains
        # once more under its own deadline).
        with contextlib.suppress(TimeoutError):
            async with wall_timeout(self.settings.runtime.shutdown_timeout_s):
                await self._drain()
        self.request_stop("all drivers finished")

    async def _drain(self) -> None:
        """Wait until every handler's subscription is empty and idle (joined, not polled)."""
        while True:
            busy = [r.subscription for r in self.running
                    if r.subscription is not None and r.subscription.unfinished
                    and r.dispatch_task is not None and not r.dispatch_task.done()]
            if not busy:
                return
            await busy[0].join()

    async def _watchdog(self) -> None:
        # systemd tells us its WatchdogSec= through WATCHDOG_USEC; ping at half of it.
        usec = os.environ.get("WATCHDOG_USEC", "")
        interval = (
            (int(usec) / 2e6)
            if usec.isdigit() and int(usec) > 0
            else self.settings.runtime.watchdog_s / 2
        )
        while True:
            sd_notify("WATCHDOG=1")
            # Wall time on purpose: systemd's watchdog counts real seconds, even in simulations
            # (a virtual sleep would ping thousands of times a second, or never).
            with contextlib.suppress(TimeoutError):
                async with wall_timeout(interval):
                    await asyncio.Event().wait()

    # -- the run

    def _session_header(self) -> RecordingHeader:
        # Plugins open relative model paths from the working directory, as given on the CLI.
        return {"models": model_files(self.loaded.behaviour, base=Path.cwd())}

    async def run(self) -> int:
        """Run until stopped; returns the process exit code (0 on a clean stop)."""
        one_blas_thread()
        loop = asyncio.get_running_loop()
        self.bus.bind_loop(loop)
        self._build()
        settings = self.settings
        if self.record:
            self.recorder = Recorder(
                self.bus, self.clock, Path(settings.recording.dir),
                config_digest=self.loaded.digest, config=self.loaded.behaviour, seed=settings.seed,
                raw_frames=settings.recording.raw_frames,
                transitions_csv=settings.recording.transitions_csv,
                exclude_kinds=settings.recording.exclude_kinds,
                header_extra=self._session_header(),
                compress=settings.recording.compress,
                transitions_path=self.transitions_path,
            )
        installed = self._install_signals(loop)
        tap = self.bus.tap(self._on_session_started, SessionStarted, name="runtime.sessions")
        try:
            async with asyncio.TaskGroup() as tg:
                self._tg = tg
                if self.recorder is not None:
                    self._spawn(self.recorder.run(), "recorder")
                for r in self.running:
                    self._start(r)
                # Only producers end a run: actuators and bridges wait for work forever.
                driver_tasks = [
                    r.run_task
                    for r in self.running
                    if r.kind == "driver" and r.component.role == "sensor" and r.run_task
                ]
                if settings.runtime.exit_when_drivers_done:
                    self._spawn(self._watch_drivers(driver_tasks), "watch:drivers")
                if os.environ.get("NOTIFY_SOCKET"):
                    self._spawn(self._watchdog(), "watchdog")
                if settings.runtime.bus_stats_s > 0:
                    self._spawn(report_stats(self.bus, self.clock, settings.runtime.bus_stats_s),
                                "bus_stats")
                sd_notify("READY=1")
                _LOGGER.info(
                    "runtime.started", components=[f"{r.kind}:{r.name}" for r in self.running]
                )
                await self._stop.wait()
                await self._shutdown()
        finally:
            tap.close()
            for sig in installed:
                with contextlib.suppress(Exception):
                    loop.remove_signal_handler(sig)
            if self.recorder is not None:
                self.recorder.close(reason=self._end_reason())
            self.bus.close()
        _LOGGER.info("runtime.stopped", reason=self.stop_reason)
        return 0

    def _end_reason(self) -> str:
        """Why a session still open at the end was cut: ``signal`` or ``shutdown``."""
        return "signal" if self.stop_reason in ("SIGTERM", "SIGINT") else "shutdown"

    def _install_signals(self, loop: asyncio.AbstractEventLoop) -> list[int]:
        installed: list[int] = []
        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                loop.add_signal_handler(sig, self.request_stop, signal.Signals(sig).name)
                installed.append(sig)
            except (NotImplementedError, RuntimeError, ValueError):
                pass  # not the main thread (tests) or no signal support
        return installed

    # -- stopping

    async def _stop_tasks(self, owner: str, tasks: list[asyncio.Task[Any]], timeout: float) -> None:
        """Cancel ``tasks`` and wait for them (wall-clock ``timeout``); log stragglers by name."""
        live = [t for t in tasks if not t.done() and t is not asyncio.current_task()]
        for t in live:
            t.cancel()
        if not live:
            return
        try:
            async with wall_timeout(timeout):
                await asyncio.wait(live)
        except TimeoutError:
            pass
        late = [t.get_name() for t in live if not t.done()]
        if late:
            self.stragglers += late
            _LOGGER.error("runtime.stragglers", component=owner, tasks=late, timeout_s=timeout)

    async def _call_safe_stop(self, name: str, comp: Component[Any], timeout: float) -> None:
        try:
            async with wall_timeout(timeout):
                await comp.safe_stop()
        except TimeoutError:
            self.stragglers.append(f"{name}.safe_stop")
            _LOGGER.error("runtime.safe_stop_timeout", component=name, timeout_s=timeout)
        except Exception:
            _LOGGER.exception("runtime.safe_stop_failed", component=name)

    async def _stop_component(self, r: _Running, timeout: float) -> None:
        comp = r.component
        if comp.role == "actuator":
            # Made safe while its run() still serves it (the robot link is up), then stopped.
            await self._call_safe_stop(r.name, comp, timeout)
            await self._stop_tasks(r.name, [*r.tasks, *comp.ctx.tasks], timeout)
        else:
            await self._stop_tasks(r.name, [*r.tasks, *comp.ctx.tasks], timeout)
            await self._call_safe_stop(r.name, comp, timeout)

    async def _shutdown(self) -> None:
        sd_notify("STOPPING=1")
        timeout = self.settings.runtime.shutdown_timeout_s
        sensors = [r for r in self.running if r.component.role == "sensor"]
        actuators = [r for r in self.running if r.component.role == "actuator"]
        others = [r for r in self.running if r not in sensors and r not in actuators]
        # 1. sensors stop producing
        for r in sensors:
            await self._stop_component(r, timeout)
        # 2. the bus drains into the handlers (and the recorder)
        try:
            async with wall_timeout(timeout):
                await self._drain()
        except TimeoutError:
            busy = {r.name: r.subscription.unfinished for r in self.running
                    if r.subscription is not None and r.subscription.unfinished}
            _LOGGER.error("runtime.drain_timeout", timeout_s=timeout, unfinished=busy)
        # 3. handlers stop; 4. actuators make themselves safe and stop
        for r in [*others, *actuators]:
            await self._stop_component(r, timeout)
        # 5. what is left (session resets in flight, watchers, the recorder) is cancelled
        leftovers = [t for t in self._tasks if not t.done() and t is not asyncio.current_task()]
        await self._stop_tasks("runtime", leftovers, timeout)
        if self.recorder is not None:
            # flush + fsync now, even if a straggler holds the group
            self.recorder.close(reason=self._end_reason())
        for r in self.running:
            if r.subscription is not None:
                r.subscription.close()
