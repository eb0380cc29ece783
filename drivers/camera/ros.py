"""A camera read from a ROS ``sensor_msgs/Image`` topic through rosbridge: ``RosImageCamera``.

Entry point ``ros_camera``. Meant for Baxter's head and hand cameras
(``/cameras/head_camera/image``, ``/cameras/left_hand_camera/image``,
``/cameras/right_hand_camera/image``). Baxter streams at most two cameras at a time and the
head camera is closed by default: open it on the robot first, e.g.
``rosrun baxter_tools camera_control.py -o head_camera -r 1280x800``.

The client subscribes with ``queue_length = 1`` and a ``throttle_rate`` so rosbridge itself
drops frames the link cannot carry, and the driver keeps only the newest received message
(older undecoded ones are counted in ``stats["dropped"]``): consumers always get the freshest
image. Decoding (base64 → pixels → bgr8) runs through ``clock.run_blocking``. ``bgr8``,
``rgb8``, ``bgra8``, ``rgba8`` become ``bgr8`` frames; ``mono8`` stays ``mono8``.

``seq`` counts received images from 0 across reconnects (a gap means dropped frames);
``t_ns`` is the injected clock's time when the image arrived. No frame for ``stale_s`` is
reported as ``DriverStatus`` ``degraded``, the next frame as ``running`` again; link losses are
handled by the rosbridge client (reconnect, re-subscribe) and reported the same way.
"""

from __future__ import annotations

import asyncio
from collections.abc import Sequence
from typing import Any, ClassVar, Literal

import cv2
import numpy as np
from pydantic import Field

from drivers.ros import protocol
from drivers.ros.client import RosbridgeClient
from drivers.ros.doctor import rosbridge_checks
from emobot.checks import Check, DoctorContext
from emobot.events import DriverStatus, Frame
from emobot.plugin import Component, Context, PluginConfig

_TO_BGR = {"rgb8": cv2.COLOR_RGB2BGR, "bgra8": cv2.COLOR_BGRA2BGR, "rgba8": cv2.COLOR_RGBA2BGR}


class RosCameraConfig(PluginConfig):
    """``[drivers.<x>_camera]`` with ``plugin = "ros_camera"``."""

    url: str = Field(default="ws://localhost:9090", pattern=r"^wss?://")
    #: logical camera copied into every Frame ("head" feeds the face interpreter, "arm" the board)
    name: str = "head"
    topic: str = "/cameras/head_camera/image"
    #: minimum ms between images sent by rosbridge (100 = at most 10 fps over the link)
    throttle_rate_ms: int = Field(default=100, ge=0, le=60000)
    #: ask rosbridge to fragment messages larger than this many characters (None: whole
    #: frames). Connection-wide on the real server; this camera has its own connection.
    fragment_size: int | None = Field(default=None, gt=0, le=67108864)
    stale_s: float = Field(default=2.0, gt=0, le=3600)
    backoff_initial_s: float = Field(default=0.5, gt=0, le=600)
    backoff_max_s: float = Field(default=10.0, gt=0, le=3600)


def decode_image(msg: dict[str, Any]) -> tuple[np.ndarray, Literal["bgr8", "mono8"]]:
    """Pixels of a ``sensor_msgs/Image`` as a bgr8 (or mono8) array.

    Raises:
        drivers.ros.protocol.ProtocolError: not a decodable image.
    """
    pixels, encoding = protocol.image_from_msg(msg)
    if encoding == "mono8":
        return np.ascontiguousarray(pixels), "mono8"
    if encoding == "bgr8":
        return np.ascontiguousarray(pixels), "bgr8"
    return cv2.cvtColor(np.ascontiguousarray(pixels), _TO_BGR[encoding]), "bgr8"


class RosImageCamera(Component[RosCameraConfig]):
    """Frames from a rosbridge image topic (see the module docstring)."""

    Config: ClassVar[type[PluginConfig]] = RosCameraConfig
    consumes = ()
    emits = (Frame, DriverStatus)
    role = "sensor"

    @classmethod
    def doctor_checks(cls, doctor: DoctorContext) -> Sequence[Check]:
        """``rosbridge <where>``: rosbridge answers and publishes ``/robot/state``."""
        return rosbridge_checks(doctor, RosCameraConfig)

    def __init__(self, config: RosCameraConfig, ctx: Context) -> None:
        super().__init__(config, ctx)
        assert isinstance(config, RosCameraConfig)
        self.cfg = config
        self.client = RosbridgeClient(
            config.url,
            clock=ctx.clock,
            name=ctx.name,
            backoff=ctx.backoff(config.backoff_initial_s, config.backoff_max_s),
            on_link=self._on_link,
            fragment_size=config.fragment_size,
        )
        self._latest: tuple[int, int, dict[str, Any]] | None = None
        self._arrived = asyncio.Event()
        self._seq = 0
        self._healthy = False
        self._stale_reported = False
        self.stats = {"received": 0, "published": 0, "dropped": 0, "bad": 0}

    def _status(self, status: str, detail: str, attempt: int = 0) -> None:
        self.ctx.emit(
            DriverStatus, driver=self.ctx.name, status=status, detail=detail, attempt=attempt
        )

    def _on_link(self, what: str, detail: str, attempt: int) -> None:
        if what == "disconnected":
            self._healthy = False
            self._status("degraded", f"rosbridge link lost ({detail}); reconnecting", attempt)

    def _on_image(self, msg: dict[str, Any]) -> None:
        if self._latest is not None:
            self.stats["dropped"] += 1  # the loop had not decoded the previous one yet
        self._latest = (self.ctx.clock.now_ns(), self._seq, msg)
        self._seq += 1
        self.stats["received"] += 1
        self._arrived.set()

    async def run(self) -> None:
        self._status("starting", f"subscribing to {self.cfg.topic} at {self.cfg.url}")
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self.client.run(), name=f"{self.ctx.name}:rosbridge")
            await self.client.subscribe(
                self.cfg.topic,
                protocol.IMAGE,
                self._on_image,
                throttle_rate_ms=self.cfg.throttle_rate_ms,
                queue_length=1,
            )
            await self._frames()

    async def _frames(self) -> None:
        while True:
            try:
                async with asyncio.timeout(self.cfg.stale_s):
                    await self._arrived.wait()
            except TimeoutError:
                if not self._stale_reported:
                    self._healthy = False
                    self._stale_reported = True
                    self._status(
                        "degraded", f"no image on {self.cfg.topic} for {self.cfg.stale_s:g} s"
                    )
                continue
            self._arrived.clear()
            item, self._latest = self._latest, None
            if item is None:
                continue
            t_ns, seq, msg = item
            try:
                image, encoding = await self.ctx.clock.run_blocking(decode_image, msg)
            except protocol.ProtocolError as err:
                self.stats["bad"] += 1
                self.ctx.log.warning("ros_camera.bad_image", topic=self.cfg.topic, error=str(err))
                continue
            if not self._healthy:
                self._healthy = True
                self._stale_reported = False
                h, w = image.shape[:2]
                self._status("running", f"{self.cfg.topic}: {w}x{h} {msg.get('encoding')}")
            self.ctx.emit(
                Frame,
                t_ns=t_ns,
                camera=self.cfg.name,
                seq=seq,
                width=image.shape[1],
                height=image.shape[0],
                encoding=encoding,
                image=image,
            )
            self.stats["published"] += 1
