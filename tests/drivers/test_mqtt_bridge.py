"""The MQTT bridge against a real mosquitto (auth on, ACLs, TCP_NODELAY) on loopback."""

from __future__ import annotations

import asyncio
import contextlib
import re
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any, ClassVar, Literal

import aiomqtt
import pytest

from drivers.mqtt.bridge import MqttBridge, MqttConfig
from emobot.bus import Bus, dispatch
from emobot.clock import RealClock
from emobot.config import parse
from emobot.events import (
    Abort,
    DriverStatus,
    EdaSamples,
    Event,
    Fault,
    SessionControl,
    Transition,
    from_json,
)
from emobot.plugin import Component, Context, register, unregister
from emobot.runtime import App
from emobot.testing import WAIT_S, EventProbe, make_context, until
from emobot.testing.conformance import check_component
from emobot.testing.mosquitto import LinkProxy, Mosquitto, MqttUser, mosquitto_fixture

STATION = "lab1"
BASE = f"emobot/{STATION}"
USERS = (
    MqttUser("bridge", "bridge-pw", (f"write {BASE}/#", f"read {BASE}/cmd/#")),
    MqttUser("operator", "operator-pw", (f"readwrite {BASE}/cmd/#", "read emobot/#")),
    MqttUser("viewer", "viewer-pw", ("read emobot/#",)),
)
broker = mosquitto_fixture(*USERS)

FAST = {
    "reconnect_initial_s": 0.02,
    "reconnect_max_s": 0.2,
    "connect_timeout_s": WAIT_S,  # generous: no test here waits for one to expire
    "ack_timeout_s": WAIT_S,
    "fault_interval_s": 0.0,
}


def bridge_config(b: Mosquitto | LinkProxy, **extra: Any) -> dict[str, Any]:
    return {
        "host": "127.0.0.1",
        "port": b.port,
        "station": STATION,
        "username": "bridge",
        "password": "bridge-pw",
        **FAST,
        **extra,
    }


@contextlib.asynccontextmanager
async def running_bridge(
    raw: dict[str, Any],
) -> AsyncIterator[tuple[MqttBridge, EventProbe, Context]]:
    """The bridge wired as the runtime wires it: its run() task and a dispatch of its queue."""
    bus = Bus()
    probe = EventProbe(bus)
    bridge = MqttBridge(
        MqttConfig.model_validate(raw), make_context("mqtt", bus=bus, source="drivers.mqtt")
    )
    sub = bus.subscribe(
        MqttBridge.consumes, maxsize=MqttBridge.queue_size, overflow=MqttBridge.overflow
    )
    feeder = asyncio.create_task(dispatch(sub, bridge.handle, component="mqtt"))
    runner = asyncio.create_task(bridge.run())
    try:
        yield bridge, probe, make_context("game", bus=bus, source="plugins.game")
    finally:
        runner.cancel()
        await asyncio.gather(runner, return_exceptions=True)
        sub.close()
        await feeder


@contextlib.asynccontextmanager
async def subscriber(
    b: Mosquitto, topic: str = "emobot/#", *, user: str = "viewer", **kw: Any
) -> AsyncIterator[list[aiomqtt.Message]]:
    """A client collecting every message on ``topic`` into a list."""
    got: list[aiomqtt.Message] = []
    async with aiomqtt.Client(
        "127.0.0.1", b.port, username=user, password=f"{user}-pw", **kw
    ) as client:
        await client.subscribe(topic, qos=1)

        async def collect() -> None:
            async for m in client.messages:
                got.append(m)

        task = asyncio.create_task(collect())
        try:
            yield got
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)


async def subscribed(probe: EventProbe) -> None:
    """Connected *and* subscribed to commands: the bridge says "running" only after the SUBACK
    (``bridge.connected`` turns true at the CONNACK, before it subscribes)."""
    await probe.wait_for(DriverStatus, where=lambda e: e.status == "running")


def transition(ctx: Context, step: int) -> Transition:
    return ctx.emit(
        Transition,
        subject="P01",
        game_id=0,
        step=step,
        state=0,
        action=4,
        reward=0.0,
        next_state=1,
        terminal=False,
        behaviour_prob=1 / 9,
        level=3,
        game_score=0,
        fe_score=0,
        n_scr=0,
    )


def payloads(got: list[aiomqtt.Message], topic: str) -> list[bytes]:
    return [bytes(m.payload) for m in got if str(m.topic) == topic]  # type: ignore[arg-type]


async def test_events_go_out_as_json_with_qos_by_kind(broker: Mosquitto) -> None:
    """Bridged kinds arrive as event JSON on <prefix>/<station>/<kind>; sensors QoS 0, else 1."""
    async with subscriber(broker) as got, running_bridge(bridge_config(broker)) as (bridge, _, ctx):
        await until(lambda: bridge.connected)
        eda = ctx.emit(EdaSamples, t0_ns=0, rate_hz=4.0, values_us=(0.42,))
        tr = transition(ctx, 1)
        fault = ctx.emit(Fault, code="board_mismatch", message="no legal move matches")
        ctx.emit(SessionControl, action="pause")  # bridged (default kinds include commands)
        await until(
            lambda: (
                len(payloads(got, f"{BASE}/fault")) >= 1
                and len(payloads(got, f"{BASE}/transition")) >= 1
                and len(payloads(got, f"{BASE}/eda_samples")) >= 1
            )
        )
        by_topic = {str(m.topic): m for m in got}
        assert from_json(by_topic[f"{BASE}/eda_samples"].payload) == eda  # type: ignore[arg-type]
        assert from_json(by_topic[f"{BASE}/transition"].payload) == tr  # type: ignore[arg-type]
        assert from_json(by_topic[f"{BASE}/fault"].payload) == fault  # type: ignore[arg-type]
        assert by_topic[f"{BASE}/eda_samples"].qos == 0
        assert by_topic[f"{BASE}/transition"].qos == 1
        assert by_topic[f"{BASE}/fault"].qos == 1
        # Kinds not configured stay off the broker.
    async with (
        subscriber(broker) as got,
        running_bridge(bridge_config(broker, kinds=["transition"])) as (b2, _, ctx),
    ):
        await until(lambda: b2.connected)
        ctx.emit(EdaSamples, t0_ns=0, rate_hz=4.0, values_us=(0.1,))
        transition(ctx, 2)
        await until(lambda: len(payloads(got, f"{BASE}/transition")) >= 1)
        assert not payloads(got, f"{BASE}/eda_samples")


async def test_authentication_is_required(broker: Mosquitto) -> None:
    """Anonymous clients and wrong passwords are refused; the bridge says so once, then retries."""
    with pytest.raises(aiomqtt.MqttError):
        async with aiomqtt.Client("127.0.0.1", broker.port, timeout=2):
            pass
    async with running_bridge(bridge_config(broker, password="wrong")) as (bridge, probe, _):
        await until(
            lambda: len([s for s in probe.of(DriverStatus) if s.status == "restarting"]) >= 3
        )
        assert not bridge.connected and bridge.connections == 0
    faults = [f for f in probe.of(Fault) if f.code == "mqtt_connect_failed"]
    assert len(faults) == 1, "one Fault per distinct error, not one per retry"
    assert "not authori" in faults[0].message.lower() and faults[0].severity == "error"


async def test_acl_is_enforced(broker: Mosquitto, tmp_path: Path) -> None:
    """A viewer may not send commands: the broker drops them; the operator's arrive.

    The bridge reads its password from a file here (as from a systemd credential).
    """
    secret = tmp_path / "mqtt-password"
    secret.write_text("bridge-pw\n")
    cfg = {
        **bridge_config(broker, accept_commands=True),
        "password": None,
        "password_file": str(secret),
    }
    async with running_bridge(cfg) as (_bridge, probe, _):
        await subscribed(probe)
        async with aiomqtt.Client(
            "127.0.0.1", broker.port, username="viewer", password="viewer-pw"
        ) as viewer:
            await viewer.publish(f"{BASE}/cmd/abort", b'{"reason": "viewer"}', qos=1)
        async with aiomqtt.Client(
            "127.0.0.1", broker.port, username="operator", password="operator-pw"
        ) as op:
            await op.publish(f"{BASE}/cmd/abort", b'{"reason": "operator"}', qos=1)
        aborts = await probe.wait_for(Abort)
        # No wait for a viewer abort: its PUBLISH was acknowledged before the operator connected,
        # and mosquitto forwards to the bridge's one connection in order, so it would be first.
        assert [a.reason for a in probe.of(Abort)] == ["operator"]
        assert aborts[0].source == "drivers.mqtt"


async def test_retained_status_and_last_will(broker: Mosquitto) -> None:
    """status is retained 'online'; an abrupt drop makes the broker retain the will 'offline'."""
    proxy = await LinkProxy("127.0.0.1", broker.port).start()
    try:
        async with running_bridge(bridge_config(proxy)) as (bridge, _, _ctx):
            await until(lambda: bridge.connected)
            async with subscriber(
                broker, f"{BASE}/status"
            ) as got:  # joins late: sees the retained value
                await until(lambda: payloads(got, f"{BASE}/status") == [b"online"])
                assert got[0].retain
                assert proxy.cut() == 1  # no DISCONNECT packet: the broker publishes the will
                await until(lambda: b"offline" in payloads(got, f"{BASE}/status"))
                await until(
                    lambda: (
                        payloads(got, f"{BASE}/status")[-1:] == [b"online"]
                        and bridge.connections == 2
                    )
                )
            async with subscriber(broker, f"{BASE}/status") as got:
                await until(lambda: len(got) >= 1)
                assert (payloads(got, f"{BASE}/status"), got[0].retain) == ([b"online"], True)
        # A clean stop says offline itself (a graceful disconnect sends no will).
        async with subscriber(broker, f"{BASE}/status") as got:
            await until(lambda: len(got) >= 1)
            assert (payloads(got, f"{BASE}/status"), got[0].retain) == ([b"offline"], True)
    finally:
        await proxy.close()


async def test_broker_restart_loses_no_qos1_message(broker: Mosquitto) -> None:
    """QoS 1 events published across a broker restart all arrive (at least once)."""
    got: list[aiomqtt.Message] = []
    sent: list[str] = []

    async def check() -> None:
        # A durable subscriber with its own reconnect loop, as a lab dashboard would have. One
        # aiomqtt Client is reused: its queue keeps messages that arrived (and were already
        # acknowledged) just before a disconnect, which a fresh Client would throw away.
        client = aiomqtt.Client(
            "127.0.0.1",
            broker.port,
            username="viewer",
            password="viewer-pw",
            timeout=WAIT_S,
            identifier="checker",
            clean_session=False,
        )
        while True:
            try:
                async with client:
                    if not subscribed.is_set():
                        await client.subscribe(f"{BASE}/transition", qos=1)
                        subscribed.set()
                    async for m in client.messages:
                        got.append(m)
            except aiomqtt.MqttError:
                await asyncio.sleep(0.02)

    subscribed = asyncio.Event()
    checker = asyncio.create_task(check())
    try:
        async with running_bridge(bridge_config(broker)) as (bridge, probe, ctx):
            await until(
                lambda: bridge.connected and subscribed.is_set(), what="bridge and checker up"
            )
            for step in range(300):
                sent.append(transition(ctx, step).event_id)
                if step == 100:
                    # some delivered, the rest in flight or queued when the broker goes down
                    await until(lambda: len(got) > 0, what="first transitions delivered")
                    await asyncio.to_thread(broker.restart, 0.3)
                elif step % 20 == 0:
                    await asyncio.sleep(0)
            assert await bridge.wait_idle(WAIT_S), bridge.stats

            def missing() -> list[str]:
                seen = {from_json(m.payload).event_id for m in got}  # type: ignore[arg-type]
                return [e for e in sent if e not in seen]

            with contextlib.suppress(TimeoutError):
                await until(lambda: not missing())
            assert not missing(), (missing(), bridge.stats, broker.log_text()[-3000:])
            assert bridge.connections >= 2
            assert bridge.stats["dropped_qos1"] == 0
            assert not [f for f in probe.of(Fault) if f.code == "mqtt_outbox_overflow"]
    finally:
        checker.cancel()
        await asyncio.gather(checker, return_exceptions=True)


async def test_outbox_overflow_is_counted_and_reported(tmp_path: Path) -> None:
    """With the broker down, QoS 1 overflow becomes a Fault; QoS 0 drops are only counted."""
    down = Mosquitto(tmp_path, USERS)  # configured, not started
    cfg = bridge_config(down, outbox_size=5, sensor_outbox_size=3)
    async with running_bridge(cfg) as (bridge, probe, ctx):
        ids = [transition(ctx, s).event_id for s in range(12)]
        for v in range(10):
            ctx.emit(EdaSamples, t0_ns=0, rate_hz=4.0, values_us=(float(v),))
        await until(lambda: any(f.code == "mqtt_outbox_overflow" for f in probe.of(Fault)))
        # settled: every event above (and the Faults they caused) has been through the bridge
        await until(lambda: bridge.stats["dropped_qos0"] >= 7
                    and all(q["queued"] == 0 for q in ctx.bus.stats().values()),
                    what="the bridge's queue drained")
        # Fault events are bridged too and sit in the same bounded outbox.
        stats = bridge.stats
        assert stats["dropped_qos0"] == 7
        overflows = [f for f in probe.of(Fault) if f.code == "mqtt_outbox_overflow"]
        assert overflows[0].severity == "error" and ids[0] in overflows[0].message
        total = re.search(r"(\d+) in total", overflows[-1].message)
        # 12 transitions into 5 places, plus the bridge's own reports that took places too.
        assert total and int(total.group(1)) == stats["dropped_qos1"] >= 7
        await asyncio.to_thread(down.start)
        try:
            async with subscriber(down, f"{BASE}/transition") as got:
                await until(lambda: bridge.connected)
                transition(ctx, 99)
                await until(lambda: any(from_json(m.payload).step == 99 for m in got))  # type: ignore[arg-type]
        finally:
            await asyncio.to_thread(down.stop)


async def test_inbound_commands_whitelisted_and_validated(broker: Mosquitto) -> None:
    """Whitelisted valid commands reach the bus; others become Faults; nothing crashes."""
    async with aiomqtt.Client(
        "127.0.0.1", broker.port, username="operator", password="operator-pw"
    ) as op:
        # Retained before the bridge subscribes: it would be replayed on every reconnect.
        await op.publish(f"{BASE}/cmd/session_control", b'{"action": "pause"}', qos=1, retain=True)
    cfg = bridge_config(broker, accept_commands=True, command_kinds=["session_control"])
    async with running_bridge(cfg) as (bridge, probe, _):
        await subscribed(probe)
        async with aiomqtt.Client(
            "127.0.0.1", broker.port, username="operator", password="operator-pw"
        ) as op:
            await op.publish(f"{BASE}/cmd/session_control", b"", qos=1, retain=True)  # clear it
            await op.publish(
                f"{BASE}/cmd/session_control", b'{"action": "set_subject", "subject": "P09"}', qos=1
            )
            await op.publish(f"{BASE}/cmd/abort", b"{}", qos=1)  # known, but not in command_kinds
            await op.publish(f"{BASE}/cmd/arm_move", b"{}", qos=1)
            await op.publish(f"{BASE}/cmd/session_control", b'{"action": "dance"}', qos=1)
            await op.publish(f"{BASE}/cmd/session_control", b"\x00garbage", qos=1)
            await op.publish(f"{BASE}/cmd/session_control", b'{"action": "resume"}', qos=1)
        await until(lambda: bridge.commands_accepted + bridge.commands_rejected >= 7)
        controls = probe.of(SessionControl)
        assert [(c.action, c.subject) for c in controls] == [
            ("set_subject", "P09"),
            ("resume", None),
        ]
        assert not probe.of(Abort)
        codes = sorted(f.code for f in probe.of(Fault) if f.component == "mqtt")
        assert codes == [
            "mqtt_bad_command",
            "mqtt_bad_command",
            "mqtt_command_refused",
            "mqtt_command_refused",
            "mqtt_command_refused",
        ]
        assert bridge.connected, "bad commands must not cost the connection"
    # Commands off: nothing is subscribed, nothing reaches the bus.
    async with running_bridge(bridge_config(broker)) as (bridge, probe, _):
        await subscribed(probe)
        async with subscriber(broker, f"{BASE}/cmd/#", user="operator") as witness:
            async with aiomqtt.Client(
                "127.0.0.1", broker.port, username="operator", password="operator-pw"
            ) as op:
                await op.publish(f"{BASE}/cmd/session_control", b'{"action": "pause"}', qos=1)
            # the broker has routed it (to the bridge too, were the bridge subscribed)
            await until(lambda: len(witness) >= 1, what="the witness got the command")
        assert not probe.of(SessionControl) and bridge.commands_rejected == 0


HOSTILE_PAYLOADS = [
    b"[" * 2000,  # issue 12: used to end run() with ExceptionGroup([RecursionError])
    b'{"action": ' + b"[" * 5000 + b"]" * 5000 + b"}",
    b'{"action": "pause", "subject": NaN}',
    b'{"action": 1e999}',
    b"\xff\xfe\x00",
    b'{"action": "pause"' + b" " * 10_000 + b"}",
    b'{"kind": {"a": 1}, "action": "pause"}',
    b'{"action": "set_subject", "subject": "' + "é".encode() * 3000 + b'"}',
]


async def test_hostile_command_payloads_cost_nothing(broker: Mosquitto) -> None:
    """Every hostile payload is one Fault; the connection survives; the next command works."""
    cfg = bridge_config(broker, accept_commands=True)
    async with running_bridge(cfg) as (bridge, probe, _):
        await subscribed(probe)
        connections = bridge.connections
        async with aiomqtt.Client(
            "127.0.0.1", broker.port, username="operator", password="operator-pw"
        ) as op:
            for payload in HOSTILE_PAYLOADS:
                await op.publish(f"{BASE}/cmd/session_control", payload, qos=1)
            await op.publish(f"{BASE}/cmd/session_control", b'{"action": "resume"}', qos=1)
        await until(lambda: bridge.commands_accepted >= 1)
        assert bridge.commands_rejected == len(HOSTILE_PAYLOADS)
        assert [c.action for c in probe.of(SessionControl)] == ["resume"]
        faults = [f for f in probe.of(Fault) if f.component == "mqtt"]
        assert len(faults) == len(HOSTILE_PAYLOADS)
        assert {f.code for f in faults} == {"mqtt_bad_command"}
        assert any("nests" in f.message for f in faults)
        assert bridge.connected and bridge.connections == connections


@pytest.mark.parametrize("protocol", ["5", "3.1.1"])
async def test_an_oversized_packet_never_reaches_the_bridge(
    broker: Mosquitto, protocol: str
) -> None:
    """MQTT 5: the bridge declares Maximum Packet Size (8 KiB here) and mosquitto drops a 4 MiB
    command for it instead of sending it. A 5 KB command (under the packet size, over
    ``max_command_bytes``) is one Fault; the next valid command still arrives. Under 3.1.1
    (no such property) the 4 MiB message does arrive and is refused by the bridge's own bound."""
    cfg = bridge_config(broker, accept_commands=True, command_kinds=["session_control"],
                        protocol=protocol, max_packet_bytes=8192)
    async with running_bridge(cfg) as (bridge, probe, _):
        await until(lambda: bridge.connected)
        async with aiomqtt.Client(
            "127.0.0.1", broker.port, username="operator", password="operator-pw"
        ) as op:
            topic = f"{BASE}/cmd/session_control"
            await op.publish(topic, b'{"action": "pause", "x": "' + b"a" * (4 << 20) + b'"}', qos=1)
            await op.publish(topic, b'{"action": "pause", "x": "' + b"a" * 5000 + b'"}', qos=1)
            await op.publish(topic, b'{"action": "resume"}', qos=1)
        # one connection, QoS 1: the broker delivers in order, so once "resume" is in, both
        # commands before it have been handled (refused or never sent)
        await until(lambda: bridge.commands_accepted >= 1)
        assert [c.action for c in probe.of(SessionControl)] == ["resume"]
        faults = [f for f in probe.of(Fault) if f.component == "mqtt"]
        assert all("over max_command_bytes (4096)" in f.message for f in faults)
        big = [f for f in faults if "payload of 41943" in f.message]  # 4 MiB + 28
        assert len(faults) == bridge.commands_rejected == (1 if protocol == "5" else 2)
        assert len(big) == (0 if protocol == "5" else 1)
        assert bridge.connected and bridge.connections == 1


def test_the_packet_size_leaves_room_for_a_command() -> None:
    with pytest.raises(ValueError, match="max_packet_bytes must exceed max_command_bytes"):
        MqttConfig.model_validate({"host": "127.0.0.1", "station": "x", "max_command_bytes": 4096,
                                   "max_packet_bytes": 4096})


async def test_conformance(broker: Mosquitto) -> None:
    """The bridge passes the shared component conformance suite against a live broker."""
    probe = await check_component(
        MqttBridge,
        bridge_config(broker),
        feed=[lambda c: c.make(EdaSamples, t0_ns=0, rate_hz=4.0, values_us=(1.0,))],
        until=lambda p: any(s.status == "running" for s in p.of(DriverStatus)),
    )
    assert any(s.status == "running" for s in probe.of(DriverStatus))


async def test_tls_with_the_configured_ca(tmp_path: Path) -> None:
    """Over TLS the bridge trusts its ca_file; without it, it reports the bad certificate."""
    tls_broker = Mosquitto(tmp_path, USERS, tls=True)
    await asyncio.to_thread(tls_broker.start)
    try:
        cfg = bridge_config(tls_broker, ca_file=str(tls_broker.ca_file), kinds=["transition"])
        async with running_bridge(cfg) as (bridge, _, ctx):
            await until(lambda: bridge.connected)
            transition(ctx, 1)
            await until(lambda: bridge.stats["acked_qos1"] >= 1)
        async with running_bridge(bridge_config(tls_broker, tls=True)) as (bridge, probe, _):
            await probe.wait_for(Fault, where=lambda f: f.code == "mqtt_connect_failed")
            assert not bridge.connected
        fault = next(f for f in probe.of(Fault) if f.code == "mqtt_connect_failed")
        assert "certificate" in fault.message.lower() and fault.severity == "error"
    finally:
        await asyncio.to_thread(tls_broker.stop)


class _Burst(Component):
    """A fake sensor: 50 transitions at once, then done."""

    emits: ClassVar[tuple[type[Event], ...]] = (Transition,)
    role: ClassVar[Literal["sensor", "handler", "actuator"]] = "sensor"
    done: ClassVar[asyncio.Event]

    async def run(self) -> None:
        for step in range(50):
            transition(self.ctx, step)
        _Burst.done.set()


async def test_runtime_stop_drains_the_bus_into_the_broker(broker: Mosquitto) -> None:
    """Under the real runtime, a stop right after a burst still delivers it, then says offline."""
    _Burst.done = asyncio.Event()
    register("emobot.drivers", "mqtt_test_burst", _Burst)
    loaded = parse(
        f"""
[clock]
mode = "real"
[recording]
enabled = false
[runtime]
exit_when_drivers_done = false
shutdown_timeout_s = {WAIT_S}
[drivers.burst]
plugin = "mqtt_test_burst"
[mqtt]
host = "127.0.0.1"
port = {broker.port}
station = "{STATION}"
username = "bridge"
password = "bridge-pw"
kinds = ["transition"]
flush_timeout_s = {WAIT_S}
""",
        environ={},
    )
    try:
        async with subscriber(broker) as got:
            app = App(loaded, RealClock())
            task = asyncio.create_task(app.run())
            await asyncio.wait_for(_Burst.done.wait(), WAIT_S)
            app.request_stop("test")
            assert await asyncio.wait_for(task, WAIT_S) == 0
            await until(lambda: len(payloads(got, f"{BASE}/transition")) >= 50)
            await until(lambda: payloads(got, f"{BASE}/status")[-1:] == [b"offline"])
        steps = sorted(from_json(p).step for p in payloads(got, f"{BASE}/transition"))  # type: ignore[attr-defined]
        assert steps == list(range(50))
    finally:
        unregister("emobot.drivers", "mqtt_test_burst")
