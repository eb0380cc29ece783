"""The E4 over Bluetooth LE with bleak: the BLE link and ``E4BleDriver`` (entry point ``e4_ble``).

What is verified and what is not
--------------------------------
* **Verified here (against a fake peripheral behind bleak's real facade)**: the link's state
  machine — scan by address or advertised-name prefix, connect, ask for a 247-byte MTU where the
  backend can, enable notifications, send the start command, notifications → bounded queue →
  decoded packets → events, the stop command before disconnecting, unsolicited disconnect →
  ``restarting`` with jittered exponential backoff → rescan/reconnect, give up after
  ``max_attempts`` with ``failed``, battery and health as ``DriverStatus``.
* **From public reverse engineering** (sources and layouts: :mod:`drivers.e4.ble_packets`): the
  GATT ids, the start command, the 20-byte packet layouts with their packet counters. Where the
  sources disagree (EDA, temperature, the BVP fields) the configuration selects the reading;
  both are **to be confirmed on a device**, which a capture (``log_raw_packets = true``) and
  ``emobot e4 decode FILE`` settle offline.

Sample times come from the packet counters (:mod:`drivers.e4.timing`): a lost notification
leaves a gap (``gap_before`` in the next event, a ``Fault``), a duplicate or late packet is
refused and reported; ``device_t0_s`` is the start command's Unix time plus the counter-based
offset. A packet the decoders cannot explain is counted and logged with its hex; a decoded
packet outside physical limits is refused with a ``Fault`` (:mod:`drivers.e4.guard`).

MTU (:func:`mtu_plan`, read from bleak 3.1's backends): bleak has no public call to ask for an
MTU, so the driver cannot ask the E4 for 247 on any real backend; what happens per backend is:

* **BlueZ** (Linux): BlueZ itself sends the ATT Exchange MTU request at connect (its default
  offer is 517), so the link gets the largest MTU both sides allow. bleak learns the value only
  through its private ``_acquire_mtu()`` (D-Bus ``AcquireWrite``, or ``AcquireNotify`` when no
  characteristic is write-without-response, which would take a notify characteristic away from
  ``start_notify``); the driver does not call it and logs the MTU as unknown (``mtu = None``)
  instead of bleak's placeholder 23.
* **Android** (python-for-android): bleak's backend calls ``requestMtu(517)`` at connect;
  ``mtu_size`` is the negotiated value, logged.
* **CoreBluetooth** (macOS) and **WinRT** (Windows): the OS negotiates; ``mtu_size`` reports it
  (``maximumWriteValueLength`` + 3, ``GattSession.MaxPduSize``), logged.
* A backend that offers ``request_mtu(n)`` (the fake peripheral of the tests does) is asked for
  ``mtu`` (247).

A 20-byte notification fits the minimum MTU of 23, so nothing depends on the MTU.

The E4 is one-central-at-a-time: while the E4 streaming server, E4 realtime app or a phone
holds it, it neither advertises nor accepts this driver.

Notification callbacks may arrive on another thread with some backends; they only enqueue
(thread-safely, stamped with the arrival time on the loop), and the loop side decodes and
publishes. The queue drops its oldest packet when full (``stats["dropped"]``).
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import itertools
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Final

from bleak import BleakClient, BleakScanner
from bleak.backends.client import BaseBleakClient
from bleak.backends.device import BLEDevice
from bleak.backends.scanner import AdvertisementData, BaseBleakScanner
from bleak.exc import BleakError
from pydantic import Field, model_validator

from drivers.e4 import ble_packets as b
from drivers.e4.capture import Capture
from drivers.e4.config import E4LinkConfig
from drivers.e4.doctor import check_ble
from drivers.e4.driver import E4Driver, Packet, PacketSink
from drivers.e4.guard import implausible
from drivers.e4.offline import decode_ble_capture
from drivers.e4.protocol import RATE_HZ, ProtocolError
from drivers.e4.timing import PacketCounter, StreamClock
from emobot.checks import Check, DoctorContext
from emobot.errors import DeviceUnavailable
from emobot.plugin import PluginConfig
from emobot.retry import Backoff

_LINK_LOST: Final = object()


@dataclass(frozen=True)
class MtuPlan:
    """What the link does about the ATT MTU on one bleak backend (module docstring)."""

    #: call the backend's ``request_mtu(n)``
    request: bool
    #: read ``mtu_size`` afterwards (False where it would only be a placeholder)
    read: bool
    #: who negotiates the MTU on this backend, for the log
    how: str


def mtu_plan(backend: object) -> MtuPlan:
    """The MTU handling for a bleak client backend, decided by what the backend offers."""
    if callable(getattr(backend, "request_mtu", None)):
        return MtuPlan(True, True, "backend request_mtu(n)")
    name = type(backend).__name__
    if "BlueZ" in name:
        # ``_mtu_size`` is set only by the private ``_acquire_mtu()``; without it ``mtu_size``
        # warns and returns 23 whatever BlueZ negotiated.
        known = getattr(backend, "_mtu_size", None) is not None
        return MtuPlan(False, known, "BlueZ exchanges the MTU at connect (offers 517)")
    if "Android" in name:
        return MtuPlan(False, True, "bleak's Android backend requests 517 at connect")
    if "CoreBluetooth" in name:
        return MtuPlan(False, True, "CoreBluetooth negotiates it")
    if "WinRT" in name:
        return MtuPlan(False, True, "Windows negotiates it (GattSession.MaxPduSize)")
    return MtuPlan(False, False, f"left to the Bluetooth stack ({name})")


class E4BleConfig(E4LinkConfig):
    """``[drivers.e4]`` with ``plugin = "e4_ble"``."""

    #: Bluetooth address (a CoreBluetooth UUID on macOS); None: scan by ``name``
    address: str | None = None
    #: advertised-name prefix to scan for when no address is given
    name: str = Field(default="Empatica E4", min_length=1)
    streams: tuple[b.BleStream, ...] = ("gsr", "bvp", "acc", "tmp", "bat")
    #: BlueZ adapter, e.g. "hci1" (None: the default one)
    adapter: str | None = None
    scan_timeout_s: float = Field(default=10.0, gt=0, le=600, allow_inf_nan=False)
    connect_timeout_s: float = Field(default=20.0, gt=0, le=600, allow_inf_nan=False)
    stop_command_timeout_s: float = Field(
        default=2.0, gt=0, le=600, allow_inf_nan=False,
        description="on stop, wait this long for the band to acknowledge the stop command",
    )
    disconnect_timeout_s: float = Field(
        default=5.0, gt=0, le=600, allow_inf_nan=False,
        description="on stop, wait this long for the BLE disconnect",
    )
    #: write the start-streaming command after enabling notifications
    send_start_command: bool = True
    #: write the stop command (0x0A) before disconnecting
    send_stop_command: bool = True
    #: ATT MTU to ask for where the backend can (see the module docstring)
    mtu: int = Field(default=b.MTU_REQUEST, ge=23, le=517)
    #: EDA layout: "u24be" (24-bit BE, [W]) or "u16be_flag" (16-bit BE + 0xAC, [V]); to be
    #: confirmed on a device
    eda_layout: b.EdaLayout = "u24be"
    #: raw → µS: "reciprocal" (numerator / raw) or "linear" (raw · gain + offset)
    eda_conversion: b.EdaConversionName = "reciprocal"
    #: the reciprocal's numerator (None: 1e6 for u24be, 1e6/256 for u16be_flag)
    eda_numerator: float | None = Field(default=None, gt=0, le=1e12, allow_inf_nan=False)
    eda_gain: float = Field(default=1.0, ge=-1e6, le=1e6, allow_inf_nan=False)
    eda_offset: float = Field(default=0.0, ge=-1e3, le=1e3, allow_inf_nan=False)
    #: temperature layout: "u16le_x8" (20 bytes, raw/500, [V]) or "u16le_x4" (12 bytes, [W])
    temp_layout: b.TempLayout = "u16le_x8"
    #: added to every decoded temperature (thermometer calibration)
    temp_offset_c: float = Field(default=0.0, ge=-10, le=10)
    #: BVP even fields as "delta" (running level, [V]) or "level"
    bvp_reading: b.BvpReading = "delta"
    #: battery counts → charge, descending (counts, fraction) pairs; PROVISIONAL default
    battery_curve: tuple[tuple[int, float], ...] = b.DEFAULT_BATTERY_CURVE
    queue_size: int = Field(default=2048, ge=16, le=1_000_000)

    @model_validator(mode="after")
    def _curve(self) -> E4BleConfig:
        curve = self.battery_curve
        if len(curve) < 2 or any(
            hi[0] <= lo[0] or hi[1] < lo[1] for hi, lo in itertools.pairwise(curve)
        ):
            raise ValueError("battery_curve needs ≥ 2 (counts, fraction) pairs, counts descending")
        if any(not 0 <= f <= 1 for _, f in curve):
            raise ValueError("battery_curve fractions must lie in 0-1")
        return self


class _StreamState:
    """Per-stream decoding state of one connection: counter unwrapping, timeline, BVP level."""

    __slots__ = ("clock", "counter", "level", "n", "rate")

    def __init__(self, stream: str, cfg: E4BleConfig) -> None:
        self.rate = RATE_HZ[stream]
        self.n = b.samples_per_packet(stream, cfg.temp_layout)
        modulus = {
            "gsr": b.EDA_COUNTER_MODULUS,
            "bvp": b.BVP_COUNTER_MODULUS,
            "acc": b.ACC_COUNTER_MODULUS,
            "tmp": b.TEMP_COUNTER_MODULUS if cfg.temp_layout == "u16le_x8" else None,
        }[stream]
        self.counter = PacketCounter(modulus, self.n / self.rate)
        self.clock = StreamClock(self.rate, self.n)
        self.level = b.BvpLevel(cfg.bvp_reading)


class BleDecoder:
    """Notifications → :class:`Packet`s under one configuration (used live and offline).

    ``sink`` is the driver (or the offline decoder's collector): it receives packets, timing
    reports and undecodable input.
    """

    def __init__(self, cfg: E4BleConfig, sink: PacketSink) -> None:
        self.cfg = cfg
        self.sink = sink
        self.to_us = b.eda_converter(
            cfg.eda_conversion, cfg.eda_layout, numerator=cfg.eda_numerator,
            gain=cfg.eda_gain, offset=cfg.eda_offset,
        )  # fmt: skip
        self.start_unix_s = 0.0
        self.start_ns = 0
        self.streams: dict[str, _StreamState] = {}

    def reset(self, start_unix_s: float, start_ns: int) -> None:
        """A new connection: counters, timelines and the BVP level start afresh."""
        self.start_unix_s = start_unix_s
        self.start_ns = start_ns
        self.streams = {s: _StreamState(s, self.cfg) for s in RATE_HZ}

    def channels(self, raw: b.RawPacket) -> tuple[tuple[float, ...], ...]:
        cfg = self.cfg
        if raw.stream == "gsr":
            return (tuple(self.to_us(v) for v in raw.channels[0]),)
        if raw.stream == "tmp":
            off = cfg.temp_offset_c
            return (tuple(b.temp_celsius(v, cfg.temp_layout) + off for v in raw.channels[0]),)
        if raw.stream == "acc":
            return tuple(tuple(b.acc_g(v) for v in axis) for axis in raw.channels)
        return (self.streams["bvp"].level(raw.channels[0]),)

    def decode(self, stream: str, data: bytes) -> b.RawPacket:
        cfg = self.cfg
        match stream:
            case "gsr":
                return b.decode_eda(data, cfg.eda_layout)
            case "bvp":
                return b.decode_bvp(data)
            case "acc":
                return b.decode_acc(data)
            case "tmp":
                return b.decode_temp(data, cfg.temp_layout)
        raise ProtocolError(f"no decoder for stream {stream!r}")

    def feed(self, stream: str, data: bytes, arrival_ns: int) -> None:
        """One notification: battery, or decoded, timed and handed to the sink."""
        sink = self.sink
        try:
            if stream == "bat":
                battery = b.decode_battery(data)
                level = b.battery_fraction(battery.counts, self.cfg.battery_curve)
                sink.on_battery(level, f"{battery.counts} counts, provisional scale")
                return
            raw = self.decode(stream, data)
        except ProtocolError as err:
            sink.bad_input(f"{stream} packet", str(err), data.hex())
            return
        state = self.streams[stream]
        # BVP levels integrate steps: computed only for a packet that is kept (below)
        channels = None if stream == "bvp" else self.channels(raw)
        reason = None if channels is None else implausible(stream, channels, self.cfg.plausible)
        if reason is not None:
            # Refused before its counter is read: garbage must not move the timeline either.
            sink.refuse(stream, reason, data.hex())
            return
        step = state.counter.step(raw.counter, arrival_ns / 1e9)
        if step.verdict in ("late", "duplicate"):
            sink.on_timing(stream, step.verdict, detail=f" (counter {raw.counter})")
            return
        if step.verdict == "resync":
            sink.on_timing(stream, "resync", detail=f" (counter {raw.counter})")
        if step.verdict == "gap":
            sink.on_timing(
                stream, "gap", step.lost * state.n, f" (packet counter gap, now {raw.counter})"
            )
        if channels is None:
            channels = self.channels(raw)
        t0_ns, reanchored = state.clock.t0_ns(step.index, arrival_ns)
        if reanchored:
            sink.on_timing(stream, "reanchor")
        sink.on_packet(
            Packet(
                stream=stream,
                channels=channels,
                rate_hz=state.rate,
                t0_ns=t0_ns,
                device_t0_s=self.start_unix_s + (t0_ns - self.start_ns) / 1e9,
                seq=step.index,
                gap_before=step.lost * state.n,
                raw=data.hex(),
            )
        )


class BleLink:
    """The E4 over bleak (see the module docstring).

    ``client_backend`` and ``scanner_backend`` are bleak's own seams
    (``BleakClient(..., backend=...)``, ``BleakScanner(..., backend=...)``); the runtime leaves
    them None (the platform's backend), tests pass ``emobot.testing.fake_e4_ble.FakeBleAir`` ones.
    """

    def __init__(
        self,
        config: E4BleConfig,
        driver: E4Driver,
        *,
        client_backend: type[BaseBleakClient] | None = None,
        scanner_backend: type[BaseBleakScanner] | None = None,
    ) -> None:
        self.cfg = config
        self.driver = driver
        self.log = driver.log
        self._client_backend = client_backend
        self._scanner_backend = scanner_backend
        self.address: str | None = None
        self.mtu: int | None = None
        self.decoder = BleDecoder(config, driver)
        self._queue: asyncio.Queue[Any] = asyncio.Queue()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._loop_thread = 0
        self._client: BleakClient | None = None

    def target(self) -> str:
        cfg = self.cfg
        return f"E4 at {cfg.address}" if cfg.address else f"an E4 advertising as {cfg.name!r}"

    def _bleak_kwargs(self) -> dict[str, Any]:
        return {"bluez": {"adapter": self.cfg.adapter}} if self.cfg.adapter else {}

    async def _find(self) -> BLEDevice:
        cfg = self.cfg
        kwargs: dict[str, Any] = self._bleak_kwargs()
        if self._scanner_backend is not None:
            kwargs["backend"] = self._scanner_backend
        try:
            if cfg.address:
                device = await BleakScanner.find_device_by_address(
                    cfg.address, timeout=cfg.scan_timeout_s, **kwargs
                )
            else:

                def wanted(dev: BLEDevice, adv: AdvertisementData) -> bool:
                    return (adv.local_name or dev.name or "").startswith(cfg.name)

                device = await BleakScanner.find_device_by_filter(
                    wanted, timeout=cfg.scan_timeout_s, **kwargs
                )
        except (BleakError, OSError) as err:
            raise DeviceUnavailable(
                f"Bluetooth scan failed ({err}); is the adapter present and powered?"
            ) from err
        if device is None:
            raise DeviceUnavailable(
                f"found no {self.target()} within {cfg.scan_timeout_s} s "
                "(wristband on, in range, not held by the streaming server or a phone?)"
            )
        return device

    async def session(self, backoff: Backoff) -> None:
        cfg, driver = self.cfg, self.driver
        self._loop = asyncio.get_running_loop()
        self._loop_thread = threading.get_ident()
        device = await self._find()
        kwargs: dict[str, Any] = self._bleak_kwargs()
        if self._client_backend is not None:
            kwargs["backend"] = self._client_backend
        client = BleakClient(
            device,
            disconnected_callback=self._on_disconnected,
            timeout=cfg.connect_timeout_s,
            **kwargs,
        )
        self._client = client
        self._queue = asyncio.Queue(maxsize=cfg.queue_size)
        started = False
        try:
            try:
                async with asyncio.timeout(cfg.connect_timeout_s):
                    await client.connect()
                driver.stats["connects"] += 1
                self.address = client.address
                await self._request_mtu(client)
                for stream in cfg.streams:
                    await client.start_notify(
                        b.BLE_STREAM_CHARS[stream], functools.partial(self._on_notify, stream)
                    )
                if "bat" in cfg.streams:
                    with contextlib.suppress(BleakError):
                        data = bytes(await client.read_gatt_char(b.BATTERY_CHAR_UUID))
                        self.decoder.feed("bat", data, driver.ctx.clock.now_ns())
                start_unix_s = driver.ctx.clock.wall_ns() // 1_000_000_000
                start_ns = driver.ctx.clock.now_ns()
                self.decoder.reset(float(start_unix_s), start_ns)
                if driver.capture is not None:
                    driver.capture.event(start_ns, "start", start_unix_s=start_unix_s)
                if cfg.send_start_command:
                    await client.write_gatt_char(
                        b.COMMAND_CHAR_UUID, b.start_command(start_unix_s), response=True
                    )
                    started = True
            except (BleakError, OSError, TimeoutError) as err:
                raise DeviceUnavailable(
                    f"E4 {device.address}: setup failed: {str(err) or type(err).__name__}"
                ) from err
            backoff.reset()
            self.log.info(
                "driver.e4.ble.connected", address=device.address, streams=list(cfg.streams),
                mtu=self.mtu,
            )  # fmt: skip
            driver.status("running", f"E4 {device.address} streaming {' '.join(cfg.streams)}")
            await self._consume(device.address)
        finally:
            self._client = None
            if started and cfg.send_stop_command and client.is_connected:
                stop = client.write_gatt_char(b.COMMAND_CHAR_UUID, b.stop_command(), response=True)
                with contextlib.suppress(Exception):
                    async with asyncio.timeout(cfg.stop_command_timeout_s):
                        await stop
            with contextlib.suppress(Exception):
                async with asyncio.timeout(cfg.disconnect_timeout_s):
                    await client.disconnect()

    async def _request_mtu(self, client: BleakClient) -> None:
        """Ask for ``cfg.mtu`` where the backend can; note what was negotiated.

        See :func:`mtu_plan`.
        """
        # BleakClient keeps its backend in ``_backend``.
        backend = getattr(client, "_backend", None)
        plan = mtu_plan(backend)
        if plan.request:
            with contextlib.suppress(BleakError, OSError, TimeoutError, NotImplementedError):
                request = backend.request_mtu  # type: ignore[union-attr]  # plan: it has one
                async with asyncio.timeout(5.0):
                    await request(self.cfg.mtu)
        self.mtu = None
        if plan.read:
            with contextlib.suppress(Exception):
                self.mtu = int(client.mtu_size)
        self.log.info("driver.e4.ble.mtu", mtu=self.mtu, how=plan.how)

    async def _consume(self, address: str) -> None:
        while True:
            try:
                # asyncio.timeout, not wait_for: on 3.11 wait_for returns the item and loses a
                # cancel that lands in the same loop pass as a notification (bpo-42130).
                async with asyncio.timeout(self.cfg.stale_after_s):
                    item = await self._queue.get()
            except TimeoutError:
                raise DeviceUnavailable(
                    f"E4 {address}: connected but no notification for {self.cfg.stale_after_s} s "
                    "(start command or packet layout may differ on this firmware)"
                ) from None
            if item is _LINK_LOST:
                raise DeviceUnavailable(f"BLE link to E4 {address} lost")
            stream, data, arrival_ns = item
            capture = self.driver.capture
            if capture is not None:
                capture.packet(arrival_ns, stream, data)
            self.decoder.feed(stream, data, arrival_ns)

    # ------------------------------------------------------------------ callbacks (any thread)

    def _on_disconnected(self, client: BleakClient) -> None:
        if client is self._client:  # a stale callback from an earlier connection is ignored
            self._enqueue(_LINK_LOST)

    def _on_notify(self, stream: str, _char: Any, data: bytearray) -> None:
        self._enqueue((stream, bytes(data)))

    def _enqueue(self, item: Any) -> None:
        if self._loop is None:
            return
        if threading.get_ident() == self._loop_thread:
            self._put(item)
        else:
            self._loop.call_soon_threadsafe(self._put, item)

    def _put(self, item: Any) -> None:
        if item is not _LINK_LOST:
            item = (*item, self.driver.ctx.clock.now_ns())  # arrival time, on the loop
        queue = self._queue
        if queue.full():
            # Drop the oldest packet: stale samples are worth less than the link-lost signal.
            with contextlib.suppress(asyncio.QueueEmpty):
                queue.get_nowait()
            self.driver.stats["dropped"] += 1
        queue.put_nowait(item)


class E4BleDriver(E4Driver):
    """Empatica E4 over BLE: the E4 facade bound to :class:`BleLink`."""

    Config: ClassVar[type[PluginConfig]] = E4BleConfig
    Link = BleLink
    link_name = "ble"
    plugin_name = "e4_ble"

    @classmethod
    def doctor_checks(cls, doctor: DoctorContext) -> Sequence[Check]:
        """``ble <where>``: a scan (bounded by the doctor's timeout) finds this E4."""
        cfg = doctor.config
        if not isinstance(cfg, E4BleConfig):
            return [doctor.invalid("ble")]
        scan_s = min(cfg.scan_timeout_s, doctor.timeout_s)
        probe = functools.partial(
            check_ble, address=cfg.address, name=cfg.name, adapter=cfg.adapter, scan_s=scan_s,
            backend=doctor.options.get("ble_backend"),
        )  # fmt: skip
        return [doctor.check("ble", cfg.address or f"{cfg.name!r}*", probe, device=True)]

    @property
    def address(self) -> str | None:
        assert isinstance(self.link, BleLink)
        return self.link.address

    @classmethod
    def decode(cls, capture: Capture, cfg: Any) -> dict[str, Any]:
        """Re-decode a BLE capture's notifications with ``cfg``'s layouts."""
        return decode_ble_capture(capture, cfg, BleDecoder)
