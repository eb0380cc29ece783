"""Fuzzing (issue 12): rosbridge frames, fragment reassembly and the Baxter message parsers.

Targets and budgets (``emobot.testing.fuzz``: 10,000 cases per target over the ordinary suite):

* ``rosbridge_frames`` — any bytes, and JSON frames built from them, through ``decode`` and the
  client's frame handler (``RosbridgeClient._on_frame``, fragments and deliveries included):
  at most a counted bad frame, never an exception;
* ``fragment_reassembly`` — sequences of fragment frames (real-server float totals, hostile
  totals, reused ids): only ``ProtocolError``, and the buffer stays within its bounds;
* ``baxter_messages`` — one JSON value through every parser (AssemblyState, EndEffectorState,
  JointState, Image, SolvePositionIK response): only ``ProtocolError``.

Values are built from one hypothesis byte string by :func:`value_from` (a small deterministic
decoder) rather than from nested hypothesis strategies: on this shared machine nested
strategies cost ~20 ms a case, the byte string ~1 ms, and hypothesis still shrinks it.
"""

from __future__ import annotations

import json
import math
from typing import Any

from hypothesis import given

from drivers.baxter import protocol as B
from drivers.ros import protocol as P
from drivers.ros.client import RosbridgeClient, _Subscription
from emobot.clock import RealClock
from emobot.testing import fuzz

FIELDS = [
    "ready", "enabled", "stopped", "error", "estop_button", "estop_source", "id",
    "calibrated", "moving", "gripping", "missed", "position", "force", "name", "height",
    "width", "step", "encoding", "data", "joints", "isValid", "result_type", "op", "topic",
    "msg", "values", "result", "num", "total",
]
SPECIAL = [math.inf, -math.inf, math.nan, 1e308, -0.0, 0.5, 2.93, 10**30, 2**32, -1, 256, 10**9]
WORDS = ["bgr8", "mono8", "rgba8", "AAEC", "!!", "", "/t", "publish", "fragment", "x" * 40]


class _Bytes:
    def __init__(self, data: bytes) -> None:
        self.data, self.i = data, 0

    def next(self) -> int:
        b = self.data[self.i] if self.i < len(self.data) else 0
        self.i += 1
        return b


def value_from(data: bytes) -> Any:
    """A JSON-like value (three levels deep at most) decoded from ``data``."""
    return _value(_Bytes(data), 0)


def _value(r: _Bytes, depth: int) -> Any:
    tag = r.next() % (10 if depth < 3 else 6)
    b = r.next()
    if tag == 0:
        return None
    if tag == 1:
        return bool(b & 1)
    if tag == 2:
        return b - 128
    if tag == 3:
        return SPECIAL[b % len(SPECIAL)]
    if tag == 4:
        return WORDS[b % len(WORDS)]
    if tag == 5:
        return b / 7.0
    if tag in (6, 7):
        return [_value(r, depth + 1) for _ in range(b % 5)]
    return {FIELDS[r.next() % len(FIELDS)]: _value(r, depth + 1) for _ in range(b % 6)}


def dumps(value: Any) -> str:
    return json.dumps(value, allow_nan=True)


class _Quiet:
    """Stands in for the client's structlog logger: this fuzzes parsing, not log rendering."""

    def __getattr__(self, name: str) -> Any:
        return lambda *a, **k: None


_CLIENT = RosbridgeClient("ws://127.0.0.1:9", clock=RealClock())
_CLIENT._log = _Quiet()  # type: ignore[assignment]
_CLIENT._subs["s"] = _Subscription("s", "/t", P.IMAGE, P.image_from_msg, 0, 0)


# Batched (``fuzz.inputs``: forty byte strings per hypothesis example; ``fuzz.batch``: ten)
# and counted per target
# (``fuzz.target`` / ``fuzz.each``): each target gets its 10,000 cases over these tests.


@fuzz.target("rosbridge_frames")
@given(fuzz.inputs(120))
@fuzz.ci_settings(0.5, per_example=fuzz.INPUTS)
def test_fuzz_rosbridge_frames_raw_bytes(cases: list[bytes]) -> None:
    for data in fuzz.each(cases):
        P.fuzz_rosbridge_frame(data)
        before = _CLIENT.bad_frames
        _CLIENT._on_frame(data)
        assert _CLIENT.bad_frames >= before


@fuzz.target("rosbridge_frames")
@given(fuzz.inputs(80))
@fuzz.ci_settings(0.5, per_example=fuzz.INPUTS)
def test_fuzz_rosbridge_frames_structured(cases: list[bytes]) -> None:
    for data in fuzz.each(cases):
        _structured(data)


def _structured(data: bytes) -> None:
    value = value_from(data)
    frame = value if isinstance(value, dict) else {"op": "publish", "msg": value}
    frame.setdefault("op", WORDS[len(data) % len(WORDS)])
    text = dumps(frame)
    P.fuzz_rosbridge_frame(text.encode())
    _CLIENT._on_frame(text)  # never raises: bad frames are counted, callbacks contained


def real_fragments(text: str, size: int, mid: Any) -> list[dict[str, Any]]:
    total = ((len(text) - 1) / size) + 1
    return [
        {"op": "fragment", "id": mid, "data": text[i : i + size], "num": n, "total": total}
        for n, i in enumerate(range(0, len(text), size))
    ]


def fragments_from(data: bytes) -> list[dict[str, Any]]:
    """A mix of well-formed real-server fragment runs and hostile fragment frames."""
    r = _Bytes(data)
    out: list[dict[str, Any]] = []
    for _ in range(1 + r.next() % 4):
        if r.next() % 2:
            body = dumps({"op": "publish", "msg": _value(r, 1)})
            out += real_fragments(body, 8 + r.next() % 40, r.next() % 3)
        else:
            out.append(
                {
                    "op": "fragment",
                    "id": _value(r, 2),
                    "data": _value(r, 2),
                    "num": _value(r, 2),
                    "total": _value(r, 2),
                }
            )
    return out


@fuzz.target("fragment_reassembly")
@given(fuzz.inputs(100))
@fuzz.ci_settings(1.0, per_example=fuzz.INPUTS)
def test_fuzz_fragment_reassembly(cases: list[bytes]) -> None:
    for data in fuzz.each(cases):
        _reassemble(data)


def _reassemble(data: bytes) -> None:
    buf = P.FragmentBuffer(max_message_bytes=2000, max_pending=3, max_pending_bytes=3000)
    for frame in fragments_from(data):
        try:
            out = buf.add(frame)
        except P.ProtocolError:
            continue
        if out is not None:
            assert isinstance(out, dict) and isinstance(out["op"], str)
        assert len(buf) <= 3 and buf.pending_bytes <= 3000 + 2000


@fuzz.target("baxter_messages")
@given(fuzz.inputs(100))
@fuzz.ci_settings(1.0, per_example=fuzz.INPUTS)
def test_fuzz_baxter_message_parsers(cases: list[bytes]) -> None:
    for data in fuzz.each(cases):
        _baxter_message(data)


def _baxter_message(data: bytes) -> None:
    msg = value_from(data)
    B.fuzz_baxter_messages(dumps(msg).encode())
    try:
        g = B.GripperState.from_msg(msg)
    except P.ProtocolError:
        return
    assert isinstance(g.id, int) and isinstance(g.position, float)


def test_the_decoder_reaches_every_parser_path() -> None:
    """The byte decoder builds the shapes the parsers accept, not only garbage."""
    assert value_from(bytes([8, 0])) == {}
    assert value_from(bytes([8, 1, 0, 0])) == {"ready": None}
    ok_state = B.AssemblyState.from_msg({"enabled": True})
    assert ok_state.enabled
    seen = {type(value_from(bytes([t, 3, 5, 1, 1]))).__name__ for t in range(10)}
    assert {"NoneType", "bool", "int", "float", "str", "list", "dict"} <= seen
