"""RosImageCamera against the fake rosbridge server (real websocket)."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator, Callable
from typing import Any

import cv2
import numpy as np
import pytest

from drivers.camera.ros import RosCameraConfig, RosImageCamera
from drivers.ros import protocol as P
from emobot.bus import Bus
from emobot.events import DriverStatus, Frame
from emobot.testing import WAIT_S, EventProbe, make_context
from emobot.testing import until as _until
from emobot.testing.conformance import check_component
from emobot.testing.fake_rosbridge import FakeRosbridge

pytestmark = pytest.mark.timeout(120)
TOPIC = "/cameras/head_camera/image"


@pytest.fixture
async def fake() -> AsyncIterator[FakeRosbridge]:
    async with FakeRosbridge() as server:
        server.serve_topic(TOPIC, P.IMAGE)
        yield server


@contextlib.asynccontextmanager
async def camera(
    fake: FakeRosbridge, **kw: Any
) -> AsyncIterator[tuple[RosImageCamera, EventProbe]]:
    ctx = make_context("head_camera", bus=Bus(), source="drivers.camera.ros")
    probe = EventProbe(ctx.bus, (Frame, DriverStatus))
    raw = {
        "url": fake.url,
        "throttle_rate_ms": 0,
        "backoff_initial_s": 0.05,
        "backoff_max_s": 0.2,
        **kw,
    }
    cam = RosImageCamera(RosCameraConfig.model_validate(raw), ctx)
    task = asyncio.create_task(cam.run())
    try:
        yield cam, probe
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


async def until(cond: Callable[[], bool], timeout_s: float = WAIT_S) -> None:
    await _until(cond, timeout_s=timeout_s)


def picture(h: int = 80, w: int = 128) -> np.ndarray:
    img = np.zeros((h, w, 3), np.uint8)
    img[:, : w // 2] = (255, 0, 0)  # blue left half in BGR
    img[:, w // 2 :] = (0, 0, 255)  # red right half
    return img


async def test_bgr_and_rgb_images_become_bgr_frames(fake: FakeRosbridge) -> None:
    """A bgr8 image passes unchanged; an rgb8 one is converted, so the same scene is equal."""
    async with camera(fake) as (_cam, probe):
        await until(lambda: fake.subscribers(TOPIC) == 1)
        img = picture()
        fake.publish(TOPIC, P.image_msg(img))
        await probe.wait_for(Frame, 1)
        fake.publish(TOPIC, P.image_msg(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), encoding="rgb8"))
        frames = await probe.wait_for(Frame, 2)
    assert [f.camera for f in frames] == ["head", "head"]
    assert all(np.array_equal(f.image, img) for f in frames)  # type: ignore[arg-type]
    assert [f.seq for f in frames] == [0, 1] and frames[0].width == 128 and frames[0].height == 80
    assert any(s.status == "running" and "128x80" in s.detail for s in probe.of(DriverStatus))


async def test_mono_images_and_fragmented_delivery(fake: FakeRosbridge) -> None:
    """mono8 stays mono8; a fragment_size subscription reassembles large images."""
    async with camera(fake, fragment_size=2000) as (_cam, probe):
        await until(lambda: fake.subscribers(TOPIC) == 1)
        grey = np.arange(60 * 90, dtype=np.uint32).reshape(60, 90).astype(np.uint8)
        fake.publish(TOPIC, P.image_msg(grey, encoding="mono8"))
        (frame,) = await probe.wait_for(Frame, 1)
    assert frame.encoding == "mono8" and np.array_equal(frame.image, grey)  # type: ignore[arg-type]


async def test_bad_images_are_skipped_and_silence_is_reported(fake: FakeRosbridge) -> None:
    """A truncated image is counted and skipped; no image for stale_s is 'degraded'."""
    async with camera(fake, stale_s=0.3) as (cam, probe):
        await until(lambda: fake.subscribers(TOPIC) == 1)
        bad = P.image_msg(picture())
        bad["height"] = 500
        fake.publish(TOPIC, bad)
        await until(lambda: cam.stats["bad"] == 1)
        await probe.wait_for(
            DriverStatus, where=lambda s: s.status == "degraded" and "no image" in s.detail
        )
        fake.publish(TOPIC, P.image_msg(picture()))
        await probe.wait_for(Frame, 1)
        await probe.wait_for(DriverStatus, where=lambda s: s.status == "running")


async def test_resubscribes_after_the_link_drops(fake: FakeRosbridge) -> None:
    """After a dropped socket the camera subscribes again and frames keep coming."""
    async with camera(fake) as (_cam, probe):
        await until(lambda: fake.subscribers(TOPIC) == 1)
        fake.drop_connections()
        await probe.wait_for(DriverStatus, where=lambda s: s.status == "degraded")
        await until(lambda: fake.connections == 2 and fake.subscribers(TOPIC) == 1)
        fake.publish(TOPIC, P.image_msg(picture()))
        await probe.wait_for(Frame, 1)


async def test_conformance(fake: FakeRosbridge) -> None:
    """Starts, stops on cancel, emits only declared kinds, config round-trips."""
    ctx = make_context("head_camera", bus=Bus())
    await check_component(RosImageCamera, {"url": fake.url}, ctx=ctx, run_for_s=0.2)
