"""The one E4 driver: a facade over a link backend (the streaming server over TCP, or BLE).

bleak's own shape (``BleakClient`` facade, ``BaseBleakClient`` backends): :class:`E4Driver`
owns everything both links share — the reconnect loop, ``DriverStatus`` and the battery, the
plausibility guard, turning decoded packets into ``EdaSamples``/``BvpSamples``/``AccSamples``/
``TempSamples`` events, ``Fault``s for refused packets and counter trouble, the raw capture and
the counters in :attr:`E4Driver.stats`. A link (:class:`E4Link`) only connects, speaks its wire
protocol and hands :class:`Packet`s to the facade. The plugin names ``e4_tcp`` and ``e4_ble``
(:mod:`drivers.e4.tcp`, :mod:`drivers.e4.ble`) bind the facade to a link and its config.
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Protocol

from drivers.e4.capture import Capture, CaptureWriter, read_capture
from drivers.e4.config import E4LinkConfig
from drivers.e4.guard import implausible
from emobot.errors import DeviceUnavailable, QueueFull, UserInputError
from emobot.events import (
    AccSamples,
    BvpSamples,
    DriverStatus,
    EdaSamples,
    Event,
    Fault,
    SamplePacket,
    TempSamples,
)
from emobot.plugin import Component, Context, PluginConfig
from emobot.retry import Backoff

#: the packet event of each stream, and the field(s) its channels go to
PACKET_EVENTS: dict[str, tuple[type[SamplePacket], tuple[str, ...]]] = {
    "gsr": (EdaSamples, ("values_us",)),
    "bvp": (BvpSamples, ("values",)),
    "acc": (AccSamples, ("x_g", "y_g", "z_g")),
    "tmp": (TempSamples, ("values_c",)),
}
_NAMES = {"gsr": "EDA", "bvp": "BVP", "acc": "ACC", "tmp": "temperature", "bat": "battery"}
#: the largest packet an event may hold (``SamplePacket`` fields' max_length)
MAX_SAMPLES = 4096


@dataclass(frozen=True, slots=True)
class Packet:
    """Decoded samples of one stream, in physical units, with their timing.

    ``channels`` has one tuple per channel (ACC: x, y, z in g). ``raw`` is what arrived (hex
    or lines), logged with a refusal.
    """

    stream: str
    channels: tuple[tuple[float, ...], ...]
    rate_hz: float
    t0_ns: int
    device_t0_s: float | None = None
    seq: int | None = None
    gap_before: int = 0
    raw: str = ""


class PacketSink(Protocol):
    """What a link's decoder reports to: the driver live, a collector offline."""

    def on_packet(self, packet: Packet) -> bool: ...

    def on_battery(self, level: float, note: str = "") -> None: ...

    def on_timing(self, stream: str, verdict: str, lost: int = 0, detail: str = "") -> None: ...

    def bad_input(self, what: str, reason: str, raw: str) -> None: ...

    def refuse(self, stream: str, reason: str, raw: str) -> None: ...


class E4Link(Protocol):
    """A link backend: connects, streams until the link is lost, hands packets to the driver."""

    def __init__(self, config: Any, driver: E4Driver, **options: Any) -> None: ...

    def target(self) -> str:
        """What it connects to, for messages ("E4 streaming server 127.0.0.1:28000")."""

    async def session(self, backoff: Backoff) -> None:
        """One connection: set up, ``backoff.reset()``, stream; raise ``DeviceUnavailable``
        when it ends. Cancellation must leave the device free for the next central/client."""


class E4Driver(Component[E4LinkConfig]):
    """Empatica E4 through a link backend (see the module docstring)."""

    Config: ClassVar[type[PluginConfig]] = E4LinkConfig
    Link: ClassVar[type[E4Link]]
    emits: ClassVar[tuple[type[Event], ...]] = (
        EdaSamples,
        BvpSamples,
        AccSamples,
        TempSamples,
        DriverStatus,
        Fault,
    )
    role = "sensor"
    #: a link's name in log event names (``driver.e4.<name>.…``)
    link_name: ClassVar[str] = "link"

    def __init__(self, config: E4LinkConfig, ctx: Context, **link_options: Any) -> None:
        super().__init__(config, ctx)
        assert isinstance(config, E4LinkConfig)
        self.cfg: E4LinkConfig = config
        self.log = ctx.log.bind(driver=ctx.name)
        #: counters for tests, doctor and status pages
        self.stats: dict[str, int] = dict.fromkeys(
            (
                "packets", "samples", "refused", "bad_input", "gaps", "lost_samples", "late",
                "duplicates", "reanchors", "dropped", "connects", "publish_refused",
                "unsolicited", "ignored",
            ),
            0,
        )  # fmt: skip
        self._battery: float | None = None
        self.status_now = ""
        self._refusing: set[str] = set()
        self._faults: dict[str, int] = {}
        self.capture: CaptureWriter | None = None
        self.link: E4Link = self.Link(config, self, **link_options)

    # ------------------------------------------------------------------ lifecycle

    async def run(self) -> None:
        cfg = self.cfg
        if cfg.log_raw_packets and self.capture is None:
            self._open_capture()
        backoff = self.ctx.backoff(cfg.backoff_initial_s, cfg.backoff_max_s)
        self.status("starting", f"connecting to {self.link.target()}")
        try:
            await self._reconnect_forever(backoff)
        finally:
            if self.capture is not None:
                self.capture.close()
                self.capture = None

    async def _reconnect_forever(self, backoff: Backoff) -> None:
        """Run the link's session again after each ``DeviceUnavailable``, waiting out ``backoff``.

        Each retry is reported (``restarting`` with the attempt and delay); after
        ``max_attempts`` consecutive failures (0: never) it reports ``failed`` and raises
        ``DeviceUnavailable``, handing over to the runtime's own restart.
        """
        target = f"{self.ctx.name}: {self.link.target()}"
        while True:
            try:
                await self.link.session(backoff)
            except DeviceUnavailable as err:
                delay = backoff.next_delay()
                if self.cfg.max_attempts and backoff.attempt >= self.cfg.max_attempts:
                    self.status(
                        "failed",
                        f"giving up after {backoff.attempt} attempt(s): {err}",
                        attempt=backoff.attempt,
                    )
                    raise DeviceUnavailable(
                        f"{target}: gave up after {backoff.attempt} attempt(s): {err}"
                    ) from err
                self.log.warning(
                    f"driver.e4.{self.link_name}.reconnect",
                    reason=str(err), attempt=backoff.attempt, delay_s=round(delay, 3),
                )  # fmt: skip
                self.status(
                    "restarting", f"{err}; retrying in {delay:.1f} s", attempt=backoff.attempt
                )
                await self.ctx.clock.sleep(delay)

    def _open_capture(self) -> None:
        """Open a new capture file (never overwriting one); a failure is a Fault, not a crash."""
        base = self._capture_path()
        for n in range(1, 100):
            path = base if n == 1 else base.with_name(f"{base.stem}-{n}{base.suffix}")
            try:
                self.capture = CaptureWriter(
                    path,
                    self.capture_header(),
                    on_error=lambda why: self._fault("e4_capture", f"{self.ctx.name}: {why}"),
                )
            except FileExistsError:
                continue
            except OSError as err:
                self._fault("e4_capture", f"{self.ctx.name}: cannot write the raw capture "
                                          f"{path}: {err.strerror or err}")  # fmt: skip
                return
            self.log.info("driver.e4.capture", path=str(path))
            return
        self._fault("e4_capture", f"{self.ctx.name}: no free capture file name beside {base}")

    def _capture_path(self) -> Path:
        if self.cfg.capture_path:
            return Path(self.cfg.capture_path).expanduser()
        stamp = dt.datetime.fromtimestamp(self.ctx.clock.wall_ns() / 1e9, dt.UTC)
        folder = Path(str(self.ctx.run_info.get("recording_dir", "."))).expanduser()
        return folder / f"e4-{self.ctx.name}-{stamp:%Y%m%dT%H%M%SZ}.capture.jsonl"

    def capture_header(self) -> dict[str, Any]:
        """What a capture must say to be re-decoded offline (plugin name and decode options)."""
        return {"plugin": self.plugin_name, "config": self.cfg.model_dump(mode="json")}

    plugin_name: ClassVar[str] = ""

    # ------------------------------------------------------------------ status

    def status(
        self, status: str, detail: str = "", *, attempt: int = 0, battery: float | None = None
    ) -> None:
        self.status_now = status
        self._publish(
            DriverStatus,
            driver=self.ctx.name,
            status=status,
            detail=detail,
            attempt=attempt,
            battery=battery if battery is not None else self._battery,
        )

    def on_battery(self, level: float, note: str = "") -> None:
        """A battery reading (0-1): reported when it changed by a percent or more."""
        if not math.isfinite(level) or not 0.0 <= level <= 1.0:
            self.bad_input("battery", f"battery level {level} is outside 0-1", "")
            return
        if self._battery is not None and abs(level - self._battery) < 0.01:
            return
        self._battery = level
        suffix = f" ({note})" if note else ""
        if level < self.cfg.low_battery:
            self.status("degraded", f"battery low ({level:.0%}){suffix}", battery=level)
        else:
            self.status("running", f"battery {level:.0%}{suffix}", battery=level)

    # ------------------------------------------------------------------ packets

    def on_packet(self, packet: Packet) -> bool:
        """Guard and publish one packet; False if it was refused."""
        self.stats["packets"] += 1
        reason = implausible(packet.stream, packet.channels, self.cfg.plausible)
        if reason is None and len(packet.channels[0]) > MAX_SAMPLES:
            reason = f"{len(packet.channels[0])} samples exceed the {MAX_SAMPLES} of one event"
        if reason is not None:
            self.refuse(packet.stream, reason, packet.raw)
            return False
        cls, names = PACKET_EVENTS[packet.stream]
        self.stats["samples"] += len(packet.channels[0])
        self._publish(
            cls,
            t0_ns=packet.t0_ns,
            rate_hz=packet.rate_hz,
            device_t0_s=packet.device_t0_s,
            seq=packet.seq,
            gap_before=packet.gap_before,
            **dict(zip(names, packet.channels, strict=True)),
        )
        if packet.stream in self._refusing:
            self._refusing.discard(packet.stream)
            if not self._refusing and self.status_now == "degraded":
                self.status("running", f"{_NAMES[packet.stream]} plausible again")
        return True

    def refuse(self, stream: str, reason: str, raw: str) -> None:
        """An implausible packet: a ``Fault`` (rate-limited), a raw log line, never an event."""
        self.stats["refused"] += 1
        n = self._count_fault(f"implausible_{stream}")
        if n <= 5 or n % 100 == 0:
            self.log.warning(
                "driver.e4.refused", stream=stream, reason=reason, raw=raw[:400], count=n
            )
        if n == 1 or n % 100 == 0:
            self._fault(
                "e4_implausible",
                f"{self.ctx.name}: refused an implausible {_NAMES.get(stream, stream)} packet "
                f"({reason}; {n} so far): {raw[:120]}",
            )
        if stream not in self._refusing:
            self._refusing.add(stream)
            self.status(
                "degraded", f"refusing implausible {_NAMES.get(stream, stream)} data ({reason})"
            )

    def bad_input(self, what: str, reason: str, raw: str) -> None:
        """Input the protocol cannot explain (a malformed line or packet): counted and logged."""
        self.stats["bad_input"] += 1
        n = self.stats["bad_input"]
        if n <= 5 or n % 100 == 0:  # never flood the log with a noisy link
            self.log.warning(
                "driver.e4.bad_input", what=what, reason=reason, raw=raw[:400], count=n
            )

    def on_timing(self, stream: str, verdict: str, lost: int = 0, detail: str = "") -> None:
        """Report a counter gap, a duplicate or a late (reordered) packet of ``stream``."""
        name = _NAMES.get(stream, stream)
        if verdict == "gap":
            self.stats["gaps"] += 1
            self.stats["lost_samples"] += lost
            what = f"{name}: {lost} sample(s) lost{detail}"
            code = "e4_gap"
        elif verdict in ("late", "duplicate"):
            self.stats["late" if verdict == "late" else "duplicates"] += 1
            what = f"{name}: {verdict} packet refused{detail}"
            code = "e4_reordered"
        elif verdict == "resync":
            self.stats["reanchors"] += 1
            what = f"{name}: packet counter jumped; timeline re-synchronised{detail}"
            code = "e4_clock"
        elif verdict == "reanchor":
            self.stats["reanchors"] += 1
            what = f"{name}: device and host clocks drifted apart; sample times re-anchored{detail}"
            code = "e4_clock"
        else:
            return
        n = self._count_fault(f"{code}_{stream}")
        if n <= 5 or n % 100 == 0:
            self.log.warning("driver.e4.timing", stream=stream, verdict=verdict, lost=lost,
                             detail=what, count=n)  # fmt: skip
        if n == 1 or n % 100 == 0:
            self._fault(code, f"{self.ctx.name}: {what} ({n} so far)", severity="warning")

    def _count_fault(self, key: str) -> int:
        n = self._faults.get(key, 0) + 1
        self._faults[key] = n
        return n

    def _fault(self, code: str, message: str, *, severity: str = "error") -> None:
        self._publish(Fault, code=code, message=message, severity=severity, component=self.ctx.name)

    def _publish(self, cls: type[Event], **fields: Any) -> None:
        try:
            self.ctx.emit(cls, **fields)
        except QueueFull:
            # Already reported by the bus as a Fault; a sensor keeps streaming.
            self.stats["publish_refused"] += 1

    # ------------------------------------------------------------------ offline decoding

    @classmethod
    def decode_capture(cls, path: Path, overrides: dict[str, Any]) -> dict[str, Any]:
        """Re-decode a capture offline (``emobot e4 decode``): the options recorded in its
        header, with ``overrides`` (e.g. another layout), through :meth:`decode`.

        Raises:
            UserInputError: the file is not a capture, or the options are refused.
        """
        capture = read_capture(path)
        recorded = capture.header.get("config", {})
        if not isinstance(recorded, dict):
            raise UserInputError(f"{path}:1: the capture header's config is not an object")
        try:
            cfg = cls.Config.model_validate({**recorded, **overrides})
        except ValueError as err:
            raise UserInputError(f"{path}: decode options refused: {err}") from None
        return cls.decode(capture, cfg)

    @classmethod
    def decode(cls, capture: Capture, cfg: Any) -> dict[str, Any]:
        """The link's offline decoding of a capture read back (a summary dict + ``packets``)."""
        raise NotImplementedError(f"{cls.__name__} cannot decode captures")
