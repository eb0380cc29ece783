"""MQTT bridge throughput and QoS 1 round trips through a local mosquitto; prints JSON.

Two configurations, each a fresh broker from ``emobot.testing.mosquitto`` (auth on, ACL):

* ``nodelay``: ``set_tcp_nodelay true`` on the broker and TCP_NODELAY on the clients (what the
  bridge does by default);
* ``baseline``: Nagle's algorithm left on at both ends (``set_tcp_nodelay false``, and the
  clients' TCP_NODELAY explicitly 0) — what an untuned setup gets.

Measured in each:

* ``puback_ms``: QoS 1 publish -> PUBACK, one at a time (aiomqtt client as the bridge makes it);
* ``e2e_qos1_ms``: bridge ``handle(event)`` -> a QoS 1 subscriber has the message, one at a time;
* ``e2e_burst_ms``: the same for a transition handed over right after a QoS 0 sensor sample (two
  small writes back to back, as at every decision point);
* ``throughput_qos0_msgs_s`` / ``throughput_qos1_msgs_s``: events handed to the bridge as fast
  as it takes them until all are on the broker (QoS 1: acknowledged), in-flight window 32.

Run: ``.venv/bin/python bench/drivers_mqtt.py [--n N]``. Timings are noisy on a shared machine.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import aiomqtt

from drivers.mqtt.bridge import MqttBridge, MqttConfig, make_client
from emobot import log
from emobot.bus import Bus
from emobot.clock import RealClock
from emobot.events import EdaSamples, Transition
from emobot.plugin import Context
from emobot.testing.mosquitto import Mosquitto, MqttUser

BASE = "emobot/bench"
USERS = (
    MqttUser("bridge", "pw", ("readwrite emobot/#",)),
    MqttUser("viewer", "pw", ("read emobot/#",)),
)


def _eda(i: int, event_id: str) -> EdaSamples:
    return EdaSamples(
        t_ns=i, t0_ns=i, rate_hz=4.0, source="bench", event_id=event_id, values_us=(1.0,)
    )


def _pct(values: list[float]) -> dict[str, float]:
    values = sorted(values)
    q = statistics.quantiles(values, n=100, method="inclusive") if len(values) > 1 else values * 99
    return {"p50": round(q[49], 3), "p99": round(q[98], 3), "n": len(values)}


def _transition(i: int) -> Transition:
    return Transition(
        t_ns=i,
        source="bench",
        event_id=f"bench#{i}",
        subject="P01",
        game_id=0,
        step=i,
        state=0,
        action=0,
        reward=0.0,
        next_state=0,
        terminal=False,
        behaviour_prob=1 / 9,
        level=3,
        game_score=0,
        fe_score=0,
        n_scr=0,
    )


async def _measure(broker: Mosquitto, nodelay: bool, n_rtt: int, n_tp: int) -> dict[str, Any]:
    cfg = MqttConfig(
        host="127.0.0.1",
        port=broker.port,
        station="bench",
        username="bridge",
        password="pw",
        tcp_nodelay=nodelay,
        kinds=("eda_samples", "transition"),
        max_inflight=32,
        outbox_size=max(n_tp, 10),
        sensor_outbox_size=max(n_tp, 10),
    )
    out: dict[str, Any] = {}

    # 1. publish -> PUBACK with a client configured as the bridge configures its own.
    async with make_client(cfg.model_copy(update={"client_id": "bench-puback"})) as client:
        lat = []
        for i in range(n_rtt):
            t0 = time.perf_counter()
            await client.publish(f"{BASE}/rtt", b"x" * 200, qos=1)
            lat.append((time.perf_counter() - t0) * 1e3)
            del i
        out["puback_ms"] = _pct(lat)

    # 2./3. through the bridge, observed by a subscriber with the same socket setting.
    bus = Bus()
    bridge = MqttBridge(
        cfg, Context(bus=bus, clock=RealClock(), name="mqtt", source="drivers.mqtt")
    )
    runner = asyncio.create_task(bridge.run())
    received: dict[str, float] = {}
    counts = {"eda": 0, "tr": 0}
    arrived = asyncio.Event()
    sock_opt = [(6, 1, 1 if nodelay else 0)]  # IPPROTO_TCP, TCP_NODELAY
    try:
        async with aiomqtt.Client(
            "127.0.0.1", broker.port, username="viewer", password="pw", socket_options=sock_opt
        ) as sub:
            await sub.subscribe(f"{BASE}/#", qos=1)

            async def collect() -> None:
                async for m in sub.messages:
                    topic = str(m.topic)
                    if topic.endswith("/transition"):
                        counts["tr"] += 1
                        received[
                            bytes(m.payload).split(b'"event_id":"', 1)[1].split(b'"', 1)[0].decode()
                        ] = (  # type: ignore[arg-type]
                            time.perf_counter()
                        )
                        arrived.set()
                    elif topic.endswith("/eda_samples"):
                        counts["eda"] += 1

            collector = asyncio.create_task(collect())
            while not bridge.connected:
                await asyncio.sleep(0.005)
            lat = []
            for i in range(n_rtt):
                ev = _transition(i)
                arrived.clear()
                t0 = time.perf_counter()
                await bridge.handle(ev)
                async with asyncio.timeout(5):
                    await arrived.wait()
                lat.append((received[ev.event_id] - t0) * 1e3)
            out["e2e_qos1_ms"] = _pct(lat)

            # A decision point: a sensor sample (QoS 0) right before the transition (QoS 1),
            # two small writes back to back - where Nagle waits for the peer's delayed ACK.
            lat = []
            for i in range(n_rtt):
                ev = _transition(1_000_000 + i)
                arrived.clear()
                t0 = time.perf_counter()
                await bridge.handle(
                    _eda(i, f"pre#{i}")
                )
                await bridge.handle(ev)
                async with asyncio.timeout(5):
                    await arrived.wait()
                lat.append((received[ev.event_id] - t0) * 1e3)
                await asyncio.sleep(0.002)
            out["e2e_burst_ms"] = _pct(lat)

            for kind, make, key in (
                (
                    "qos0",
                    lambda i: _eda(i, f"eda#{i}"),
                    "eda",
                ),
                ("qos1", lambda i: _transition(10_000_000 + i), "tr"),
            ):
                start_count = counts[key]
                t0 = time.perf_counter()
                for i in range(n_tp):
                    await bridge.handle(make(i))
                    if i % 256 == 0:
                        await asyncio.sleep(0)
                idle = await bridge.wait_idle(60)
                t_sent = time.perf_counter() - t0
                while counts[key] - start_count < n_tp and time.perf_counter() - t0 < 60:
                    await asyncio.sleep(0.001)
                out[f"throughput_{kind}_msgs_s"] = round(n_tp / t_sent) if idle else None
                out[f"throughput_{kind}_delivered"] = counts[key] - start_count
            collector.cancel()
            await asyncio.gather(collector, return_exceptions=True)
    finally:
        runner.cancel()
        await asyncio.gather(runner, return_exceptions=True)
    out["bridge_stats"] = {
        k: v for k, v in bridge.stats.items() if k.startswith(("dropped", "resent"))
    }
    return out


def run(n_rtt: int = 200, n_tp: int = 5000, n_rtt_baseline: int = 40) -> dict[str, Any]:
    """Both configurations (see the module docstring); returns the JSON-able results."""
    results: dict[str, Any] = {
        "broker": "mosquitto (local, loopback)",
        "payload": "event JSON (~300 B)",
    }
    for name, nodelay, n in (("nodelay", True, n_rtt), ("baseline", False, n_rtt_baseline)):
        with tempfile.TemporaryDirectory(prefix="emobot-bench-mqtt-") as tmp:
            # No cap on the subscriber's queue: the broker's default (1000 QoS 1 messages per
            # client) would drop messages the bench subscriber has not read yet.
            broker = Mosquitto(
                Path(tmp),
                USERS,
                tcp_nodelay=nodelay,
                persistence=False,
                extra_config=("max_queued_messages 0",),
            )
            broker.start()
            try:
                results[name] = asyncio.run(
                    _measure(broker, nodelay, n, n_tp if nodelay else n_tp // 5)
                )
            finally:
                broker.stop()
    try:
        results["speedup_puback_p50"] = round(
            results["baseline"]["puback_ms"]["p50"] / results["nodelay"]["puback_ms"]["p50"], 1
        )
        for key in ("e2e_qos1_ms", "e2e_burst_ms"):
            results[f"speedup_{key[:-3]}_p50"] = round(
                results["baseline"][key]["p50"] / results["nodelay"][key]["p50"], 1
            )
    except (KeyError, ZeroDivisionError):
        pass
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=200, help="sequential round trips (nodelay)")
    parser.add_argument("--throughput-n", type=int, default=5000, help="events per throughput run")
    args = parser.parse_args()
    log.configure("json", "warning")  # logs to stderr; stdout carries only the JSON
    print(json.dumps(run(args.n, args.throughput_n), indent=2))


if __name__ == "__main__":
    main()
