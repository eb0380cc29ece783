"""Offline re-decoding of raw E4 captures (``emobot e4 decode FILE``).

The capture is fed through the same decoders, counters and plausibility guard as live, with
the options recorded in its header or overridden on the command line, and summarised per
stream: packets, samples, refusals (with the first reasons), counter steps, gaps, value ranges.
Comparing two layouts on one capture is how a lab settles the readings the public sources
disagree on (see :mod:`drivers.e4.ble_packets`).
"""

from __future__ import annotations

import math
from collections import Counter
from typing import Any

from drivers.e4 import protocol as p
from drivers.e4.capture import Capture
from drivers.e4.driver import Packet
from drivers.e4.guard import Plausible, implausible


class _StreamSummary:
    def __init__(self) -> None:
        self.packets = 0
        self.samples = 0
        self.refused = 0
        self.bad = 0
        self.gaps = 0
        self.lost = 0
        self.late = 0
        self.duplicates = 0
        self.reanchors = 0
        self.reasons: list[str] = []
        self.lo: list[float] = []
        self.hi: list[float] = []
        self.sum: list[float] = []
        self.seq_steps: Counter[int] = Counter()
        self._last_seq: int | None = None

    def values(self, channels: tuple[tuple[float, ...], ...]) -> None:
        if not self.lo:
            self.lo = [math.inf] * len(channels)
            self.hi = [-math.inf] * len(channels)
            self.sum = [0.0] * len(channels)
        for c, channel in enumerate(channels):
            self.lo[c] = min(self.lo[c], *channel)
            self.hi[c] = max(self.hi[c], *channel)
            self.sum[c] += sum(channel)

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "packets": self.packets, "samples": self.samples, "refused": self.refused,
            "undecodable": self.bad, "gaps": self.gaps, "lost_samples": self.lost,
            "late": self.late, "duplicates": self.duplicates, "reanchors": self.reanchors,
        }  # fmt: skip
        if self.samples:
            out["min"] = [round(v, 6) for v in self.lo]
            out["max"] = [round(v, 6) for v in self.hi]
            out["mean"] = [round(v / self.samples, 6) for v in self.sum]
        if self.seq_steps:
            out["seq_steps"] = dict(sorted(self.seq_steps.items()))
        if self.reasons:
            out["first_problems"] = self.reasons
        return out


class Collector:
    """A packet sink that summarises instead of publishing (same guard as the driver)."""

    def __init__(self, plausible: Plausible) -> None:
        self.plausible = plausible
        self.streams: dict[str, _StreamSummary] = {}
        self.battery: list[float] = []
        self.packets: list[Packet] = []

    def _s(self, stream: str) -> _StreamSummary:
        return self.streams.setdefault(stream, _StreamSummary())

    def _note(self, s: _StreamSummary, text: str) -> None:
        if len(s.reasons) < 5:
            s.reasons.append(text)

    def on_packet(self, packet: Packet) -> bool:
        s = self._s(packet.stream)
        reason = implausible(packet.stream, packet.channels, self.plausible)
        if reason is not None:
            self.refuse(packet.stream, reason, packet.raw)
            return False
        s.packets += 1
        s.samples += len(packet.channels[0])
        s.values(packet.channels)
        if packet.seq is not None:
            if s._last_seq is not None:
                s.seq_steps[packet.seq - s._last_seq] += 1
            s._last_seq = packet.seq
        self.packets.append(packet)
        return True

    def refuse(self, stream: str, reason: str, raw: str) -> None:
        s = self._s(stream)
        s.refused += 1
        self._note(s, f"refused: {reason} [{raw[:60]}]")

    def on_battery(self, level: float, note: str = "") -> None:
        self.battery.append(level)

    def on_timing(self, stream: str, verdict: str, lost: int = 0, detail: str = "") -> None:
        s = self._s(stream)
        if verdict == "gap":
            s.gaps += 1
            s.lost += lost
        elif verdict == "late":
            s.late += 1
        elif verdict == "duplicate":
            s.duplicates += 1
        elif verdict in ("reanchor", "resync"):
            s.reanchors += 1

    def bad_input(self, what: str, reason: str, raw: str) -> None:
        first = what.split()[0] if what.split() else ""
        stream = first if first in (*p.RATE_HZ, "bat") else "other"
        s = self._s(stream)
        s.bad += 1
        self._note(s, f"undecodable: {reason}")

    def summary(self, capture: Capture, options: dict[str, Any]) -> dict[str, Any]:
        return {
            "file": str(capture.path),
            "plugin": capture.header.get("plugin"),
            "records": len(capture.records),
            "unreadable_lines": capture.problems,
            "options": options,
            "streams": {k: v.as_dict() for k, v in sorted(self.streams.items())},
            "battery": [round(b, 3) for b in self.battery][:20],
        }


BLE_OPTIONS = ("eda_layout", "eda_conversion", "eda_numerator", "temp_layout", "bvp_reading")


def decode_ble_capture(capture: Capture, cfg: Any, decoder_cls: Any) -> dict[str, Any]:
    """Feed every BLE record through ``decoder_cls(cfg, collector)``; summarise."""
    collector = Collector(cfg.plausible)
    decoder = decoder_cls(cfg, collector)
    decoder.reset(0.0, capture.records[0][1]["t_ns"] if capture.records else 0)
    for _, record in capture.records:
        if record.get("event") == "start":
            start = record.get("start_unix_s")
            ok = isinstance(start, int | float) and not isinstance(start, bool)
            decoder.reset(float(start) if ok and start is not None else 0.0, record["t_ns"])
        elif "data" in record:
            decoder.feed(record["stream"], record["data"], record["t_ns"])
    options = {k: getattr(cfg, k) for k in BLE_OPTIONS}
    out = collector.summary(capture, options)
    out["packets"] = collector.packets
    return out


def decode_tcp_capture(capture: Capture, cfg: Any, decoder_cls: Any) -> dict[str, Any]:
    """Re-parse every streaming-server line with ``decoder_cls`` (the live link's
    ``LineDecoder``, passed in so that this module never imports the link), grouped and guarded
    as live; summarise."""
    collector = Collector(cfg.plausible)
    now = [0]
    lines = decoder_cls(cfg, collector, lambda: now[0])
    for _, record in capture.records:
        if isinstance(record.get("line"), str):
            now[0] = record["t_ns"]
            lines.feed(record["line"])
    lines.flush_all()
    out = collector.summary(capture, {"group_s": cfg.group_s})
    out["packets"] = collector.packets
    return out
