"""A fake rosbridge v2 server with a simulated Baxter behind it, on a real loopback websocket.

:class:`FakeRosbridge` speaks the subset of the rosbridge v2 protocol a ROS 1
``rosbridge_websocket`` server speaks to the Baxter driver, with its quirks kept:

* JSON text frames; ``advertise`` / ``unadvertise`` / ``publish`` / ``subscribe`` /
  ``unsubscribe`` / ``call_service`` from the client; ``publish`` (without ``id``),
  ``service_response`` and ``fragment`` from the server;
* a bad ``publish`` (topic not advertised by that client, message not matching the type) gets
  **no answer at all** — it is only counted here (:attr:`FakeRosbridge.dropped_publishes`);
* a failed or unknown service gets ``service_response`` with ``result: false`` and the error
  string in ``values``;
* ``uint8[]`` fields travel base64 (images, ``result_type`` of the IK response);
* a subscription with ``fragment_size`` gets large messages as ``fragment`` frames;
* latched topics deliver their last message to each new subscriber; a client's latched value
  disappears with its connection (as the ROS publisher it owned does).

:class:`SimulatedBaxter` is the robot: ``/robot/state`` following ``/robot/set_super_enable``
and ``/robot/set_super_reset``, an e-stop, joints moving toward ``JointCommand`` targets at a
finite speed (scaled by ``set_speed_ratio``, holding after 0.2 s without commands, as the real
limb controller does), ``/robot/joint_states`` at ~100 Hz, an electric gripper with a hardware
id that must be calibrated before it goes anywhere, a canned IK service (valid inside a
reachable box, ``isValid`` false outside) and an ``/robot/xdisplay`` that captures the images it
is sent after checking their size and encoding.

Fault switches: :meth:`FakeRosbridge.drop_connections` (abort every socket), ``refuse`` (reject
new connections), ``service_delay_s`` / ``never_answer`` (per service name or ``"*"``),
``SimulatedBaxter.ik_invalid``, ``SimulatedBaxter.gripper_miss``,
:meth:`SimulatedBaxter.press_estop`.

This module is the *other side* of ``drivers.baxter``: it shares no code with it.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import contextlib
import http
import itertools
import json
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

ServiceHandler = Callable[[dict[str, Any]], dict[str, Any]]

DISPLAY_WIDTH = 1024
DISPLAY_HEIGHT = 600


class FakeServiceError(Exception):
    """Raised by a fake service handler: becomes ``result: false`` with this message."""


# --------------------------------------------------------------------------- message checks


def _is_num(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _check_image(m: dict[str, Any]) -> bool:
    return (
        all(isinstance(m.get(k), int) for k in ("height", "width", "step"))
        and isinstance(m.get("encoding"), str)
        and isinstance(m.get("data"), str | list)
    )


_CHECKS: dict[str, Callable[[dict[str, Any]], bool]] = {
    "std_msgs/Bool": lambda m: isinstance(m.get("data"), bool),
    "std_msgs/Float64": lambda m: _is_num(m.get("data")),
    "std_msgs/Empty": lambda m: True,
    "baxter_core_msgs/JointCommand": lambda m: (
        isinstance(m.get("mode"), int)
        and isinstance(m.get("command"), list)
        and isinstance(m.get("names"), list)
        and all(_is_num(v) for v in m["command"])
        and all(isinstance(n, str) for n in m["names"])
    ),
    "baxter_core_msgs/EndEffectorCommand": lambda m: (
        isinstance(m.get("id"), int)
        and isinstance(m.get("command"), str)
        and isinstance(m.get("args", ""), str)
    ),
    "sensor_msgs/Image": _check_image,
}


# --------------------------------------------------------------------------- server


@dataclass
class _Sub:
    id: str | None
    topic: str
    fragment_size: int | None


@dataclass
class _Conn:
    number: int
    ws: ServerConnection
    subs: list[_Sub] = field(default_factory=list)
    advertised: dict[str, tuple[str, bool]] = field(default_factory=dict)


class FakeRosbridge:
    """The fake server (see the module docstring). Use ``async with FakeRosbridge() as fake``."""

    def __init__(self, *, robot: SimulatedBaxter | None = None, host: str = "127.0.0.1") -> None:
        self.host = host
        self.port = 0
        self.robot = robot if robot is not None else SimulatedBaxter()
        self._server: Server | None = None
        self._conns: dict[int, _Conn] = {}
        self._numbers = itertools.count(1)
        self._frag_ids = itertools.count(1)
        self._tasks: set[asyncio.Task[Any]] = set()
        #: topic -> ROS type, for topics the robot serves or a client advertised
        self.topic_types: dict[str, str] = {}
        #: topic -> last message of a latched topic, and the connection that latched it
        self._latched: dict[str, tuple[int, dict[str, Any]]] = {}
        self._publish_handlers: dict[str, Callable[[dict[str, Any]], None]] = {}
        self.services: dict[str, ServiceHandler] = {}
        #: every client frame, as (connection number, frame)
        self.frames: deque[tuple[int, dict[str, Any]]] = deque(maxlen=20000)
        self.dropped_publishes = 0
        self.drop_reasons: deque[str] = deque(maxlen=100)
        self.connections = 0
        # fault switches
        self.refuse = False
        self.service_delay_s: dict[str, float] = {}
        self.never_answer: set[str] = set()
        self.robot.attach(self)

    # ------------------------------------------------------------------ lifecycle

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    async def start(self) -> None:
        self._server = await serve(
            self._handle, self.host, 0, max_size=None, process_request=self._process_request
        )
        self.port = self._server.sockets[0].getsockname()[1]
        self.robot.start()

    async def stop(self) -> None:
        await self.robot.stop()
        for task in list(self._tasks):
            task.cancel()
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
            self._server = None

    async def __aenter__(self) -> FakeRosbridge:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        if self.refuse:
            return connection.respond(http.HTTPStatus.SERVICE_UNAVAILABLE, "refusing connections\n")
        return None

    # ------------------------------------------------------------------ fault switches

    def drop_connections(self) -> int:
        """Abort every client socket (no close frame), as a pulled cable or a crash would."""
        n = 0
        for conn in list(self._conns.values()):
            conn.ws.transport.abort()
            n += 1
        return n

    # ------------------------------------------------------------------ observability

    def client_frames(
        self, op: str, topic: str | None = None, conn: int | None = None
    ) -> list[dict[str, Any]]:
        """Frames received with ``op`` (and ``topic``/``service``, connection number)."""
        return [
            f
            for n, f in self.frames
            if f.get("op") == op
            and (topic is None or f.get("topic", f.get("service")) == topic)
            and (conn is None or n == conn)
        ]

    def subscribers(self, topic: str) -> int:
        return sum(1 for c in self._conns.values() for s in c.subs if s.topic == topic)

    @property
    def live_connections(self) -> list[int]:
        return sorted(self._conns)

    # ------------------------------------------------------------------ robot side API

    def serve_topic(self, topic: str, msg_type: str) -> None:
        """Declare a topic the robot publishes."""
        self.topic_types[topic] = msg_type

    def on_publish(
        self, topic: str, msg_type: str, handler: Callable[[dict[str, Any]], None]
    ) -> None:
        """Route client publishes on ``topic`` to ``handler`` (the robot's ROS subscriber)."""
        self.topic_types[topic] = msg_type
        self._publish_handlers[topic] = handler

    def publish(self, topic: str, msg: dict[str, Any]) -> None:
        """Send ``msg`` to every subscriber of ``topic`` (a robot publish; no id)."""
        text: str | None = None
        for conn in list(self._conns.values()):
            for sub in conn.subs:
                if sub.topic != topic:
                    continue
                if text is None:
                    text = json.dumps({"op": "publish", "topic": topic, "msg": msg})
                self._send_to(conn, sub, text)

    def _send_to(self, conn: _Conn, sub: _Sub, text: str) -> None:
        if sub.fragment_size and len(text) > sub.fragment_size:
            fid = f"fragment_{next(self._frag_ids)}"
            parts = [
                text[i : i + sub.fragment_size] for i in range(0, len(text), sub.fragment_size)
            ]
            for num, part in enumerate(parts):
                self._spawn(
                    self._send(
                        conn,
                        json.dumps(
                            {
                                "op": "fragment",
                                "id": fid,
                                "data": part,
                                "num": num,
                                "total": len(parts),
                            }
                        ),
                    )
                )
        else:
            self._spawn(self._send(conn, text))

    async def _send(self, conn: _Conn, text: str) -> None:
        with contextlib.suppress(ConnectionClosed):
            await conn.ws.send(text)

    def _spawn(self, coro: Any) -> None:
        task = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    # ------------------------------------------------------------------ protocol

    async def _handle(self, ws: ServerConnection) -> None:
        conn = _Conn(next(self._numbers), ws)
        self._conns[conn.number] = conn
        self.connections += 1
        try:
            async for text in ws:
                try:
                    frame = json.loads(text)
                except ValueError:
                    continue  # rosbridge logs and ignores what it cannot parse
                if not isinstance(frame, dict) or not isinstance(frame.get("op"), str):
                    continue
                self.frames.append((conn.number, frame))
                self._dispatch(conn, frame)
        except ConnectionClosed:
            pass
        finally:
            del self._conns[conn.number]
            # The ROS publishers this client owned go away, and with them their latched values.
            for topic in [t for t, (n, _) in self._latched.items() if n == conn.number]:
                del self._latched[topic]

    def _dispatch(self, conn: _Conn, frame: dict[str, Any]) -> None:
        op = frame["op"]
        if op == "advertise":
            topic, msg_type = frame.get("topic"), frame.get("type")
            if not isinstance(topic, str) or not isinstance(msg_type, str):
                return
            known = self.topic_types.get(topic)
            if known is not None and known != msg_type:
                return  # type conflict: the real server answers a status error, then drops it
            self.topic_types[topic] = msg_type
            conn.advertised[topic] = (msg_type, bool(frame.get("latch", False)))
        elif op == "unadvertise":
            conn.advertised.pop(str(frame.get("topic")), None)
        elif op == "publish":
            self._client_publish(conn, frame)
        elif op == "subscribe":
            topic = frame.get("topic")
            if not isinstance(topic, str):
                return
            msg_type = frame.get("type")
            known = self.topic_types.get(topic)
            if msg_type is not None and known is not None and known != msg_type:
                return
            size = frame.get("fragment_size")
            sub = _Sub(frame.get("id"), topic, size if isinstance(size, int) and size > 0 else None)
            conn.subs = [s for s in conn.subs if not (s.topic == topic and s.id == sub.id)]
            conn.subs.append(sub)
            latched = self._latched.get(topic)
            if latched is not None:
                self._send_to(
                    conn, sub, json.dumps({"op": "publish", "topic": topic, "msg": latched[1]})
                )
        elif op == "unsubscribe":
            topic, id_ = frame.get("topic"), frame.get("id")
            conn.subs = [
                s for s in conn.subs if not (s.topic == topic and (id_ is None or s.id == id_))
            ]
        elif op == "call_service":
            self._spawn(self._call(conn, frame))

    def _client_publish(self, conn: _Conn, frame: dict[str, Any]) -> None:
        topic, msg = frame.get("topic"), frame.get("msg")
        adv = conn.advertised.get(topic) if isinstance(topic, str) else None
        if adv is None or not isinstance(msg, dict):
            self._drop(f"publish on {topic!r}: not advertised by this client")
            return
        msg_type, latch = adv
        check = _CHECKS.get(msg_type)
        if check is not None and not check(msg):
            self._drop(f"publish on {topic}: message does not match {msg_type}")
            return
        assert isinstance(topic, str)
        if latch or frame.get("latch"):
            self._latched[topic] = (conn.number, msg)
        handler = self._publish_handlers.get(topic)
        if handler is not None:
            handler(msg)
        self.publish(topic, msg)  # other clients subscribed to it see it too

    def _drop(self, reason: str) -> None:
        self.dropped_publishes += 1
        self.drop_reasons.append(reason)

    async def _call(self, conn: _Conn, frame: dict[str, Any]) -> None:
        service, id_ = frame.get("service"), frame.get("id")
        name = str(service)
        if name in self.never_answer or "*" in self.never_answer:
            return
        delay = self.service_delay_s.get(name, self.service_delay_s.get("*", 0.0))
        if delay > 0:
            await asyncio.sleep(delay)
        handler = self.services.get(name)
        reply: dict[str, Any] = {"op": "service_response", "service": service}
        if id_ is not None:
            reply["id"] = id_
        args = frame.get("args") or {}
        if handler is None:
            reply.update(result=False, values=f"Service {service} does not exist")
        else:
            try:
                reply.update(result=True, values=handler(args if isinstance(args, dict) else {}))
            except FakeServiceError as err:
                reply.update(result=False, values=str(err))
        if conn.number in self._conns:
            await self._send(conn, json.dumps(reply))


# --------------------------------------------------------------------------- the robot

_SUFFIXES = ("s0", "s1", "e0", "e1", "w0", "w1", "w2")


@dataclass
class _Gripper:
    limb: str
    hardware_id: int
    calibrated: bool = False
    calibrating_until: float = 0.0
    position: float = 0.0
    target: float = 0.0
    gripping: bool = False
    missed: bool = False
    last_sequence: int = -1

    @property
    def moving(self) -> bool:
        return abs(self.position - self.target) > 1e-6 or self.calibrating_until > 0


class SimulatedBaxter:
    """The robot behind :class:`FakeRosbridge` (see the module docstring).

    Args:
        joint_state_hz: rate of ``/robot/joint_states`` (and of the motion simulation).
        state_hz: rate of ``/robot/state`` and the gripper ``state`` topics.
        max_joint_speed_rad_s: joint speed at ``set_speed_ratio`` 1.0.
        reach_min/reach_max: the box (base frame, metres) in which the canned IK succeeds.
        gripper_id: the hardware id the gripper state reports (commands must carry it).
        object_width_pct: where a closing gripper stops on a piece (``gripping`` 1).
    """

    def __init__(
        self,
        *,
        joint_state_hz: float = 100.0,
        state_hz: float = 20.0,
        max_joint_speed_rad_s: float = 2.0,
        command_timeout_s: float = 0.2,
        reach_min: tuple[float, float, float] = (0.25, -1.0, -0.4),
        reach_max: tuple[float, float, float] = (1.1, 1.0, 0.8),
        gripper_id: int = 65538,
        gripper_speed_pct_s: float = 400.0,
        calibration_s: float = 0.2,
        object_width_pct: float = 25.0,
    ) -> None:
        self.joint_state_hz = joint_state_hz
        self.state_hz = state_hz
        self.max_joint_speed_rad_s = max_joint_speed_rad_s
        self.command_timeout_s = command_timeout_s
        self.reach_min = reach_min
        self.reach_max = reach_max
        self.gripper_speed_pct_s = gripper_speed_pct_s
        self.calibration_s = calibration_s
        self.object_width_pct = object_width_pct
        self.names = [f"{limb}_{s}" for limb in ("left", "right") for s in _SUFFIXES] + ["head_pan"]
        self.positions = dict.fromkeys(self.names, 0.0)
        self.targets = dict(self.positions)
        self.speed_ratio = {"left": 0.3, "right": 0.3}
        self._last_command: dict[str, float] = {"left": -math.inf, "right": -math.inf}
        self.grippers = {
            limb: _Gripper(limb, gripper_id + i) for i, limb in enumerate(("left", "right"))
        }
        # AssemblyState
        self.enabled = False
        self.stopped = False
        self.error = False
        self.estop_button = 0
        self.estop_source = 0
        # fault switches
        self.ik_invalid = False
        self.gripper_miss = False
        #: received xdisplay images (receive time s, pixels) and the rejected ones' reasons
        self.display_images: list[tuple[float, np.ndarray]] = []
        self.display_rejected: list[str] = []
        self.ik_calls = 0
        self.joint_commands = 0
        self.server: FakeRosbridge | None = None
        self._task: asyncio.Task[None] | None = None

    # ------------------------------------------------------------------ wiring

    def attach(self, server: FakeRosbridge) -> None:
        self.server = server
        server.serve_topic("/robot/state", "baxter_core_msgs/AssemblyState")
        server.serve_topic("/robot/joint_states", "sensor_msgs/JointState")
        server.on_publish("/robot/set_super_enable", "std_msgs/Bool", self._on_enable)
        server.on_publish("/robot/set_super_reset", "std_msgs/Empty", self._on_reset)
        server.on_publish("/robot/xdisplay", "sensor_msgs/Image", self._on_display)
        for limb in ("left", "right"):
            server.on_publish(
                f"/robot/limb/{limb}/joint_command",
                "baxter_core_msgs/JointCommand",
                lambda m, limb=limb: self._on_joint_command(limb, m),
            )
            server.on_publish(
                f"/robot/limb/{limb}/set_speed_ratio",
                "std_msgs/Float64",
                lambda m, limb=limb: self._on_speed_ratio(limb, m),
            )
            server.on_publish(
                f"/robot/end_effector/{limb}_gripper/command",
                "baxter_core_msgs/EndEffectorCommand",
                lambda m, limb=limb: self._on_gripper_command(limb, m),
            )
            server.serve_topic(
                f"/robot/end_effector/{limb}_gripper/state", "baxter_core_msgs/EndEffectorState"
            )
            server.services[f"/ExternalTools/{limb}/PositionKinematicsNode/IKService"] = (
                lambda args, limb=limb: self._ik(limb, args)
            )

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._loop(), name="fake-baxter")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None

    @staticmethod
    def _now() -> float:
        return asyncio.get_running_loop().time()

    # ------------------------------------------------------------------ e-stop

    def press_estop(self) -> None:
        """The big red button: disabled, stopped, joints hold where they are."""
        self.enabled = False
        self.stopped = True
        self.estop_button = 1
        self.estop_source = 1
        self.targets = dict(self.positions)

    def release_estop(self) -> None:
        """Button released; the robot stays stopped until ``/robot/set_super_reset``."""
        self.estop_button = 0

    def assembly_state(self) -> dict[str, Any]:
        return {
            "ready": not self.stopped and not self.error,
            "enabled": self.enabled,
            "stopped": self.stopped,
            "error": self.error,
            "estop_button": self.estop_button,
            "estop_source": self.estop_source,
        }

    # ------------------------------------------------------------------ topic handlers

    def _on_enable(self, msg: dict[str, Any]) -> None:
        if msg["data"] and (self.stopped or self.error):
            return  # refuses to enable until reset
        self.enabled = bool(msg["data"])
        self.targets = dict(self.positions)

    def _on_reset(self, msg: dict[str, Any]) -> None:
        if self.estop_button == 1:
            return  # cannot reset while the e-stop is asserted
        self.stopped = False
        self.error = False
        self.estop_source = 0
        self.enabled = False

    def _on_speed_ratio(self, limb: str, msg: dict[str, Any]) -> None:
        self.speed_ratio[limb] = min(1.0, max(0.0, float(msg["data"])))

    def _on_joint_command(self, limb: str, msg: dict[str, Any]) -> None:
        self.joint_commands += 1
        if not self.enabled or self.stopped or msg["mode"] != 1:
            return
        if len(msg["names"]) != len(msg["command"]):
            return
        for name, value in zip(msg["names"], msg["command"], strict=True):
            if name in self.targets and name.startswith(limb + "_"):
                self.targets[name] = float(value)
        self._last_command[limb] = self._now()

    def _on_gripper_command(self, limb: str, msg: dict[str, Any]) -> None:
        g = self.grippers[limb]
        if msg["id"] != g.hardware_id or not self.enabled:
            return  # a command for another id is silently ignored, as on the robot
        g.last_sequence = int(msg.get("sequence", 0))
        command = msg["command"]
        if command == "calibrate":
            g.calibrated = False
            g.calibrating_until = self._now() + self.calibration_s
        elif command == "go" and g.calibrated:
            try:
                args = json.loads(msg.get("args") or "{}")
                target = float(args["position"])
            except (ValueError, KeyError, TypeError):
                return
            g.target = min(100.0, max(0.0, target))
            g.missed = False
            if g.target >= g.position:
                g.gripping = False

    def _on_display(self, msg: dict[str, Any]) -> None:
        try:
            raw = (
                base64.b64decode(msg["data"], validate=True)
                if isinstance(msg["data"], str)
                else bytes(msg["data"])
            )
        except (binascii.Error, ValueError, TypeError) as err:
            self.display_rejected.append(f"data not decodable: {err}")
            return
        w, h, step, enc = msg["width"], msg["height"], msg["step"], msg["encoding"]
        if (w, h) != (DISPLAY_WIDTH, DISPLAY_HEIGHT):
            self.display_rejected.append(
                f"size {w}x{h}, the display is {DISPLAY_WIDTH}x{DISPLAY_HEIGHT}"
            )
        elif enc != "bgr8" or step != w * 3:
            self.display_rejected.append(f"encoding {enc} step {step}, expected bgr8 step {w * 3}")
        elif len(raw) != step * h:
            self.display_rejected.append(f"{len(raw)} bytes of data, expected {step * h}")
        else:
            self.display_images.append((self._now(), np.frombuffer(raw, np.uint8).reshape(h, w, 3)))

    # ------------------------------------------------------------------ IK

    def reachable(self, x: float, y: float, z: float) -> bool:
        lo, hi = self.reach_min, self.reach_max
        return lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1] and lo[2] <= z <= hi[2]

    def ik_solution(self, limb: str, x: float, y: float, z: float) -> list[float]:
        """The canned joint solution for a reachable point (smooth, within joint limits)."""
        r = math.hypot(x, y)
        return [
            0.6 * math.atan2(y, x),
            -0.6 + 0.9 * z,
            0.2 * y,
            0.4 + 0.8 * r,
            0.1 * x,
            1.2 - 0.9 * z,
            0.3 * y,
        ]

    def _ik(self, limb: str, args: dict[str, Any]) -> dict[str, Any]:
        self.ik_calls += 1
        poses = args.get("pose_stamp")
        if not isinstance(poses, list):
            raise FakeServiceError("SolvePositionIK: pose_stamp must be a list")
        joints, valid, kinds = [], [], bytearray()
        for ps in poses:
            try:
                p = ps["pose"]["position"]
                x, y, z = float(p["x"]), float(p["y"]), float(p["z"])
            except (KeyError, TypeError, ValueError) as err:
                raise FakeServiceError(f"SolvePositionIK: malformed pose: {err}") from None
            ok = not self.ik_invalid and self.reachable(x, y, z)
            names = [f"{limb}_{s}" for s in _SUFFIXES] if ok else []
            joints.append(
                {
                    "header": {"seq": 0, "stamp": {"secs": 0, "nsecs": 0}, "frame_id": ""},
                    "name": names,
                    "position": self.ik_solution(limb, x, y, z) if ok else [],
                    "velocity": [],
                    "effort": [],
                }
            )
            valid.append(ok)
            kinds.append(1 if ok else 0)
        return {
            "joints": joints,
            "isValid": valid,
            "result_type": base64.b64encode(bytes(kinds)).decode(),
        }

    # ------------------------------------------------------------------ simulation

    def tick(self, dt_s: float) -> None:
        """Advance the simulation by ``dt_s`` seconds (joints and grippers)."""
        now = self._now()
        for limb in ("left", "right"):
            if now - self._last_command[limb] > self.command_timeout_s:
                # The limb controller holds position when commands stop arriving.
                for name in self.names:
                    if name.startswith(limb + "_"):
                        self.targets[name] = self.positions[name]
            step = self.max_joint_speed_rad_s * self.speed_ratio[limb] * dt_s
            if not self.enabled:
                continue
            for name in self.names:
                if name.startswith(limb + "_"):
                    d = self.targets[name] - self.positions[name]
                    self.positions[name] += max(-step, min(step, d))
        for g in self.grippers.values():
            if g.calibrating_until and now >= g.calibrating_until:
                g.calibrating_until = 0.0
                g.calibrated = True
                g.position = g.target = 100.0
                continue
            d = g.target - g.position
            if abs(d) < 1e-9:
                continue
            step = self.gripper_speed_pct_s * dt_s
            new = g.position + max(-step, min(step, d))
            if d < 0 and not self.gripper_miss and new <= self.object_width_pct < g.position + 1e-9:
                new = self.object_width_pct  # closed on the piece
                g.target = new
                g.gripping = True
            elif d < 0 and new <= 0.0:
                g.missed = g.target <= 0.0
            g.position = new

    def gripper_state(self, limb: str) -> dict[str, Any]:
        g = self.grippers[limb]
        return {
            "timestamp": {"secs": 0, "nsecs": 0},
            "id": g.hardware_id,
            "enabled": 1 if self.enabled else 0,
            "calibrated": 1 if g.calibrated else 0,
            "ready": 0 if g.moving else 1,
            "moving": 1 if g.moving else 0,
            "gripping": 1 if g.gripping else 0,
            "missed": 1 if g.missed else 0,
            "error": 0,
            "reverse": 0,
            "position": round(g.position, 3),
            "force": 30.0 if g.gripping else 0.0,
            "state": "",
            "command": "",
            "command_sender": "",
            "command_sequence": max(0, g.last_sequence),
        }

    async def _loop(self) -> None:
        assert self.server is not None
        period = 1.0 / self.joint_state_hz
        every = max(1, round(self.joint_state_hz / self.state_hz))
        last = self._now()
        for n in itertools.count():
            await asyncio.sleep(period)
            now = self._now()
            self.tick(now - last)
            last = now
            self.server.publish(
                "/robot/joint_states",
                {
                    "header": {
                        "seq": n,
                        "stamp": {"secs": int(now), "nsecs": int(now % 1 * 1e9)},
                        "frame_id": "",
                    },
                    "name": self.names,
                    "position": [round(self.positions[k], 6) for k in self.names],
                    "velocity": [0.0] * len(self.names),
                    "effort": [0.0] * len(self.names),
                },
            )
            if n % every == 0:
                self.server.publish("/robot/state", self.assembly_state())
                for limb in ("left", "right"):
                    self.server.publish(
                        f"/robot/end_effector/{limb}_gripper/state", self.gripper_state(limb)
                    )
