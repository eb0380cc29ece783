"""``emobot doctor``: check that what the configuration names is there and answers.

The doctor owns no device knowledge. :func:`build_checks` discovers the checks of a loaded
configuration — only for the sections it enables — and :func:`run_checks` runs them
concurrently, each under a timeout, into :class:`CheckResult` rows of ``OK`` / ``FAIL`` /
``SKIP`` with a fix for every failure:

* :func:`plugin_checks`: every enabled plugin loads and accepts its section (the validation
  ``emobot run`` does);
* :func:`clock_checks`: the clock is real when a driver with ``hardware = True`` is enabled;
* :func:`component_checks`: each component's own checks, from its
  :meth:`~emobot.plugin.Component.doctor_checks` hook, called on the class with a
  :class:`DoctorContext` (its validated config, the timeout) — the component is never started.
  The E4 drivers scan BLE / ask the streaming server, the camera grabs a frame, the rosbridge
  drivers read ``/robot/state``, the MQTT bridge logs in, the face interpreter and the policy
  load their models (:func:`check_onnx_model`), and a lab's own driver brings its own;
* :func:`recording_check`: the recordings folder is writable.

This module holds the check vocabulary (:class:`Check`, :class:`Outcome`, :func:`ok`,
:func:`fail`, :func:`skip`) and the generic probes (files, models, folders) the hooks use; it
never imports ``drivers`` or ``plugins``. The table is for people; :func:`results_as_json` is
for scripts.
"""

from __future__ import annotations

import asyncio
import functools
import json
import os
import shutil
import tempfile
import threading
import time
from collections.abc import Awaitable, Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar

from emobot.config import ComponentSpec, LoadedConfig
from emobot.errors import EmobotError

Status = Literal["OK", "FAIL", "SKIP"]
T = TypeVar("T")



@dataclass(frozen=True)
class Outcome:
    """What one check found: its status, a one-line detail, and how to fix a failure."""

    status: Status
    detail: str
    fix: str = ""


def ok(detail: str) -> Outcome:
    return Outcome("OK", detail)


def fail(detail: str, fix: str) -> Outcome:
    return Outcome("FAIL", detail, fix)


def skip(detail: str) -> Outcome:
    return Outcome("SKIP", detail)


@dataclass(frozen=True)
class Check:
    """One check: a name (``kind where``), what it targets, and the coroutine that runs it."""

    name: str
    target: str
    probe: Callable[[], Awaitable[Outcome]]
    #: the probe applies it to its device I/O; run_checks adds slack and enforces it
    timeout_s: float = 10.0


@dataclass(frozen=True)
class CheckResult:
    name: str
    target: str
    status: Status
    detail: str
    fix: str
    duration_s: float


# ---------------------------------------------------------------------------- helpers


def in_daemon_thread(fn: Callable[[], T]) -> asyncio.Future[T]:
    """Run blocking ``fn`` in a daemon thread. A hung driver call (a camera that never answers)
    then cannot keep the process alive the way a pool thread would at interpreter exit."""
    loop = asyncio.get_running_loop()
    fut: asyncio.Future[T] = loop.create_future()

    def work() -> None:
        try:
            result = fn()
        except BaseException as err:
            loop.call_soon_threadsafe(_settle, fut, None, err)
        else:
            loop.call_soon_threadsafe(_settle, fut, result, None)

    threading.Thread(target=work, name="doctor-blocking", daemon=True).start()
    return fut


def _settle(fut: asyncio.Future[T], result: T | None, err: BaseException | None) -> None:
    if fut.done():
        return  # the awaiting check already timed out
    if err is not None:
        fut.set_exception(err)
    else:
        fut.set_result(result)  # type: ignore[arg-type]


def describe_error(err: BaseException) -> str:
    """``Type: message`` (or just the type) for a check's detail line."""
    text = str(err)
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


# ---------------------------------------------------------------------------- checks


async def check_plugin(spec: ComponentSpec, loaded: LoadedConfig) -> Outcome:
    """The plugin of ``spec`` imports and its config section validates."""
    from emobot.plugin import load, validate_config

    try:
        cls = load(spec.group, spec.plugin)
        validate_config(
            cls, spec.raw, where=spec.where, file=str(loaded.path or ""), text=loaded.text,
            sources=loaded.sources,
        )
    except EmobotError as err:
        return fail(
            str(err).splitlines()[0] if str(err) else type(err).__name__,
            f"fix [{spec.where}] (see `emobot run --help` and the plugin's Config)",
        )
    return ok(f"{spec.plugin} ({cls.__module__}.{cls.__name__}) accepts [{spec.where}]")


async def check_onnx_model(path: Path, fix: str) -> Outcome:
    """``path`` exists and onnxruntime can load it."""
    if not path.is_file():
        return fail(f"{path} not found", fix)

    def load() -> str:
        import onnxruntime as ort

        sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        inp = sess.get_inputs()[0]
        return f"input {inp.name} {list(inp.shape)}"

    try:
        info = await in_daemon_thread(load)
    except Exception as err:  # onnxruntime raises its own Fail/InvalidGraph classes
        return fail(f"{path} does not load: {describe_error(err)}".splitlines()[0], fix)
    return ok(f"{path} loads ({info})")


async def check_file(path: Path, fix: str) -> Outcome:
    if path.is_file():
        return ok(f"{path} present ({path.stat().st_size} bytes)")
    return fail(f"{path} not found", fix)


async def check_writable_dir(path: Path) -> Outcome:
    """``path`` (or the nearest existing parent, which the recorder would create it in) is a
    writable folder; reports the free space."""
    probe = path
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        return fail(f"{probe} is not a folder", f"point [recording] dir somewhere else than {path}")
    try:
        with tempfile.NamedTemporaryFile(dir=probe, prefix=".emobot-doctor-"):
            pass
    except OSError as err:
        return fail(
            f"{probe} is not writable: {describe_error(err)}",
            "run as the user that owns it, or use the service's StateDirectory "
            "(EMOBOT__RECORDING__DIR=/var/lib/emobot/recordings)",
        )
    free_gb = shutil.disk_usage(probe).free / 1e9
    where = str(path) if probe == path else f"{path} (would be created in {probe})"
    if free_gb < 1.0:
        return fail(
            f"{where} writable but only {free_gb:.2f} GB free", "free disk space before a session"
        )
    return ok(f"{where} writable, {free_gb:.1f} GB free")


# ---------------------------------------------------------------------------- building


@dataclass(frozen=True)
class DoctorContext:
    """What a component's :meth:`~emobot.plugin.Component.doctor_checks` gets: its section, its
    validated config (``None`` when the section does not validate: the plugin check reports
    why), the device timeout, the environment and test seams (``options``, e.g. a BLE backend)."""

    spec: ComponentSpec
    config: Any | None
    timeout_s: float
    environ: Mapping[str, str]
    options: Mapping[str, Any] = field(default_factory=dict)

    @property
    def where(self) -> str:
        return self.spec.where

    def check(
        self, kind: str, target: str, probe: Callable[[], Awaitable[Outcome]], *, device: bool
    ) -> Check:
        """A check named ``<kind> <where>``. Device checks get the device timeout; file checks
        (model loading) at least 10 s whatever it is."""
        timeout = self.timeout_s if device else max(self.timeout_s, 10.0)
        return Check(f"{kind} {self.where}", target, probe, timeout)

    def invalid(self, kind: str) -> Check:
        """The SKIP row for a device check whose config did not validate."""
        return self.check(kind, "?", _skip_invalid, device=False)


def build_checks(
    loaded: LoadedConfig,
    *,
    timeout_s: float = 5.0,
    environ: Mapping[str, str] | None = None,
    options: Mapping[str, Any] | None = None,
    ble_backend: Any = None,
) -> list[Check]:
    """The checks for everything ``loaded`` enables (see the module docstring).

    ``options`` are handed to every component's hook (test seams); ``ble_backend`` is kept as a
    shorthand for ``options={"ble_backend": ...}``.
    """
    env = os.environ if environ is None else environ
    opts = dict(options or {})
    if ble_backend is not None:
        opts.setdefault("ble_backend", ble_backend)
    specs = loaded.components()
    classes = {spec.where: _load_class(spec) for spec in specs}
    return [
        *plugin_checks(loaded, specs, timeout_s),
        *clock_checks(loaded, specs, classes, timeout_s),
        *component_checks(specs, classes, timeout_s, env, opts),
        recording_check(loaded, timeout_s),
    ]


def plugin_checks(
    loaded: LoadedConfig, specs: Sequence[ComponentSpec], timeout_s: float
) -> list[Check]:
    """One ``plugin <where>`` check per enabled section: it loads and its config validates."""
    return [
        Check(
            f"plugin {spec.where}",
            spec.plugin,
            functools.partial(check_plugin, spec, loaded),
            max(timeout_s, 10.0),
        )
        for spec in specs
    ]


def clock_checks(
    loaded: LoadedConfig,
    specs: Sequence[ComponentSpec],
    classes: Mapping[str, type[Any] | None],
    timeout_s: float,
) -> list[Check]:
    """``clock``: the real clock when a driver that talks to real devices is enabled (a class
    that does not load counts as real hardware)."""
    hardware = [
        sp
        for sp in specs
        if sp.group == "emobot.drivers" and getattr(classes[sp.where], "hardware", True)
    ]
    if not hardware:
        return []
    names = ", ".join(sp.where for sp in hardware)
    mode = loaded.settings.clock.mode

    async def clock() -> Outcome:
        if mode == "real":
            return ok("real clock for " + names)
        return fail(
            f"clock.mode = 'virtual' with real devices ({names})",
            'set [clock] mode = "real" (the service unit forces it with EMOBOT__CLOCK__MODE)',
        )

    return [Check("clock", mode, clock, max(timeout_s, 10.0))]


def component_checks(
    specs: Sequence[ComponentSpec],
    classes: Mapping[str, type[Any] | None],
    timeout_s: float,
    environ: Mapping[str, str],
    options: Mapping[str, Any],
) -> list[Check]:
    """Every enabled component's own checks, from its ``doctor_checks`` hook (none when the
    class does not load: the plugin check reports that)."""
    checks: list[Check] = []
    for spec in specs:
        cls = classes[spec.where]
        hook = getattr(cls, "doctor_checks", None)
        if hook is None:
            continue
        ctx = DoctorContext(spec, _validated(cls, spec), timeout_s, environ, options)
        checks.extend(hook(ctx))
    return checks


def recording_check(loaded: LoadedConfig, timeout_s: float) -> Check:
    """``recordings``: the recordings folder is writable (SKIP when recording is off)."""
    rec = loaded.settings.recording
    if not rec.enabled:
        return Check("recordings", "", functools.partial(_skip, "[recording] enabled = false"))
    path = Path(rec.dir).expanduser()
    return Check(
        "recordings", str(rec.dir), functools.partial(check_writable_dir, path),
        max(timeout_s, 10.0),
    )  # fmt: skip


def _load_class(spec: ComponentSpec) -> type[Any] | None:
    from emobot.plugin import load

    try:
        return load(spec.group, spec.plugin)
    except EmobotError:  # reported by the plugin check
        return None


def _validated(cls: type[Any] | None, spec: ComponentSpec) -> Any | None:
    """The plugin's validated config object, or None when it does not validate."""
    if cls is None:
        return None
    try:
        return cls.Config.model_validate(spec.raw)
    except Exception:  # reported by the plugin check; device checks then SKIP
        return None


async def _skip(why: str) -> Outcome:
    return skip(why)


async def _skip_invalid() -> Outcome:
    return skip("its config is invalid (see the plugin check)")



# ---------------------------------------------------------------------------- running


async def run_checks(checks: Sequence[Check]) -> list[CheckResult]:
    """Run ``checks`` concurrently; a check that overruns its timeout or raises is a FAIL."""

    async def one(check: Check) -> CheckResult:
        start = time.monotonic()
        try:
            # A little slack over the timeout, which device probes apply themselves.
            async with asyncio.timeout(check.timeout_s + 2.0):
                out = await check.probe()
        except TimeoutError:
            out = fail(f"no answer within {check.timeout_s:g}s", "is the device on and reachable?")
        except Exception as err:  # a check must report, never crash the doctor
            out = fail(f"check crashed: {describe_error(err)}", "report this as an emobot bug")
        return CheckResult(
            check.name,
            check.target,
            out.status,
            out.detail,
            out.fix,
            round(time.monotonic() - start, 3),
        )

    return list(await asyncio.gather(*(one(c) for c in checks)))


def format_table(results: Sequence[CheckResult]) -> str:
    """A fixed-width table, one row per check, each failure followed by its fix."""
    headers = ("CHECK", "TARGET", "RESULT", "DETAIL")
    rows = [
        (r.name, r.target if len(r.target) <= 40 else r.target[:37] + "...", r.status, r.detail)
        for r in results
    ]
    w = [max([len(h)] + [len(row[i]) for row in rows]) for i, h in enumerate(headers[:3])]
    lines = [f"{headers[0]:<{w[0]}}  {headers[1]:<{w[1]}}  {headers[2]:<{w[2]}}  {headers[3]}"]
    for r, row in zip(results, rows, strict=True):
        lines.append(f"{row[0]:<{w[0]}}  {row[1]:<{w[1]}}  {row[2]:<{w[2]}}  {row[3]}")
        if r.status == "FAIL" and r.fix:
            lines.append(f"{'':<{w[0] + w[1] + w[2] + 6}}fix: {r.fix}")
    n_fail = sum(r.status == "FAIL" for r in results)
    n_ok = sum(r.status == "OK" for r in results)
    lines.append(f"\n{n_ok} ok, {n_fail} failed, {len(results) - n_ok - n_fail} skipped")
    return "\n".join(lines)


def results_as_json(results: Sequence[CheckResult]) -> str:
    return json.dumps([asdict(r) for r in results], indent=2)
