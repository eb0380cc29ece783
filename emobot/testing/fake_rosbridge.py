"""A fake rosbridge v2 server with a simulated Baxter behind it, on a real loopback websocket.

:class:`FakeRosbridge` behaves like the real ROS 1 server the Baxter driver talks to —
``rosbridge_server`` 0.11 (rosbridge_suite ``ros1`` branch; autobahn/twisted websocket) — where
the driver depends on it. Each behaviour follows a named real source:

* **Fragments** (``rosbridge_library/capabilities/fragmentation.py``): an outgoing message
  longer than the connection's ``fragment_size`` goes as ``fragment`` frames with
  ``total = ((len - 1) / size) + 1`` computed with true division (a float such as
  ``2.9299999999999997``; the count is its floor) and ``id`` = the message's ``id`` or else
  the integer 0 (the real counter is an attribute of a fresh ``Fragmentation`` each time, so it
  never advances).
* **Connection-wide fragment_size** (``rosbridge_library/protocol.py``, ``Protocol.incoming``):
  ``fragment_size`` in *any* client frame sets it for every later outgoing message of that
  connection, service responses included.
* **Client fragments** (``capabilities/defragmentation.py``): ``fragment`` frames from a client
  are collected per ``id`` (across clients, as the real singleton list), accepted while
  ``num <= total`` and ``total`` matches, joined in arrival order and handled as one frame.
* **No status or error frames, ever**: a bad frame or a publish that does not match its type is
  dropped and only logged (:attr:`FakeRosbridge.log`), with the real exception texts of
  ``internal/message_conversion.py`` (``... requires a float64 for field command, but got a
  <class 'str'>``, ``... does not have a field speed``), field types checked exactly against
  the schema generated from the real message definitions (:mod:`emobot.testing.ros_schema`).
  A failed service call answers ``service_response`` with ``result: false`` and the error text
  in ``values`` (``capabilities/call_service.py``).
* **Publishing** (``capabilities/publish.py``, ``internal/publishers.py``): a publish on an
  existing topic that this client never advertised is delivered (the server registers a
  publisher on the fly); on an unknown topic it is dropped ("Cannot infer topic type");
  publishing without ``"latch": true`` on a topic registered latched logs "New non-latched
  publisher registration ... already registered as latched".
* **unregister_timeout** (``rosbridge_server/autobahn_websocket.py``: 10 s): a client's
  publishers outlive its disconnect by that long, so a latched value survives a quick
  reconnect and goes once nobody has re-advertised the topic in time.
* **Stalls** (measured on the real server, issue 13): the autobahn reactor validates the UTF-8
  of a text frame before anything else runs, ≈ 0.25 s per MB (``stall_s_per_mb``), and JSON
  plus base64 cost ≈ 0.015 s per MB more (``parse_s_per_mb``, the only cost of a binary frame,
  whose UTF-8 autobahn does not validate). While a frame stalls, no frame of any client is
  handled and nothing is sent. (Unlike the real reactor, websocket pings are still answered.)

Other behaviour kept from the real protocol: JSON frames; ``advertise`` / ``unadvertise`` /
``publish`` / ``subscribe`` / ``unsubscribe`` / ``call_service`` / ``fragment`` from the client;
``publish`` (without ``id``), ``service_response`` and ``fragment`` from the server; ``uint8[]``
fields travel base64; latched topics deliver their last message to each new subscriber.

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

This module is the *other side* of ``drivers.ros``/``drivers.baxter``: it shares no code with
them.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import contextlib
import functools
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

from emobot.testing import ros_schema

ServiceHandler = Callable[[dict[str, Any]], dict[str, Any]]

DISPLAY_WIDTH = 1024
DISPLAY_HEIGHT = 600


class FakeServiceError(Exception):
    """Raised by a fake service handler: becomes ``result: false`` with this message."""


# --------------------------------------------------------------------------- server


@dataclass
class _Sub:
    id: Any
    topic: str


@dataclass
class _Conn:
    number: int
    ws: ServerConnection
    subs: list[_Sub] = field(default_factory=list)
    #: topic -> (type, latched) of this client's publishers
    advertised: dict[str, tuple[str, bool]] = field(default_factory=dict)
    #: connection-wide, set by any client frame carrying ``fragment_size``
    fragment_size: int | None = None


@dataclass
class _Publisher:
    """A ROS publisher the server holds for clients (``internal/publishers.py``)."""

    msg_type: str
    latch: bool
    owners: set[int] = field(default_factory=set)
    last: dict[str, Any] | None = None
    orphaned_at: float | None = None


class FakeRosbridge:
    """The fake server (see the module docstring). Use ``async with FakeRosbridge() as fake``.

    Args:
        stall_s_per_mb: UTF-8 validation cost of a text frame (0 switches stalls off).
        parse_s_per_mb: JSON + base64 cost of any frame.
        unregister_timeout_s: how long a disconnected client's publishers live on.
    """

    def __init__(
        self,
        *,
        robot: SimulatedBaxter | None = None,
        host: str = "127.0.0.1",
        stall_s_per_mb: float = 0.25,
        parse_s_per_mb: float = 0.015,
        unregister_timeout_s: float = 10.0,
    ) -> None:
        self.host = host
        self.port = 0
        self.robot = robot if robot is not None else SimulatedBaxter()
        self.stall_s_per_mb = stall_s_per_mb
        self.parse_s_per_mb = parse_s_per_mb
        self.unregister_timeout_s = unregister_timeout_s
        self._server: Server | None = None
        self._conns: dict[int, _Conn] = {}
        self._numbers = itertools.count(1)
        self._tasks: set[asyncio.Task[Any]] = set()
        self._busy = asyncio.Lock()
        self._idle = asyncio.Event()
        self._idle.set()
        #: topic -> ROS type, for topics the robot serves or subscribes to, or a client advertised
        self.topic_types: dict[str, str] = {}
        self._publishers: dict[str, _Publisher] = {}
        self._publish_handlers: dict[str, Callable[[dict[str, Any]], None]] = {}
        self.services: dict[str, ServiceHandler] = {}
        #: service name -> srv type, for request checks against the schema
        self.service_types: dict[str, str] = {}
        self._defrag: dict[Any, dict[str, Any]] = {}
        #: every client frame (reassembled ones included), as (connection number, frame)
        self.frames: deque[tuple[int, dict[str, Any]]] = deque(maxlen=20000)
        #: what the real server would write to rosout (errors and warnings)
        self.log: deque[str] = deque(maxlen=1000)
        self.dropped_publishes = 0
        #: service calls that ``service_delay_s`` held back (read when the call is handled)
        self.calls_delayed = 0
        self.drop_reasons: deque[str] = deque(maxlen=100)
        self.connections = 0
        #: (start, seconds) of every stall, for tests and benches
        self.stalls: deque[tuple[float, float]] = deque(maxlen=10000)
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

    def latched(self, topic: str) -> dict[str, Any] | None:
        """The latched value a new subscriber of ``topic`` would get now."""
        pub = self._publishers.get(topic)
        return pub.last if pub is not None and pub.latch else None

    def _log(self, level: str, text: str, conn: _Conn | None = None) -> None:
        who = f"[Client {conn.number}] " if conn is not None else ""
        self.log.append(f"{level}: {who}{text}")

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
        for conn in list(self._conns.values()):
            for _ in [s for s in conn.subs if s.topic == topic]:
                self._out(conn, {"op": "publish", "topic": topic, "msg": msg})

    # ------------------------------------------------------------------ outgoing

    def _out(self, conn: _Conn, frame: dict[str, Any]) -> None:
        """``Protocol.send``: serialize, fragment by the connection's fragment_size, send."""
        text = json.dumps(frame)
        size = conn.fragment_size
        if size is not None and len(text) > size:
            mid = frame.get("id")
            if mid is None:
                mid = 0
            total = ((len(text) - 1) / size) + 1  # true division, as the real server
            for num, i in enumerate(range(0, len(text), size)):
                part = {"op": "fragment", "id": mid, "data": text[i : i + size]}
                part.update(num=num, total=total)
                self._spawn(self._send(conn, json.dumps(part)))
        else:
            self._spawn(self._send(conn, text))

    async def _send(self, conn: _Conn, text: str) -> None:
        await self._idle.wait()  # the reactor sends nothing while it validates a frame
        with contextlib.suppress(ConnectionClosed):
            await conn.ws.send(text)

    def _spawn(self, coro: Any) -> None:
        task = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    # ------------------------------------------------------------------ incoming

    async def _stall(self, seconds: float) -> None:
        if seconds <= 0.0005:
            return
        self._idle.clear()
        self.stalls.append((asyncio.get_running_loop().time(), seconds))
        try:
            await asyncio.sleep(seconds)
        finally:
            self._idle.set()

    async def _handle(self, ws: ServerConnection) -> None:
        conn = _Conn(next(self._numbers), ws)
        self._conns[conn.number] = conn
        self.connections += 1
        try:
            async for data in ws:
                async with self._busy:  # one frame at a time, across every client
                    mb = len(data) / 1e6
                    rate = self.parse_s_per_mb
                    if isinstance(data, str):
                        rate += self.stall_s_per_mb
                    await self._stall(mb * rate)
                    await self._incoming(conn, data)
        except ConnectionClosed:
            pass
        finally:
            del self._conns[conn.number]
            self._client_gone(conn)

    def _client_gone(self, conn: _Conn) -> None:
        """Keep the client's publishers for ``unregister_timeout_s``, then drop the orphans."""
        now = asyncio.get_running_loop().time()
        for topic in conn.advertised:
            pub = self._publishers.get(topic)
            if pub is None:
                continue
            pub.owners.discard(conn.number)
            if not pub.owners:
                pub.orphaned_at = now
                self._spawn(self._unregister_later(topic, now))

    async def _unregister_later(self, topic: str, orphaned_at: float) -> None:
        await asyncio.sleep(self.unregister_timeout_s)
        pub = self._publishers.get(topic)
        if pub is not None and not pub.owners and pub.orphaned_at == orphaned_at:
            del self._publishers[topic]

    async def _incoming(self, conn: _Conn, data: str | bytes) -> None:
        if isinstance(data, bytes):
            try:
                data = data.decode("utf-8")
            except UnicodeDecodeError:
                self._log("error", "Received binary message with invalid UTF-8 encoding", conn)
                return
        try:
            frame = json.loads(data)
        except ValueError:
            return  # the real server keeps it in its buffer and logs nothing useful
        if not isinstance(frame, dict) or "op" not in frame:
            self._log("error", "Received a message without an op.", conn)
            return
        self.frames.append((conn.number, frame))
        if "fragment_size" in frame:
            size = frame["fragment_size"]
            if isinstance(size, int) and not isinstance(size, bool) and size > 0:
                conn.fragment_size = size
            else:
                self._log("error", f"fragment_size {size!r} is not usable", conn)
        op = frame["op"]
        if op == "advertise":
            self._advertise(conn, frame)
        elif op == "unadvertise":
            conn.advertised.pop(str(frame.get("topic")), None)
        elif op == "publish":
            self._client_publish(conn, frame)
        elif op == "subscribe":
            self._subscribe(conn, frame)
        elif op == "unsubscribe":
            topic, id_ = frame.get("topic"), frame.get("id")
            conn.subs = [
                s for s in conn.subs if not (s.topic == topic and (id_ is None or s.id == id_))
            ]
        elif op == "call_service":
            self._spawn(self._call(conn, frame))
        elif op == "fragment":
            whole = self._defragment(conn, frame)
            if whole is not None:
                await self._stall(len(whole) / 1e6 * self.parse_s_per_mb)
                await self._incoming(conn, whole)
        else:
            self._log("error", f"Unknown operation: {op}", conn)

    def _defragment(self, conn: _Conn, frame: dict[str, Any]) -> str | None:
        id_, num, total, data = (frame.get(k) for k in ("id", "num", "total", "data"))
        if None in (id_, num, total, data):
            self._log("error", "received invalid fragment!", conn)
            return None
        try:
            entry = self._defrag.setdefault(id_, {"total": total, "parts": {}})
        except TypeError:
            self._log("error", "received invalid fragment!", conn)
            return None
        parts: dict[Any, Any] = entry["parts"]  # as untyped as the real server's dict
        try:
            ok = num not in parts and num <= entry["total"] and total == entry["total"]
        except TypeError:
            ok = False
        if not ok:
            self._log("error", f"error while trying to append fragment {num}", conn)
            return None
        parts[num] = data
        if len(parts) != entry["total"] or any(i not in parts for i in range(len(parts))):
            return None
        del self._defrag[id_]
        return "".join(str(p) for p in parts.values())  # arrival order, as the real one

    def _advertise(self, conn: _Conn, frame: dict[str, Any]) -> None:
        topic, msg_type = frame.get("topic"), frame.get("type")
        if not isinstance(topic, str) or not isinstance(msg_type, str):
            self._log("error", "advertise: missing topic or type", conn)
            return
        known = self.topic_types.get(topic)
        if known is not None and known != msg_type:
            self._log(
                "error",
                f"advertise: Tried to register topic {topic} with type {msg_type} but it is "
                f"already established with type {known}",
                conn,
            )
            return
        latch = frame.get("latch") is True
        self.topic_types[topic] = msg_type
        conn.advertised[topic] = (msg_type, latch)
        self._register(conn, topic, msg_type, latch)

    def _register(self, conn: _Conn, topic: str, msg_type: str, latch: bool) -> _Publisher:
        pub = self._publishers.get(topic)
        if pub is None:
            pub = self._publishers[topic] = _Publisher(msg_type, latch)
        elif pub.latch and not latch:
            self._log(
                "warning",
                f"New non-latched publisher registration for topic {topic} which is already "
                "registered as latched. but keeping latched",
                conn,
            )
        pub.owners.add(conn.number)
        pub.orphaned_at = None
        return pub

    def _subscribe(self, conn: _Conn, frame: dict[str, Any]) -> None:
        topic = frame.get("topic")
        if not isinstance(topic, str):
            self._log("error", "subscribe: missing topic", conn)
            return
        msg_type = frame.get("type")
        known = self.topic_types.get(topic)
        if msg_type is not None and known is not None and known != msg_type:
            self._log("error", f"subscribe: {topic} is of type {known}, not {msg_type}", conn)
            return
        sub = _Sub(frame.get("id"), topic)
        conn.subs = [s for s in conn.subs if not (s.topic == topic and s.id == sub.id)]
        conn.subs.append(sub)
        latched = self.latched(topic)
        if latched is not None:
            self._out(conn, {"op": "publish", "topic": topic, "msg": latched})

    def _client_publish(self, conn: _Conn, frame: dict[str, Any]) -> None:
        topic, msg = frame.get("topic"), frame.get("msg", {})
        if not isinstance(topic, str):
            self._drop(conn, "publish: missing topic")
            return
        adv = conn.advertised.get(topic)
        msg_type = adv[0] if adv is not None else self.topic_types.get(topic)
        if msg_type is None:
            self._drop(
                conn,
                f"publish: Cannot infer topic type for topic {topic} as it is not yet advertised",
            )
            return
        try:
            ros_schema.check(msg, msg_type)
        except ros_schema.FieldError as err:
            self._drop(conn, f"publish: {err}")
            return
        except KeyError:
            self._log("warning", f"fake: no schema for {msg_type}; not checked", conn)
        pub = self._register(conn, topic, msg_type, frame.get("latch") is True)
        if pub.latch:
            pub.last = msg
        handler = self._publish_handlers.get(topic)
        if handler is not None:
            try:
                handler(msg)
            except (KeyError, TypeError, ValueError) as err:  # a ROS node would log it too
                self._log("error", f"robot: {topic} callback failed: {err!r}", conn)
        self.publish(topic, msg)  # other clients subscribed to it see it too

    def _drop(self, conn: _Conn, reason: str) -> None:
        self.dropped_publishes += 1
        self.drop_reasons.append(reason)
        self._log("error", reason, conn)

    async def _call(self, conn: _Conn, frame: dict[str, Any]) -> None:
        service, id_ = frame.get("service"), frame.get("id")
        name = str(service)
        if name in self.never_answer or "*" in self.never_answer:
            return
        delay = self.service_delay_s.get(name, self.service_delay_s.get("*", 0.0))
        if delay > 0:
            self.calls_delayed += 1
            await asyncio.sleep(delay)
        handler = self.services.get(name)
        reply: dict[str, Any] = {"op": "service_response", "service": service}
        if id_ is not None:
            reply["id"] = id_
        args = frame.get("args", {})
        srv = self.service_types.get(name)
        if handler is None:
            reply.update(result=False, values=f"Service {service} does not exist")
        else:
            try:
                if srv is not None:
                    ros_schema.check(args, srv + "Request")
                values = handler(args if isinstance(args, dict) else {})
                if srv is not None:
                    ros_schema.check(values, srv + "Response")
                reply.update(result=True, values=values)
            except (FakeServiceError, ros_schema.FieldError) as err:
                reply.update(result=False, values=str(err))
        if conn.number in self._conns:
            self._out(conn, reply)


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
        #: pause the robot's own topic publishing (tests inject messages meanwhile)
        self.stop_publishing = False
        #: IK calls with at least one pose, and without any (the driver's face barrier)
        self.ik_calls = 0
        self.ik_empty_calls = 0
        self.joint_commands = 0
        #: simulation steps taken (~joint_state_hz a second): tests count these, not wall time
        self.ticks = 0
        #: (receive time s, targets) of every joint command, for gap measurements
        self.joint_command_log: deque[tuple[float, tuple[float, ...]]] = deque(maxlen=100_000)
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
                functools.partial(self._on_joint_command, limb),
            )
            server.on_publish(
                f"/robot/limb/{limb}/set_speed_ratio",
                "std_msgs/Float64",
                functools.partial(self._on_speed_ratio, limb),
            )
            server.on_publish(
                f"/robot/end_effector/{limb}_gripper/command",
                "baxter_core_msgs/EndEffectorCommand",
                functools.partial(self._on_gripper_command, limb),
            )
            server.serve_topic(
                f"/robot/end_effector/{limb}_gripper/state", "baxter_core_msgs/EndEffectorState"
            )
            ik = f"/ExternalTools/{limb}/PositionKinematicsNode/IKService"
            server.services[ik] = functools.partial(self._ik, limb)
            server.service_types[ik] = "baxter_core_msgs/SolvePositionIK"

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
        self.joint_command_log.append((self._now(), tuple(msg.get("command", ()))))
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
        poses = args.get("pose_stamp", [])
        if not isinstance(poses, list):
            raise FakeServiceError("SolvePositionIK: pose_stamp must be a list")
        if poses:
            self.ik_calls += 1
        else:
            self.ik_empty_calls += 1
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
            self.ticks += 1
            if self.stop_publishing:
                continue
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
