"""Pure rosbridge v2 frames and the common ROS messages (std_msgs, sensor_msgs). No I/O here.

Shared by every driver that talks to a ROS 1 robot through rosbridge (``drivers.baxter`` and
``drivers.camera.ros``); robot-specific messages live with their driver.

rosbridge v2 (``ROSBRIDGE_PROTOCOL.md`` of rosbridge_suite) carries one JSON object per
websocket frame; ``op`` names the operation. Facts about the real ROS 1 server (rosbridge_suite
``ros1`` branch, 0.11.x; ``rosbridge_library/protocol.py``, ``capabilities/fragmentation.py``,
``capabilities/defragmentation.py``, ``rosbridge_server/autobahn_websocket.py``) that this
module relies on:

* It answers ``call_service`` with ``service_response`` (``result`` false and an error string
  in ``values`` on failure) but sends **no** error frame for a bad ``publish``: the message is
  dropped and only logged on the server.
* Its outgoing ``fragment`` frames carry ``total = ((len(msg) - 1) / size) + 1`` computed with
  Python 3 *true* division (a float such as ``2.9299999999999997``), so the real number of
  fragments is ``floor(total)``; ``id`` is the message's own ``id`` (a service response keeps
  the call's id) or else an integer counter that restarts from 0 (in practice always 0).
* ``fragment_size`` in *any* client frame sets a connection-wide value: every later outgoing
  message on that connection, service responses included, is fragmented. The client therefore
  sends it only when asked to (see :class:`drivers.ros.client.RosbridgeClient`).
* Client-to-server ``fragment`` frames are reassembled by its ``Defragment`` capability
  (``id``, ``num`` 0-based, integer ``total``; joined in arrival order, so they are sent in
  order). The ``png`` op of the protocol document is server-to-client only on ROS 1: no
  capability handles it inbound.

Encoding rule: ROS ``uint8[]`` / ``char[]`` fields travel as a base64 string
(``sensor_msgs/Image.data``), every other array as a JSON list.

Inbound frames go through :func:`emobot.wirejson.loads` (size and depth limits, no recursion);
every parser here raises only :class:`ProtocolError`.
"""

from __future__ import annotations

import base64
import binascii
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from emobot.wirejson import WireFormatError
from emobot.wirejson import loads as wire_loads

# --------------------------------------------------------------------------- ROS types

BOOL = "std_msgs/Bool"
EMPTY = "std_msgs/Empty"
FLOAT64 = "std_msgs/Float64"
IMAGE = "sensor_msgs/Image"
JOINT_STATE = "sensor_msgs/JointState"

#: The largest legitimate inbound frame: a 1280x800 bgr8 camera image is 4.1 MB of JSON
#: (base64 data); four times that leaves room for bigger cameras.
MAX_FRAME_BYTES = 16 << 20
#: rosbridge messages nest a few levels (frame > values > joints[] > header > stamp).
MAX_FRAME_DEPTH = 32


class ProtocolError(ValueError):
    """A frame or message from the server that is not valid rosbridge v2 / not the ROS type."""


# --------------------------------------------------------------------------- frames


def encode(frame: Mapping[str, Any]) -> str:
    """One websocket text frame (compact JSON; NaN is not valid JSON and is refused)."""
    return json.dumps(frame, separators=(",", ":"), allow_nan=False)


def decode(text: str | bytes, *, max_bytes: int = MAX_FRAME_BYTES) -> dict[str, Any]:
    """Parse one frame under the inbound-JSON policy.

    NaN/Infinity are accepted (Python's ``json.dumps`` on the server writes them for float
    fields); the message parsers check the fields they use.

    Raises:
        ProtocolError: too large, too deep, not JSON, not an object, or no string ``op``.
    """
    try:
        frame = wire_loads(
            text,
            max_bytes=max_bytes,
            max_depth=MAX_FRAME_DEPTH,
            allow_nonfinite=True,
            what="rosbridge frame",
        )
    except WireFormatError as err:
        raise ProtocolError(str(err)) from None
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


def publish(
    topic: str, msg: Mapping[str, Any], *, id_: str | None = None, latch: bool = False
) -> dict[str, Any]:
    """``publish``; ``latch`` must be repeated on every publish to a latched topic.

    The real server's publish path re-registers the publisher with the publish frame's
    ``latch`` flag (default false), so leaving it out turns a latched topic non-latched and
    logs "New non-latched publisher registration ... already registered as latched".
    """
    frame: dict[str, Any] = {"op": "publish", "topic": topic, "msg": dict(msg)}
    if latch:
        frame["latch"] = True
    return _with_id(frame, id_)


def subscribe(
    topic: str,
    msg_type: str,
    *,
    id_: str | None = None,
    throttle_rate_ms: int = 0,
    queue_length: int = 0,
    fragment_size: int | None = None,
) -> dict[str, Any]:
    """``subscribe``. ``fragment_size`` is connection-wide on the real server (see module doc)."""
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
    service: str, args: Mapping[str, Any] | None = None, *, id_: str
) -> dict[str, Any]:
    """``call_service``. Never carries ``fragment_size``: on the real server that would
    fragment every later message of the connection, not just this response."""
    return {
        "op": "call_service",
        "id": id_,
        "service": service,
        "args": dict(args) if args is not None else {},
    }


def service_response(
    service: str, *, id_: str | None, result: bool, values: Any = None
) -> dict[str, Any]:
    frame: dict[str, Any] = {"op": "service_response", "service": service, "result": result}
    if values is not None:
        frame["values"] = values
    return _with_id(frame, id_)


def fragments(frame_json: str, *, id_: str, size: int) -> list[dict[str, Any]]:
    """Split a JSON frame into client ``fragment`` frames of at most ``size`` characters.

    ``total`` is the integer count and ``num`` runs 0..total-1, as the real server's
    ``Defragment`` capability expects; send them in order (it joins them in arrival order).
    """
    if size < 1:
        raise ValueError(f"fragment size must be >= 1, got {size}")
    parts = [frame_json[i : i + size] for i in range(0, len(frame_json), size)] or [""]
    return [
        {"op": "fragment", "id": id_, "data": part, "num": num, "total": len(parts)}
        for num, part in enumerate(parts)
    ]


def fragment_count(total: Any) -> int:
    """The real number of fragments announced by a ``total`` field.

    rosbridge 0.11 computes ``total = ((len - 1) / size) + 1`` with true division, so the count
    is ``floor(total)`` (``2.9299999999999997`` → 2 fragments, ``3.0`` → 3); an integer total
    (other servers, and ours) is the count itself, which ``floor`` leaves unchanged.

    Raises:
        ProtocolError: not a finite positive number (booleans are not numbers here).
    """
    if isinstance(total, bool) or not isinstance(total, int | float):
        raise ProtocolError(f"fragment total must be a number, got {type(total).__name__}")
    if isinstance(total, float) and not math.isfinite(total):
        raise ProtocolError(f"fragment total {total} is not finite")
    count = math.floor(total)
    if count < 1:
        raise ProtocolError(f"fragment total {total!r} announces no fragment")
    return count


@dataclass
class _Partial:
    count: int
    total: int | float
    started_s: float
    parts: dict[int, str] = field(default_factory=dict)
    nbytes: int = 0


class FragmentBuffer:
    """Reassembles ``fragment`` frames into the frames they carry, within hard bounds.

    Fragments may arrive interleaved across ids (``id`` is a string or an integer). Bounds, so
    that no sequence of frames can pin memory: at most ``max_parts`` fragments and
    ``max_message_bytes`` characters per message (a ``total`` of ``10**9`` is refused at once,
    as is a part whose length times the count could not fit), at most ``max_pending`` messages
    and ``max_pending_bytes`` characters in flight (the oldest go first), and a message whose
    fragments never complete is discarded after ``max_age_s`` (see :meth:`expire`).
    """

    def __init__(
        self,
        *,
        max_age_s: float = 10.0,
        max_pending: int = 16,
        max_parts: int = 65536,
        max_message_bytes: int = MAX_FRAME_BYTES,
        max_pending_bytes: int = 2 * MAX_FRAME_BYTES,
    ) -> None:
        self.max_age_s = max_age_s
        self.max_pending = max_pending
        self.max_parts = max_parts
        self.max_message_bytes = max_message_bytes
        self.max_pending_bytes = max_pending_bytes
        self._pending: dict[str | int, _Partial] = {}
        #: incomplete messages thrown away (expired, inconsistent, refused or over a limit)
        self.discarded = 0

    def __len__(self) -> int:
        return len(self._pending)

    @property
    def pending_bytes(self) -> int:
        return sum(p.nbytes for p in self._pending.values())

    def _drop(self, key: str | int) -> None:
        if self._pending.pop(key, None) is not None:
            self.discarded += 1

    def add(self, frame: Mapping[str, Any], *, now_s: float = 0.0) -> dict[str, Any] | None:
        """Take one fragment; returns the reassembled frame once its last part is in.

        Raises:
            ProtocolError: the fragment is malformed or over a bound (its message is dropped),
                or the reassembled text is not a frame.
        """
        id_, data, num = frame.get("id"), frame.get("data"), frame.get("num")
        if isinstance(id_, bool) or not isinstance(id_, str | int):
            raise ProtocolError(f"malformed fragment: id={id_!r}")
        if not isinstance(data, str):
            raise ProtocolError(f"malformed fragment {id_!r}: data is {type(data).__name__}")
        total = frame.get("total")
        count = fragment_count(total)
        assert isinstance(total, int | float)  # fragment_count refused anything else
        if isinstance(num, bool) or not isinstance(num, int) or not 0 <= num < count:
            raise ProtocolError(f"malformed fragment {id_!r}: num={num!r} of total={total!r}")
        if count > self.max_parts:
            self._drop(id_)
            raise ProtocolError(
                f"fragment {id_!r}: {count} fragments exceed the limit of {self.max_parts}"
            )
        if num < count - 1 and len(data) * (count - 1) > self.max_message_bytes:
            self._drop(id_)
            raise ProtocolError(
                f"fragment {id_!r}: {count} parts of {len(data)} characters exceed the "
                f"message limit of {self.max_message_bytes}"
            )
        partial = self._pending.get(id_)
        if partial is not None and partial.total != total:
            self._drop(id_)  # a new message reusing the id (the real server's ids repeat)
            partial = None
        if partial is None:
            while len(self._pending) >= self.max_pending:
                self._drop(min(self._pending, key=lambda k: self._pending[k].started_s))
            partial = self._pending[id_] = _Partial(count=count, total=total, started_s=now_s)
        old = partial.parts.get(num)
        if old is not None:
            partial.nbytes -= len(old)
        if partial.nbytes + len(data) > self.max_message_bytes:
            self._drop(id_)
            raise ProtocolError(
                f"fragment {id_!r}: message exceeds {self.max_message_bytes} characters"
            )
        partial.parts[num] = data
        partial.nbytes += len(data)
        while self.pending_bytes > self.max_pending_bytes and len(self._pending) > 1:
            others = [k for k in self._pending if k != id_]
            self._drop(min(others, key=lambda k: self._pending[k].started_s))
        if len(partial.parts) < count:
            return None
        del self._pending[id_]
        whole = decode(
            "".join(partial.parts[i] for i in range(count)), max_bytes=self.max_message_bytes
        )
        if whole["op"] == "fragment":
            raise ProtocolError(f"fragment {id_!r} reassembles into another fragment")
        return whole

    def expire(self, now_s: float) -> int:
        """Drop incomplete messages older than ``max_age_s``; returns how many."""
        old = [k for k, p in self._pending.items() if now_s - p.started_s > self.max_age_s]
        for key in old:
            self._drop(key)
        return len(old)


# --------------------------------------------------------------------------- uint8[]


def b64encode_bytes(data: bytes | bytearray | memoryview) -> str:
    return base64.b64encode(bytes(data)).decode("ascii")


def uint8_array(value: Any) -> bytes:
    """A ``uint8[]`` field as bytes: base64 text (rosbridge's encoding) or a list of ints.

    Raises:
        ProtocolError: anything else (bad base64, values outside 0..255, other types).
    """
    if isinstance(value, str):
        try:
            return base64.b64decode(value, validate=True)
        except (binascii.Error, ValueError) as err:
            raise ProtocolError(f"uint8[] field is not valid base64: {err}") from None
    if isinstance(value, list | tuple):
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
            raise ProtocolError("uint8[] list holds something other than integers")
        try:
            return bytes(value)
        except ValueError as err:
            raise ProtocolError(f"uint8[] field has values outside 0..255: {err}") from None
    raise ProtocolError(f"uint8[] field has type {type(value).__name__}")


# --------------------------------------------------------------------------- field checks


def int_field(msg: Mapping[str, Any], key: str, *, lo: int, hi: int, default: Any = ...) -> int:
    """An integer field within ``[lo, hi]`` (no bool, no float, no missing unless defaulted)."""
    if key not in msg:
        if default is ...:
            raise ProtocolError(f"field {key!r} is missing")
        return default  # type: ignore[no-any-return]  # the caller's default, as given
    v = msg[key]
    if isinstance(v, bool) or not isinstance(v, int):
        raise ProtocolError(f"field {key!r} must be an integer, got {type(v).__name__}")
    if not lo <= v <= hi:
        raise ProtocolError(f"field {key!r} = {v} outside {lo}..{hi}")
    return v


def bool_field(msg: Mapping[str, Any], key: str, *, default: bool = False) -> bool:
    """A ``bool`` field (rosbridge sends JSON true/false)."""
    v = msg.get(key, default)
    if not isinstance(v, bool):
        raise ProtocolError(f"field {key!r} must be a boolean, got {type(v).__name__}")
    return v


def float_field(
    msg: Mapping[str, Any], key: str, *, default: float | None = None, finite: bool = True
) -> float:
    """A float field (an integer is accepted: JSON does not distinguish ``1`` and ``1.0``)."""
    if key not in msg:
        if default is None:
            raise ProtocolError(f"field {key!r} is missing")
        return default
    v = msg[key]
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ProtocolError(f"field {key!r} must be a number, got {type(v).__name__}")
    try:
        out = float(v)
    except OverflowError:
        raise ProtocolError(f"field {key!r} is out of range") from None
    if finite and not math.isfinite(out):
        raise ProtocolError(f"field {key!r} = {out} is not finite")
    return out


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
#: larger than any camera or display; refuses absurd sizes before any arithmetic
MAX_IMAGE_SIDE = 1 << 14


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
        ProtocolError: missing or mistyped fields (``height: Infinity`` included), unsupported
            encoding, or too little data.
    """
    if not isinstance(msg, Mapping):
        raise ProtocolError(f"not a sensor_msgs/Image: a {type(msg).__name__}")
    height = int_field(msg, "height", lo=1, hi=MAX_IMAGE_SIDE)
    width = int_field(msg, "width", lo=1, hi=MAX_IMAGE_SIDE)
    step = int_field(msg, "step", lo=1, hi=MAX_IMAGE_SIDE * 8)
    encoding = msg.get("encoding")
    if not isinstance(encoding, str):
        raise ProtocolError("not a sensor_msgs/Image: encoding is not a string")
    channels = _CHANNELS.get(encoding)
    if channels is None:
        raise ProtocolError(f"unsupported image encoding {encoding[:40]!r}")
    if "data" not in msg:
        raise ProtocolError("not a sensor_msgs/Image: no data")
    raw = uint8_array(msg["data"])
    row = width * channels
    if step < row or len(raw) < step * height:
        raise ProtocolError(
            f"image {width}x{height} {encoding}: step {step}, {len(raw)} bytes of data"
        )
    arr = np.frombuffer(raw, dtype=np.uint8, count=step * height).reshape(height, step)[:, :row]
    shape = (height, width) if channels == 1 else (height, width, channels)
    return arr.reshape(shape), encoding


# --------------------------------------------------------------------------- sensor_msgs/JointState


def joint_state(msg: Mapping[str, Any]) -> dict[str, float]:
    """``sensor_msgs/JointState`` as ``{name: position}`` (names matched, never by index).

    A non-finite position (NaN/Infinity, which the server's ``json.dumps`` writes for a joint
    without a reading) leaves that joint out rather than refusing the whole message.

    Raises:
        ProtocolError: no name/position lists, a name that is not a string, or a position that
            is not a number.
    """
    if not isinstance(msg, Mapping):
        raise ProtocolError(f"not a JointState: a {type(msg).__name__}")
    names, positions = msg.get("name"), msg.get("position")
    if not isinstance(names, list) or not isinstance(positions, list):
        raise ProtocolError("JointState without name/position lists")
    out: dict[str, float] = {}
    for n, p in zip(names, positions, strict=False):
        if not isinstance(n, str):
            raise ProtocolError(f"JointState name {n!r} is not a string")
        value = float_field({"position": p}, "position", finite=False)
        if math.isfinite(value):
            out[n] = value
    return out


# --------------------------------------------------------------------------- fuzz entry point


def fuzz_rosbridge_frame(data: bytes) -> None:
    """Fuzz target (see :mod:`emobot.testing.fuzz`): one inbound frame, and its fragment path.

    Returns normally when the frame was accepted or refused with :class:`ProtocolError`.
    """
    try:
        frame = decode(data)
        if frame["op"] == "fragment":
            FragmentBuffer(max_message_bytes=1 << 16).add(frame)
        elif frame["op"] == "publish" and isinstance(frame.get("msg"), dict):
            image_from_msg(frame["msg"])
    except ProtocolError:
        pass
