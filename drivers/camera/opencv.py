"""OpenCV camera: ``CameraDriver``, entry point ``camera``.

One instance per logical camera (``name = "head"`` or ``"arm"``) reading a ``cv2.VideoCapture``
source: a device index (``0``), a path (a video file or a device node such as ``/dev/video2``)
or a URL (RTSP/HTTP/MJPEG stream). It publishes

* ``Frame`` events — the pixels as an in-memory ``numpy`` reference (never written to JSON unless
  raw-frame recording is on), ``seq`` counting captured frames from 0 across reconnects (a gap
  means frames were dropped), ``t_ns`` = the injected clock's time right after the capture;
* ``DriverStatus`` — ``starting``; ``running`` with the source's real size and rate;
  ``restarting`` with the reason and attempt (open failed, reads failing — "unplugged");
  ``failed`` after ``max_attempts``; ``stopped`` at the end of a file that does not loop.

Threading: ``VideoCapture.read`` blocks (a V4L2 device, a network stream), so capture runs in a
dedicated worker thread, paced by the source itself — a camera delivers at its own rate, a file
is paced at its fps — independently of the injected clock. The worker hands frames to the loop
through a small deque (``queue_size``) that drops the *oldest* frame when the loop falls behind
(``stats["dropped"]``), so consumers always get the freshest image and the loop stays real-time.

Reconnect: ``read_failures`` failed reads in a row (unplugged USB camera, dead stream) release
the capture and reopen it with jittered exponential backoff, reported as ``restarting``. A file
with ``loop = true`` is reopened at its end, so a removed file shows up as an open failure (and
a restored one plays again). ``width``/``height``/``fps`` are requested from devices and
streams; when both ``width`` and ``height`` are set, frames that still differ (files, cameras
that ignore the request) are resized so consumers get the configured size.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import functools
import os
import threading
import time
from collections.abc import Sequence
from typing import Annotated, Any, ClassVar, Literal

import cv2
import numpy as np
from pydantic import Field, field_validator, model_validator

from drivers.camera.doctor import check_camera
from emobot.checks import Check, DoctorContext
from emobot.errors import DeviceUnavailable, QueueFull
from emobot.events import DriverStatus, Event, Frame
from emobot.plugin import Component, Context, PluginConfig

_APIS: dict[str, int] = {
    "any": cv2.CAP_ANY,
    "v4l2": cv2.CAP_V4L2,
    "ffmpeg": cv2.CAP_FFMPEG,
    "gstreamer": cv2.CAP_GSTREAMER,
    "dshow": cv2.CAP_DSHOW,
    "msmf": cv2.CAP_MSMF,
    "avfoundation": cv2.CAP_AVFOUNDATION,
}


class CameraConfig(PluginConfig):
    """``[drivers.<x>_camera]`` with ``plugin = "camera"``."""

    #: logical camera, copied into every Frame ("head" feeds the face interpreter, "arm" the board)
    name: str = Field(default="head", pattern=r"^[A-Za-z0-9_.-]+$")
    #: device index, file/device path, or URL
    source: Annotated[int, Field(ge=0, le=1023)] | str = 0
    width: int | None = Field(default=None, gt=0, le=16384)
    height: int | None = Field(default=None, gt=0, le=16384)
    fps: float | None = Field(default=None, gt=0, le=1000)
    #: files only: start again at the end instead of stopping
    loop: bool = False
    #: OpenCV capture backend
    api: Literal["any", "v4l2", "ffmpeg", "gstreamer", "dshow", "msmf", "avfoundation"] = "any"
    #: pixel format to request from a device, e.g. "MJPG" (many USB cameras need it for 1080p30)
    fourcc: str | None = Field(default=None, min_length=4, max_length=4)
    encoding: Literal["bgr8", "mono8"] = "bgr8"
    #: frames held between the capture thread and the loop (oldest dropped beyond)
    queue_size: int = Field(default=2, ge=1, le=64)
    #: consecutive failed reads that count as "unplugged"
    read_failures: int = Field(default=5, ge=1, le=10000)
    backoff_initial_s: float = Field(default=0.5, gt=0, le=600)
    backoff_max_s: float = Field(default=10.0, gt=0, le=3600)
    #: consecutive failed opens before reporting ``failed`` and raising (0 = retry forever)
    max_attempts: int = Field(default=0, ge=0, le=1000000)
    stop_join_s: float = Field(
        default=3.0, gt=0, le=600,
        description="on stop, wait this long for the capture thread (a read blocked on a dead "
        "device can take a while); then log it as stuck and go on",
    )

    @field_validator("source", mode="before")
    @classmethod
    def _source(cls, value: Any) -> Any:
        if isinstance(value, bool):
            raise ValueError("source must be a device index, a path or a URL")
        if isinstance(value, str):
            value = value.strip()
            if not value:
                raise ValueError("source must not be empty")
            if value.isdigit():
                return int(value)
        if isinstance(value, int) and value < 0:
            raise ValueError(f"device index must be >= 0, got {value}")
        return value

    @model_validator(mode="after")
    def _size_pair(self) -> CameraConfig:
        if (self.width is None) != (self.height is None):
            raise ValueError("set both width and height, or neither")
        return self


def _kind(source: int | str) -> Literal["device", "url", "path"]:
    if isinstance(source, int):
        return "device"
    return "url" if "://" in source else "path"


class CameraDriver(Component[CameraConfig]):
    """An OpenCV ``VideoCapture`` publishing ``Frame`` events (see the module docstring)."""

    Config: ClassVar[type[PluginConfig]] = CameraConfig
    emits: ClassVar[tuple[type[Event], ...]] = (Frame, DriverStatus)
    role = "sensor"

    @classmethod
    def doctor_checks(cls, doctor: DoctorContext) -> Sequence[Check]:
        """``camera <where>``: the source opens and gives a frame."""
        cfg = doctor.config
        if not isinstance(cfg, CameraConfig):
            return [doctor.invalid("camera")]
        probe = functools.partial(check_camera, cfg.source, cfg.api)
        return [doctor.check("camera", repr(cfg.source), probe, device=True)]

    def __init__(self, config: CameraConfig, ctx: Context) -> None:
        super().__init__(config, ctx)
        assert isinstance(config, CameraConfig)
        self.cfg: CameraConfig = config
        self.log = ctx.log.bind(driver=ctx.name, camera=config.name)
        self.stats: dict[str, int] = {
            "captured": 0,
            "published": 0,
            "dropped": 0,
            "opens": 0,
            "read_errors": 0,
        }
        self._frames: collections.deque[tuple[int, int, np.ndarray]] = collections.deque()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._wake: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._outcome: BaseException | str | None = None
        #: the reopen schedule (emobot.retry, jitter from the run's seed); the worker thread
        #: counts its own attempts and waits on its stop event, not on the loop's clock
        self.backoff = ctx.backoff(config.backoff_initial_s, config.backoff_max_s)

    # ------------------------------------------------------------------ loop side

    async def run(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        self._stop.clear()
        self._outcome = None
        self._status("starting", f"opening {self._describe()}")
        thread = threading.Thread(target=self._worker, name=f"camera:{self.cfg.name}", daemon=True)
        thread.start()
        try:
            while True:
                await self._wake.wait()
                self._wake.clear()
                self._drain()
                outcome = self._outcome
                if outcome is not None:
                    self._drain()
                    if isinstance(outcome, BaseException):
                        raise outcome
                    self._status("stopped", outcome)
                    return
        finally:
            self._stop.set()
            # A blocked read on a dead device can take a while; never block the loop on it.
            await asyncio.to_thread(thread.join, self.cfg.stop_join_s)
            if thread.is_alive():
                self.log.warning(
                    "driver.camera.thread_stuck", detail="capture thread still blocked in read()"
                )

    def _drain(self) -> None:
        while True:
            with self._lock:
                if not self._frames:
                    return
                seq, t_ns, image = self._frames.popleft()
            height, width = image.shape[:2]
            try:
                self.ctx.emit(
                    Frame,
                    t_ns=t_ns,
                    camera=self.cfg.name,
                    seq=seq,
                    width=width,
                    height=height,
                    encoding=self.cfg.encoding,
                    image=image,
                )
                self.stats["published"] += 1
            except QueueFull:
                pass  # reported by the bus as a Fault; frames are replaceable

    def _status(self, status: str, detail: str = "", *, attempt: int = 0) -> None:
        with contextlib.suppress(QueueFull):
            self.ctx.emit(
                DriverStatus, driver=self.ctx.name, status=status, detail=detail, attempt=attempt
            )

    # ------------------------------------------------------------------ worker side (own thread)

    def _post(self, fn: Any, *args: Any, **kwargs: Any) -> None:
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        with contextlib.suppress(RuntimeError):  # the loop is shutting down
            loop.call_soon_threadsafe(lambda: fn(*args, **kwargs))

    def _offer(self, seq: int, t_ns: int, image: np.ndarray) -> None:
        with self._lock:
            was_empty = not self._frames
            if len(self._frames) >= self.cfg.queue_size:
                self._frames.popleft()
                self.stats["dropped"] += 1
            self._frames.append((seq, t_ns, image))
        if was_empty and self._wake is not None:
            self._post(self._wake.set)

    def _finish(self, outcome: BaseException | str) -> None:
        def done() -> None:
            self._outcome = outcome
            if self._wake is not None:
                self._wake.set()

        self._post(done)

    def _describe(self) -> str:
        return f"camera {self.cfg.name!r} ({_kind(self.cfg.source)} {self.cfg.source!r})"

    def _open(self) -> tuple[cv2.VideoCapture | None, str]:
        """A capture, or None and why not."""
        cfg = self.cfg
        kind = _kind(cfg.source)
        if kind == "path" and not os.path.exists(str(cfg.source)):
            return None, "no such file or device"
        cap = cv2.VideoCapture(cfg.source, _APIS[cfg.api])
        if not cap.isOpened():
            cap.release()
            return None, "OpenCV could not open it (unsupported format, busy or absent device?)"
        if kind != "path" or not os.path.isfile(str(cfg.source)):
            if cfg.fourcc:
                cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter.fourcc(*cfg.fourcc))
            if cfg.width and cfg.height:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, cfg.width)
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, cfg.height)
            if cfg.fps:
                cap.set(cv2.CAP_PROP_FPS, cfg.fps)
        return cap, ""

    def _prepare(self, image: np.ndarray) -> np.ndarray:
        cfg = self.cfg
        if cfg.width and cfg.height and (image.shape[1], image.shape[0]) != (cfg.width, cfg.height):
            image = cv2.resize(image, (cfg.width, cfg.height), interpolation=cv2.INTER_AREA)
        if cfg.encoding == "mono8" and image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        elif cfg.encoding == "bgr8" and image.ndim == 2:
            image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        return image

    def _backoff(self, attempt: int) -> float:
        return self.backoff.delay_for(attempt)

    def _worker(self) -> None:
        try:
            self._capture_loop()
        except DeviceUnavailable as err:
            self._finish(err)
        except Exception as err:  # an OpenCV surprise must surface in run(), not die silently
            self._finish(DeviceUnavailable(f"{self._describe()}: capture thread failed: {err!r}"))

    def _capture_loop(self) -> None:
        cfg = self.cfg
        seq = 0
        attempt = 0
        healthy = False  # "running" is announced once per recovery, not at every file loop
        while not self._stop.is_set():
            cap, why = self._open()
            if cap is None:
                attempt += 1
                healthy = False
                self._failed_attempt(attempt, f"cannot open {self._describe()}: {why}")
                continue
            self.stats["opens"] += 1
            is_file = _kind(cfg.source) == "path" and os.path.isfile(str(cfg.source))
            src_fps = cap.get(cv2.CAP_PROP_FPS) or 0.0
            pace_fps = cfg.fps or (src_fps if src_fps > 0 else 30.0)
            frames_this_open = 0
            failures = 0
            next_due = time.monotonic()
            try:
                while not self._stop.is_set():
                    if is_file:
                        # Files read as fast as the disk allows; pace them like a camera.
                        wait = next_due - time.monotonic()
                        if wait > 0 and self._stop.wait(wait):
                            return
                        next_due = max(next_due + 1.0 / pace_fps, time.monotonic() - 1.0)
                    ok, image = cap.read()
                    t_ns = self.ctx.clock.now_ns()
                    if not ok or image is None:
                        if is_file:
                            break  # end of file
                        failures += 1
                        self.stats["read_errors"] += 1
                        if failures >= cfg.read_failures:
                            break
                        if self._stop.wait(0.02):
                            return
                        continue
                    failures = 0
                    image = self._prepare(image)
                    if not healthy:
                        healthy = True
                        attempt = 0
                        h, w = image.shape[:2]
                        rate = f"{pace_fps:g} fps (paced)" if is_file else f"{src_fps:g} fps"
                        self._post(
                            self._status, "running", f"{self._describe()} open: {w}x{h} @ {rate}"
                        )
                    frames_this_open += 1
                    self.stats["captured"] += 1
                    self._offer(seq, t_ns, image)
                    seq += 1
            finally:
                cap.release()
            if self._stop.is_set():
                return
            if is_file:
                if frames_this_open and not cfg.loop:
                    self._finish(
                        f"{self._describe()}: end of file after {frames_this_open} frame(s)"
                    )
                    return
                if frames_this_open:
                    continue  # loop: reopen at once, which also notices a removed/replaced file
                attempt += 1
                healthy = False
                self._failed_attempt(attempt, f"{self._describe()} opened but gave no frame")
            else:
                attempt += 1
                healthy = False
                self._failed_attempt(
                    attempt, f"{self._describe()}: {failures} failed reads in a row (unplugged?)"
                )

    def _failed_attempt(self, attempt: int, reason: str) -> None:
        if self.cfg.max_attempts and attempt >= self.cfg.max_attempts:
            self._post(
                self._status,
                "failed",
                f"giving up after {attempt} attempt(s): {reason}",
                attempt=attempt,
            )
            raise DeviceUnavailable(
                f"{self.ctx.name}: {reason} (gave up after {attempt} attempt(s))"
            )
        delay = self._backoff(attempt)
        self.log.warning(
            "driver.camera.reopen", reason=reason, attempt=attempt, delay_s=round(delay, 3)
        )
        self._post(
            self._status, "restarting", f"{reason}; retrying in {delay:.1f} s", attempt=attempt
        )
        self._stop.wait(delay)
