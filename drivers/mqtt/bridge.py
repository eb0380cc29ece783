"""The MQTT bridge driver: bus events out to a broker, operator commands in.

Configured from the top-level ``[mqtt]`` section (see :class:`MqttConfig`). What it does:

* every consumed event whose kind is in ``kinds`` goes out as ``emobot.events.to_json`` on
  ``<prefix>/<station>/<kind>``: QoS 0 for sensor streams (``qos0_kinds``), QoS 1 for the rest
  (decisions, transitions, faults, status);
* ``<prefix>/<station>/status`` is ``online`` (retained) while connected, and the broker's last
  will sets it to ``offline`` (retained) when the bridge vanishes; a clean stop publishes
  ``offline`` itself;
* TLS (CA, client certificate and key) and username/password (or a password file, e.g. a
  systemd credential) come from the config; TCP_NODELAY is set on its socket because Nagle's
  algorithm against delayed ACKs costs a QoS 1 round trip tens of milliseconds;
* aiomqtt does not reconnect, so the bridge runs its own loop with jittered exponential
  backoff. While disconnected, messages wait in a bounded :class:`~drivers.mqtt.outbox.Outbox`;
  QoS 1 messages stay owned by the bridge until the broker acknowledges them, are re-sent after
  a reconnect (at-least-once: a subscriber may see a duplicate ``event_id``), and any dropped
  for overflow are counted and reported as a ``Fault``;
* inbound commands on ``<prefix>/<station>/cmd/<kind>`` only when ``accept_commands = true``
  and only whitelisted kinds (``session_control``, ``abort``); each is validated into the
  command event and published on the bus; anything else becomes a ``Fault``, never a crash.
  Retained command messages are refused: replaying a stale ``abort`` on every reconnect would
  be worse than losing it.

The bridge needs a real clock: on the virtual clock its network timeouts would expire the
moment the loop goes idle, so it reports a ``Fault`` and stays out of the way.

Verified against a real mosquitto 2.0 (tests/drivers/test_mqtt_bridge.py): authentication,
ACLs, retained status and will, QoS 1 across a broker restart, outbox overflow, the command
whitelist, TLS with a private CA. Client certificates are configured but not exercised.
Topics, payloads and a broker set-up: drivers/mqtt/README.md.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import socket
import ssl
import traceback
from collections.abc import Sequence
from pathlib import Path
from typing import Any, ClassVar, Literal

import aiomqtt
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties
from pydantic import Field, field_validator, model_validator

from drivers.mqtt.doctor import check_broker
from drivers.mqtt.outbox import Outbox, OutMessage
from drivers.mqtt.protocol import (
    COMMANDS,
    STATUS_OFFLINE,
    STATUS_ONLINE,
    CommandRejected,
    base_topic,
    command_filter,
    command_kind,
    event_topic,
    parse_command,
    status_topic,
)
from emobot.checks import Check, DoctorContext
from emobot.errors import QueueFull
from emobot.events import EVENT_TYPES, Abort, DriverStatus, Event, Fault, SessionControl, to_json
from emobot.plugin import Component, Context, PluginConfig

#: sensor streams and per-frame readings: QoS 0, dropped oldest-first while disconnected
SENSOR_KINDS: tuple[str, ...] = (
    "eda_samples", "bvp_samples", "acc_samples", "temp_samples", "frame", "face_emotion",
)  # fmt: skip

#: what a lab dashboard wants by default (raw BVP/ACC and frame metadata are opt-in)
DEFAULT_KINDS: tuple[str, ...] = (
    "eda_samples", "arousal_state", "scr_peak", "board_observed", "user_moved", "game_status",
    "session_started", "session_ended", "game_started", "step_started", "robot_action",
    "transition", "shown_face", "arm_status", "driver_status", "fault",
    "show_face", "set_difficulty", "arm_move", "abort", "session_control",
)  # fmt: skip

CommandKind = Literal["session_control", "abort"]
#: the bridge's own status-like Faults (the state of the link): only the latest one waits to be
#: sent; the bus and the recording still have every one
_SUMMARY_FAULTS = frozenset({"mqtt_outbox_overflow", "mqtt_connect_failed"})
_TOPIC_SAFE = r"^[A-Za-z0-9_.\-]+(/[A-Za-z0-9_.\-]+)*$"


class MqttConfig(PluginConfig):
    """The ``[mqtt]`` section."""

    host: str = "localhost"
    port: int = Field(default=1883, ge=1, le=65535)
    #: this robot's name in topics (one broker may serve several stations)
    station: str = Field(default="station1", pattern=r"^[A-Za-z0-9_.\-]+$")
    prefix: str = Field(default="emobot", pattern=_TOPIC_SAFE)
    #: MQTT client id (default ``emobot-<station>``); a second bridge with the same id takes over
    client_id: str | None = None
    username: str | None = None
    password: str | None = Field(default=None, repr=False)
    #: read the password from this file at connect time (e.g. a systemd credential)
    password_file: Path | None = None
    #: TLS on; implied by ``ca_file``. Without ``ca_file`` the system CAs are trusted.
    tls: bool = False
    ca_file: Path | None = None
    cert_file: Path | None = None
    key_file: Path | None = None
    #: skip the broker hostname check (self-signed lab brokers reached by IP); never in production
    tls_insecure: bool = False
    #: TCP_NODELAY on the client socket; off only to measure the Nagle baseline
    tcp_nodelay: bool = True
    #: event kinds bridged to MQTT
    kinds: tuple[str, ...] = DEFAULT_KINDS
    #: kinds published with QoS 0 (all others QoS 1)
    qos0_kinds: tuple[str, ...] = SENSOR_KINDS
    keepalive_s: int = Field(default=30, ge=5, le=3600)
    connect_timeout_s: float = Field(default=5.0, gt=0, le=600)
    #: a QoS 1 publish not acknowledged in this time counts as a lost connection
    ack_timeout_s: float = Field(default=10.0, gt=0, le=600)
    #: QoS 1 messages awaiting PUBACK at once
    max_inflight: int = Field(default=32, ge=1, le=65535)
    #: QoS 1 messages kept while the broker is unreachable (overflow: a Fault)
    outbox_size: int = Field(default=10_000, ge=1, le=10000000)
    #: QoS 0 messages kept while the broker is unreachable (overflow: counted drops)
    sensor_outbox_size: int = Field(default=2_000, ge=1, le=10000000)
    reconnect_initial_s: float = Field(default=0.5, gt=0, le=600)
    reconnect_max_s: float = Field(default=30.0, gt=0, le=3600)
    #: time allowed on shutdown to deliver what is queued and publish ``offline``
    flush_timeout_s: float = Field(default=2.0, gt=0, le=600)
    #: least time between two outbox-overflow Faults (each counts every drop since the last)
    fault_interval_s: float = Field(default=5.0, ge=0, le=86400)
    accept_commands: bool = False
    command_kinds: tuple[CommandKind, ...] = ("session_control", "abort")
    max_command_bytes: int = Field(default=4096, ge=64, le=1 << 20)
    #: MQTT protocol version. 5 lets the bridge declare ``max_packet_bytes`` to the broker;
    #: 3.1.1 has no such property (any packet up to 256 MB is read whole by paho)
    protocol: Literal["3.1.1", "5"] = "5"
    #: largest MQTT packet the broker may send the bridge (MQTT 5 CONNECT property Maximum
    #: Packet Size, §3.1.2.11.4): the broker drops a larger message for this client rather
    #: than send it (mosquitto does, tests/drivers/test_mqtt_bridge.py), so no inbound message
    #: can make the bridge read more than this. Must leave room for a command of
    #: ``max_command_bytes`` plus its topic and header.
    max_packet_bytes: int = Field(default=64 * 1024, ge=1024, le=268_435_455)
    #: inbound messages waiting to be handled; beyond this aiomqtt discards them
    max_queued_commands: int = Field(default=256, ge=1, le=65_536)

    @field_validator("kinds", "qos0_kinds")
    @classmethod
    def _known_kinds(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        unknown = [k for k in value if k not in EVENT_TYPES]
        if unknown:
            raise ValueError(
                f"unknown event kind(s) {', '.join(unknown)} "
                f"(known: {', '.join(sorted(EVENT_TYPES))})"
            )
        return value

    @model_validator(mode="after")
    def _consistent(self) -> MqttConfig:
        if self.password is not None and self.password_file is not None:
            raise ValueError("give password or password_file, not both")
        if (self.password is not None or self.password_file is not None) and not self.username:
            raise ValueError("a password needs a username")
        if (self.cert_file is None) != (self.key_file is None):
            raise ValueError("cert_file and key_file go together (client certificate and its key)")
        if self.reconnect_max_s < self.reconnect_initial_s:
            raise ValueError("reconnect_max_s must be >= reconnect_initial_s")
        if self.max_packet_bytes < self.max_command_bytes + 512:
            raise ValueError(
                "max_packet_bytes must exceed max_command_bytes by 512 (topic, header)"
            )
        return self

    @property
    def use_tls(self) -> bool:
        return self.tls or self.ca_file is not None or self.cert_file is not None


def make_tls_context(cfg: MqttConfig) -> ssl.SSLContext:
    """The client TLS context for ``cfg`` (CA, optional client certificate).

    Raises:
        OSError: a certificate or key file cannot be read (ssl.SSLError is an OSError).
    """
    context = ssl.create_default_context(
        ssl.Purpose.SERVER_AUTH, cafile=str(cfg.ca_file) if cfg.ca_file else None
    )
    if cfg.cert_file is not None and cfg.key_file is not None:
        context.load_cert_chain(str(cfg.cert_file), str(cfg.key_file))
    if cfg.tls_insecure:
        context.check_hostname = False
    return context


def read_password(cfg: MqttConfig) -> str | None:
    """The broker password from the config or its file (trailing newline stripped).

    Raises:
        OSError: the password file cannot be read.
    """
    if cfg.password_file is not None:
        return cfg.password_file.read_text(encoding="utf-8").rstrip("\r\n")
    return cfg.password


def make_client(cfg: MqttConfig, *, will: aiomqtt.Will | None = None) -> aiomqtt.Client:
    """An aiomqtt client configured from ``cfg`` (not yet connected).

    Raises:
        OSError: a TLS file or the password file cannot be read.
    """
    nodelay = 1 if cfg.tcp_nodelay else 0
    # Clean session (MQTT 5: clean start, and the session ends with the connection): the outbox
    # is the source of truth for what still has to go out, and commands queued by the broker
    # while the robot was away must not run late.
    if cfg.protocol == "5":
        connect = Properties(PacketTypes.CONNECT)  # type: ignore[no-untyped-call]  # paho: unannotated
        connect.MaximumPacketSize = cfg.max_packet_bytes
        session: dict[str, Any] = {"protocol": aiomqtt.ProtocolVersion.V5, "clean_start": True,
                                   "properties": connect}
    else:
        session = {"protocol": aiomqtt.ProtocolVersion.V311, "clean_session": True}
    client = aiomqtt.Client(
        cfg.host,
        cfg.port,
        username=cfg.username,
        password=read_password(cfg),
        identifier=cfg.client_id or f"emobot-{cfg.station}",
        **session,
        will=will,
        timeout=cfg.connect_timeout_s,
        keepalive=cfg.keepalive_s,
        max_inflight_messages=cfg.max_inflight,
        # Bounded: a client flooding cmd/ topics makes aiomqtt discard (and log), not grow.
        max_queued_incoming_messages=cfg.max_queued_commands,
        tls_context=make_tls_context(cfg) if cfg.use_tls else None,
        # aiomqtt applies these right after the TCP connect; paho itself never sets NODELAY.
        socket_options=[(socket.IPPROTO_TCP, socket.TCP_NODELAY, nodelay)],
    )
    # A full in-flight window is normal here, not worth aiomqtt's per-publish warning.
    client.pending_calls_threshold = cfg.max_inflight + 1
    return client


class MqttBridge(Component[MqttConfig]):
    """Bridge selected bus events to MQTT and whitelisted MQTT commands to the bus."""

    Config: ClassVar[type[PluginConfig]] = MqttConfig
    consumes: ClassVar[tuple[type[Event], ...]] = (Event,)
    emits: ClassVar[tuple[type[Event], ...]] = (DriverStatus, Fault, SessionControl, Abort)
    # One subscription sees every kind, so per-kind drop_oldest is impossible here: the bus
    # queue is large and never drops; the bounded outbox applies the QoS-specific policy.
    queue_size: ClassVar[int] = 65_536
    overflow: ClassVar[Literal["drop_oldest", "never"]] = "never"

    @classmethod
    def doctor_checks(cls, doctor: DoctorContext) -> Sequence[Check]:
        """``broker mqtt``: the broker accepts the configured credentials (and TLS)."""
        cfg = doctor.config
        if not isinstance(cfg, MqttConfig):
            return [doctor.invalid("broker")]
        section = cfg.model_dump()
        probe = functools.partial(check_broker, section, doctor.timeout_s)
        return [doctor.check("broker", f"{cfg.host}:{cfg.port}", probe, device=True)]
    # Stops after the bus has drained, so the last transitions and faults still go out.
    role: ClassVar[Literal["sensor", "handler", "actuator"]] = "handler"

    def __init__(self, config: MqttConfig, ctx: Context) -> None:
        super().__init__(config, ctx)
        assert isinstance(config, MqttConfig)
        self.cfg: MqttConfig = config
        self.base = base_topic(config.prefix, config.station)
        self.status_topic = status_topic(self.base)
        self._kinds = frozenset(config.kinds)
        self._qos0 = frozenset(config.qos0_kinds)
        self._allowed = frozenset(config.command_kinds)
        self.outbox = Outbox(config.outbox_size, config.sensor_outbox_size)
        self._inflight: dict[int, OutMessage] = {}
        self._idle = asyncio.Event()
        self._idle.set()
        #: the reconnect schedule (emobot.retry: full jitter from the run's seed, clock's sleep)
        self.backoff = ctx.backoff(self.cfg.reconnect_initial_s, self.cfg.reconnect_max_s)
        self._log = ctx.log.bind(driver="mqtt", broker=f"{config.host}:{config.port}")
        self.connected = False
        self.connections = 0
        self.sent_qos0 = 0
        self.acked_qos1 = 0
        self.resent_qos1 = 0
        self.commands_accepted = 0
        self.commands_rejected = 0
        self._reported_drops = 0
        self._last_drop_fault_ns: int | None = None
        self._last_error: str | None = None
        self._had_session = False

    # ------------------------------------------------------------------ bus side

    async def handle(self, event: Event) -> None:
        """Queue ``event`` for the broker when its kind is bridged."""
        kind = event.kind
        if kind not in self._kinds:
            return
        qos = 0 if kind in self._qos0 else 1
        key = None
        if event.source == self.ctx.source and (
            isinstance(event, DriverStatus) or getattr(event, "code", "") in _SUMMARY_FAULTS
        ):
            # The bridge's own reports while it cannot send: keep only the latest of each (the
            # overflow report carries running totals), or a long outage would fill the outbox
            # with retry statuses and overflow reports.
            key = f"{kind}:{getattr(event, 'code', '')}"
        msg = OutMessage(
            event_topic(self.base, kind),
            to_json(event).encode(),
            qos,
            event_id=event.event_id,
            key=key,
        )
        self._idle.clear()
        dropped = self.outbox.put(msg)
        if dropped is not None and dropped.qos == 1:
            self._report_drops()

    def _report_drops(self, *, force: bool = False) -> None:
        """A Fault for QoS 1 drops not yet reported, at most once per ``fault_interval_s``."""
        box = self.outbox
        new = box.dropped_qos1 - self._reported_drops
        if new <= 0:
            return
        now = self.ctx.clock.now_ns()
        last = self._last_drop_fault_ns
        if not force and last is not None and now - last < self.cfg.fault_interval_s * 1e9:
            return
        self._reported_drops = box.dropped_qos1
        self._last_drop_fault_ns = now
        message = (
            f"MQTT outbox full ({box.qos1_size} QoS 1 messages) while the broker was unreachable: "
            f"{new} more QoS 1 message(s) dropped, {box.dropped_qos1} in total "
            f"(first {box.first_dropped_qos1}, latest {box.last_dropped_qos1}); "
            "they are still in the recording"
        )
        self._log.error("driver.mqtt.outbox_overflow", dropped=new, total=box.dropped_qos1)
        self._emit(
            Fault, code="mqtt_outbox_overflow", message=message, severity="error", component="mqtt"
        )

    def _emit(self, cls: type[Event], **fields: Any) -> None:
        # On QueueFull the bus has already published a Fault and logged it.
        with contextlib.suppress(QueueFull):
            self.ctx.emit(cls, **fields)

    def _status(self, status: str, detail: str = "", attempt: int = 0) -> None:
        self._emit(DriverStatus, driver="mqtt", status=status, detail=detail, attempt=attempt)

    @property
    def stats(self) -> dict[str, int | bool]:
        """Counters for ``DriverStatus`` details, tests and benchmarks."""
        box = self.outbox
        return {
            "connected": self.connected,
            "connections": self.connections,
            "sent_qos0": self.sent_qos0,
            "acked_qos1": self.acked_qos1,
            "resent_qos1": self.resent_qos1,
            "pending_qos0": box.pending_qos0,
            "pending_qos1": box.pending_qos1 + sum(m.qos for m in self._inflight.values()),
            "dropped_qos0": box.dropped_qos0,
            "dropped_qos1": box.dropped_qos1,
            "commands_accepted": self.commands_accepted,
            "commands_rejected": self.commands_rejected,
        }

    def _detail(self) -> str:
        s = self.stats
        return (
            f"{self.cfg.host}:{self.cfg.port}{' tls' if self.cfg.use_tls else ''} as {self.base}; "
            f"qos0 sent {s['sent_qos0']} dropped {s['dropped_qos0']}; "
            f"qos1 acked {s['acked_qos1']} pending {s['pending_qos1']} resent {s['resent_qos1']} "
            f"dropped {s['dropped_qos1']}"
        )

    async def wait_idle(self, timeout_s: float) -> bool:
        """Wait until everything queued so far is delivered (QoS 1: acknowledged)."""
        try:
            async with asyncio.timeout(timeout_s):
                await self._idle.wait()
        except TimeoutError:
            return False
        return True

    # ------------------------------------------------------------------ connection loop

    async def run(self) -> None:
        """Connect, publish, reconnect with jittered backoff; on cancel, flush and say offline."""
        if self.ctx.clock.virtual:
            self._log.error("driver.mqtt.virtual_clock")
            self._emit(
                Fault,
                code="mqtt_needs_real_clock",
                severity="error",
                component="mqtt",
                message="the MQTT bridge needs clock.mode = 'real' (network timeouts cannot "
                "run on virtual time); it is inactive in this run",
            )
            self._status("stopped", "inactive on the virtual clock")
            self._kinds = frozenset()  # stop buffering what can never be sent
            return
        self._status("starting", self._detail())
        backoff = self.backoff
        try:
            while True:
                try:
                    await self._connection()
                    return  # only a clean stop ends a connection without an error
                except Exception as err:
                    leaf = _expected_error(err)
                    if leaf is None:
                        raise  # a bug, not the network: let the runtime restart the driver
                    if not self._had_session:
                        _close_orphan_sockets(leaf)
                    reason = self._on_connection_error(leaf)
                if self._had_session:
                    backoff.reset()  # the last connection worked: start the backoff over
                delay = backoff.next_delay()
                self._status(
                    "restarting", f"{reason}; retry in {delay:.2f}s; {self._detail()}",
                    backoff.attempt,
                )  # fmt: skip
                await self.ctx.clock.sleep(delay)
        finally:
            self._report_drops(force=True)
            lost = int(self.stats["pending_qos1"])
            if lost:
                self._log.error(
                    "driver.mqtt.unsent_at_stop", qos1=lost, qos0=self.outbox.pending_qos0
                )
                self._emit(
                    Fault,
                    code="mqtt_unsent_at_stop",
                    severity="warning",
                    component="mqtt",
                    message=f"{lost} QoS 1 message(s) not delivered to the broker before stop",
                )
            self._status("stopped", self._detail())

    def _on_connection_error(self, err: BaseException) -> str:
        """Log and report one failed or lost connection; returns the reason for the status."""
        text = f"{type(err).__name__}: {err}" if str(err) else type(err).__name__
        if self._had_session:
            self._log.warning("driver.mqtt.disconnected", error=text)
            self._last_error = None
            return f"connection lost ({text})"
        if text != self._last_error:
            # Tell an operator once per distinct error, not on every retry. Refused credentials
            # or a bad certificate will not fix themselves (error); an unreachable broker may
            # just be restarting (warning).
            refused = isinstance(err, aiomqtt.MqttCodeError | ssl.SSLError) or any(
                isinstance(e, ssl.SSLError) for e in (err.__cause__, err.__context__)
            )
            self._log.error("driver.mqtt.connect_failed", error=text)
            self._emit(
                Fault,
                code="mqtt_connect_failed",
                severity="error" if refused else "warning",
                component="mqtt",
                message=f"cannot connect to MQTT broker {self.cfg.host}:{self.cfg.port}: {text}",
            )
        self._last_error = text
        return f"connect failed ({text})"

    def _requeue_inflight(self) -> None:
        if self._inflight:
            self.resent_qos1 += sum(1 for m in self._inflight.values() if m.qos == 1)
            self.outbox.requeue(self._inflight.values())
            self._inflight.clear()

    async def _connection(self) -> None:
        self._had_session = False
        will = aiomqtt.Will(self.status_topic, STATUS_OFFLINE, qos=1, retain=True)
        client = make_client(self.cfg, will=will)
        await self._connect(client)
        async with contextlib.AsyncExitStack() as stack:
            stack.push_async_exit(client)  # connected: disconnect on the way out
            self.connected = self._had_session = True
            self.connections += 1
            self._last_error = None
            self._log.info("driver.mqtt.connected", connections=self.connections)
            try:
                await client.publish(
                    self.status_topic,
                    STATUS_ONLINE,
                    qos=1,
                    retain=True,
                    timeout=self.cfg.ack_timeout_s,
                )
                if self.cfg.accept_commands:
                    await client.subscribe(
                        command_filter(self.base), qos=1, timeout=self.cfg.ack_timeout_s
                    )
                self._status("running", self._detail())
                self._report_drops(force=True)
                # The session runs in its own task so that a stop does not cancel publishes in
                # flight (they would be sent twice): it keeps sending while _drain waits.
                session = asyncio.create_task(self._session(client), name="mqtt:session")
                try:
                    await asyncio.shield(session)
                except asyncio.CancelledError:
                    if not session.done():
                        await self._drain(session)
                    raise
                finally:
                    if not session.done():
                        session.cancel()
                    await asyncio.gather(session, return_exceptions=True)
            except asyncio.CancelledError:
                await self._goodbye(client)
                raise
            finally:
                self.connected = False
                # Whatever the broker has not acknowledged goes back in front of the outbox.
                self._requeue_inflight()

    async def _session(self, client: aiomqtt.Client) -> None:
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self._receive(client), name="mqtt:receive")
            tg.create_task(self._send(client, tg), name="mqtt:send")

    async def _drain(self, session: asyncio.Task[None]) -> None:
        """On stop: let the running session deliver the outbox, up to ``flush_timeout_s``."""
        idle = asyncio.ensure_future(self._idle.wait())
        try:
            await asyncio.wait(
                {idle, session},
                timeout=self.cfg.flush_timeout_s,
                return_when=asyncio.FIRST_COMPLETED,
            )
        finally:
            idle.cancel()

    async def _connect(self, client: aiomqtt.Client) -> None:
        """Connect; a stop arriving meanwhile waits for the connect, then flushes and leaves.

        Stopping right after a burst of events (a short run, a quick restart) must not drop what
        is queued just because the first connect was still in progress; and abandoning a
        half-made connection would orphan paho's socket. The wait is bounded by the connect
        timeout, the flush by ``flush_timeout_s``.
        """
        connecting = asyncio.ensure_future(client.__aenter__())
        # Retrieve its outcome even if nobody awaits it any more (no "never retrieved" noise).
        connecting.add_done_callback(lambda t: t.cancelled() or t.exception())
        try:
            await asyncio.shield(connecting)
        except asyncio.CancelledError:
            if not connecting.done():
                try:
                    async with asyncio.timeout(self.cfg.connect_timeout_s + 1.0):
                        await asyncio.shield(connecting)
                except (TimeoutError, aiomqtt.MqttError, OSError):
                    raise asyncio.CancelledError from None
            if connecting.cancelled() or connecting.exception() is not None:
                raise
            try:
                await self._goodbye(client)
            finally:
                with contextlib.suppress(aiomqtt.MqttError, OSError, TimeoutError):
                    await client.__aexit__(None, None, None)
            raise

    async def _send(self, client: aiomqtt.Client, tg: asyncio.TaskGroup) -> None:
        window = asyncio.Semaphore(self.cfg.max_inflight)
        box = self.outbox
        while True:
            # Take a window slot *before* popping: a message must never be held only in a local
            # variable across an await, or a cancellation there would lose it silently.
            await window.acquire()
            msg = box.pop()
            if msg is None:
                window.release()
                if not self._inflight:
                    self._idle.set()
                await box.wait()
                continue
            # Both QoS go through the window: QoS 1 stays in flight until its PUBACK, QoS 0
            # until paho has written it to the socket.
            self._inflight[msg.seq] = msg
            tg.create_task(self._publish(client, msg, window), name="mqtt:publish")

    async def _publish(
        self, client: aiomqtt.Client, msg: OutMessage, window: asyncio.Semaphore
    ) -> None:
        try:
            await client.publish(
                msg.topic,
                msg.payload,
                qos=msg.qos,
                retain=msg.retain,
                timeout=self.cfg.ack_timeout_s,
            )
        finally:
            window.release()
        if self._inflight.pop(msg.seq, None) is not None:
            if msg.qos:
                self.acked_qos1 += 1
            else:
                self.sent_qos0 += 1
        if not self._inflight and not len(self.outbox):
            self._idle.set()

    async def _receive(self, client: aiomqtt.Client) -> None:
        # Iterating also notices a lost connection (MqttError), commands accepted or not.
        async for message in client.messages:
            try:
                self._on_command(str(message.topic), message.payload, retained=message.retain)
            except Exception as err:  # a bug in command handling must not end the connection
                self.commands_rejected += 1
                self._log.exception("driver.mqtt.command_error", topic=str(message.topic))
                self._emit(
                    Fault,
                    code="mqtt_command_error",
                    message=f"MQTT {message.topic}: command not handled ({type(err).__name__})",
                    severity="error",
                    component="mqtt",
                )

    def _on_command(self, topic: str, payload: Any, *, retained: bool) -> None:
        kind = command_kind(self.base, topic)
        if kind is None:
            return
        raw = payload if isinstance(payload, bytes | bytearray) else str(payload or "").encode()
        if not raw:
            return  # deletes a retained message (see drivers.mqtt.protocol); not a command
        try:
            if len(raw) > self.cfg.max_command_bytes:  # before any copy or parse
                raise CommandRejected(
                    "mqtt_bad_command",
                    f"payload of {len(raw)} bytes, over max_command_bytes "
                    f"({self.cfg.max_command_bytes})",
                )
            if retained:
                raise CommandRejected(
                    "mqtt_command_refused",
                    f"retained message on {topic} refused (commands must not be retained)",
                )
            cls, fields = parse_command(
                kind, bytes(raw), allowed=self._allowed, max_bytes=self.cfg.max_command_bytes
            )
        except CommandRejected as err:
            self.commands_rejected += 1
            self._log.warning(
                "driver.mqtt.command_rejected", topic=topic, code=err.code, error=str(err)
            )
            self._emit(
                Fault,
                code=err.code,
                message=f"MQTT {topic}: {err}",
                severity="warning",
                component="mqtt",
            )
            return
        self.commands_accepted += 1
        self._log.info("driver.mqtt.command", topic=topic, kind=kind)
        self._emit(cls, **fields)

    async def _goodbye(self, client: aiomqtt.Client) -> None:
        """On stop: deliver what is queued (bounded in time), then retain ``offline``."""
        self._requeue_inflight()
        box = self.outbox
        try:
            async with asyncio.timeout(self.cfg.flush_timeout_s):
                while (msg := box.pop()) is not None:
                    try:
                        await client.publish(
                            msg.topic,
                            msg.payload,
                            qos=msg.qos,
                            retain=msg.retain,
                            timeout=self.cfg.ack_timeout_s,
                        )
                    except BaseException:
                        box.requeue([msg])
                        raise
                    if msg.qos == 1:
                        self.acked_qos1 += 1
                    else:
                        self.sent_qos0 += 1
                await client.publish(
                    self.status_topic,
                    STATUS_OFFLINE,
                    qos=1,
                    retain=True,
                    timeout=self.cfg.ack_timeout_s,
                )
        except (TimeoutError, aiomqtt.MqttError, OSError) as err:
            self._log.warning("driver.mqtt.flush_incomplete", error=f"{type(err).__name__}: {err}")
        self._idle.set()


def _close_orphan_sockets(err: BaseException) -> None:
    """Close sockets left open by a failed connect.

    NB: paho-mqtt 2.x does not close the ``SSLSocket`` of a failed TLS handshake (its
    ``_ssl_wrap_socket`` lets the exception escape with the socket in a local variable), so a
    long outage with a bad certificate would pile up file descriptors until the garbage
    collector runs. The socket is still reachable from the exception's traceback: close it.
    """
    seen: set[int] = set()
    todo: list[BaseException | None] = [err]
    while todo:
        exc = todo.pop()
        if exc is None or id(exc) in seen:
            continue
        seen.add(id(exc))
        todo.extend((exc.__cause__, exc.__context__))
        for frame, _ in traceback.walk_tb(exc.__traceback__):
            for value in frame.f_locals.values():
                if isinstance(value, socket.socket) and value.fileno() != -1:
                    value.close()


def _expected_error(err: BaseException) -> BaseException | None:
    """The first network error inside ``err`` (possibly an exception group), or None when
    anything in it is not a network error."""
    if isinstance(err, BaseExceptionGroup):
        leaves = [_expected_error(e) for e in err.exceptions]
        return None if any(leaf is None for leaf in leaves) else leaves[0]
    return err if isinstance(err, aiomqtt.MqttError | OSError) else None


__all__ = ["COMMANDS", "DEFAULT_KINDS", "SENSOR_KINDS", "MqttBridge", "MqttConfig", "make_client"]
