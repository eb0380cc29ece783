"""E4 over Empatica's streaming server (TCP): ``E4TcpDriver``, entry point ``e4_tcp``.

The streaming server (Windows, BLED112 dongle) holds the BTLE link to the wristband and
forwards its samples as ASCII lines (format and sources: :mod:`drivers.e4.protocol`). This
link connects to it, lists the connected devices, binds to the configured one (or the first),
subscribes the configured streams, and hands the E4 facade (:mod:`drivers.e4.driver`) packets:
consecutive lines of one stream are grouped into one packet (up to ``group_s`` of samples, cut
at a timestamp gap), with the server's Unix timestamp of the first sample in ``device_t0_s``.
The facade publishes

* ``EdaSamples`` (µS), ``BvpSamples``, ``AccSamples`` (g) and ``TempSamples`` (°C), after the
  plausibility guard (a line outside physical limits is refused with a ``Fault``);
* ``DriverStatus``: ``starting``, ``running`` (also carrying ``battery`` 0-1), ``degraded``
  (BTLE link lost, device turned off, battery low), ``restarting`` (with the attempt and the
  reason) and ``failed``.

IBI/HR and tag lines are parsed and counted but not published: the event set has no type for
them yet.

Reconnects happen **inside** ``run()``: a lost TCP connection, an ``ERR`` answer during setup,
a response timeout, no data for ``stale_after_s``, or a BTLE loss not re-established within
``btle_loss_timeout_s`` each raise :class:`~emobot.errors.DeviceUnavailable` internally; the
driver reports ``restarting``, waits a jittered exponential backoff on the injected clock, then
reconnects and re-subscribes from scratch. A successful setup resets the backoff. After
``max_attempts`` consecutive failures (0 = never give up) it reports ``failed`` and lets
``DeviceUnavailable`` escape ``run()``, handing over to the runtime's restart policy.

TCP segments are reassembled by :class:`~drivers.e4.protocol.LineBuffer`, so a line split
anywhere is never lost or torn; malformed lines are counted (``stats["bad_input"]``) and skipped.
Responses are queued only while a request waits for one (at most ``max_responses``); an
unsolicited ``R …`` line is counted (``stats["unsolicited"]``) and dropped, so a chatty server
cannot grow memory.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any, ClassVar

from pydantic import Field

from drivers.e4 import protocol as p
from drivers.e4.capture import Capture
from drivers.e4.config import E4LinkConfig
from drivers.e4.doctor import check_e4_server
from drivers.e4.driver import E4Driver, Packet, PacketSink
from drivers.e4.guard import implausible
from drivers.e4.offline import decode_tcp_capture
from emobot.checks import Check, DoctorContext
from emobot.errors import DeviceUnavailable
from emobot.plugin import PluginConfig
from emobot.retry import Backoff

_DATA_STREAMS = frozenset({"gsr", "bvp", "acc", "tmp", "ibi"})


class E4TcpConfig(E4LinkConfig):
    """``[drivers.e4]`` with ``plugin = "e4_tcp"``."""

    host: str = "127.0.0.1"
    port: int = Field(default=p.DEFAULT_PORT, ge=1, le=65535)
    #: the wristband's id as the server lists it (e.g. "9ff167"); None binds to the first one
    device_id: str | None = Field(default=None, pattern=r"^\S+$")
    streams: tuple[p.Stream, ...] = ("gsr", "bvp", "acc", "tmp", "bat")
    #: the server runs with "Manual BTLE": discover and connect the device over BTLE first
    manual_btle: bool = False
    #: Manual BTLE: minutes the E4 stays discoverable after an accidental disconnect (0 = forever)
    btle_timeout_min: int | None = Field(default=None, ge=0, le=254)
    connect_timeout_s: float = Field(default=5.0, gt=0, le=600, allow_inf_nan=False)
    response_timeout_s: float = Field(default=5.0, gt=0, le=600, allow_inf_nan=False)
    close_timeout_s: float = Field(
        default=1.0, gt=0, le=600, allow_inf_nan=False,
        description="on stop or reconnect, wait this long for the socket to close",
    )
    #: after "connection lost to device", wait this long for "re-established" before reconnecting
    btle_loss_timeout_s: float = Field(default=30.0, gt=0, le=3600, allow_inf_nan=False)
    backoff_initial_s: float = Field(default=0.5, gt=0, le=600, allow_inf_nan=False)
    #: a packet event holds at most this long a run of one stream's lines (and waits no longer)
    group_s: float = Field(default=0.5, gt=0, le=60, allow_inf_nan=False)
    #: responses held for a waiting request; more are dropped oldest-first
    max_responses: int = Field(default=32, ge=1, le=10_000)


class _Run:
    """Consecutive lines of one stream, becoming one packet."""

    __slots__ = ("channels", "first_ns", "gap_before", "lines", "t_first", "t_last")

    def __init__(self, t: float, values: tuple[float, ...], line: str, now_ns: int, gap: int):
        self.t_first = self.t_last = t
        self.channels: list[list[float]] = [[v] for v in values]
        self.lines = [line]
        self.first_ns = now_ns
        self.gap_before = gap

    def add(self, t: float, values: tuple[float, ...], line: str) -> None:
        self.t_last = t
        for channel, v in zip(self.channels, values, strict=True):
            channel.append(v)
        self.lines.append(line)

    def __len__(self) -> int:
        return len(self.lines)


class LineGrouper:
    """Server data lines → packets: one stream's consecutive samples, cut at gaps and ``group_s``.

    Timestamps come from the server (its first-packet time plus index / rate); a step of more
    than 1.5 sample periods starts a new packet whose ``gap_before`` counts the missing samples,
    a step back (or a repeat) refuses the line as late — unless three in a row do, when the
    earlier timestamp was the odd one and the stream re-synchronises. The device → clock offset
    is taken at
    the session's first line and re-anchored when the two drift apart by over 2 s.
    """

    def __init__(self, cfg: E4TcpConfig, sink: PacketSink, now_ns: Any) -> None:
        self.cfg = cfg
        self.sink = sink
        self.now_ns = now_ns
        self.runs: dict[str, _Run] = {}
        self.last_t: dict[str, float] = {}
        self.late_run: dict[str, int] = {}
        self.offset_ns: int | None = None

    def add(self, stream: str, t: float, values: tuple[float, ...], line: str) -> None:
        rate = p.RATE_HZ[stream]
        reason = implausible(stream, tuple((v,) for v in values), self.cfg.plausible)
        if reason is not None:
            # Refused before its timestamp is used: garbage must not move the timeline either.
            self.sink.refuse(stream, reason, line)
            return
        last = self.last_t.get(stream)
        gap = 0
        if last is not None:
            step = (t - last) * rate
            if step < 0.5:
                late = self.late_run.get(stream, 0) + 1
                self.late_run[stream] = late
                if late < 3:
                    verdict = "late" if step < -0.5 else "duplicate"
                    why = f" (timestamp {t:.6f} after {last:.6f})"
                    self.sink.on_timing(stream, verdict, detail=why)
                    return
                # Three in a row: the earlier timestamp was the odd one; follow the server.
                self.flush(stream)
                self.sink.on_timing(stream, "resync", detail=f" (timestamp {t:.6f})")
                step = 1.0
            if step > 1.5:
                self.flush(stream)
                gap = round(step) - 1
                self.sink.on_timing(stream, "gap", gap, f" (timestamps {last:.3f} → {t:.3f})")
        self.late_run[stream] = 0
        self.last_t[stream] = t
        run = self.runs.get(stream)
        if run is None:
            self.runs[stream] = _Run(t, values, line, self.now_ns(), gap)
        else:
            run.add(t, values, line)
        if len(self.runs[stream]) >= max(1, round(rate * self.cfg.group_s)):
            self.flush(stream)

    def flush(self, stream: str) -> None:
        run = self.runs.pop(stream, None)
        if run is None:
            return
        now = self.now_ns()
        device_ns = round(run.t_first * 1e9)
        last_ns = round(run.t_last * 1e9)
        if self.offset_ns is None:
            self.offset_ns = now - last_ns
        elif abs(last_ns + self.offset_ns - now) > 2e9:
            self.offset_ns = now - last_ns
            self.sink.on_timing(stream, "reanchor")
        self.sink.on_packet(
            Packet(
                stream=stream,
                channels=tuple(tuple(c) for c in run.channels),
                rate_hz=p.RATE_HZ[stream],
                t0_ns=device_ns + self.offset_ns,
                device_t0_s=run.t_first,
                gap_before=run.gap_before,
                raw="\n".join(run.lines),
            )
        )

    def flush_due(self) -> None:
        """Flush the runs that have waited ``group_s`` (a slow stream must not wait for more)."""
        now = self.now_ns()
        wait_ns = self.cfg.group_s * 1e9
        for stream in [s for s, r in self.runs.items() if now - r.first_ns >= wait_ns]:
            self.flush(stream)

    def flush_all(self) -> None:
        for stream in list(self.runs):
            self.flush(stream)


class LineDecoder:
    """Streaming-server lines → parsed messages; samples grouped and guarded, battery reported.

    The one place lines become packets, used live by :class:`TcpLink` and offline by
    ``emobot e4 decode``. :meth:`feed` returns the parsed message (None if it was undecodable)
    so the caller can act on responses and system messages.
    """

    def __init__(self, cfg: E4TcpConfig, sink: PacketSink, now_ns: Callable[[], int]) -> None:
        self.sink = sink
        self.grouper = LineGrouper(cfg, sink, now_ns)

    def feed(self, line: str) -> p.Message | None:
        try:
            message = p.parse_line(line)
        except p.ProtocolError as err:
            self.sink.bad_input("line", str(err), line)
            return None
        match message:
            case p.GsrReading(device_t_s=t, value_us=v):
                self.grouper.add("gsr", t, (v,), line)
            case p.BvpReading(device_t_s=t, value=v):
                self.grouper.add("bvp", t, (v,), line)
            case p.AccReading(device_t_s=t):
                self.grouper.add("acc", t, message.g, line)
            case p.TempReading(device_t_s=t, value_c=v):
                self.grouper.add("tmp", t, (v,), line)
            case p.BatteryReading(level=level):
                self.sink.on_battery(level)
        return message

    def flush_all(self) -> None:
        self.grouper.flush_all()


class TcpLink:
    """The E4 through Empatica's streaming server (see the module docstring)."""

    def __init__(self, config: E4TcpConfig, driver: E4Driver) -> None:
        self.cfg = config
        self.driver = driver
        self.log = driver.log
        self.device_id: str | None = None
        self._responses: deque[p.Response] = deque(maxlen=config.max_responses)
        self._response_ready = asyncio.Event()
        self._waiting = False
        self._last_data_s: float | None = None
        self._lost_since_s: float | None = None
        self.lines = LineDecoder(config, driver, driver.ctx.clock.now_ns)

    def target(self) -> str:
        return f"E4 streaming server {self.cfg.host}:{self.cfg.port}"

    async def session(self, backoff: Backoff) -> None:
        cfg, driver = self.cfg, self.driver
        try:
            async with asyncio.timeout(cfg.connect_timeout_s):
                reader, writer = await asyncio.open_connection(cfg.host, cfg.port)
        except (OSError, TimeoutError) as err:
            raise DeviceUnavailable(
                f"cannot reach the E4 streaming server at {cfg.host}:{cfg.port} "
                f"({str(err) or 'timeout'})"
            ) from err
        driver.stats["connects"] += 1
        self._responses.clear()
        self._lost_since_s = None
        self._last_data_s = None
        self.lines = LineDecoder(cfg, driver, driver.ctx.clock.now_ns)
        name = driver.ctx.name
        read_task = asyncio.create_task(self._read_loop(reader), name=f"driver:{name}:read")
        main_task = asyncio.create_task(
            self._setup_and_watch(writer, backoff), name=f"driver:{name}:watch"
        )
        try:
            done, _ = await asyncio.wait(
                {read_task, main_task}, return_when=asyncio.FIRST_COMPLETED
            )
            for task in done:
                task.result()  # re-raises DeviceUnavailable (or a bug) from either side
            raise DeviceUnavailable("E4 session ended unexpectedly")
        except asyncio.CancelledError:
            # Shutting down: unbind politely so the server frees the device for other clients.
            with contextlib.suppress(Exception):
                writer.write(p.format_command("device_disconnect"))
            raise
        finally:
            for task in (read_task, main_task):
                task.cancel()
            await asyncio.gather(read_task, main_task, return_exceptions=True)
            self.lines.flush_all()
            writer.close()
            with contextlib.suppress(Exception):
                async with asyncio.timeout(self.cfg.close_timeout_s):
                    await writer.wait_closed()

    # ------------------------------------------------------------------ setup and watchdog

    async def _request(
        self, writer: asyncio.StreamWriter, command: str, *args: str, answers: tuple[str, ...] = ()
    ) -> p.Response:
        self._responses.clear()
        self._waiting = True
        try:
            writer.write(p.format_command(command, *args))
            try:
                await writer.drain()
            except OSError as err:
                raise DeviceUnavailable(
                    f"lost the streaming server while sending {command!r}: {err}"
                ) from err
            wanted = answers or (command,)
            try:
                async with asyncio.timeout(self.cfg.response_timeout_s):
                    while True:
                        while not self._responses:
                            self._response_ready.clear()
                            await self._response_ready.wait()
                        response = self._responses.popleft()
                        same = command != "device_subscribe" or response.args[:1] == args[:1]
                        if response.command in wanted and same:
                            return response
                        self.log.info(
                            "driver.e4.unexpected_response",
                            command=response.command,
                            args=list(response.args)[:8],
                        )
            except TimeoutError:
                raise DeviceUnavailable(
                    f"no answer to {' '.join((command, *args))!r} "
                    f"within {self.cfg.response_timeout_s} s"
                ) from None
        finally:
            self._waiting = False
            self._responses.clear()

    async def _setup_and_watch(self, writer: asyncio.StreamWriter, backoff: Backoff) -> None:
        cfg, driver = self.cfg, self.driver
        if cfg.manual_btle:
            await self._connect_btle(writer)
        listed = await self._request(writer, "device_list")
        if not listed.ok:
            raise DeviceUnavailable(f"device_list refused: {listed.reason}")
        ids = [d.device_id for d in listed.devices]
        if not ids:
            raise DeviceUnavailable(
                "no E4 is connected to the streaming server "
                "(wristband on, in range, paired with the dongle?)"
            )
        if cfg.device_id is not None and cfg.device_id not in ids:
            raise DeviceUnavailable(
                f"E4 {cfg.device_id} is not connected to the server (it lists {', '.join(ids)})"
            )
        device_id = cfg.device_id or ids[0]
        bound = await self._request(writer, "device_connect", device_id)
        if not bound.ok:
            raise DeviceUnavailable(f"device_connect {device_id} refused: {bound.reason}")
        self.device_id = device_id
        for stream in cfg.streams:
            answer = await self._request(writer, "device_subscribe", stream, "ON")
            if not answer.ok:
                raise DeviceUnavailable(f"device_subscribe {stream} refused: {answer.reason}")
        backoff.reset()
        self.log.info("driver.e4.connected", device_id=device_id, streams=list(cfg.streams))
        driver.status("running", f"E4 {device_id} streaming {' '.join(cfg.streams)}")
        self._last_data_s = driver.ctx.clock.now_s()
        await self._watch()

    async def _connect_btle(self, writer: asyncio.StreamWriter) -> None:
        cfg = self.cfg
        found = await self._request(
            writer, "device_discover_list", answers=("device_discover_list", "device_list")
        )
        if not found.ok:
            raise DeviceUnavailable(f"device_discover_list refused: {found.reason}")
        candidates = [d for d in found.devices if d.allowed is not False]
        if cfg.device_id is not None:
            candidates = [d for d in candidates if d.device_id == cfg.device_id]
        if not candidates:
            # Perhaps already connected over BTLE (then it is in device_list, not discoverable).
            return
        args = [candidates[0].device_id]
        if cfg.btle_timeout_min is not None:
            args.append(str(cfg.btle_timeout_min))
        answer = await self._request(writer, "device_connect_btle", *args)
        if not answer.ok:
            raise DeviceUnavailable(f"device_connect_btle {args[0]} refused: {answer.reason}")

    async def _watch(self) -> None:
        cfg, clock = self.cfg, self.driver.ctx.clock
        samples_expected = bool(_DATA_STREAMS.intersection(cfg.streams))
        period = min(0.25, cfg.stale_after_s / 4, cfg.btle_loss_timeout_s / 4, cfg.group_s)
        while True:
            await clock.sleep(period)
            self.lines.grouper.flush_due()
            now = clock.now_s()
            if self._lost_since_s is not None:
                if now - self._lost_since_s > cfg.btle_loss_timeout_s:
                    raise DeviceUnavailable(
                        f"E4 {self.device_id} did not come back within {cfg.btle_loss_timeout_s} s"
                    )
            elif (
                samples_expected
                and self._last_data_s is not None
                and now - self._last_data_s > cfg.stale_after_s
            ):
                raise DeviceUnavailable(
                    f"no data from E4 {self.device_id} for {cfg.stale_after_s} s"
                )

    # ------------------------------------------------------------------ reading

    async def _read_loop(self, reader: asyncio.StreamReader) -> None:
        buffer = p.LineBuffer()
        while True:
            try:
                data = await reader.read(65536)
            except OSError as err:
                raise DeviceUnavailable(
                    f"connection to the streaming server failed: {err}"
                ) from err
            if not data:
                raise DeviceUnavailable("the streaming server closed the connection")
            overlong = buffer.overlong
            for line in buffer.feed(data):
                self.on_line(line)
            if buffer.overlong != overlong:
                self.driver.bad_input("line", f"line longer than {buffer.max_line} bytes", "")

    def on_line(self, line: str) -> None:
        """One line from the server: captured, decoded, then responses and system messages."""
        driver = self.driver
        if not line.strip():
            return
        capture = driver.capture
        if capture is not None:
            capture.line(driver.ctx.clock.now_ns(), line)
        message = self.lines.feed(line)
        match message:
            case None | p.BatteryReading():
                pass
            case p.GsrReading() | p.BvpReading() | p.AccReading() | p.TempReading():
                self._last_data_s = driver.ctx.clock.now_s()
            case p.Response():
                if self._waiting:
                    self._responses.append(message)  # bounded: the oldest falls out
                    self._response_ready.set()
                else:
                    driver.stats["unsolicited"] += 1
                    n = driver.stats["unsolicited"]
                    if n <= 5 or n % 1000 == 0:
                        self.log.info("driver.e4.unsolicited_response", line=line[:200], count=n)
            case p.ConnectionLost(device_id=dev) | p.DeviceTurnedOff(device_id=dev):
                what = (
                    "turned off via its button"
                    if isinstance(message, p.DeviceTurnedOff)
                    else "lost its BTLE link"
                )
                self._lost_since_s = driver.ctx.clock.now_s()
                self.lines.flush_all()
                self.log.warning("driver.e4.device_lost", device_id=dev, detail=what)
                driver.status(
                    "degraded", f"E4 {dev} {what}; waiting up to {self.cfg.btle_loss_timeout_s} s"
                )
            case p.ConnectionReestablished(device_id=dev):
                self._lost_since_s = None
                self._last_data_s = driver.ctx.clock.now_s()
                self.log.info("driver.e4.device_back", device_id=dev)
                driver.status("running", f"E4 {dev} re-established")
            case _:
                # IBI, HR, tags: parsed, no event type for them yet.
                driver.stats["ignored"] += 1


class E4TcpDriver(E4Driver):
    """Empatica E4 through the E4 streaming server: the E4 facade bound to :class:`TcpLink`."""

    Config: ClassVar[type[PluginConfig]] = E4TcpConfig
    Link = TcpLink
    link_name = "tcp"
    plugin_name = "e4_tcp"

    @classmethod
    def doctor_checks(cls, doctor: DoctorContext) -> Sequence[Check]:
        """``e4 server <where>``: the streaming server answers ``device_list``."""
        cfg = doctor.config
        if not isinstance(cfg, E4TcpConfig):
            return [doctor.invalid("e4 server")]
        probe = functools.partial(check_e4_server, cfg.host, cfg.port, doctor.timeout_s)
        return [doctor.check("e4 server", f"{cfg.host}:{cfg.port}", probe, device=True)]

    @property
    def device_id(self) -> str | None:
        assert isinstance(self.link, TcpLink)
        return self.link.device_id

    @classmethod
    def decode(cls, capture: Capture, cfg: Any) -> dict[str, Any]:
        """Re-parse a streaming-server capture line by line, as the live link would."""
        return decode_tcp_capture(capture, cfg, LineDecoder)
