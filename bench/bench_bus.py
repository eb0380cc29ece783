"""Bus throughput and latency; prints JSON.

* ``throughput_1_sub`` / ``throughput_4_subs``: events/s published and consumed (one core, one
  loop), each subscriber an ``async for`` consumer.
* ``latency_realistic``: publish→receive latency p50/p99 (µs) under the lab's mix on a real
  clock — EDA 4 Hz, BVP 64 Hz, ACC 32 Hz, TEMP 4 Hz (one sample per packet event: the bus's
  worst case; the E4 really sends 6-11 a packet), two 30 fps frame streams — plus bursts of
  200 events every second, for ``--seconds`` of wall time, with 4 subscribers (recorder-like
  catch-all, EDA interpreter, two frame interpreters).

Targets (issue 2): >= 200k events/s on one core; p99 <= 1 ms at the realistic load.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import time

import numpy as np

from emobot.bus import Bus
from emobot.events import AccSamples, BvpSamples, EdaSamples, Event, Frame, TempSamples


def _eda(i: int, t_ns: int = 0) -> EdaSamples:
    return EdaSamples(t_ns=t_ns, t0_ns=t_ns, rate_hz=4.0, source="bench", event_id=f"bench#{i}",
                      values_us=(1.0,))


async def throughput(n_subs: int, n_events: int) -> float:
    bus = Bus()
    subs = [bus.subscribe(EdaSamples, maxsize=4096, overflow="drop_oldest") for _ in range(n_subs)]
    events = [_eda(i) for i in range(n_events)]
    received = [0] * n_subs

    async def consume(k: int) -> None:
        async for _ in subs[k]:
            received[k] += 1

    tasks = [asyncio.create_task(consume(k)) for k in range(n_subs)]
    await asyncio.sleep(0)
    t0 = time.perf_counter()
    for i, e in enumerate(events):
        bus.publish(e)
        if i % 1024 == 1023:
            await asyncio.sleep(0)  # let consumers run, as a real producer would between reads
    bus.close()
    await asyncio.gather(*tasks)
    dt = time.perf_counter() - t0
    assert sum(received) + sum(s.drops for s in subs) == n_subs * n_events
    return n_events / dt


async def realistic(seconds: float) -> dict[str, float]:
    bus = Bus()
    lat_us: list[float] = []
    burst_us: list[float] = []
    # publish time per event id, stamped right before publish(): the bus, not event building
    sent_ns: dict[str, int] = {}
    catch_all = bus.subscribe(Event, maxsize=100_000, overflow="never")
    eda_sub = bus.subscribe(EdaSamples, maxsize=1024)
    head = bus.subscribe(Frame, maxsize=4)
    arm = bus.subscribe(Frame, maxsize=4)

    async def consume(sub, measure: bool) -> None:
        async for e in sub:
            if measure:
                dt = (time.perf_counter_ns() - sent_ns[e.event_id]) / 1e3
                (burst_us if e.source == "burst" else lat_us).append(dt)

    tasks = [asyncio.create_task(consume(s, m)) for s, m in
             ((catch_all, True), (eda_sub, False), (head, False), (arm, False))]
    img = np.zeros((480, 640, 3), np.uint8)
    seq = [0]

    def make(kind: str) -> Event:
        seq[0] += 1
        t = time.perf_counter_ns()
        eid = f"bench#{seq[0]}"
        if kind == "eda":
            return EdaSamples(
                t_ns=t, t0_ns=t, rate_hz=4.0, source="e4", event_id=eid, values_us=(1.0,)
            )
        if kind == "bvp":
            return BvpSamples(
                t_ns=t, t0_ns=t, rate_hz=64.0, source="e4", event_id=eid, values=(0.1,)
            )
        if kind == "acc":
            return AccSamples(t_ns=t, t0_ns=t, rate_hz=32.0, source="e4", event_id=eid, x_g=(0.0,),
                              y_g=(0.0,), z_g=(1.0,))
        if kind == "temp":
            return TempSamples(
                t_ns=t, t0_ns=t, rate_hz=4.0, source="e4", event_id=eid, values_c=(33.0,)
            )
        return Frame(t_ns=t, source=kind, event_id=eid, camera=kind, seq=seq[0], width=640,
                     height=480, image=img)

    async def stream(kind: str, hz: float) -> None:
        period = 1 / hz
        nxt = time.perf_counter()
        end = nxt + seconds
        while nxt < end:
            e = make(kind)
            sent_ns[e.event_id] = time.perf_counter_ns()
            bus.publish(e)
            nxt += period
            await asyncio.sleep(max(0.0, nxt - time.perf_counter()))

    async def bursts() -> None:
        end = time.perf_counter() + seconds
        while time.perf_counter() < end:
            await asyncio.sleep(1.0)
            burst = [make("eda").model_copy(update={"source": "burst"}) for _ in range(200)]
            for e in burst:
                sent_ns[e.event_id] = time.perf_counter_ns()
                bus.publish(e)

    await asyncio.gather(stream("eda", 4), stream("bvp", 64), stream("acc", 32), stream("temp", 4),
                         stream("head", 30), stream("arm", 30), bursts())
    await asyncio.sleep(0.01)
    bus.close()
    await asyncio.gather(*tasks)
    def pct(xs: list[float]) -> dict[str, float]:
        xs.sort()
        return {"events": len(xs), "p50_us": round(statistics.median(xs), 1),
                "p99_us": round(xs[int(0.99 * (len(xs) - 1))], 1), "max_us": round(xs[-1], 1)}

    return {"streams": pct(lat_us), "bursts_of_200": pct(burst_us)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--events", type=int, default=300_000)
    ap.add_argument("--seconds", type=float, default=5.0)
    args = ap.parse_args()
    out = {
        "throughput_1_sub_events_per_s": round(asyncio.run(throughput(1, args.events))),
        "throughput_4_subs_events_per_s": round(asyncio.run(throughput(4, args.events))),
        "latency_realistic": asyncio.run(realistic(args.seconds)),
        "target_events_per_s": 200_000,
        "target_p99_us": 1000,
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
