"""``emobot doctor``: each check against a real peer (or a fake that speaks the real protocol)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import ClassVar

import cv2
import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from drivers.camera.doctor import check_camera
from drivers.e4.doctor import check_ble, check_e4_server
from drivers.mqtt.doctor import check_broker
from drivers.ros.doctor import check_rosbridge
from emobot.cli import main
from emobot.config import parse
from emobot.doctor import (
    Check,
    DoctorContext,
    Outcome,
    build_checks,
    check_writable_dir,
    fail,
    format_table,
    ok,
    run_checks,
)
from emobot.plugin import Component, PluginConfig, register, unregister
from emobot.testing.fake_e4 import FakeBleAir, FakeE4Peripheral, FakeE4Server
from emobot.testing.fake_rosbridge import FakeRosbridge
from emobot.testing.mosquitto import Mosquitto, MqttUser, free_port, mosquitto_fixture

REPO = Path(__file__).resolve().parents[1]
broker = mosquitto_fixture(MqttUser("bridge", "bridge-pw", ("write emobot/#",)))


def tiny_onnx(path: Path) -> Path:
    node = helper.make_node("Identity", ["input"], ["output"])
    graph = helper.make_graph(
        [node],
        "g",
        [helper.make_tensor_value_info("input", TensorProto.FLOAT, [1, 3])],
        [helper.make_tensor_value_info("output", TensorProto.FLOAT, [1, 3])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.save(model, str(path))
    return path


def by_name(results: list, prefix: str):  # type: ignore[no-untyped-def]
    return next(r for r in results if r.name.startswith(prefix))


async def test_default_sim_config_is_healthy(tmp_path: Path) -> None:
    """The shipped simulator config passes: plugins valid, no model needed, recordings writable."""
    loaded = parse(
        (REPO / "config.toml").read_text(),
        overrides={"recording.dir": str(tmp_path / "rec")},
        environ={},
    )
    results = await run_checks(build_checks(loaded, timeout_s=1.0))
    assert [r for r in results if r.status == "FAIL"] == []
    assert by_name(results, "face model").status == "SKIP"
    assert by_name(results, "recordings").status == "OK"
    assert not [
        r for r in results if r.name.startswith(("ble", "camera", "rosbridge", "broker", "clock"))
    ]


async def test_only_configured_devices_are_checked_with_their_options(tmp_path: Path) -> None:
    """Each enabled driver gets its device check with its own options; disabled ones none."""
    text = f"""
[clock]
mode = "virtual"
[recording]
dir = "{tmp_path}"
[drivers.arm_camera]
plugin = "camera"
source = "{tmp_path / "missing.avi"}"
[drivers.head_camera]
plugin = "camera"
enabled = false
[drivers.baxter]
url = "ws://127.0.0.1:{free_port()}"
[drivers.e4]
plugin = "e4_tcp"
port = "not a port"
[mqtt]
enabled = false
"""
    loaded = parse(text, environ={})
    results = await run_checks(build_checks(loaded, timeout_s=1.0))
    names = [r.name for r in results]
    assert "camera drivers.head_camera" not in names
    assert by_name(results, "camera drivers.arm_camera").status == "FAIL"
    assert by_name(results, "rosbridge drivers.baxter").status == "FAIL"
    assert by_name(results, "plugin drivers.e4").status == "FAIL"
    assert "drivers.e4.port" in by_name(results, "plugin drivers.e4").detail
    assert by_name(results, "e4 server drivers.e4").status == "SKIP"
    assert not [r for r in results if r.name.startswith("broker")]  # [mqtt] is disabled
    clock = by_name(results, "clock")
    assert clock.status == "FAIL" and "mode" in clock.fix
    table = format_table(results)
    assert "fix: list cameras" in table and table.splitlines()[0].startswith("CHECK")


async def test_camera_opens_a_real_video_and_fails_on_a_missing_one(tmp_path: Path) -> None:
    """A readable source is OK with its frame size; a missing one FAILs with a fix."""
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (160, 120))
    for i in range(5):
        writer.write(np.full((120, 160, 3), i * 40, np.uint8))
    writer.release()
    good = await check_camera(str(path))
    assert (good.status, good.detail) == ("OK", f"{str(path)!r} gives 160x120 frames")
    bad = await check_camera(str(tmp_path / "nope.avi"))
    assert bad.status == "FAIL" and "v4l2-ctl" in bad.fix


async def test_rosbridge_reports_robot_state_and_estop() -> None:
    """rosbridge up and /robot/state flowing is OK; a pressed e-stop FAILs; a dead port FAILs."""
    async with FakeRosbridge() as fake:
        res = await check_rosbridge(fake.url, 3.0)
        assert res.status == "OK", res
        assert "enabled=False" in res.detail and "e-stop released" in res.detail
        fake.robot.press_estop()
        res = await check_rosbridge(fake.url, 3.0)
        assert res.status == "FAIL" and "PRESSED" in res.detail and "e-stop" in res.fix
    res = await check_rosbridge(f"ws://127.0.0.1:{free_port()}", 1.0)
    assert res.status == "FAIL" and "rosbridge_websocket" in res.fix


async def test_broker_credentials(broker: Mosquitto) -> None:
    """The broker check connects with the [mqtt] credentials and names bad ones."""
    section = {
        "host": "127.0.0.1",
        "port": broker.port,
        "username": "bridge",
        "password": "bridge-pw",
    }
    assert (await check_broker(section, 2.0)).status == "OK"
    bad = await check_broker({**section, "password": "nope"}, 2.0)
    assert bad.status == "FAIL" and "mosquitto_passwd" in bad.fix
    down = await check_broker({**section, "port": free_port()}, 1.0)
    assert down.status == "FAIL" and "unreachable" in down.detail


async def test_ble_scan_finds_the_e4_by_name_or_address() -> None:
    """With a (fake, at bleak's backend seam) adapter: found by name or address, else FAIL."""
    e4 = FakeE4Peripheral("00:07:80:E4:00:01", "Empatica E4 - A01")
    air = FakeBleAir([e4])
    found = await check_ble(
        address=None, name="Empatica E4", adapter=None, scan_s=0.2, backend=air.scanner_backend
    )
    assert found.status == "OK" and "00:07:80:E4:00:01" in found.detail
    by_addr = await check_ble(
        address="00:07:80:e4:00:01", name="x", adapter=None, scan_s=0.2, backend=air.scanner_backend
    )
    assert by_addr.status == "OK"
    e4.in_range = False
    gone = await check_ble(
        address=None, name="Empatica E4", adapter=None, scan_s=0.2, backend=air.scanner_backend
    )
    assert gone.status == "FAIL" and "wake the E4" in gone.fix


async def test_e4_streaming_server() -> None:
    """The streaming server check speaks device_list to a fake server over real TCP."""
    async with FakeE4Server() as server:
        res = await check_e4_server("127.0.0.1", server.port, 2.0)
        assert res.status == "OK" and "1 E4 listed" in res.detail
    res = await check_e4_server("127.0.0.1", free_port(), 1.0)
    assert res.status == "FAIL" and "28000" in res.fix


async def test_face_model_from_the_cache_dir(tmp_path: Path) -> None:
    """The face model is looked up in $EMOBOT_MODEL_DIR; missing or corrupt models FAIL."""
    text = '[interpreters.facial_emotion]\nmode = "model"\n[recording]\nenabled = false\n'
    loaded = parse(text, environ={})
    env = {"EMOBOT_MODEL_DIR": str(tmp_path)}
    res = by_name(await run_checks(build_checks(loaded, environ=env)), "face model")
    assert res.status == "FAIL" and "emobot models fetch" in res.fix
    tiny_onnx(tmp_path / "mini_xception_fer.onnx")
    res = by_name(await run_checks(build_checks(loaded, environ=env)), "face model")
    assert res.status == "OK" and str(tmp_path) in res.detail
    (tmp_path / "mini_xception_fer.onnx").write_bytes(b"not onnx")
    res = by_name(await run_checks(build_checks(loaded, environ=env)), "face model")
    assert res.status == "FAIL" and "does not load" in res.detail


async def test_recordings_dir(tmp_path: Path) -> None:
    """A folder to be created under a writable parent is OK; one under a file FAILs."""
    assert (await check_writable_dir(tmp_path / "a" / "b")).status == "OK"
    blocker = tmp_path / "file"
    blocker.write_text("x")
    res = await check_writable_dir(blocker / "rec")
    assert res.status == "FAIL" and "not a folder" in res.detail


def test_cli_exit_code_and_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`emobot doctor` exits 1 when a check fails and can print JSON."""
    cfg = tmp_path / "c.toml"
    cfg.write_text(
        f'[recording]\ndir = "{tmp_path}"\n[drivers.cam]\nplugin = "camera"\n'
        f'source = "{tmp_path / "none.avi"}"\n[clock]\nmode = "real"\n'
    )
    assert main(["doctor", "--config", str(cfg), "--timeout", "1", "--json"]) == 1
    rows = json.loads(capsys.readouterr().out)
    assert {r["name"]: r["status"] for r in rows}["camera drivers.cam"] == "FAIL"
    assert main(["doctor", "--config", str(cfg), "--only", "recordings"]) == 0
    assert "recordings" in capsys.readouterr().out
    assert main(["doctor", "--config", str(cfg), "--only", "nothing-like-this"]) == 2


async def test_broker_over_tls(tmp_path: Path) -> None:
    """The broker check speaks TLS with the configured CA."""
    with Mosquitto(tmp_path, [MqttUser("bridge", "pw")], tls=True) as tls_broker:
        section = {
            "host": "127.0.0.1",
            "port": tls_broker.port,
            "username": "bridge",
            "password": "pw",
            "ca_file": str(tls_broker.ca_file),
        }
        res = await check_broker(section, 2.0)
        assert res.status == "OK" and "(TLS)" in res.detail


class _GaugeConfig(PluginConfig):
    port: int
    hardware_ok: bool = True


class _GaugeDriver(Component):
    """A lab's own driver: it declares its check; the doctor knows nothing about it."""

    Config = _GaugeConfig
    calls: ClassVar[list[str]] = []

    @classmethod
    def doctor_checks(cls, doctor: DoctorContext) -> list[Check]:
        cfg = doctor.config
        if not isinstance(cfg, _GaugeConfig):
            return [doctor.invalid("gauge")]

        async def probe() -> Outcome:
            cls.calls.append(doctor.where)
            if cfg.hardware_ok:
                return ok(f"gauge on port {cfg.port} answers")
            return fail(f"gauge on port {cfg.port} is silent", "power the gauge")

        return [doctor.check("gauge", f"port {cfg.port}", probe, device=True)]


@pytest.fixture
def gauge_plugin():  # type: ignore[no-untyped-def]
    register("emobot.drivers", "test_gauge", _GaugeDriver)
    _GaugeDriver.calls.clear()
    yield _GaugeDriver
    unregister("emobot.drivers", "test_gauge")


def test_a_registered_plugin_brings_its_own_check(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], gauge_plugin: type[_GaugeDriver]
) -> None:
    """`emobot doctor` runs the hook of a plugin it has never heard of, with its options, without
    starting it; a failing check fails the run; an invalid section SKIPs the device check."""
    cfg = tmp_path / "c.toml"
    cfg.write_text(
        f'[recording]\ndir = "{tmp_path}"\n[clock]\nmode = "real"\n'
        '[drivers.g1]\nplugin = "test_gauge"\nport = 7\n'
        '[drivers.g2]\nplugin = "test_gauge"\nport = 8\nhardware_ok = false\n'
    )
    assert main(["doctor", "--config", str(cfg), "--json"]) == 1
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    assert rows["gauge drivers.g1"]["status"] == "OK"
    assert rows["gauge drivers.g1"]["detail"] == "gauge on port 7 answers"
    assert rows["gauge drivers.g2"]["status"] == "FAIL"
    assert rows["gauge drivers.g2"]["fix"] == "power the gauge"
    assert rows["clock"]["status"] == "OK"  # a plugin is real hardware unless it says not
    assert sorted(gauge_plugin.calls) == ["drivers.g1", "drivers.g2"]
    cfg.write_text(
        f'[recording]\ndir = "{tmp_path}"\n[drivers.g1]\nplugin = "test_gauge"\nport = "x"\n'
    )
    assert main(["doctor", "--config", str(cfg), "--json"]) == 1
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    assert rows["plugin drivers.g1"]["status"] == "FAIL"
    assert rows["gauge drivers.g1"]["status"] == "SKIP"
    assert rows["clock"]["status"] == "FAIL"  # virtual clock with a hardware driver


def test_doctor_has_no_plugin_switches() -> None:
    """The doctor discovers checks; it names no plugin and keeps no model-directory rule."""
    text = (REPO / "emobot" / "doctor.py").read_text()
    for name in ("e4_ble", "e4_tcp", '"camera"', "baxter", "ros_camera", "facial_emotion",
                 "XDG_CACHE_HOME", "EMOBOT_MODEL_DIR", "spec.plugin =="):
        assert name not in text, name


def test_model_dir_is_platformdirs_cache(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """emobot.paths: $EMOBOT_MODEL_DIR wins, else platformdirs' user cache (XDG on Linux)."""
    import platformdirs

    from emobot import paths

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert paths.cache_dir() == Path(platformdirs.user_cache_dir("emobot", appauthor=False))
    assert paths.model_dir({}) == paths.cache_dir() / "models"
    assert paths.model_dir({"EMOBOT_MODEL_DIR": str(tmp_path / "m")}) == tmp_path / "m"
    assert paths.face_model_path({"EMOBOT_MODEL_DIR": "/x"}) == Path("/x/mini_xception_fer.onnx")
