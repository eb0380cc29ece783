"""Pure rosbridge v2 frames and the ROS messages the Baxter driver speaks. No I/O here.

rosbridge v2 (``ROSBRIDGE_PROTOCOL.md`` of rosbridge_suite) carries one JSON object per
websocket text frame; ``op`` names the operation. The ROS 1 server answers ``call_service``
with ``service_response`` (``result`` false and an error string in ``values`` on failure) but
sends **no** error frame for a bad ``publish``: the message is dropped. Large outgoing
messages may arrive as ``fragment`` frames (``id``, ``data``, ``num``, ``total``) whose ``data``
strings concatenate to the original JSON.

Encoding rule that matters for Baxter: ROS ``uint8[]`` / ``char[]`` fields travel as a base64
string (``sensor_msgs/Image.data``, ``SolvePositionIK`` ``result_type``), every other array as a
JSON list.

Message facts (baxter_core_msgs, sensor_msgs, std_msgs):

* ``AssemblyState``: ``ready enabled stopped error`` (bool), ``estop_button`` (0 unpressed,
  1 pressed, 2 unknown, 3 released), ``estop_source`` (0 none, 1 user, 2 unknown, 3 fault,
  4 brain). After an e-stop the robot stays ``stopped`` until ``/robot/set_super_reset``.
* ``JointCommand``: ``mode`` (1 position, 2 velocity, 3 torque, 4 raw position),
  ``command`` float64[], ``names`` string[].
* ``EndEffectorState``: ``id`` (hardware id), tristate uint8 flags ``enabled calibrated ready
  moving gripping missed error reverse`` (0 false, 1 true, 2 unknown), ``position`` and
  ``force`` in percent (position 100 = open), ``state``/``command`` strings.
* ``EndEffectorCommand``: ``id``, ``command`` ("calibrate", "go", "grip", "release", ...),
  ``args`` (a JSON string, e.g. ``{"position": 50.0}``), ``sender``, ``sequence``.
* ``SolvePositionIK``: request ``pose_stamp`` (PoseStamped[]), ``seed_angles`` (JointState[]),
  ``seed_mode`` (0 auto); response ``joints`` (JointState[]), ``isValid`` (bool[]),
  ``result_type`` (uint8[]; 0 = invalid).
"""

from __future__ import annotations

import base64
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

# --------------------------------------------------------------------------- ROS types

BOOL = "std_msgs/Bool"
EMPTY = "std_msgs/Empty"
FLOAT64 = "std_msgs/Float64"
IMAGE = "sensor_msgs/Image"
JOINT_STATE = "sensor_msgs/JointState"
ASSEMBLY_STATE = "baxter_core_msgs/AssemblyState"
JOINT_COMMAND = "baxter_core_msgs/JointCommand"
END_EFFECTOR_COMMAND = "baxter_core_msgs/EndEffectorCommand"
END_EFFECTOR_STATE = "baxter_core_msgs/EndEffectorState"
SOLVE_POSITION_IK = "baxter_core_msgs/SolvePositionIK"

POSITION_MODE = 1

ESTOP_BUTTON_UNPRESSED = 0
ESTOP_BUTTON_PRESSED = 1
ESTOP_BUTTON_UNKNOWN = 2
ESTOP_BUTTON_RELEASED = 3
ESTOP_SOURCE_NAMES = {0: "none", 1: "user", 2: "unknown", 3: "fault", 4: "brain"}

TRISTATE_FALSE = 0
TRISTATE_TRUE = 1
TRISTATE_UNKNOWN = 2

#: Baxter's seven joints per limb, in the order the SDK lists them.
JOINT_SUFFIXES = ("s0", "s1", "e0", "e1", "w0", "w1", "w2")


def limb_joint_names(limb: str) -> tuple[str, ...]:
    """``left_s0`` ... ``left_w2`` for ``limb``."""
    return tuple(f"{limb}_{s}" for s in JOINT_SUFFIXES)


class ProtocolError(ValueError):
    """A frame from the server that is not valid rosbridge v2 JSON."""


# --------------------------------------------------------------------------- frames


def encode(frame: Mapping[str, Any]) -> str:
    """One websocket text frame (compact JSON; NaN is not valid JSON and is refused)."""
    return json.dumps(frame, separators=(",", ":"), allow_nan=False)


def decode(text: str | bytes) -> dict[str, Any]:
    """Parse one frame.

    Raises:
        ProtocolError: not JSON, not an object, or no string ``op``.
    """
    try:
        frame = json.loads(text)
    except (ValueError, UnicodeDecodeError) as err:
        raise ProtocolError(f"rosbridge frame is not JSON: {err}") from None
    if not isinstance(frame, dict) or not isinstance(frame.get("op"), str):
        raise ProtocolError(f"rosbridge frame has no 'op': {str(text)[:120]!r}")
    return frame


def _with_id(frame: dict[str, Any], id_: str | None) -> dict[str, Any]:
    if id_ is not None:
        frame["id"] = id_
    return frame


def advertise(
    topic: str, msg_type: str, *, id_: str | None = None, latch: bool = False, queue_size: int = 1
) -> dict[str, Any]:
    """``advertise`` (``latch``/``queue_size`` are ROS 1 rosbridge extensions)."""
    frame: dict[str, Any] = {"op": "advertise", "topic": topic, "type": msg_type}
    if latch:
        frame["latch"] = True
    frame["queue_size"] = queue_size
    return _with_id(frame, id_)


def unadvertise(topic: str, *, id_: str | None = None) -> dict[str, Any]:
    return _with_id({"op": "unadvertise", "topic": topic}, id_)


def publish(topic: str, msg: Mapping[str, Any], *, id_: str | None = None) -> dict[str, Any]:
    return _with_id({"op": "publish", "topic": topic, "msg": dict(msg)}, id_)


def subscribe(
    topic: str,
    msg_type: str,
    *,
    id_: str | None = None,
    throttle_rate_ms: int = 0,
    queue_length: int = 0,
    fragment_size: int | None = None,
) -> dict[str, Any]:
    frame: dict[str, Any] = {
        "op": "subscribe",
        "topic": topic,
        "type": msg_type,
        "throttle_rate": throttle_rate_ms,
        "queue_length": queue_length,
    }
    if fragment_size is not None:
        frame["fragment_size"] = fragment_size
    return _with_id(frame, id_)


def unsubscribe(topic: str, *, id_: str | None = None) -> dict[str, Any]:
    return _with_id({"op": "unsubscribe", "topic": topic}, id_)


def call_service(
    service: str,
    args: Mapping[str, Any] | None = None,
    *,
    id_: str,
    fragment_size: int | None = None,
) -> dict[str, Any]:
    frame: dict[str, Any] = {"op": "call_service", "id": id_, "service": service}
    frame["args"] = dict(args) if args is not None else {}
    if fragment_size is not None:
        frame["fragment_size"] = fragment_size
    return frame


def service_response(
    service: str, *, id_: str | None, result: bool, values: Any = None
) -> dict[str, Any]:
    frame: dict[str, Any] = {"op": "service_response", "service": service, "result": result}
    if values is not None:
        frame["values"] = values
    return _with_id(frame, id_)


def fragments(frame_json: str, *, id_: str, size: int) -> list[dict[str, Any]]:
    """Split a JSON frame into ``fragment`` frames of at most ``size`` characters of data."""
    if size < 1:
        raise ValueError(f"fragment size must be >= 1, got {size}")
    parts = [frame_json[i : i + size] for i in range(0, len(frame_json), size)] or [""]
    return [
        {"op": "fragment", "id": id_, "data": part, "num": num, "total": len(parts)}
        for num, part in enumerate(parts)
    ]


@dataclass
class _Partial:
    total: int
    parts: dict[int, str] = field(default_factory=dict)
    started_s: float = 0.0


class FragmentBuffer:
    """Reassembles ``fragment`` frames into the frames they carry.

    Fragments may arrive interleaved across ids; a message whose fragments never complete is
    discarded after ``max_age_s`` (see :meth:`expire`) so a lost fragment cannot leak memory.
    """

    def __init__(self, *, max_age_s: float = 10.0, max_pending: int = 64) -> None:
        self.max_age_s = max_age_s
        self.max_pending = max_pending
        self._pending: dict[str, _Partial] = {}
        #: incomplete messages thrown away (expired, inconsistent or over the limit)
        self.discarded = 0

    def __len__(self) -> int:
        return len(self._pending)

    def add(self, frame: Mapping[str, Any], *, now_s: float = 0.0) -> dict[str, Any] | None:
        """Take one fragment; returns the reassembled frame once its last part is in.

        Raises:
            ProtocolError: the fragment is malformed or the reassembled text is not a frame.
        """
        id_, data, num, total = (
            frame.get("id"),
            frame.get("data"),
            frame.get("num"),
            frame.get("total"),
        )
        if (
            not isinstance(id_, str | int)
            or not isinstance(data, str)
            or not isinstance(num, int)
            or not isinstance(total, int)
            or not 0 <= num < total
        ):
            raise ProtocolError(f"malformed fragment: id={id_!r} num={num!r} total={total!r}")
        key = str(id_)
        partial = self._pending.get(key)
        if partial is None or partial.total != total:
            if partial is not None:
                self.discarded += 1
            if len(self._pending) >= self.max_pending:
                oldest = min(self._pending, key=lambda k: self._pending[k].started_s)
                del self._pending[oldest]
                self.discarded += 1
            partial = self._pending[key] = _Partial(total=total, started_s=now_s)
        partial.parts[num] = data
        if len(partial.parts) < total:
            return None
        del self._pending[key]
        return decode("".join(partial.parts[i] for i in range(total)))

    def expire(self, now_s: float) -> int:
        """Drop incomplete messages older than ``max_age_s``; returns how many."""
        old = [k for k, p in self._pending.items() if now_s - p.started_s > self.max_age_s]
        for key in old:
            del self._pending[key]
        self.discarded += len(old)
        return len(old)


# --------------------------------------------------------------------------- uint8[]


def b64encode_bytes(data: bytes | bytearray | memoryview) -> str:
    return base64.b64encode(bytes(data)).decode("ascii")


def uint8_array(value: Any) -> bytes:
    """A ``uint8[]`` field as bytes: base64 text (rosbridge's encoding) or a list of ints."""
    if isinstance(value, str):
        try:
            return base64.b64decode(value, validate=True)
        except ValueError as err:
            raise ProtocolError(f"uint8[] field is not valid base64: {err}") from None
    if isinstance(value, list | tuple):
        try:
            return bytes(value)
        except (TypeError, ValueError) as err:
            raise ProtocolError(f"uint8[] field has values outside 0..255: {err}") from None
    raise ProtocolError(f"uint8[] field has type {type(value).__name__}")


# --------------------------------------------------------------------------- std_msgs


def header(frame_id: str = "", stamp_ns: int | None = None) -> dict[str, Any]:
    """``std_msgs/Header``; ``stamp_ns`` None leaves the stamp zero (the server fills it)."""
    secs, nsecs = divmod(stamp_ns or 0, 1_000_000_000)
    return {"seq": 0, "stamp": {"secs": int(secs), "nsecs": int(nsecs)}, "frame_id": frame_id}


def bool_msg(value: bool) -> dict[str, Any]:
    return {"data": bool(value)}


def float64_msg(value: float) -> dict[str, Any]:
    if not math.isfinite(value):
        raise ValueError(f"Float64 value must be finite, got {value}")
    return {"data": float(value)}


# --------------------------------------------------------------------------- sensor_msgs/Image

_CHANNELS = {"bgr8": 3, "rgb8": 3, "mono8": 1, "bgra8": 4, "rgba8": 4}


def image_msg(image: np.ndarray, *, encoding: str = "bgr8", frame_id: str = "") -> dict[str, Any]:
    """``sensor_msgs/Image`` with ``data`` base64, from an HxWxC (or HxW mono) uint8 array."""
    if image.dtype != np.uint8:
        raise ValueError(f"image must be uint8, got {image.dtype}")
    channels = _CHANNELS.get(encoding)
    if channels is None:
        raise ValueError(f"unsupported image encoding {encoding!r}")
    shape_ok = (image.ndim == 3 and image.shape[2] == channels) or (
        image.ndim == 2 and channels == 1
    )
    if not shape_ok:
        raise ValueError(f"image of shape {image.shape} does not match encoding {encoding}")
    height, width = image.shape[:2]
    data = np.ascontiguousarray(image).tobytes()
    return {
        "header": header(frame_id),
        "height": height,
        "width": width,
        "encoding": encoding,
        "is_bigendian": 0,
        "step": width * channels,
        "data": b64encode_bytes(data),
    }


def image_from_msg(msg: Mapping[str, Any]) -> tuple[np.ndarray, str]:
    """Pixels of a ``sensor_msgs/Image`` as ``(array, encoding)`` (HxWxC, or HxW for mono8).

    Rows may be padded (``step`` > width·channels); padding is cut off.

    Raises:
        ProtocolError: missing fields, unsupported encoding, or too little data.
    """
    try:
        height, width, step = int(msg["height"]), int(msg["width"]), int(msg["step"])
        encoding = str(msg["encoding"])
        raw = uint8_array(msg["data"])
    except (KeyError, TypeError, ValueError) as err:
        raise ProtocolError(f"not a sensor_msgs/Image: {err}") from None
    channels = _CHANNELS.get(encoding)
    if channels is None:
        raise ProtocolError(f"unsupported image encoding {encoding!r}")
    row = width * channels
    if height < 1 or width < 1 or step < row or len(raw) < step * height:
        raise ProtocolError(
            f"image {width}x{height} {encoding}: step {step}, {len(raw)} bytes of data"
        )
    arr = np.frombuffer(raw, dtype=np.uint8, count=step * height).reshape(height, step)[:, :row]
    shape = (height, width) if channels == 1 else (height, width, channels)
    return arr.reshape(shape), encoding


# --------------------------------------------------------------------------- joints


def joint_state(msg: Mapping[str, Any]) -> dict[str, float]:
    """``sensor_msgs/JointState`` as ``{name: position}`` (names matched, never by index)."""
    names, positions = msg.get("name"), msg.get("position")
    if not isinstance(names, list) or not isinstance(positions, list):
        raise ProtocolError("JointState without name/position lists")
    return {str(n): float(p) for n, p in zip(names, positions, strict=False)}


def joint_command(names: Sequence[str], positions: Sequence[float]) -> dict[str, Any]:
    """``baxter_core_msgs/JointCommand`` in position mode."""
    if len(names) != len(positions):
        raise ValueError(f"{len(names)} joint names but {len(positions)} positions")
    return {"mode": POSITION_MODE, "command": [float(p) for p in positions], "names": list(names)}


# --------------------------------------------------------------------------- robot state


@dataclass(frozen=True)
class AssemblyState:
    """``baxter_core_msgs/AssemblyState``."""

    ready: bool = False
    enabled: bool = False
    stopped: bool = False
    error: bool = False
    estop_button: int = ESTOP_BUTTON_UNPRESSED
    estop_source: int = 0

    @classmethod
    def from_msg(cls, msg: Mapping[str, Any]) -> AssemblyState:
        return cls(
            ready=bool(msg.get("ready", False)),
            enabled=bool(msg.get("enabled", False)),
            stopped=bool(msg.get("stopped", False)),
            error=bool(msg.get("error", False)),
            estop_button=int(msg.get("estop_button", 0)),
            estop_source=int(msg.get("estop_source", 0)),
        )

    def to_msg(self) -> dict[str, Any]:
        return {
            "ready": self.ready,
            "enabled": self.enabled,
            "stopped": self.stopped,
            "error": self.error,
            "estop_button": self.estop_button,
            "estop_source": self.estop_source,
        }

    @property
    def estop_pressed(self) -> bool:
        return self.estop_button == ESTOP_BUTTON_PRESSED

    @property
    def can_move(self) -> bool:
        return self.enabled and not self.stopped and not self.error

    def describe(self) -> str:
        """Operator-readable summary, e.g. ``stopped (e-stop pressed, source user)``."""
        if self.can_move:
            return "enabled"
        parts = []
        if self.estop_pressed:
            parts.append("e-stop pressed")
        if self.estop_source:
            parts.append(f"source {ESTOP_SOURCE_NAMES.get(self.estop_source, self.estop_source)}")
        if self.error:
            parts.append("error")
        head = "stopped" if self.stopped else "disabled"
        return f"{head} ({', '.join(parts)})" if parts else head


# --------------------------------------------------------------------------- gripper


@dataclass(frozen=True)
class GripperState:
    """``baxter_core_msgs/EndEffectorState`` (the fields the driver confirms steps with)."""

    id: int
    enabled: int = TRISTATE_UNKNOWN
    calibrated: int = TRISTATE_UNKNOWN
    ready: int = TRISTATE_UNKNOWN
    moving: int = TRISTATE_UNKNOWN
    gripping: int = TRISTATE_UNKNOWN
    missed: int = TRISTATE_UNKNOWN
    error: int = TRISTATE_UNKNOWN
    position: float = math.nan
    force: float = math.nan

    @classmethod
    def from_msg(cls, msg: Mapping[str, Any]) -> GripperState:
        try:
            return cls(
                id=int(msg["id"]),
                enabled=int(msg.get("enabled", 2)),
                calibrated=int(msg.get("calibrated", 2)),
                ready=int(msg.get("ready", 2)),
                moving=int(msg.get("moving", 2)),
                gripping=int(msg.get("gripping", 2)),
                missed=int(msg.get("missed", 2)),
                error=int(msg.get("error", 2)),
                position=float(msg.get("position", math.nan)),
                force=float(msg.get("force", math.nan)),
            )
        except (KeyError, TypeError, ValueError) as err:
            raise ProtocolError(f"not an EndEffectorState: {err}") from None


def end_effector_command(
    hardware_id: int,
    command: str,
    args: Mapping[str, Any] | None = None,
    *,
    sender: str = "emobot",
    sequence: int = 0,
) -> dict[str, Any]:
    """``baxter_core_msgs/EndEffectorCommand``; ``args`` is sent as a JSON string."""
    return {
        "id": int(hardware_id),
        "command": command,
        "args": json.dumps(dict(args)) if args else "",
        "sender": sender,
        "sequence": int(sequence),
    }


# --------------------------------------------------------------------------- IK


def pose_stamped(
    position: Sequence[float], orientation_xyzw: Sequence[float], *, frame_id: str = "base"
) -> dict[str, Any]:
    """``geometry_msgs/PoseStamped`` in ``frame_id`` (Baxter's IK expects ``base``)."""
    x, y, z = (float(v) for v in position)
    qx, qy, qz, qw = (float(v) for v in orientation_xyzw)
    return {
        "header": header(frame_id),
        "pose": {
            "position": {"x": x, "y": y, "z": z},
            "orientation": {"x": qx, "y": qy, "z": qz, "w": qw},
        },
    }


def ik_request(poses: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """``SolvePositionIK`` request args for PoseStamped ``poses`` (auto seeding)."""
    return {"pose_stamp": [dict(p) for p in poses], "seed_angles": [], "seed_mode": 0}


def ik_solutions(values: Mapping[str, Any]) -> list[dict[str, float] | None]:
    """One ``{joint: angle}`` per requested pose, None where ``isValid`` is false.

    Raises:
        ProtocolError: the response lacks ``joints``/``isValid`` or their lengths differ.
    """
    joints, valid = values.get("joints"), values.get("isValid")
    if not isinstance(joints, list) or not isinstance(valid, list) or len(joints) != len(valid):
        raise ProtocolError(f"malformed SolvePositionIK response: {str(values)[:200]}")
    result_type = values.get("result_type")
    kinds = uint8_array(result_type) if result_type is not None else bytes(len(valid))
    out: list[dict[str, float] | None] = []
    for i, (js, ok) in enumerate(zip(joints, valid, strict=True)):
        # result_type 0 is RESULT_INVALID; treat a disagreement as invalid, never as a solution.
        if not ok or (result_type is not None and i < len(kinds) and kinds[i] == 0):
            out.append(None)
        else:
            out.append(joint_state(js))
    return out
