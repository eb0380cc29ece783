"""E4 driver figures as one JSON line: decode throughput and events per sample (issue 15).

* ``ble_packets_per_s``: 20-byte notifications through the BLE decoder (counters, timeline,
  guard), all four sensor streams in the E4's proportions;
* ``tcp_lines_per_s``: streaming-server lines through parsing, grouping (``group_s`` 0.5) and
  the guard;
* ``events_per_sample``: packet events per sample on each link (the per-sample build was 1.0);
* ``build_s_packets`` / ``build_s_per_sample`` / ``speedup``: building the events of one
  simulated minute of all four streams as packet events vs one event per sample (the reference,
  one-sample packet events, measured in the same run).

Pure CPU, no sockets; the machine is shared, so figures are noisy.
"""

from __future__ import annotations

import json
import math
import time
from typing import Any

from drivers.e4.ble import BleDecoder, E4BleConfig
from drivers.e4.driver import PACKET_EVENTS
from drivers.e4.guard import Plausible
from drivers.e4.offline import Collector
from drivers.e4.tcp import E4TcpConfig, LineDecoder
from emobot.testing import make_context
from emobot.testing.fake_e4_ble import acc_packet, eda_packet, pack_7bit, temp_packet

RATES = {"gsr": 4.0, "bvp": 64.0, "acc": 32.0, "tmp": 4.0}
PER = {"gsr": 6, "bvp": 11, "acc": 6, "tmp": 8}


def _ble_stream(seconds: float) -> list[tuple[int, str, bytes]]:
    out = []
    for stream, rate in RATES.items():
        n = PER[stream]
        for k in range(int(seconds * rate / n)):
            c = k + 1
            if stream == "gsr":
                data = eda_packet([2.0 + 0.01 * (k % 7)] * 6, c % 255 + 1)
            elif stream == "bvp":
                data = pack_7bit([(i % 5) - 2 for i in range(22)], c % 63 + 1)
            elif stream == "acc":
                data = acc_packet([(0, 0, 64)] * 6, c % 255 + 1)
            else:
                data = temp_packet([33.0] * 8, c)
            out.append((round((k + 1) * n / rate * 1e9), stream, data))
    out.sort()
    return out


def _tcp_lines(seconds: float) -> list[tuple[int, str]]:
    out = []
    for stream, rate in RATES.items():
        token = {"gsr": "E4_Gsr", "bvp": "E4_Bvp", "acc": "E4_Acc", "tmp": "E4_Temperature"}
        for i in range(int(seconds * rate)):
            t = 1_700_000_000 + i / rate
            value = "0 0 64" if stream == "acc" else f"{2.0 + math.sin(i / 10):.6f}"
            if stream == "tmp":
                value = "33.000000"
            out.append((round(i / rate * 1e9), f"{token[stream]} {t:.6f} {value}"))
    out.sort()
    return out


def run(seconds: float = 600.0) -> dict[str, Any]:
    ble = _ble_stream(seconds)
    cfg = E4BleConfig()
    sink = Collector(cfg.plausible)
    decoder = BleDecoder(cfg, sink)
    decoder.reset(1_700_000_000.0, 0)
    t = time.perf_counter()
    for t_ns, stream, data in ble:
        decoder.feed(stream, data, t_ns)
    ble_s = time.perf_counter() - t
    ble_samples = sum(len(p.channels[0]) for p in sink.packets)

    lines = _tcp_lines(seconds)
    tcp_sink = Collector(Plausible())
    now = [0]
    tcp = LineDecoder(E4TcpConfig(group_s=0.5), tcp_sink, lambda: now[0])
    t = time.perf_counter()
    for t_ns, line in lines:
        now[0] = t_ns
        tcp.feed(line)
    tcp.flush_all()
    tcp_s = time.perf_counter() - t
    tcp_samples = sum(len(p.channels[0]) for p in tcp_sink.packets)

    # one simulated minute of events, as packets vs one per sample (the reference)
    ctx = make_context("e4")
    minute = [p for p in sink.packets if p.t0_ns < 60e9]
    t = time.perf_counter()
    for p in minute:
        cls, names = PACKET_EVENTS[p.stream]
        ctx.make(cls, t0_ns=p.t0_ns, rate_hz=p.rate_hz, seq=p.seq,
                 **dict(zip(names, p.channels, strict=True)))  # fmt: skip
    packets_s = time.perf_counter() - t
    # the reference: one event per sample (what the retired EdaSample & co. were), built as a
    # one-sample packet event of the same stream
    t = time.perf_counter()
    for p in minute:
        cls, names = PACKET_EVENTS[p.stream]
        step = 1e9 / p.rate_hz
        for i in range(len(p.channels[0])):
            ctx.make(cls, t0_ns=p.t0_ns + round(i * step), rate_hz=p.rate_hz,
                     **{name: (col[i],) for name, col in zip(names, p.channels, strict=True)})
    per_sample_s = time.perf_counter() - t
    return {
        "ble_packets_per_s": round(len(ble) / ble_s),
        "ble_samples_per_s": round(ble_samples / ble_s),
        "tcp_lines_per_s": round(len(lines) / tcp_s),
        "events_per_sample_ble": round(len(sink.packets) / ble_samples, 4),
        "events_per_sample_tcp": round(len(tcp_sink.packets) / tcp_samples, 4),
        "build_s_packets": round(packets_s, 4),
        "build_s_per_sample": round(per_sample_s, 4),
        "speedup": round(per_sample_s / packets_s, 1),
        "simulated_s": seconds,
    }


if __name__ == "__main__":
    print(json.dumps(run()))
