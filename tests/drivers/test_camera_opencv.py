"""CameraDriver on real OpenCV captures of real MJPG .avi files written with cv2.VideoWriter."""

from __future__ import annotations

import asyncio
import contextlib
import os
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from drivers.camera.opencv import CameraConfig, CameraDriver
from emobot.errors import DeviceUnavailable
from emobot.events import DriverStatus, Frame
from emobot.testing import WAIT_S, EventProbe, make_context
from emobot.testing.conformance import check_component

N_FRAMES = 20


def write_video(
    path: Path, n: int = N_FRAMES, size: tuple[int, int] = (320, 240), fps: float = 30.0
) -> Path:
    """A real MJPG AVI whose frame i is a flat grey of level 10*i mod 250 (survives JPEG to ±3)."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, size)
    assert writer.isOpened(), "OpenCV cannot write MJPG AVI here"
    for i in range(n):
        writer.write(np.full((size[1], size[0], 3), (10 * i) % 250, np.uint8))
    writer.release()
    return path


@pytest.fixture
def video(tmp_path: Path) -> Path:
    return write_video(tmp_path / "board.avi")


@contextlib.asynccontextmanager
async def running(**cfg: Any) -> AsyncIterator[tuple[CameraDriver, EventProbe, asyncio.Task[None]]]:
    ctx = make_context("arm_camera")
    probe = EventProbe(ctx.bus)
    driver = CameraDriver(
        CameraConfig.model_validate({"backoff_initial_s": 0.05, "backoff_max_s": 0.2, **cfg}), ctx
    )
    task = asyncio.create_task(driver.run())
    try:
        yield driver, probe, task
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)


def level(frame: Frame) -> int:
    assert frame.image is not None
    return round(float(frame.image.mean()) / 10)


async def test_file_plays_in_order_with_metadata_then_stops(video: Path) -> None:
    """Every frame once, in order, as a Frame with pixels; then 'stopped' and run() returns."""
    before = time.monotonic_ns()  # the driver's RealClock: frame i is read >= open + i / fps
    async with running(name="arm", source=str(video), fps=100, queue_size=64) as (_, probe, task):
        await asyncio.wait_for(task, WAIT_S)
    frames = probe.of(Frame)
    assert [f.seq for f in frames] == list(range(N_FRAMES))
    assert [level(f) for f in frames] == list(range(N_FRAMES))
    first = frames[0]
    assert (first.camera, first.width, first.height, first.encoding) == ("arm", 320, 240, "bgr8")
    assert (
        first.image is not None
        and first.image.shape == (240, 320, 3)
        and first.image.dtype == np.uint8
    )
    t = [f.t_ns for f in frames]
    # paced at 100 fps: the last frame no earlier than (N - 1) / 100 s after the open (a stalled
    # reader catches up, so the first-to-last span alone may be shorter on a busy machine)
    assert t == sorted(t) and t[-1] - before >= (N_FRAMES - 1) / 100 * 1e9
    states = [(e.status, e.detail) for e in probe.of(DriverStatus)]
    assert states[0][0] == "starting" and states[1][0] == "running" and "320x240" in states[1][1]
    assert states[-1] == (
        "stopped",
        f"camera 'arm' (path {str(video)!r}): end of file after {N_FRAMES} frame(s)",
    )
    assert "image" not in first.model_dump(mode="json")  # pixels never reach JSON by default


async def test_configured_size_and_mono_encoding(video: Path) -> None:
    """width/height/encoding from config: frames come out resized and grey."""
    async with running(source=str(video), width=160, height=120, encoding="mono8", fps=200) as (
        _,
        probe,
        task,
    ):
        await asyncio.wait_for(task, WAIT_S)
    frame = probe.of(Frame)[0]
    assert (frame.width, frame.height, frame.encoding) == (160, 120, "mono8")
    assert frame.image is not None and frame.image.shape == (120, 160)


async def test_unplug_and_replug_a_looping_source(tmp_path: Path) -> None:
    """File gone: open failures with backoff; file back: frames resume, seq keeps counting."""
    path = write_video(tmp_path / "head.avi", n=5)
    hidden = tmp_path / "away.avi"
    run = running(name="head", source=str(path), loop=True, fps=100, queue_size=64)
    async with run as (driver, probe, _):
        await probe.wait_for(Frame, 12)  # looped at least twice
        os.rename(path, hidden)  # "unplugged"
        await probe.wait_for(DriverStatus, 2, where=lambda e: e.status == "restarting")
        seen = len(probe.of(Frame))
        os.rename(hidden, path)  # "plugged back in"
        await probe.wait_for(Frame, seen + 3)
    restarting = [e for e in probe.of(DriverStatus) if e.status == "restarting"]
    assert "no such file or device" in restarting[0].detail and str(path) in restarting[0].detail
    assert [e.attempt for e in restarting[:2]] == [1, 2]
    assert [e.status for e in probe.of(DriverStatus)].count("running") == 2  # first open + recovery
    seqs = [f.seq for f in probe.of(Frame)]
    # counting on across the replug; a gap only where the queue dropped frames (a busy loop)
    assert seqs == sorted(set(seqs)) and seqs[0] == 0
    assert len(set(range(seqs[-1] + 1)) - set(seqs)) <= driver.stats["dropped"]
    assert driver.stats["opens"] >= 4


async def test_bad_path_fails_clearly(tmp_path: Path) -> None:
    """A source that never opens: restarting, then failed, and run() raises naming the path."""
    missing = tmp_path / "nope.avi"
    async with running(source=str(missing), max_attempts=2) as (_, probe, task):
        with pytest.raises(DeviceUnavailable, match=r"nope\.avi.*no such file or device"):
            await asyncio.wait_for(task, WAIT_S)
    states = [e.status for e in probe.of(DriverStatus)]
    assert states == ["starting", "restarting", "failed"]
    assert "giving up after 2 attempt(s)" in probe.of(DriverStatus)[-1].detail


async def test_unreadable_file_is_reported(tmp_path: Path) -> None:
    """A file OpenCV cannot decode is an open failure with a reason, not a crash."""
    junk = tmp_path / "junk.avi"
    junk.write_bytes(b"\x00not a video at all" * 100)
    async with running(source=str(junk), max_attempts=1) as (_, probe, task):
        with pytest.raises(DeviceUnavailable):
            await asyncio.wait_for(task, WAIT_S)
    assert probe.of(DriverStatus)[-1].status == "failed"
    assert not probe.of(Frame)


async def test_slow_loop_gets_the_newest_frames_not_a_backlog(tmp_path: Path) -> None:
    """While the loop is blocked the capture keeps going; only the newest frames are kept."""
    path = write_video(tmp_path / "fast.avi", n=60)
    async with running(source=str(path), fps=500, queue_size=2) as (driver, probe, task):
        await probe.wait_for(Frame, 1)
        # The loop is busy (blocking on purpose) until the thread has captured the whole file.
        deadline = time.monotonic() + WAIT_S
        while driver.stats["captured"] < 60 and time.monotonic() < deadline:
            time.sleep(0.002)
        assert driver.stats["captured"] == 60, (
            "the capture thread stalled while the loop was blocked"
        )
        await asyncio.wait_for(task, WAIT_S)
    assert driver.stats["dropped"] > 0
    seqs = [f.seq for f in probe.of(Frame)]
    assert seqs[-1] == 59 and seqs == sorted(seqs) and len(seqs) < 60
    assert driver.stats["published"] + driver.stats["dropped"] == 60


async def test_conformance(video: Path) -> None:
    """Starts, emits only declared kinds, stops on cancel (joins its thread), config round-trips."""
    probe = await check_component(
        CameraDriver, {"source": str(video), "loop": True, "fps": 60},
        until=lambda p: p.of(Frame),
    )
    assert probe.of(Frame)


def test_config_validation() -> None:
    """Digits become a device index; empty sources, half sizes and negative indices are refused."""
    assert CameraConfig.model_validate({"source": "2"}).source == 2
    assert (
        CameraConfig.model_validate({"source": "rtsp://cam/stream"}).source == "rtsp://cam/stream"
    )
    for bad in (
        {"source": ""},
        {"source": -1},
        {"width": 640},
        {"fourcc": "MJ"},
        {"name": "head camera"},
    ):
        with pytest.raises(ValueError):
            CameraConfig.model_validate(bad)


@pytest.mark.hardware
async def test_real_camera_gives_frames() -> None:
    """A real camera (EMOBOT_CAMERA, default device 0) delivers frames at the requested size."""
    source = os.environ.get("EMOBOT_CAMERA", "0")
    async with running(source=source, width=640, height=480, max_attempts=3) as (_, probe, _):
        frames = await probe.wait_for(Frame, 10)
    assert all((f.width, f.height) == (640, 480) for f in frames)
