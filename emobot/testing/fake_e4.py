"""Fakes of the Empatica E4 for tests: the streaming server over real TCP, and a BLE peripheral.

:class:`FakeE4Server` is a real asyncio TCP server on 127.0.0.1 (a free port) speaking the E4
streaming-server line protocol as Empatica documents it (see ``drivers/e4/protocol.py`` for the
sources): ``server_status``, ``device_discover_list``, ``device_connect_btle``,
``device_disconnect_btle``, ``device_list``, ``device_connect``, ``device_disconnect``,
``device_subscribe <stream> ON|OFF``, ``pause ON|OFF``; ``R ...`` responses and system
messages; ``E4_*`` data lines at the E4's rates (GSR 4 Hz, BVP 64 Hz, ACC 32 Hz, TEMP 4 Hz,
battery every ``battery_period_s``) from configurable waveforms, with timestamps computed the
way the real server does (a reference Unix time plus sample index / rate).

Faults: :meth:`FakeE4Server.drop_connections`, :meth:`~FakeE4Server.lose_device` (with or
without re-establishing), :meth:`~FakeE4Server.turn_off`, ``garbage_every`` (junk lines,
undecodable bytes included), ``split_lines`` (writes cut at random byte positions, each piece
sent on its own), ``decimal_comma`` (a comma-decimal Windows locale), ``fail_next`` (an ``ERR``
answer to the next such command), ``accept_connections = False`` (accept and drop at once),
and unknown commands answered ``R <cmd> ERR unknown command`` (the real server's answer to an
unknown command is undocumented; this is the fake's choice).

:class:`FakeE4Peripheral` simulates the wristband's BLE side (GATT layout from public reverse
engineering; the packet layout is the *unverified* reading documented in the driver) and
:class:`FakeBleAir` turns one or more peripherals into backend classes for bleak's seams,
``BleakClient(..., backend=air.client_backend)`` and
``BleakScanner(..., backend=air.scanner_backend)``.
The fake builds its GATT database from bleak's own service/characteristic classes, so the
real ``BleakClient`` facade resolves UUIDs, wraps callbacks and reports disconnects exactly as
it does for a platform backend. Faults: out of range, refused connects, dropped links.

The wire formats are written out here independently of ``drivers.e4.protocol`` (``emobot`` never
imports ``drivers``), so the tests check the driver's parser against a second implementation.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import random
import socket
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

from bleak.backends.characteristic import BleakGATTCharacteristic
from bleak.backends.client import BaseBleakClient, NotifyCallback
from bleak.backends.descriptor import BleakGATTDescriptor
from bleak.backends.device import BLEDevice
from bleak.backends.scanner import AdvertisementData, AdvertisementDataCallback, BaseBleakScanner
from bleak.backends.service import BleakGATTService, BleakGATTServiceCollection
from bleak.exc import BleakDeviceNotFoundError, BleakError

#: a waveform: sample time since stream start (s, exactly n / rate) -> value (ACC: x, y, z counts),
#: or a sequence cycled by sample index
Waveform = Callable[[float], Any] | Sequence[Any]

RATES_HZ: dict[str, float] = {"gsr": 4.0, "bvp": 64.0, "acc": 32.0, "tmp": 4.0}
_TOKENS = {"gsr": "E4_Gsr", "bvp": "E4_Bvp", "acc": "E4_Acc", "tmp": "E4_Temperature"}
_STREAMS = ("acc", "bvp", "gsr", "ibi", "tmp", "bat", "tag")
_NOT_CONNECTED = "You are not connected to any device"


def default_waveforms() -> dict[str, Waveform]:
    """Plausible signals: slow EDA drift, a 72 bpm pulse, the wrist at rest, 33 °C skin."""
    return {
        "gsr": lambda t: 2.0 + 0.05 * math.sin(2 * math.pi * t / 10.0),
        "bvp": lambda t: 50.0 * math.sin(2 * math.pi * 1.2 * t),
        "acc": lambda t: (0, 0, 64),
        "tmp": lambda t: 33.0 + 0.1 * math.sin(2 * math.pi * t / 60.0),
    }


def _sample(waveform: Waveform, n: int, rate_hz: float) -> Any:
    if callable(waveform):
        return waveform(n / rate_hz)
    return waveform[n % len(waveform)]


_GARBAGE: tuple[bytes, ...] = (
    b"E4_Gsr not-a-number 1.0",
    b"E4_Acc 1700000000.000 1 2",
    b"\xff\xfe\x00garbage\x80",
    b"?? unexpected chatter",
    b"E4_Unknown 1700000000.0 1.0",
    b"R",
)


# =========================================================================== streaming server


@dataclass
class FakeE4Device:
    """One wristband known to the fake server."""

    device_id: str = "9ff167"
    name: str = "Empatica_E4"
    #: whether the API key allows it (``device_discover_list``)
    allowed: bool = True
    #: connected over BTLE (listed by ``device_list``); Manual-BTLE servers start with False
    btle_connected: bool = True
    streaming: bool = True
    # sample counters per stream, advanced by the server's clock
    _next: dict[str, int] = field(default_factory=dict)


class _Session:
    """One TCP client of the fake server."""

    def __init__(
        self, server: FakeE4Server, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        self.server = server
        self.reader = reader
        self.writer = writer
        self.device: FakeE4Device | None = None
        self.subscriptions: set[str] = set()
        self.paused = False
        self.outbox: asyncio.Queue[bytes | None] = asyncio.Queue()

    def send_line(self, text: str | bytes) -> None:
        data = text if isinstance(text, bytes) else text.encode()
        self.outbox.put_nowait(data + b"\r\n")

    def wants(self, stream: str) -> bool:
        return self.device is not None and not self.paused and stream in self.subscriptions

    async def writer_loop(self) -> None:
        rng = self.server._rng
        while True:
            data = await self.outbox.get()
            if data is None:
                return
            # Coalesce what is queued, like a real server's socket buffer would.
            while not self.outbox.empty():
                more = self.outbox.get_nowait()
                if more is None:
                    self.outbox.put_nowait(None)
                    break
                data += more
            if self.server.split_lines and len(data) > 1:
                cuts = sorted(
                    rng.sample(range(1, len(data)), k=min(len(data) - 1, rng.randint(1, 4)))
                )
                pieces = [data[a:b] for a, b in zip([0, *cuts], [*cuts, len(data)], strict=True)]
            else:
                pieces = [data]
            for piece in pieces:
                self.writer.write(piece)
                await self.writer.drain()
                if len(pieces) > 1:
                    # A real pause so each piece leaves as its own TCP segment.
                    await asyncio.sleep(0.0005)


class FakeE4Server:
    """A fake E4 streaming server on 127.0.0.1 (see the module docstring)."""

    def __init__(
        self,
        devices: Sequence[FakeE4Device] | None = None,
        *,
        waveforms: dict[str, Waveform] | None = None,
        start_unix_s: float = 1_700_000_000.0,
        battery_level: float = 0.87,
        battery_period_s: float = 10.0,
        ibi_period_s: float = 0.8,
        tick_s: float = 1 / 64,
        seed: int = 0,
    ) -> None:
        self.devices: list[FakeE4Device] = (
            list(devices) if devices is not None else [FakeE4Device()]
        )
        self.waveforms = {**default_waveforms(), **(waveforms or {})}
        self.start_unix_s = start_unix_s
        self.battery_level = battery_level
        self.battery_period_s = battery_period_s
        self.ibi_period_s = ibi_period_s
        self.tick_s = tick_s
        # fault switches
        self.split_lines = False
        self.garbage_every = 0
        self.decimal_comma = False
        self.accept_connections = True
        self._fail_next: dict[str, str] = {}
        # observation
        self.commands: list[str] = []
        self.connections = 0
        self.lines_sent: dict[str, int] = {}
        self.garbage_sent = 0
        self._rng = random.Random(seed)
        self._sessions: set[_Session] = set()
        self._tasks: set[asyncio.Task[Any]] = set()
        self._server: asyncio.Server | None = None
        self._t0 = 0.0
        self._data_lines = 0
        self.host = "127.0.0.1"
        self.port = 0

    # -- lifecycle

    async def start(self) -> FakeE4Server:
        loop = asyncio.get_running_loop()
        self._t0 = loop.time()
        self._server = await asyncio.start_server(self._on_client, self.host, 0)
        self.port = self._server.sockets[0].getsockname()[1]
        self._spawn(self._generator(), "fake-e4:generator")
        return self

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
        for session in list(self._sessions):
            session.writer.transport.abort()
        for task in list(self._tasks):
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        if self._server is not None:
            with contextlib.suppress(Exception):
                await self._server.wait_closed()
            self._server = None

    async def __aenter__(self) -> FakeE4Server:
        return await self.start()

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    def _spawn(self, coro: Any, name: str) -> asyncio.Task[Any]:
        task = asyncio.get_running_loop().create_task(coro, name=name)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    # -- fault switches

    def fail_next(self, command: str, reason: str = "simulated failure") -> None:
        """Answer the next ``command`` with ``R <command> ... ERR <reason>``."""
        self._fail_next[command] = reason

    def drop_connections(self) -> None:
        """Abort every client's TCP connection (as if the server crashed)."""
        for session in list(self._sessions):
            session.writer.transport.abort()

    def lose_device(
        self, device_id: str | None = None, *, reestablish_after_s: float | None = None
    ) -> None:
        """The BTLE link to a device drops; optionally it comes back after a while."""
        device = self._device(device_id)
        device.streaming = False
        device.btle_connected = False
        self._broadcast(device, f"R connection lost to device {device.device_id}")
        if reestablish_after_s is not None:
            self._spawn(self._reestablish(device, reestablish_after_s), "fake-e4:reestablish")

    def turn_off(self, device_id: str | None = None) -> None:
        """The wearer pressed the button: the device announces it and disappears."""
        device = self._device(device_id)
        device.streaming = False
        device.btle_connected = False
        self._broadcast(device, f"R device {device.device_id} turned off via button")

    def press_button(self, device_id: str | None = None) -> None:
        """A short press: an ``E4_Tag`` line to clients subscribed to ``tag``."""
        device = self._device(device_id)
        ts = self.start_unix_s + self._now()
        for session in self._sessions:
            if session.device is device and session.wants("tag"):
                session.send_line(f"E4_Tag {self._fmt(ts, 6)}")

    async def _reestablish(self, device: FakeE4Device, after_s: float) -> None:
        await asyncio.sleep(after_s)
        device.btle_connected = True
        device.streaming = True
        # Samples during the gap are lost, as on the real link.
        now = self._now()
        device._next = {s: math.ceil(now * r) for s, r in RATES_HZ.items()}
        self._broadcast(device, f"R connection re-established to device {device.device_id}")

    def _device(self, device_id: str | None) -> FakeE4Device:
        for device in self.devices:
            if device_id is None or device.device_id == device_id:
                return device
        raise KeyError(f"fake E4 server has no device {device_id!r}")

    def _broadcast(self, device: FakeE4Device, line: str) -> None:
        for session in self._sessions:
            if session.device is device:
                session.send_line(line)

    # -- protocol

    async def _on_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.connections += 1
        if not self.accept_connections:
            writer.transport.abort()
            return
        sock = writer.get_extra_info("socket")
        if sock is not None:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        session = _Session(self, reader, writer)
        self._sessions.add(session)
        writer_task = self._spawn(session.writer_loop(), "fake-e4:writer")
        try:
            while True:
                raw = await reader.readline()
                if not raw:
                    break
                line = raw.decode("utf-8", errors="replace").strip()
                if not line:
                    continue
                self.commands.append(line)
                if not self._handle(session, line.split()):
                    break
        except (ConnectionError, asyncio.IncompleteReadError):
            pass
        finally:
            self._sessions.discard(session)
            session.outbox.put_nowait(None)
            with contextlib.suppress(Exception):
                await asyncio.wait_for(writer_task, 1.0)
            writer.transport.abort()

    def _handle(self, session: _Session, words: list[str]) -> bool:
        """Answer one request; False closes the connection afterwards."""
        cmd, args = words[0], words[1:]
        reply = session.send_line
        failure = self._fail_next.pop(cmd, None)
        prefix = " ".join(["R", cmd, *args[:1]]) if cmd == "device_subscribe" else f"R {cmd}"
        if failure is not None:
            reply(f"{prefix} ERR {failure}")
            return True
        if cmd == "server_status":
            reply("R server_status OK")
        elif cmd == "device_discover_list":
            found = [d for d in self.devices if not d.btle_connected and d.streaming]
            body = "".join(
                f" | {d.device_id} {d.name} {'allowed' if d.allowed else 'not_allowed'}"
                for d in found
            )
            reply(f"R device_discover_list {len(found)}{body}")
        elif cmd == "device_connect_btle":
            device = next((d for d in self.devices if args and d.device_id == args[0]), None)
            if device is None or not device.streaming:
                reply("R device_connect_btle ERR The device has not been discovered yet")
            elif not device.allowed:
                reply("R device_connect_btle ERR The device is not registered with the API key")
            else:
                device.btle_connected = True
                reply("R device_connect_btle OK")
        elif cmd == "device_disconnect_btle":
            device = next((d for d in self.devices if args and d.device_id == args[0]), None)
            if device is None or not device.btle_connected:
                reply("R device_disconnect_btle ERR The device is not connected over btle")
            else:
                device.btle_connected = False
                reply("R device_disconnect_btle OK")
        elif cmd == "device_list":
            listed = [d for d in self.devices if d.btle_connected]
            body = "".join(f" | {d.device_id} {d.name}" for d in listed)
            reply(f"R device_list {len(listed)}{body}")
        elif cmd == "device_connect":
            device = next(
                (d for d in self.devices if args and d.device_id == args[0] and d.btle_connected),
                None,
            )
            if device is None:
                reply("R device_connect ERR the requested device is not available")
            else:
                if session.device is not device:
                    session.subscriptions.clear()
                session.device = device
                reply("R device_connect OK")
        elif cmd == "device_disconnect":
            if session.device is None:
                reply("R device_disconnect ERR No connected device.")
                return True
            reply("R device_disconnect OK")
            return False
        elif cmd == "device_subscribe":
            if len(args) != 2 or args[0] not in _STREAMS or args[1] not in ("ON", "OFF"):
                reply(f"{prefix} ERR usage: device_subscribe <stream> ON|OFF")
            elif session.device is None:
                reply(f"{prefix} ERR {_NOT_CONNECTED}")
            else:
                if args[1] == "ON":
                    session.subscriptions.add(args[0])
                    if args[0] == "bat":
                        self._send_battery(session)
                else:
                    session.subscriptions.discard(args[0])
                reply(f"{prefix} OK")
        elif cmd == "pause":
            if len(args) != 1 or args[0] not in ("ON", "OFF"):
                reply("R pause ERR usage: pause ON|OFF")
            elif session.device is None:
                reply(f"R pause ERR {_NOT_CONNECTED}")
            else:
                session.paused = args[0] == "ON"
                reply(f"R pause {args[0]}")
        else:
            reply(f"R {cmd} ERR unknown command")
        return True

    # -- data

    def _now(self) -> float:
        return asyncio.get_running_loop().time() - self._t0

    def _fmt(self, value: float, decimals: int) -> str:
        text = f"{value:.{decimals}f}"
        return text.replace(".", ",") if self.decimal_comma else text

    def _send_battery(self, session: _Session) -> None:
        ts = self.start_unix_s + self._now()
        session.send_line(f"E4_Battery {self._fmt(ts, 6)} {self._fmt(self.battery_level, 2)}")
        self.lines_sent["E4_Battery"] = self.lines_sent.get("E4_Battery", 0) + 1

    def _data_line(self, session: _Session, line: str) -> None:
        session.send_line(line)
        token = line.split(" ", 1)[0]
        self.lines_sent[token] = self.lines_sent.get(token, 0) + 1
        self._data_lines += 1
        if self.garbage_every and self._data_lines % self.garbage_every == 0:
            session.send_line(self._rng.choice(_GARBAGE))
            self.garbage_sent += 1

    async def _generator(self) -> None:
        next_battery = self.battery_period_s
        next_ibi = self.ibi_period_s
        while True:
            await asyncio.sleep(self.tick_s)
            now = self._now()
            for device in self.devices:
                if not device.streaming:
                    continue
                clients = [s for s in self._sessions if s.device is device]
                for stream, rate in RATES_HZ.items():
                    n = device._next.get(stream, 0)
                    due = math.floor(now * rate)
                    while n <= due:
                        ts = self.start_unix_s + n / rate
                        value = _sample(self.waveforms[stream], n, rate)
                        if stream == "acc":
                            x, y, z = (round(v) for v in value)
                            line = f"E4_Acc {self._fmt(ts, 6)} {x} {y} {z}"
                        else:
                            line = (
                                f"{_TOKENS[stream]} {self._fmt(ts, 6)} {self._fmt(float(value), 6)}"
                            )
                        for session in clients:
                            if session.wants(stream):
                                self._data_line(session, line)
                        n += 1
                    device._next[stream] = n
                if now >= next_ibi:
                    ts = self.start_unix_s + now
                    for session in clients:
                        if session.wants("ibi"):
                            self._data_line(
                                session, f"E4_Ibi {self._fmt(ts, 6)} {self._fmt(0.833, 3)}"
                            )
                            self._data_line(
                                session, f"E4_Hr {self._fmt(ts, 6)} {self._fmt(72.0, 3)}"
                            )
                if now >= next_battery:
                    for session in clients:
                        if session.wants("bat"):
                            self._send_battery(session)
            if now >= next_ibi:
                next_ibi += self.ibi_period_s
            if now >= next_battery:
                next_battery += self.battery_period_s


# =========================================================================== BLE


def _uuid16(short: int) -> str:
    return f"0000{short:04x}-0000-1000-8000-00805f9b34fb"


#: the E4's GATT layout as published by reverse engineering: service -> characteristic -> props
E4_GATT: dict[str, dict[str, list[str]]] = {
    _uuid16(0x3EA0): {
        _uuid16(0x3EA1): ["notify"],  # BVP
        _uuid16(0x3EA3): ["notify"],  # ACC
        _uuid16(0x3EA6): ["notify"],  # skin temperature
        _uuid16(0x3EA8): ["notify"],  # GSR
    },
    _uuid16(0x3EB0): {
        _uuid16(0x3EB2): ["read", "notify"],  # control
        _uuid16(0x3EB3): ["read", "notify"],  # battery
    },
    _uuid16(0x3E70): {
        _uuid16(0x3E71): ["write", "write-without-response"],  # command
    },
}
_BLE_CHAR = {
    "bvp": _uuid16(0x3EA1), "acc": _uuid16(0x3EA3), "tmp": _uuid16(0x3EA6),
    "gsr": _uuid16(0x3EA8), "bat": _uuid16(0x3EB3),
}  # fmt: skip
_COMMAND_CHAR = _uuid16(0x3E71)


class FakeE4Peripheral:
    """The wristband's BLE side: advertises, accepts one connection, notifies once started.

    Streaming starts after the start command (``0x01`` + LE uint32 Unix time) is written to the
    command characteristic; each enabled stream then notifies packets of
    ``samples_per_packet[stream]`` samples at the E4's rate (float32 LE; ACC int8 triples),
    and the battery characteristic notifies one percent byte every ``battery_period_s``.
    """

    def __init__(
        self,
        address: str = "00:07:80:E4:00:01",
        name: str = "Empatica E4",
        *,
        waveforms: dict[str, Waveform] | None = None,
        samples_per_packet: dict[str, int] | None = None,
        battery_pct: int = 80,
        battery_period_s: float = 10.0,
        tick_s: float = 1 / 64,
    ) -> None:
        self.address = address
        self.name = name
        self.waveforms = {**default_waveforms(), **(waveforms or {})}
        self.samples_per_packet = {
            "gsr": 1,
            "tmp": 1,
            "bvp": 4,
            "acc": 4,
            **(samples_per_packet or {}),
        }
        self.battery_pct = battery_pct
        self.battery_period_s = battery_period_s
        self.tick_s = tick_s
        # fault switches
        self.in_range = True
        self.refuse_connects = 0
        # observation
        self.connects = 0
        self.start_commands: list[int] = []
        self.writes: list[tuple[str, bytes]] = []
        self.packets_sent: dict[str, int] = {}
        self.client: FakeE4BleClient | None = None
        self._callbacks: dict[str, NotifyCallback] = {}
        self._stream_task: asyncio.Task[None] | None = None

    # -- faults

    def drop_link(self) -> None:
        """An unsolicited disconnect (out of range, battery out): the client is told."""
        client = self.client
        self._stop()
        if client is not None:
            client._lost()

    def leave(self) -> None:
        """Walk out of range: the link drops and scans stop finding the device."""
        self.in_range = False
        self.drop_link()

    def come_back(self) -> None:
        self.in_range = True

    # -- called by the fake client

    def _attach(self, client: FakeE4BleClient) -> None:
        self.connects += 1
        self.client = client
        self._callbacks.clear()

    def _stop(self) -> None:
        if self._stream_task is not None:
            self._stream_task.cancel()
            self._stream_task = None
        self.client = None
        self._callbacks.clear()

    def _on_write(self, uuid: str, data: bytes) -> None:
        self.writes.append((uuid, data))
        if uuid == _COMMAND_CHAR and len(data) == 5 and data[0] == 0x01:
            self.start_commands.append(struct.unpack_from("<I", data, 1)[0])
            if self._stream_task is None:
                self._stream_task = asyncio.get_running_loop().create_task(
                    self._stream(), name=f"fake-e4-ble:{self.address}"
                )

    def _notify(self, stream: str, payload: bytes) -> None:
        callback = self._callbacks.get(_BLE_CHAR[stream])
        if callback is not None:
            self.packets_sent[stream] = self.packets_sent.get(stream, 0) + 1
            callback(bytearray(payload))

    async def _stream(self) -> None:
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        sent = dict.fromkeys(RATES_HZ, 0)
        next_battery = 0.0
        while True:
            now = loop.time() - t0
            for stream, rate in RATES_HZ.items():
                per = self.samples_per_packet[stream]
                while (sent[stream] + per) / rate <= now + 1e-9:
                    values = [
                        _sample(self.waveforms[stream], sent[stream] + i, rate) for i in range(per)
                    ]
                    if stream == "acc":
                        flat = [max(-128, min(127, round(v))) for xyz in values for v in xyz]
                        payload = struct.pack(f"<{len(flat)}b", *flat)
                    else:
                        payload = struct.pack(f"<{per}f", *(float(v) for v in values))
                    sent[stream] += per
                    self._notify(stream, payload)
            if now >= next_battery:
                self._notify("bat", bytes([self.battery_pct]))
                next_battery += self.battery_period_s
            await asyncio.sleep(self.tick_s)


class FakeE4BleClient(BaseBleakClient):
    """A bleak backend client talking to a :class:`FakeE4Peripheral` (no adapter needed)."""

    air: ClassVar[FakeBleAir]

    def __init__(self, address_or_ble_device: BLEDevice | str, **kwargs: Any) -> None:
        kwargs.setdefault("disconnected_callback", None)
        kwargs.setdefault("timeout", 10.0)
        super().__init__(address_or_ble_device, **kwargs)
        details = (
            address_or_ble_device.details if isinstance(address_or_ble_device, BLEDevice) else None
        )
        self._peripheral: FakeE4Peripheral | None = (
            details if isinstance(details, FakeE4Peripheral) else self.air.find(self.address)
        )
        self._connected = False

    @property
    def name(self) -> str:
        return self._peripheral.name if self._peripheral else self.address

    @property
    def mtu_size(self) -> int:
        return 23

    @property
    def is_connected(self) -> bool:
        return self._connected

    async def connect(self, pair: bool, **kwargs: Any) -> None:
        peripheral = self._peripheral
        await asyncio.sleep(0.005)  # radio round trips
        if peripheral is None or not peripheral.in_range:
            raise BleakDeviceNotFoundError(
                self.address, f"Device with address {self.address} was not found."
            )
        if peripheral.refuse_connects > 0:
            peripheral.refuse_connects -= 1
            raise BleakError(
                f"fake: connection to {self.address} failed (le-connection-abort-by-local)"
            )
        if peripheral.client is not None:
            raise BleakError(f"fake: {self.address} is already connected to another central")
        self.services = self._build_services()
        self._connected = True
        peripheral._attach(self)

    def _build_services(self) -> BleakGATTServiceCollection:
        collection = BleakGATTServiceCollection()
        handle = 1
        for service_uuid, chars in E4_GATT.items():
            service = BleakGATTService(None, handle, service_uuid)
            collection.add_service(service)
            handle += 1
            for char_uuid, props in chars.items():
                collection.add_characteristic(
                    BleakGATTCharacteristic(None, handle, char_uuid, props, lambda: 20, service)  # type: ignore[arg-type]
                )
                handle += 2
        return collection

    async def disconnect(self) -> None:
        if self._connected and self._peripheral is not None and self._peripheral.client is self:
            self._peripheral._stop()
        self._connected = False

    def _lost(self) -> None:
        was = self._connected
        self._connected = False
        if was and self._disconnected_callback is not None:
            # bleak backends schedule the callback on the loop, never call it inline.
            asyncio.get_running_loop().call_soon(self._disconnected_callback)

    async def pair(self, *args: Any, **kwargs: Any) -> None:
        return None

    async def unpair(self) -> None:
        return None

    def _require(self) -> FakeE4Peripheral:
        if not self._connected or self._peripheral is None:
            raise BleakError("Not connected")
        return self._peripheral

    async def read_gatt_char(
        self, characteristic: BleakGATTCharacteristic, *, use_cached: bool = False, **kwargs: Any
    ) -> bytearray:
        peripheral = self._require()
        if characteristic.uuid == _BLE_CHAR["bat"]:
            return bytearray([peripheral.battery_pct])
        return bytearray()

    async def read_gatt_descriptor(
        self, descriptor: BleakGATTDescriptor, *, use_cached: bool = False, **kwargs: Any
    ) -> bytearray:
        raise BleakError("fake E4: descriptors are not simulated")

    async def write_gatt_char(
        self, characteristic: BleakGATTCharacteristic, data: Any, response: bool
    ) -> None:
        peripheral = self._require()
        if (
            "write" not in characteristic.properties
            and "write-without-response" not in characteristic.properties
        ):
            raise BleakError(f"characteristic {characteristic.uuid} is not writable")
        peripheral._on_write(characteristic.uuid, bytes(data))

    async def write_gatt_descriptor(self, descriptor: BleakGATTDescriptor, data: Any) -> None:
        raise BleakError("fake E4: descriptors are not simulated")

    async def start_notify(
        self, characteristic: BleakGATTCharacteristic, callback: NotifyCallback, **kwargs: Any
    ) -> None:
        peripheral = self._require()
        if "notify" not in characteristic.properties:
            raise BleakError(f"characteristic {characteristic.uuid} does not notify")
        peripheral._callbacks[characteristic.uuid] = callback

    async def stop_notify(self, characteristic: BleakGATTCharacteristic) -> None:
        if self._peripheral is not None:
            self._peripheral._callbacks.pop(characteristic.uuid, None)


class FakeBleScanner(BaseBleakScanner):
    """A bleak backend scanner that "hears" the in-range peripherals of its :class:`FakeBleAir`."""

    air: ClassVar[FakeBleAir]

    def __init__(
        self,
        detection_callback: AdvertisementDataCallback | None,
        service_uuids: list[str] | None,
        scanning_mode: str = "active",
        **kwargs: Any,
    ) -> None:
        super().__init__(detection_callback, service_uuids)
        self._task: asyncio.Task[None] | None = None

    async def start(self) -> None:
        self.seen_devices = {}
        self.air.scans += 1
        self._task = asyncio.get_running_loop().create_task(
            self._advertise(), name="fake-ble-scanner"
        )

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None

    async def _advertise(self) -> None:
        while True:
            for p in self.air.peripherals:
                if not p.in_range or p.client is not None:
                    continue  # a connected E4 stops advertising
                adv = AdvertisementData(
                    local_name=p.name,
                    manufacturer_data={},
                    service_data={},
                    service_uuids=[],
                    tx_power=None,
                    rssi=-60,
                    platform_data=(),
                )
                if not self.is_allowed_uuid(adv.service_uuids):
                    continue
                device = self.create_or_update_device(p.address, p.address, p.name, p, adv)
                self.call_detection_callbacks(device, adv)
            await asyncio.sleep(0.02)


class FakeBleAir:
    """The radio neighbourhood of a fake adapter: which peripherals can be scanned and connected."""

    def __init__(self, peripherals: Sequence[FakeE4Peripheral] = ()) -> None:
        self.peripherals = list(peripherals)
        self.scans = 0
        self.client_backend: type[FakeE4BleClient] = type(
            "FakeE4BleClient", (FakeE4BleClient,), {"air": self}
        )
        self.scanner_backend: type[FakeBleScanner] = type(
            "FakeBleScanner", (FakeBleScanner,), {"air": self}
        )

    def find(self, address: str) -> FakeE4Peripheral | None:
        return next((p for p in self.peripherals if p.address.lower() == address.lower()), None)
