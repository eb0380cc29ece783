"""Every reconnect loop backs off with emobot.retry's schedule: full jitter seeded from the
run's seed and the component's name, slept on the injected clock (rosbridge, MQTT, camera)."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable
from pathlib import Path

import pytest

from drivers.camera.opencv import CameraConfig, CameraDriver
from drivers.mqtt.bridge import MqttBridge, MqttConfig
from drivers.ros.client import RosbridgeClient
from emobot.clock import RealClock
from emobot.events import DriverStatus
from emobot.retry import Backoff, derive_rng
from emobot.testing import WAIT_S, EventProbe, make_context
from emobot.testing.mosquitto import free_port

pytestmark = pytest.mark.timeout(120)


class SleepLog(RealClock):
    """A real clock whose sleeps are recorded (and shortened, so a test does not wait them)."""

    def __init__(self) -> None:
        super().__init__()
        self.slept: list[float] = []

    async def sleep(self, seconds: float) -> None:
        self.slept.append(seconds)
        await asyncio.sleep(0.001)


def schedule(initial: float, maximum: float, seed: int, name: str, n: int) -> list[float]:
    b = Backoff(initial, maximum, rng=derive_rng(seed, name))
    return [b.next_delay() for _ in range(n)]


async def until(cond: Callable[[], bool], timeout_s: float = WAIT_S) -> None:
    async with asyncio.timeout(timeout_s):
        while not cond():
            await asyncio.sleep(0.005)


async def test_rosbridge_client_sleeps_the_retry_schedule() -> None:
    """A dead server: the client's sleeps are exactly the seeded full-jitter draws, on its clock;
    another seed gives other draws."""
    slept = {}
    for seed in (3, 4):
        clock = SleepLog()
        client = RosbridgeClient(
            f"ws://127.0.0.1:{free_port()}", clock=clock, name="baxter", seed=seed,
            backoff_initial_s=0.5, backoff_max_s=4.0, open_timeout_s=1.0,
        )  # fmt: skip
        task = asyncio.create_task(client.run())
        await until(lambda clock=clock: len(clock.slept) >= 6)
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        assert clock.slept[:6] == schedule(0.5, 4.0, seed, "baxter", 6)
        assert all(0 <= d <= min(4.0, 0.5 * 2**i) for i, d in enumerate(clock.slept[:6]))
        slept[seed] = clock.slept[:6]
    assert slept[3] != slept[4]


async def test_rosbridge_driver_backoff_comes_from_its_context() -> None:
    """Drivers hand the client ``ctx.backoff(...)``: seeded from the run seed and their name."""
    from drivers.camera.ros import RosCameraConfig, RosImageCamera

    ctx = make_context("head_cam", seed=11, clock=SleepLog())
    cam = RosImageCamera(
        RosCameraConfig.model_validate(
            {"url": f"ws://127.0.0.1:{free_port()}", "backoff_initial_s": 0.2,
             "backoff_max_s": 1.0}
        ),
        ctx,
    )  # fmt: skip
    expected = schedule(0.2, 1.0, 11, "head_cam", 5)
    assert [cam.client.backoff.next_delay() for _ in range(5)] == expected


async def test_mqtt_bridge_sleeps_the_retry_schedule() -> None:
    """No broker: the bridge reports ``restarting`` with the attempt and sleeps the seeded
    full-jitter draws on its context's clock."""
    clock = SleepLog()
    ctx = make_context("mqtt", clock=clock, seed=5, source="drivers.mqtt")
    probe = EventProbe(ctx.bus)
    cfg = MqttConfig.model_validate(
        {"host": "127.0.0.1", "port": free_port(), "reconnect_initial_s": 0.1,
         "reconnect_max_s": 2.0, "connect_timeout_s": 1.0}
    )  # fmt: skip
    bridge = MqttBridge(cfg, ctx)
    task = asyncio.create_task(bridge.run())
    await until(lambda: len(clock.slept) >= 5)
    task.cancel()
    await asyncio.gather(task, return_exceptions=True)
    expected = schedule(0.1, 2.0, 5, "mqtt", 5)
    assert clock.slept[:5] == expected
    restarting = [e for e in probe.of(DriverStatus) if e.status == "restarting"]
    assert [e.attempt for e in restarting[:5]] == [1, 2, 3, 4, 5]
    assert all(f"retry in {d:.2f}s" in e.detail for d, e in zip(expected, restarting, strict=False))


async def test_camera_reopens_with_the_retry_schedule(tmp_path: Path) -> None:
    """A missing source: each ``restarting`` report carries the seeded full-jitter delay."""
    ctx = make_context("arm_camera", seed=9)
    probe = EventProbe(ctx.bus)
    cfg = CameraConfig.model_validate(
        {"source": str(tmp_path / "missing.avi"), "backoff_initial_s": 0.01,
         "backoff_max_s": 0.05}
    )  # fmt: skip
    driver = CameraDriver(cfg, ctx)
    task = asyncio.create_task(driver.run())

    def restarting() -> list[DriverStatus]:
        return [e for e in probe.of(DriverStatus) if e.status == "restarting"]

    await until(lambda: len(restarting()) >= 4)
    task.cancel()
    await asyncio.gather(task, return_exceptions=True)
    expected = schedule(0.01, 0.05, 9, "arm_camera", 4)
    got = restarting()[:4]
    assert [e.attempt for e in got] == [1, 2, 3, 4]
    assert all(f"retrying in {d:.1f} s" in e.detail for d, e in zip(expected, got, strict=True))
    # the drawn values themselves: the same Backoff, asked for the same attempts
    again = CameraDriver(cfg, make_context("arm_camera", seed=9))
    assert [again._backoff(n) for n in (1, 2, 3, 4)] == expected
