"""A fake Empatica E4 BLE peripheral behind bleak's real facade, for tests.

:class:`FakeE4Peripheral` simulates the wristband's BLE side and :class:`FakeBleAir` turns one or
more peripherals into backend classes for bleak's seams,
``BleakClient(..., backend=air.client_backend)`` and
``BleakScanner(..., backend=air.scanner_backend)``. The fake builds its GATT database from
bleak's own service/characteristic classes, so the real ``BleakClient`` facade resolves UUIDs,
wraps callbacks and reports disconnects exactly as it does for a platform backend.

Sources of what it sends (the same two public reverse-engineered decoders the driver cites,
written out here independently of ``drivers.e4.ble_packets``; ``emobot`` never imports
``drivers``): ``ismaelwarnants/e4-python-server`` ``main.py`` (Nov 2025) and
``Vatsa0408/Empatica_E4_Wristband`` ``lib/transport/e4_ble_decoder.dart`` with its tests of
captured packets. GATT ids and the start command (``0x01`` + LE uint32 Unix time to ``3e71``)
as both give them; ``0x0A`` stops streaming. After the start command each enabled stream
notifies packed 20-byte packets at the E4's rates, each with its packet counter (cycling
``1..modulus``, 0 skipped):

* EDA: 6 samples, ``eda_layout`` "u24be" (24-bit BE raw with µS = 1e6 / raw) or "u16be_flag"
  (16-bit BE count ≈ (1e6/256) / µS, then 0xAC); byte 18 = 0, counter byte 19 (1..255);
* BVP: 11 samples as 22 signed 7-bit fields MSB-first — even fields the step of the waveform's
  integer level (clamped to ±63), odd fields 0 — counter in the low 6 bits of byte 19 (1..63);
* ACC: 6 int8 (x, y, z) triples in 1/64 g, byte 18 = 0x85, counter byte 19 (1..255);
* TEMP: ``temp_layout`` "u16le_x8" (8 x uint16 LE = round(°C·500), BE uint32 counter in 16..19)
  or "u16le_x4" (12 bytes: 4 x uint16 LE = round((°C + 275.54) / 0.02), then 4 zero bytes);
* battery (``3eb3``): 14 x 10-bit fields of ``battery_counts`` MSB-first, pad nibble 0, BE
  uint16 counter in bytes 18..19, every ``battery_period_s`` and on read.

Faults: out of range (:meth:`~FakeE4Peripheral.leave`), refused connects, dropped links,
:meth:`~FakeE4Peripheral.skip_packets` (packets lost on the air: the counter moves on),
:meth:`~FakeE4Peripheral.reorder_next` (the next two packets of a stream swapped),
:meth:`~FakeE4Peripheral.inject` (any payload on a stream's characteristic).
"""

from __future__ import annotations

import asyncio
import contextlib
import struct
from collections.abc import Sequence
from typing import Any, ClassVar

from bleak.backends.characteristic import BleakGATTCharacteristic
from bleak.backends.client import BaseBleakClient, NotifyCallback
from bleak.backends.descriptor import BleakGATTDescriptor
from bleak.backends.device import BLEDevice
from bleak.backends.scanner import AdvertisementData, AdvertisementDataCallback, BaseBleakScanner
from bleak.backends.service import BleakGATTService, BleakGATTServiceCollection
from bleak.exc import BleakDeviceNotFoundError, BleakError

from emobot.testing.fake_e4_signals import RATES_HZ, Waveform, default_waveforms, sample_at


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
_MODULUS = {"gsr": 255, "acc": 255, "bvp": 63, "tmp": 2**32}


# --------------------------------------------------------------------------- packet encoders


def eda_packet(values_us: Sequence[float], counter: int, layout: str = "u24be") -> bytes:
    """Six EDA samples (µS) as the sources decode them (see the module docstring)."""
    out = bytearray()
    for us in values_us:
        if layout == "u24be":
            raw = max(1, min(0xFFFFFF, round(1e6 / us))) if us > 0 else 0
            out += raw.to_bytes(3, "big")
        else:
            raw = max(1, min(0xFFFF, round(1e6 / 256 / us))) if us > 0 else 0
            out += raw.to_bytes(2, "big") + b"\xac"
    return bytes(out) + bytes([0, counter & 0xFF])


def pack_7bit(fields: Sequence[int], counter: int) -> bytes:
    """22 signed 7-bit fields MSB-first in 154 bits, then the 6-bit counter (BVP)."""
    bits = 0
    for f in fields:
        bits = (bits << 7) | (f & 0x7F)
    bits = (bits << 6) | (counter & 0x3F)
    return bits.to_bytes(20, "big")


def acc_packet(triples: Sequence[Sequence[int]], counter: int) -> bytes:
    """Six (x, y, z) int8 triples (1/64 g), byte 18 = 0x85, the counter."""
    flat = [max(-128, min(127, round(v))) for xyz in triples for v in xyz]
    return struct.pack(">18b", *flat) + bytes([0x85, counter & 0xFF])


def temp_packet(values_c: Sequence[float], counter: int, layout: str = "u16le_x8") -> bytes:
    """Skin temperatures (°C) in one of the two published layouts."""
    if layout == "u16le_x8":
        raw = [max(0, min(0xFFFF, round(c * 500))) for c in values_c]
        return struct.pack("<8H", *raw) + counter.to_bytes(4, "big")
    raw = [max(0, min(0xFFFF, round((c + 276.0 - 0.46) / 0.02))) for c in values_c]
    return struct.pack("<4H", *raw) + bytes(4)


def battery_packet(counts: int, counter: int) -> bytes:
    """14 equal 10-bit battery fields MSB-first, a zero pad nibble, a BE uint16 counter."""
    bits = 0
    for _ in range(14):
        bits = (bits << 10) | (counts & 0x3FF)
    return (bits << 4).to_bytes(18, "big") + (counter & 0xFFFF).to_bytes(2, "big")


def _next_counter(counter: int, stream: str) -> int:
    """Counters cycle 1..modulus and skip 0."""
    return counter % _MODULUS[stream] + 1


class FakeE4Peripheral:
    """The wristband's BLE side: advertises, accepts one connection, notifies once started."""

    PER_PACKET: ClassVar[dict[str, int]] = {"gsr": 6, "bvp": 11, "acc": 6, "tmp": 8}

    def __init__(
        self,
        address: str = "00:07:80:E4:00:01",
        name: str = "Empatica E4",
        *,
        waveforms: dict[str, Waveform] | None = None,
        eda_layout: str = "u24be",
        temp_layout: str = "u16le_x8",
        battery_counts: int = 990,
        battery_period_s: float = 10.0,
        max_mtu: int = 247,
        tick_s: float = 1 / 64,
    ) -> None:
        self.address = address
        self.name = name
        self.waveforms = {**default_waveforms(), **(waveforms or {})}
        self.eda_layout = eda_layout
        self.temp_layout = temp_layout
        self.battery_counts = battery_counts
        self.battery_period_s = battery_period_s
        self.max_mtu = max_mtu
        self.tick_s = tick_s
        # fault switches
        self.in_range = True
        self.refuse_connects = 0
        self._skip: dict[str, int] = {}
        self._reorder: set[str] = set()
        self._held: dict[str, bytes] = {}
        # observation
        self.connects = 0
        self.start_commands: list[int] = []
        self.stop_commands = 0
        self.mtu_requests: list[int] = []
        self.writes: list[tuple[str, bytes]] = []
        self.packets_sent: dict[str, int] = {}
        self.client: FakeE4BleClient | None = None
        self._callbacks: dict[str, NotifyCallback] = {}
        self._stream_task: asyncio.Task[None] | None = None
        self._battery_counter = 0

    def per_packet(self, stream: str) -> int:
        return 4 if stream == "tmp" and self.temp_layout == "u16le_x4" else self.PER_PACKET[stream]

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

    def skip_packets(self, stream: str, n: int) -> None:
        """The next ``n`` packets of ``stream`` are lost on the air (their counters are used)."""
        self._skip[stream] = self._skip.get(stream, 0) + n

    def reorder_next(self, stream: str) -> None:
        """The next two packets of ``stream`` arrive swapped."""
        self._reorder.add(stream)

    def inject(self, stream: str, payload: bytes) -> None:
        """Notify any payload on ``stream``'s characteristic (a corrupt or foreign packet)."""
        self._notify(stream, payload)

    # -- called by the fake client

    def _attach(self, client: FakeE4BleClient) -> None:
        self.connects += 1
        self.client = client
        self._callbacks.clear()
        self._battery_counter = 0

    def _stop(self) -> None:
        if self._stream_task is not None:
            self._stream_task.cancel()
            self._stream_task = None
        self.client = None
        self._callbacks.clear()

    def _on_write(self, uuid: str, data: bytes) -> None:
        self.writes.append((uuid, data))
        if uuid != _COMMAND_CHAR:
            return
        if len(data) == 5 and data[0] == 0x01:
            self.start_commands.append(struct.unpack_from("<I", data, 1)[0])
            if self._stream_task is None:
                self._stream_task = asyncio.get_running_loop().create_task(
                    self._stream(), name=f"fake-e4-ble:{self.address}"
                )
        elif data == b"\x0a":
            self.stop_commands += 1
            if self._stream_task is not None:
                self._stream_task.cancel()
                self._stream_task = None

    def battery_packet(self) -> bytes:
        self._battery_counter += 1
        return battery_packet(self.battery_counts, self._battery_counter)

    def _notify(self, stream: str, payload: bytes) -> None:
        callback = self._callbacks.get(_BLE_CHAR[stream])
        if callback is not None:
            self.packets_sent[stream] = self.packets_sent.get(stream, 0) + 1
            callback(bytearray(payload))

    def _send(self, stream: str, payload: bytes) -> None:
        if self._skip.get(stream):
            self._skip[stream] -= 1
            return
        if stream in self._held:
            held = self._held.pop(stream)
            self._notify(stream, payload)
            self._notify(stream, held)
            return
        if stream in self._reorder:
            self._reorder.discard(stream)
            self._held[stream] = payload
            return
        self._notify(stream, payload)

    def _packet(self, stream: str, first: int, counter: int) -> bytes:
        rate, n = RATES_HZ[stream], self.per_packet(stream)
        values = [sample_at(self.waveforms[stream], first + i, rate) for i in range(n)]
        if stream == "gsr":
            return eda_packet(values, counter, self.eda_layout)
        if stream == "acc":
            return acc_packet(values, counter)
        if stream == "tmp":
            return temp_packet(values, counter, self.temp_layout)
        # BVP: the step of the integer level from the previous sample, clamped to 7 bits
        prev = round(sample_at(self.waveforms[stream], first - 1, rate)) if first else 0
        fields = []
        for v in values:
            level = round(v)
            fields += [max(-64, min(63, level - prev)), 0]
            prev = level
        return pack_7bit(fields, counter)

    async def _stream(self) -> None:
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        sent = dict.fromkeys(RATES_HZ, 0)
        counters = dict.fromkeys(RATES_HZ, 0)
        next_battery = self.battery_period_s
        while True:
            now = loop.time() - t0
            for stream, rate in RATES_HZ.items():
                per = self.per_packet(stream)
                # a packet leaves as soon as its last sample is taken
                while (sent[stream] + per - 1) / rate <= now + 1e-9:
                    counters[stream] = _next_counter(counters[stream], stream)
                    payload = self._packet(stream, sent[stream], counters[stream])
                    sent[stream] += per
                    self._send(stream, payload)
            if now >= next_battery:
                self._notify("bat", self.battery_packet())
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
        self._mtu = 23

    @property
    def name(self) -> str:
        return self._peripheral.name if self._peripheral else self.address

    @property
    def mtu_size(self) -> int:
        return self._mtu

    async def request_mtu(self, mtu: int) -> int:
        """The optional MTU request the driver makes where a backend offers one."""
        peripheral = self._require()
        peripheral.mtu_requests.append(mtu)
        self._mtu = max(23, min(mtu, peripheral.max_mtu))
        return self._mtu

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
                # bleak types ``obj`` as its backends' native object; a fake has none (None)
                char = BleakGATTCharacteristic(
                    None, handle, char_uuid, props, lambda: 20, service  # type: ignore[arg-type]
                )
                collection.add_characteristic(char)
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
            return bytearray(peripheral.battery_packet())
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
