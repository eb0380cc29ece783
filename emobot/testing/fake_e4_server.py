"""A fake Empatica E4 streaming server over real TCP on 127.0.0.1, for tests.

:class:`FakeE4Server` is a real asyncio TCP server on 127.0.0.1 (a free port) speaking the E4
streaming-server line protocol as Empatica documents it (developer.empatica.com, "E4 streaming
server > Message Protocol" and "Data Streaming Packets"; the driver's parser cites the same pages
in ``drivers/e4/protocol.py``): ``server_status``, ``device_discover_list``,
``device_connect_btle``,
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
:meth:`~FakeE4Server.send_raw` (any line to every bound client), and unknown commands answered
``R <cmd> ERR unknown command`` (the real server's answer to an unknown command is undocumented;
this is the fake's choice).

The wire format is written out here independently of ``drivers.e4.protocol`` (``emobot`` never
imports ``drivers``), so the tests check the driver's parser against a second implementation.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import random
import socket
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from emobot.testing.fake_e4_signals import RATES_HZ, Waveform, default_waveforms, sample_at

_TOKENS = {"gsr": "E4_Gsr", "bvp": "E4_Bvp", "acc": "E4_Acc", "tmp": "E4_Temperature"}
_STREAMS = ("acc", "bvp", "gsr", "ibi", "tmp", "bat", "tag")
_NOT_CONNECTED = "You are not connected to any device"

_GARBAGE: tuple[bytes, ...] = (
    b"E4_Gsr not-a-number 1.0",
    b"E4_Acc 1700000000.000 1 2",
    b"\xff\xfe\x00garbage\x80",
    b"?? unexpected chatter",
    b"E4_Unknown 1700000000.0 1.0",
    b"R",
)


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

    def send_raw(self, line: str | bytes, device_id: str | None = None) -> None:
        """Send any line (a hostile one, say) to every client bound to a device."""
        device = self._device(device_id)
        for session in self._sessions:
            if session.device is device:
                session.send_line(line)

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
                async with asyncio.timeout(1.0):
                    await writer_task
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
                        value = sample_at(self.waveforms[stream], n, rate)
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
