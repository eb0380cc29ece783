"""The vocabulary of ``emobot doctor``'s checks, and the generic probes components use.

A component declares its checks in :meth:`emobot.plugin.Component.doctor_checks`, which gets a
:class:`DoctorContext` and returns :class:`Check` rows built with :meth:`DoctorContext.check`;
each check's probe returns an :class:`Outcome` (:func:`ok`, :func:`fail` with a fix,
:func:`skip`). Generic probes for files, ONNX models and folders are here; device probes live
with their drivers (``drivers/<name>/doctor.py``). :mod:`emobot.doctor` discovers and runs them.

Below :mod:`emobot.plugin` and :mod:`emobot.doctor` (it imports neither), so both can use it.
"""

from __future__ import annotations

import asyncio
import shutil
import tempfile
import threading
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar

from emobot.config import ComponentSpec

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

    def skipped(self, kind: str, why: str, target: str = "") -> Check:
        """A SKIP row: this check does not apply to the configuration, and ``why``."""

        async def probe() -> Outcome:
            return skip(why)

        return self.check(kind, target, probe, device=False)


async def _skip_invalid() -> Outcome:
    return skip("its config is invalid (see the plugin check)")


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
        fut.set_result(result)  # type: ignore[arg-type]  # without an error, result is a T


def describe_error(err: BaseException) -> str:
    """``Type: message`` (or just the type) for a check's detail line."""
    text = str(err)
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


# ---------------------------------------------------------------------------- generic probes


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
