"""``emobot doctor``: check that what the configuration names is there and answers.

:func:`build_checks` turns a loaded configuration into a list of :class:`Check` — only for the
components it enables, each with its own options — and :func:`run_checks` runs them
concurrently, each under a timeout, into :class:`CheckResult` rows of ``OK`` / ``FAIL`` /
``SKIP`` with a fix for every failure. What is checked:

* every enabled plugin loads and accepts its section (the same validation ``emobot run`` does);
* the clock is real when real hardware is configured;
* ``e4_ble``: a BLE adapter answers a scan and the E4 (address, or name prefix) is in range;
* ``e4_tcp``: the E4 streaming server accepts a connection and answers ``device_list``;
* ``camera``: ``cv2.VideoCapture`` opens the source and reads a frame;
* ``baxter`` / ``ros_camera``: rosbridge accepts a websocket and publishes ``/robot/state``
  (enabled, stopped, e-stop) — spoken as rosbridge v2 JSON here, without the driver;
* ``[mqtt]``: the broker accepts the configured credentials (and TLS);
* the face model (``interpreters.facial_emotion.model_path`` or the cached mini-Xception in
  ``$EMOBOT_MODEL_DIR`` / ``~/.cache/emobot/models``) and a policy model load;
* the recordings folder is writable.

Checks never import ``drivers``: they read plugin options from the validated config object
(``getattr``) and talk to the devices with the same third-party libraries the drivers use.
The table is for people; :func:`results_as_json` is for scripts.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import json
import os
import shutil
import ssl
import tempfile
import threading
import time
from collections.abc import Awaitable, Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal, TypeVar

from emobot.config import ComponentSpec, LoadedConfig
from emobot.errors import EmobotError

Status = Literal["OK", "FAIL", "SKIP"]
T = TypeVar("T")

#: drivers that need no hardware (and may run on the virtual clock)
SOFT_DRIVERS = frozenset({"sim", "replay"})
MODEL_FILENAME = "mini_xception_fer.onnx"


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


def _in_daemon_thread(fn: Callable[[], T]) -> asyncio.Future[T]:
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
        fut.set_result(result)  # type: ignore[arg-type]  # a T whenever err is None


def _err(err: BaseException) -> str:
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


async def check_ble(
    *, address: str | None, name: str, adapter: str | None, scan_s: float, backend: Any = None
) -> Outcome:
    """A BLE scan works (adapter present) and finds the E4 by address or name prefix."""
    from bleak import BleakScanner

    kwargs: dict[str, Any] = {}
    if backend is not None:
        kwargs["backend"] = backend
    if adapter:
        kwargs["bluez"] = {"adapter": adapter}
    try:
        found = await BleakScanner.discover(timeout=scan_s, return_adv=True, **kwargs)
    except Exception as err:  # bleak raises BleakError, D-Bus and OS errors depending on the host
        return fail(
            f"no BLE adapter usable: {_err(err)}",
            "check `bluetoothctl show` (adapter powered?), that bluetoothd runs, and that the "
            "user is in group 'bluetooth' (the service unit adds it)",
        )
    want = address.lower() if address else None
    for device, adv in found.values():
        dev_name = adv.local_name or device.name or ""
        if (want and device.address.lower() == want) or (not want and dev_name.startswith(name)):
            return ok(f"found {dev_name or '?'} {device.address} (RSSI {adv.rssi} dBm)")
    wanted = f"address {address}" if address else f"a device named {name!r}*"
    return fail(
        f"adapter works ({len(found)} device(s) heard) but no {wanted} within {scan_s:g}s",
        "wake the E4 (hold its button until the LED blinks blue), keep it within a few metres, "
        "and disconnect it from E4 realtime / E4 streaming server on other hosts",
    )


async def check_e4_server(host: str, port: int, timeout_s: float) -> Outcome:
    """The E4 streaming server accepts TCP and answers ``device_list``."""
    try:
        reader, writer = await asyncio.wait_for(asyncio.open_connection(host, port), timeout_s)
    except (OSError, TimeoutError) as err:
        return fail(
            f"{host}:{port} unreachable: {_err(err)}",
            "start the E4 streaming server on its Windows PC, check host/port (default 28000) "
            "and that its firewall lets this machine in",
        )
    try:
        writer.write(b"device_list\r\n")
        await writer.drain()
        while True:
            line = (
                (await asyncio.wait_for(reader.readline(), timeout_s))
                .decode(errors="replace")
                .strip()
            )
            if not line:
                return fail("the server closed the connection", "restart the E4 streaming server")
            if line.startswith("R device_list"):
                rest = line[len("R device_list") :].strip()
                count = rest.split("|")[0].strip() or "0"
                if count == "0":
                    return fail(
                        "server answers but lists no E4",
                        "pair the E4 in the streaming server (BTLE dongle plugged in, E4 awake)",
                    )
                return ok(f"server answers; {count} E4 listed")
    except (OSError, TimeoutError) as err:
        return fail(f"no answer to device_list: {_err(err)}", "restart the E4 streaming server")
    finally:
        writer.close()
        with contextlib.suppress(OSError):
            await writer.wait_closed()


async def check_camera(source: int | str, api: str = "any") -> Outcome:
    """``cv2.VideoCapture`` opens ``source`` and reads one frame."""
    import cv2

    api_pref = getattr(cv2, f"CAP_{api.upper()}", cv2.CAP_ANY) if api != "any" else cv2.CAP_ANY

    def grab() -> tuple[bool, tuple[int, ...] | None]:
        cap = cv2.VideoCapture(source, api_pref)
        try:
            if not cap.isOpened():
                return False, None
            ok_, frame = cap.read()
            return True, (frame.shape if ok_ and frame is not None else None)
        finally:
            cap.release()

    opened, shape = await _in_daemon_thread(grab)
    if not opened:
        return fail(
            f"cannot open {source!r}",
            "list cameras with `v4l2-ctl --list-devices`; check the index/path, that the user "
            "is in group 'video', and that no other program holds the camera",
        )
    if shape is None:
        return fail(
            f"{source!r} opens but gives no frame",
            "replug the camera; try another fourcc (e.g. MJPG) or resolution in the config",
        )
    return ok(f"{source!r} gives {shape[1]}x{shape[0]} frames")


_ESTOP = {0: "released", 1: "PRESSED", 2: "unknown", 3: "released"}


async def check_rosbridge(url: str, timeout_s: float) -> Outcome:
    """rosbridge accepts a websocket and publishes ``/robot/state`` (rosbridge v2 JSON)."""
    from websockets.asyncio.client import connect

    try:
        ws = await asyncio.wait_for(connect(url, open_timeout=timeout_s, max_size=None), timeout_s)
    except (OSError, TimeoutError, EmobotError) as err:
        return fail(
            f"{url} unreachable: {_err(err)}",
            "on the robot PC: `roslaunch rosbridge_server rosbridge_websocket.launch`; check the "
            "url (default port 9090) and that both hosts share the network",
        )
    except Exception as err:  # websockets' handshake errors (InvalidStatus, InvalidURI, ...)
        return fail(
            f"{url} refused the websocket: {_err(err)}", "check the url; is it really rosbridge?"
        )
    try:
        sub_id = "emobot-doctor"
        await ws.send(
            json.dumps(
                {
                    "op": "subscribe",
                    "id": sub_id,
                    "topic": "/robot/state",
                    "type": "baxter_core_msgs/AssemblyState",
                }
            )
        )
        async with asyncio.timeout(timeout_s):
            while True:
                frame = json.loads(await ws.recv())
                if frame.get("op") == "publish" and frame.get("topic") == "/robot/state":
                    state = frame.get("msg") or {}
                    break
        with contextlib.suppress(Exception):
            await ws.send(json.dumps({"op": "unsubscribe", "id": sub_id, "topic": "/robot/state"}))
    except TimeoutError:
        return fail(
            f"{url} connected but no /robot/state within {timeout_s:g}s",
            "is the Baxter on and its ROS master up? "
            "try `rostopic echo /robot/state` on the robot PC",
        )
    except Exception as err:
        return fail(f"{url}: {_err(err)}", "restart rosbridge_websocket on the robot PC")
    finally:
        await ws.close()
    estop = _ESTOP.get(int(state.get("estop_button", 2)), "unknown")
    detail = (
        f"robot state: enabled={bool(state.get('enabled'))} stopped={bool(state.get('stopped'))} "
        f"error={bool(state.get('error'))} e-stop {estop}"
    )
    if estop == "PRESSED":
        return fail(
            detail, "release the e-stop; emobot re-enables the robot via /robot/set_super_enable"
        )
    if state.get("error"):
        return fail(
            detail, "clear the robot error (`rosrun baxter_tools enable_robot.py -r`), then retry"
        )
    return ok(detail)


async def check_broker(section: Mapping[str, Any], timeout_s: float) -> Outcome:
    """The MQTT broker accepts a connection with the ``[mqtt]`` credentials and TLS."""
    import aiomqtt

    host = str(section.get("host", "localhost"))
    port = int(section.get("port", 1883))
    username = section.get("username")
    password = section.get("password")
    try:
        if section.get("password_file"):
            password = Path(section["password_file"]).read_text(encoding="utf-8").rstrip("\r\n")
        tls = (
            bool(section.get("tls"))
            or bool(section.get("ca_file"))
            or bool(section.get("cert_file"))
        )
        context = None
        if tls:
            context = ssl.create_default_context(cafile=section.get("ca_file"))
            if section.get("cert_file"):
                context.load_cert_chain(section["cert_file"], section.get("key_file"))
            if section.get("tls_insecure"):
                context.check_hostname = False
    except OSError as err:
        return fail(
            f"cannot read a credential/TLS file: {_err(err)}",
            "check the paths in [mqtt] and that the service user may read them",
        )
    station = section.get("station", "station1")
    client = aiomqtt.Client(
        host,
        port,
        username=username,
        password=password,
        timeout=timeout_s,
        identifier=f"emobot-doctor-{station}-{os.getpid()}",
        tls_context=context,
    )
    try:
        async with asyncio.timeout(timeout_s + 1):
            async with client:
                pass
    except aiomqtt.MqttCodeError as err:
        if err.rc in (4, 5, 134, 135):
            return fail(
                f"{host}:{port} refused the credentials: {err}",
                "check username and password(_file) in [mqtt] against the broker's password_file "
                "(`mosquitto_passwd -b FILE USER PASS`, then reload mosquitto)",
            )
        return fail(f"{host}:{port} refused the connection: {err}", "see the broker's log")
    except (aiomqtt.MqttError, OSError, TimeoutError) as err:
        return fail(
            f"{host}:{port} unreachable: {_err(err)}",
            "is the broker running (`systemctl status mosquitto`)? check host/port, and ca_file "
            "if the broker speaks TLS",
        )
    return ok(f"{host}:{port}{' (TLS)' if tls else ''} accepts {username or 'anonymous'}")


def default_model_dir(environ: Mapping[str, str] | None = None) -> Path:
    """``$EMOBOT_MODEL_DIR``, else ``$XDG_CACHE_HOME/emobot/models``, else the home cache.

    The same rule as ``emobot.perception.facemodel.default_model_dir`` (not imported here: it
    pulls in the converter's dependencies), ending in ``~/.cache/emobot/models``.
    """
    env = os.environ if environ is None else environ
    if env.get("EMOBOT_MODEL_DIR"):
        return Path(env["EMOBOT_MODEL_DIR"]).expanduser()
    base = (
        Path(env["XDG_CACHE_HOME"]).expanduser()
        if env.get("XDG_CACHE_HOME")
        else Path.home() / ".cache"
    )
    return base / "emobot" / "models"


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
        info = await _in_daemon_thread(load)
    except Exception as err:  # onnxruntime raises its own Fail/InvalidGraph classes
        return fail(f"{path} does not load: {_err(err)}".splitlines()[0], fix)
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
            f"{probe} is not writable: {_err(err)}",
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


def _validated(spec: ComponentSpec) -> Any | None:
    """The plugin's validated config object, or None when loading or validating fails."""
    from emobot.plugin import load

    try:
        return load(spec.group, spec.plugin).Config.model_validate(spec.raw)
    except Exception:  # reported by the plugin check; device checks then SKIP
        return None


def build_checks(
    loaded: LoadedConfig,
    *,
    timeout_s: float = 5.0,
    environ: Mapping[str, str] | None = None,
    ble_backend: Any = None,
) -> list[Check]:
    """The checks for everything ``loaded`` enables (see the module docstring)."""
    env = os.environ if environ is None else environ
    checks: list[Check] = []
    specs = loaded.components()
    s = loaded.settings

    def add(
        name: str, target: str, probe: Callable[[], Awaitable[Outcome]], device: bool = False
    ) -> None:
        # File checks (model loading) get at least 10 s whatever the device timeout.
        checks.append(Check(name, target, probe, timeout_s if device else max(timeout_s, 10.0)))

    for spec in specs:
        add(f"plugin {spec.where}", spec.plugin, functools.partial(check_plugin, spec, loaded))

    hardware = [
        sp for sp in specs if sp.group == "emobot.drivers" and sp.plugin not in SOFT_DRIVERS
    ]
    if hardware:
        names = ", ".join(sp.where for sp in hardware)

        async def clock() -> Outcome:
            if s.clock.mode == "real":
                return ok("real clock for " + names)
            return fail(
                f"clock.mode = 'virtual' with real devices ({names})",
                'set [clock] mode = "real" (the service unit forces it with EMOBOT__CLOCK__MODE)',
            )

        add("clock", s.clock.mode, clock)

    for spec in specs:
        cfg = _validated(spec)
        where = spec.where
        if spec.plugin == "e4_ble":
            address = getattr(cfg, "address", None)
            target = address or repr(getattr(cfg, "name", "Empatica E4")) + "*"
            if cfg is None:
                add(f"ble {where}", "?", lambda: _skip_invalid())
            else:
                scan_s = min(float(cfg.scan_timeout_s), timeout_s)
                add(
                    f"ble {where}",
                    target,
                    functools.partial(
                        check_ble,
                        address=cfg.address,
                        name=cfg.name,
                        adapter=cfg.adapter,
                        scan_s=scan_s,
                        backend=ble_backend,
                    ),
                    device=True,
                )
        elif spec.plugin == "e4_tcp":
            if cfg is None:
                add(f"e4 server {where}", "?", lambda: _skip_invalid())
            else:
                add(
                    f"e4 server {where}",
                    f"{cfg.host}:{cfg.port}",
                    functools.partial(check_e4_server, cfg.host, cfg.port, timeout_s),
                    device=True,
                )
        elif spec.plugin == "camera":
            if cfg is None:
                add(f"camera {where}", "?", lambda: _skip_invalid())
            else:
                add(
                    f"camera {where}",
                    repr(cfg.source),
                    functools.partial(check_camera, cfg.source, getattr(cfg, "api", "any")),
                    device=True,
                )
        elif spec.plugin in ("baxter", "ros_camera"):
            url = getattr(cfg, "url", None) if cfg is not None else None
            if url is None:
                add(f"rosbridge {where}", "?", lambda: _skip_invalid())
            else:
                add(
                    f"rosbridge {where}",
                    url,
                    functools.partial(check_rosbridge, url, timeout_s),
                    device=True,
                )
        elif spec.plugin == "facial_emotion":
            add(f"face model {where}", "", functools.partial(_face_model, cfg, env))
        elif spec.plugin == "policy":
            model = getattr(cfg, "model", None) if cfg is not None else None
            if model:
                path = Path(model).expanduser()
                fix = "export a policy (`emobot policy export ...`) or fix [policy] model"
                add(
                    f"policy model {where}",
                    str(path),
                    functools.partial(
                        check_onnx_model if path.suffix == ".onnx" else check_file, path, fix
                    ),
                )

    if s.mqtt is not None:
        section = {k: v for k, v in s.mqtt.items() if k != "plugin"}
        if section.get("enabled", True) is False:
            add("broker mqtt", "", lambda: _skip("[mqtt] enabled = false"))
        else:
            target = f"{section.get('host', 'localhost')}:{section.get('port', 1883)}"
            add("broker mqtt", target, lambda: check_broker(section, timeout_s), device=True)

    if s.recording.enabled:
        add(
            "recordings",
            str(s.recording.dir),
            lambda: check_writable_dir(Path(s.recording.dir).expanduser()),
        )
    else:
        add("recordings", "", lambda: _skip("[recording] enabled = false"))
    return checks


async def _skip(why: str) -> Outcome:
    return skip(why)


async def _skip_invalid() -> Outcome:
    return skip("its config is invalid (see the plugin check)")


async def _face_model(cfg: Any, env: Mapping[str, str]) -> Outcome:
    if cfg is None:
        return skip("its config is invalid (see the plugin check)")
    if getattr(cfg, "mode", "model") != "model":
        return skip(f"mode = {cfg.mode!r}: no model needed")
    explicit = getattr(cfg, "model_path", None)
    path = Path(explicit).expanduser() if explicit else default_model_dir(env) / MODEL_FILENAME
    fix = (
        "fix interpreters.facial_emotion.model_path"
        if explicit
        else "run `emobot models fetch` as the user that runs emobot (or set EMOBOT_MODEL_DIR to "
        "where the model is; the service unit uses /var/lib/emobot/models)"
    )
    return await check_onnx_model(path, fix)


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
            out = fail(f"check crashed: {_err(err)}", "report this as an emobot bug")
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
