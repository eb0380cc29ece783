"""Empatica E4 streaming-server wire format, as pure functions (ASCII lines over TCP).

Nothing here does I/O; :mod:`drivers.e4.tcp` only connects, queues and hands on what these
functions return. Every parser raises only :class:`ProtocolError`.

E4 streaming server (TCP, default port 28000)
=============================================
Confirmed against Empatica's developer pages ("E4 streaming server > Message Protocol" and
"Data Streaming Packets", developer.empatica.com, updated 2018/2019):

* ASCII lines, UTF-8, terminated by a newline (``\\r\\n`` on Windows). Fields are separated by
  spaces.
* Requests: ``device_discover_list``, ``device_connect_btle <id> [<timeout_min>]``,
  ``device_disconnect_btle <id>`` (only in *Manual BTLE* mode), ``device_list``,
  ``device_connect <id>``, ``device_disconnect`` (the server also closes the TCP connection),
  ``device_subscribe <stream> ON|OFF`` with streams ``acc bvp gsr ibi tmp bat tag``,
  ``pause ON|OFF``; the Windows *BLE server* page also has ``server_status``.
* Responses start with ``R <command>``: ``R device_connect OK``,
  ``R device_connect ERR <reason>``, ``R device_subscribe gsr OK`` (the page's generic example
  echoes the status instead: ``R device_subscribe acc ON``; both are read as success),
  ``R device_list 2 | 9ff167 Empatica_E4 | 740163 Empatica_E4`` and
  ``R device_discover_list 2 | 9ff167 Empatica_E4 allowed | 740163 Empatica_E4 not_allowed``.
* System messages, also prefixed ``R`` (not ``X``): ``R connection lost to device <id>``,
  ``R connection re-established to device <id>``, ``R device <id> turned off via button``.
  The TCP connection stays bound to the device through a BTLE loss, and subscriptions persist.
* Data: ``<STREAM_TYPE> <unix timestamp, s, fractional> <values>``: ``E4_Acc ts x y z``
  (integers, 1/64 g), ``E4_Bvp ts v``, ``E4_Gsr ts µS``, ``E4_Temperature ts °C`` (the list
  on the same page says ``E4_Temp``; both are accepted), ``E4_Ibi ts s``, ``E4_Hr ts bpm``
  (sent with IBI), ``E4_Battery ts level`` (0.0-1.0), ``E4_Tag ts``. Timestamps are computed by
  the server from the arrival time of the first packet and each stream's nominal rate.

Not in the official pages, handled defensively: third-party clients replace ``,`` by ``.``
before parsing, i.e. a server on a comma-decimal Windows locale may send ``3,129``; the
parsers accept that. What the real server answers to an unknown command is undocumented.

E4 BLE: see :mod:`drivers.e4.ble_packets` (GATT ids, commands and the 20-byte packet decoders,
with their public sources).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final, Literal, TypeAlias

DEFAULT_PORT: Final = 28000

Stream: TypeAlias = Literal["acc", "bvp", "gsr", "ibi", "tmp", "bat", "tag"]
STREAMS: Final[tuple[Stream, ...]] = ("acc", "bvp", "gsr", "ibi", "tmp", "bat", "tag")

#: nominal sampling rates of the E4 (Empatica: EDA 4 Hz, BVP 64 Hz, ACC 32 Hz, TEMP 4 Hz)
RATE_HZ: Final[dict[str, float]] = {"gsr": 4.0, "bvp": 64.0, "acc": 32.0, "tmp": 4.0}

#: larger timestamps are refused (they would overflow nanosecond clock times); Empatica's own
#: documentation example uses 123345627891.123, so the bound is generous
MAX_UNIX_S: Final = 1e12

#: raw accelerometer unit: 1/64 g
ACC_COUNTS_PER_G: Final = 64.0


class ProtocolError(ValueError):
    """A line or packet that does not follow the E4 formats (the message says what and why)."""


# --------------------------------------------------------------------------- streaming server


@dataclass(frozen=True, slots=True)
class GsrReading:
    device_t_s: float
    value_us: float


@dataclass(frozen=True, slots=True)
class BvpReading:
    device_t_s: float
    value: float


@dataclass(frozen=True, slots=True)
class AccReading:
    """Acceleration in raw counts (1/64 g), as sent."""

    device_t_s: float
    x_raw: float
    y_raw: float
    z_raw: float

    @property
    def g(self) -> tuple[float, float, float]:
        return (
            self.x_raw / ACC_COUNTS_PER_G,
            self.y_raw / ACC_COUNTS_PER_G,
            self.z_raw / ACC_COUNTS_PER_G,
        )


@dataclass(frozen=True, slots=True)
class TempReading:
    device_t_s: float
    value_c: float


@dataclass(frozen=True, slots=True)
class IbiReading:
    device_t_s: float
    ibi_s: float


@dataclass(frozen=True, slots=True)
class HrReading:
    device_t_s: float
    bpm: float


@dataclass(frozen=True, slots=True)
class BatteryReading:
    device_t_s: float
    level: float  # 0.0 .. 1.0


@dataclass(frozen=True, slots=True)
class TagReading:
    device_t_s: float


Reading: TypeAlias = (
    GsrReading
    | BvpReading
    | AccReading
    | TempReading
    | IbiReading
    | HrReading
    | BatteryReading
    | TagReading
)


@dataclass(frozen=True, slots=True)
class DeviceInfo:
    """One entry of ``device_list`` / ``device_discover_list``."""

    device_id: str
    name: str
    #: ``device_discover_list`` only: whether the API key may use this device
    allowed: bool | None = None


@dataclass(frozen=True, slots=True)
class Response:
    """``R <command> <args...>``: ``ok`` is False for ``ERR`` answers, whose text is ``reason``."""

    command: str
    args: tuple[str, ...]
    ok: bool
    reason: str = ""
    devices: tuple[DeviceInfo, ...] = ()


@dataclass(frozen=True, slots=True)
class ConnectionLost:
    """``R connection lost to device <id>``: the server lost the BTLE link."""

    device_id: str


@dataclass(frozen=True, slots=True)
class ConnectionReestablished:
    """``R connection re-established to device <id>``."""

    device_id: str


@dataclass(frozen=True, slots=True)
class DeviceTurnedOff:
    """``R device <id> turned off via button``."""

    device_id: str


StatusMessage: TypeAlias = ConnectionLost | ConnectionReestablished | DeviceTurnedOff
Message: TypeAlias = Reading | Response | StatusMessage

# stream-type token -> (reading class, number of values)
_DATA_TYPES: Final[dict[str, tuple[type, int]]] = {
    "E4_Gsr": (GsrReading, 1),
    "E4_Bvp": (BvpReading, 1),
    "E4_Acc": (AccReading, 3),
    "E4_Temperature": (TempReading, 1),
    "E4_Temp": (TempReading, 1),
    "E4_Ibi": (IbiReading, 1),
    "E4_Hr": (HrReading, 1),
    "E4_Battery": (BatteryReading, 1),
    "E4_Tag": (TagReading, 0),
}

#: the ``E4_*`` data-line token of each subscribable stream (``ibi`` also brings ``E4_Hr``)
STREAM_TOKENS: Final[dict[str, str]] = {
    "acc": "E4_Acc", "bvp": "E4_Bvp", "gsr": "E4_Gsr", "ibi": "E4_Ibi",
    "tmp": "E4_Temperature", "bat": "E4_Battery", "tag": "E4_Tag",
}  # fmt: skip


def _number(text: str, line: str) -> float:
    try:
        value = float(text.replace(",", "."))
    except ValueError:
        raise ProtocolError(f"not a number {text!r} in line {line!r}") from None
    if math.isinf(value):
        raise ProtocolError(f"infinite value {text!r} in line {line!r}")
    return value


def parse_data(line: str) -> Reading:
    """Parse one ``E4_*`` data line.

    Raises:
        ProtocolError: unknown stream type, wrong number of fields, or a field that is not a
            number.
    """
    parts = line.split()
    if not parts:
        raise ProtocolError("empty line")
    spec = _DATA_TYPES.get(parts[0])
    if spec is None:
        raise ProtocolError(f"unknown stream type {parts[0]!r} in line {line!r}")
    cls, n_values = spec
    if len(parts) != 2 + n_values:
        raise ProtocolError(
            f"{parts[0]} needs a timestamp and {n_values} value(s), "
            f"got {len(parts) - 1} field(s): {line!r}"
        )
    t_s = _number(parts[1], line)
    if math.isnan(t_s) or not 0 <= t_s <= MAX_UNIX_S:
        raise ProtocolError(f"bad timestamp {parts[1]!r} in line {line!r}")
    values = [_number(p, line) for p in parts[2:]]
    reading: Reading = cls(t_s, *values)
    return reading


def _parse_devices(rest: str, line: str) -> tuple[int, tuple[DeviceInfo, ...]]:
    chunks = [c.strip() for c in rest.split("|")]
    try:
        count = int(chunks[0])
    except ValueError:
        raise ProtocolError(f"device count {chunks[0]!r} is not an integer: {line!r}") from None
    devices = []
    for chunk in chunks[1:]:
        fields = chunk.split()
        if not fields:
            continue
        allowed: bool | None = None
        if len(fields) >= 3 and fields[-1] in ("allowed", "not_allowed"):
            allowed = fields[-1] == "allowed"
            fields = fields[:-1]
        name = " ".join(fields[1:])
        devices.append(DeviceInfo(fields[0], name, allowed))
    if count != len(devices):
        raise ProtocolError(
            f"device list announces {count} device(s) but lists {len(devices)}: {line!r}"
        )
    return count, tuple(devices)


def parse_response(line: str) -> Response | StatusMessage:
    """Parse one ``R ...`` line: a command response or a system message.

    Raises:
        ProtocolError: it does not start with ``R`` or is malformed.
    """
    parts = line.split()
    if len(parts) < 2 or parts[0] != "R":
        raise ProtocolError(f"not a server response: {line!r}")
    words = parts[1:]
    if words[:4] == ["connection", "lost", "to", "device"] and len(words) == 5:
        return ConnectionLost(words[4])
    if words[:4] == ["connection", "re-established", "to", "device"] and len(words) == 5:
        return ConnectionReestablished(words[4])
    if len(words) == 6 and words[0] == "device" and words[2:] == ["turned", "off", "via", "button"]:
        return DeviceTurnedOff(words[1])
    command, args = words[0], words[1:]
    if command in ("device_list", "device_discover_list"):
        if args and args[0] == "ERR":
            return Response(command, (), False, " ".join(args[1:]))
        rest = line.split(command, 1)[1]
        _, devices = _parse_devices(rest, line)
        return Response(command, (), True, devices=devices)
    if "ERR" in args:
        i = args.index("ERR")
        return Response(command, tuple(args[:i]), False, " ".join(args[i + 1 :]))
    if args and args[-1] == "OK":
        args = args[:-1]
    return Response(command, tuple(args), True)


def parse_line(line: str) -> Message:
    """Parse any line the streaming server sends (without its line terminator).

    Raises:
        ProtocolError: the line is not a known response, system message or data line.
    """
    stripped = line.strip()
    if not stripped:
        raise ProtocolError("empty line")
    if stripped.startswith("R "):
        return parse_response(stripped)
    if stripped.startswith("E4_"):
        return parse_data(stripped)
    raise ProtocolError(f"unrecognised line {stripped[:80]!r}")


def format_command(command: str, *args: str) -> bytes:
    """One request line, ``\\r\\n``-terminated as the Windows server expects.

    Raises:
        ValueError: a part is empty or contains whitespace (it would split into two fields).
    """
    for part in (command, *args):
        if not part or any(c.isspace() for c in part):
            raise ValueError(f"command part {part!r} must be non-empty without whitespace")
    return (" ".join((command, *args)) + "\r\n").encode("ascii")


class LineBuffer:
    """Reassembles lines from TCP segments cut at arbitrary byte positions.

    ``feed(data)`` returns the complete lines (decoded, terminator stripped) and keeps the
    partial tail for the next call, so no sample is lost or torn at a segment boundary.
    A line longer than ``max_line`` bytes without a terminator is discarded (counted in
    ``overlong``) so garbage cannot grow the buffer without bound. Undecodable bytes become
    U+FFFD and the line then fails to parse, which the caller counts as garbage.
    """

    __slots__ = ("_buf", "_skipping", "max_line", "overlong")

    def __init__(self, max_line: int = 4096) -> None:
        self._buf = bytearray()
        self.max_line = max_line
        self.overlong = 0
        self._skipping = False

    def feed(self, data: bytes) -> list[str]:
        self._buf += data
        lines: list[str] = []
        while True:
            nl = self._buf.find(b"\n")
            if nl < 0:
                break
            raw = bytes(self._buf[:nl])
            del self._buf[: nl + 1]
            if self._skipping:
                self._skipping = False
                continue
            lines.append(raw.rstrip(b"\r").decode("utf-8", errors="replace"))
        if len(self._buf) > self.max_line:
            self._buf.clear()
            if not self._skipping:
                self.overlong += 1
            self._skipping = True
        return lines

    @property
    def pending(self) -> int:
        """Bytes held back waiting for a line terminator."""
        return len(self._buf)
