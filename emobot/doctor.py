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
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from emobot.checks import (
    Check,
    DoctorContext,
    Outcome,
    Status,
    check_file,
    check_onnx_model,
    check_writable_dir,
    describe_error,
    fail,
    in_daemon_thread,
    ok,
    skip,
)
from emobot.config import ComponentSpec, LoadedConfig
from emobot.errors import EmobotError

__all__ = [
    "Check", "CheckResult", "DoctorContext", "Outcome", "Status", "build_checks",
    "check_file", "check_onnx_model", "check_plugin", "check_writable_dir", "clock_checks",
    "component_checks", "describe_error", "fail", "format_table", "in_daemon_thread", "ok",
    "plugin_checks", "recording_check", "results_as_json", "run_checks", "skip",
]  # fmt: skip




@dataclass(frozen=True)
class CheckResult:
    name: str
    target: str
    status: Status
    detail: str
    fix: str
    duration_s: float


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


# ---------------------------------------------------------------------------- building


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
