"""An asyncio rosbridge v2 client on ``websockets``.

One :class:`RosbridgeClient` owns one websocket to a rosbridge server (``rosbridge_server``'s
``rosbridge_websocket``, port 9090 by default). It keeps a registry of what the application
asked for — advertised topics (with the last message of latched ones), subscriptions, pending
service calls — so that after the socket drops it reconnects with jittered exponential backoff
(:class:`emobot.retry.Backoff`, full jitter on the injected clock)
and restores every advertisement, the latched messages and every subscription before it reports
itself connected again. Pending service calls fail with :class:`ConnectionLost`; a ROS 1
rosbridge server never answers a call sent over a socket that has since closed.

What the server does *not* do matters more than what it does: it sends no error frame for a
bad ``publish``, so anything the application needs confirmed must be confirmed from a state
topic (see :mod:`drivers.baxter.driver`).

Real-server facts this client follows (rosbridge_suite ``ros1`` 0.11; see
:mod:`drivers.ros.protocol`): ``fragment_size`` is connection-wide, so it is a constructor
argument sent with every subscription (never per call); every publish to a latched topic
repeats ``"latch": true``; inbound frames are parsed under :func:`emobot.wirejson.loads`'s
limits and reassembled within :class:`~drivers.ros.protocol.FragmentBuffer`'s bounds. No frame
makes :meth:`RosbridgeClient.run` exit: bad ones are logged and counted, a frame over the size
limit closes the socket and the client reconnects.

A large publish (a 2.5 MB face image) can be sent as client ``fragment`` frames
(``publish(..., fragment_chars=N)``, reassembled by the server's ``Defragment`` capability) so
that no single websocket frame holds the server's reader for long, and/or as a binary frame
(``binary=True``): autobahn validates UTF-8 only on text frames, and the ROS 1 protocol decodes
a binary payload itself (``Protocol.incoming``). Binary JSON frames depend on the server
version: confirm them on the lab's server before switching them on.

Typical use::

    client = RosbridgeClient("ws://baxter.local:9090", clock=clock)
    async with asyncio.TaskGroup() as tg:
        tg.create_task(client.run(), name="rosbridge")
        await client.advertise("/robot/xdisplay", "sensor_msgs/Image", latch=True)
        await client.subscribe("/robot/state", "baxter_core_msgs/AssemblyState", on_state)
        await client.wait_connected(5.0)
        values = await client.call_service("/some/service", {...}, timeout_s=2.0)
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import structlog
import websockets
from websockets.asyncio.client import ClientConnection, connect

from drivers.ros import protocol
from emobot.clock import Clock
from emobot.errors import DeviceUnavailable
from emobot.retry import Backoff, derive_rng

MessageCallback = Callable[[dict[str, Any]], None]
LinkCallback = Callable[[Literal["connected", "disconnected"], str, int], None]

_LOGGER = structlog.get_logger("drivers.ros.client")


class RosbridgeError(DeviceUnavailable):
    """Base of the client's expected failures (the robot or the link, not our code)."""


class NotConnected(RosbridgeError):
    """The websocket is down right now (the client keeps reconnecting)."""


class ConnectionLost(RosbridgeError):
    """The websocket closed while a service call was waiting for its answer."""


class ServiceFailed(RosbridgeError):
    """The server answered ``result: false``; the message is its error string."""


class ServiceTimeout(RosbridgeError):
    """No ``service_response`` arrived in time."""


@dataclass
class _Subscription:
    id: str
    topic: str
    msg_type: str
    callback: MessageCallback
    throttle_rate_ms: int
    queue_length: int
    #: exceptions raised by the callback so far
    errors: int = 0

    def frame(self, fragment_size: int | None) -> dict[str, Any]:
        return protocol.subscribe(
            self.topic,
            self.msg_type,
            id_=self.id,
            throttle_rate_ms=self.throttle_rate_ms,
            queue_length=self.queue_length,
            fragment_size=fragment_size,
        )


@dataclass
class _Advertisement:
    id: str
    topic: str
    msg_type: str
    latch: bool
    queue_size: int
    #: last message published on a latched topic, re-published after a reconnect (the server
    #: drops our publisher, and with it the latched value, 10 s after the socket closes), with
    #: the fragment/binary options it was first sent with
    last: dict[str, Any] | None = None
    fragment_chars: int | None = None
    binary: bool = False


class RosbridgeClient:
    """A reconnecting rosbridge v2 client (see the module docstring)."""

    def __init__(
        self,
        url: str,
        *,
        clock: Clock,
        name: str = "rosbridge",
        open_timeout_s: float = 5.0,
        close_timeout_s: float = 1.0,
        backoff_initial_s: float = 0.5,
        backoff_max_s: float = 10.0,
        ping_interval_s: float | None = 10.0,
        seed: int = 0,
        backoff: Backoff | None = None,
        on_link: LinkCallback | None = None,
        fragment_size: int | None = None,
        max_frame_bytes: int = protocol.MAX_FRAME_BYTES,
    ) -> None:
        """See the module docstring.

        Args:
            fragment_size: ask the server to fragment every outgoing message larger than this
                many characters. Connection-wide on the real server (service responses too):
                sent with every subscription, so it holds again after a reconnect.
            max_frame_bytes: the largest inbound frame (and reassembled message) accepted; a
                larger frame closes the socket (the client reconnects).
            backoff: the reconnect schedule (a component passes ``ctx.backoff(...)``); default
                an :class:`~emobot.retry.Backoff` over ``backoff_initial_s``/``backoff_max_s``
                with jitter from :func:`~emobot.retry.derive_rng` of ``seed`` and ``name``.
        """
        if fragment_size is not None and fragment_size < 1:
            raise ValueError(f"fragment_size must be >= 1, got {fragment_size}")
        if not url.startswith(("ws://", "wss://")):
            raise ValueError(f"rosbridge url must start with ws:// or wss://, got {url!r}")
        self.url = url
        self.clock = clock
        self.name = name
        self.open_timeout_s = open_timeout_s
        self.close_timeout_s = close_timeout_s
        self.backoff_initial_s = backoff_initial_s
        self.backoff_max_s = backoff_max_s
        self.ping_interval_s = ping_interval_s
        self.on_link = on_link
        self.backoff = backoff or Backoff(
            backoff_initial_s, backoff_max_s, rng=derive_rng(seed, name)
        )
        self._ids = itertools.count(1)
        self._ws: ClientConnection | None = None
        self._connected = asyncio.Event()
        self._subs: dict[str, _Subscription] = {}
        self._advs: dict[str, _Advertisement] = {}
        self._calls: dict[str, asyncio.Future[dict[str, Any]]] = {}
        self.fragment_size = fragment_size
        self.max_frame_bytes = max_frame_bytes
        self._fragments = protocol.FragmentBuffer(max_message_bytes=max_frame_bytes)
        self._frag_ids = itertools.count()
        self._log = _LOGGER.bind(client=name, url=url)
        #: completed connections so far (1 after the first connect)
        self.connections = 0
        #: frames from the server that were not valid rosbridge (logged and skipped)
        self.bad_frames = 0
        self.last_error = ""

    # ------------------------------------------------------------------ state

    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    async def wait_connected(self, timeout_s: float) -> bool:
        """True once connected (advertisements and subscriptions restored), False on timeout."""
        if self._connected.is_set():
            return True
        try:
            async with asyncio.timeout(timeout_s):
                await self._connected.wait()
        except TimeoutError:
            return False
        return True

    def _next_id(self, op: str, name: str) -> str:
        return f"{op}:{name}:{next(self._ids)}"

    # ------------------------------------------------------------------ connection loop

    async def run(self) -> None:
        """Connect, serve, reconnect with jittered backoff — until cancelled."""
        backoff = self.backoff
        try:
            while True:
                try:
                    async with connect(
                        self.url,
                        max_size=self.max_frame_bytes,
                        open_timeout=self.open_timeout_s,
                        ping_interval=self.ping_interval_s,
                        ping_timeout=self.ping_interval_s,
                        close_timeout=self.close_timeout_s,
                    ) as ws:
                        backoff.reset()
                        await self._serve(ws)
                    reason = "server closed the connection"
                except asyncio.CancelledError:
                    raise
                except (OSError, TimeoutError, websockets.exceptions.WebSocketException) as err:
                    reason = f"{type(err).__name__}: {err}".rstrip(": ")
                except Exception as err:  # a bug must not end the link for good: log, retry
                    self._log.exception("rosbridge.internal_error")
                    reason = f"internal error: {err!r}"
                finally:
                    self._link_down()
                self.last_error = reason
                delay = backoff.next_delay()
                attempt = backoff.attempt
                self._log.warning(
                    "rosbridge.disconnected",
                    reason=reason,
                    attempt=attempt,
                    retry_s=round(delay, 3),
                )
                if self.on_link is not None:
                    self.on_link("disconnected", reason, attempt)
                await self.clock.sleep(delay)  # the injected clock (virtual in tests)
        finally:
            self._link_down()

    async def _serve(self, ws: ClientConnection) -> None:
        self._ws = ws
        # Restore what the application asked for before anyone may use the link. The reader is
        # not running yet, but the server only needs our frames here.
        for adv in list(self._advs.values()):
            await ws.send(protocol.encode(self._advertise_frame(adv)))
        for sub in list(self._subs.values()):
            await ws.send(protocol.encode(sub.frame(self.fragment_size)))
        # Latched values last: a face is 2.5 MB and must not hold up the subscriptions.
        for adv in list(self._advs.values()):
            if adv.last is not None:
                await self._send_texts(
                    ws,
                    protocol.publish(adv.topic, adv.last, latch=adv.latch),
                    fragment_chars=adv.fragment_chars,
                    binary=adv.binary,
                )
        self.connections += 1
        self._connected.set()
        self._log.info("rosbridge.connected", connections=self.connections)
        if self.on_link is not None:
            self.on_link("connected", f"connected to {self.url}", 0)
        async for text in ws:
            try:
                self._on_frame(text)
            except Exception:  # never let one frame end the link (or run())
                self.bad_frames += 1
                self._log.exception("rosbridge.frame_error")

    def _link_down(self) -> None:
        self._connected.clear()
        self._ws = None
        calls, self._calls = self._calls, {}
        for fut in calls.values():
            if not fut.done():
                fut.set_exception(
                    ConnectionLost(f"rosbridge {self.url}: connection lost during call")
                )

    # ------------------------------------------------------------------ inbound

    def _on_frame(self, text: str | bytes) -> None:
        try:
            frame = protocol.decode(text)
            if frame["op"] == "fragment":
                now = self.clock.now_s()
                self._fragments.expire(now)
                whole = self._fragments.add(frame, now_s=now)
                if whole is None:
                    return
                frame = whole
        except protocol.ProtocolError as err:
            self.bad_frames += 1
            self._log.warning("rosbridge.bad_frame", error=str(err))
            return
        op = frame["op"]
        if op == "publish":
            self._deliver(frame)
        elif op == "service_response":
            self._resolve(frame)
        elif op == "status":
            self._log.info(
                "rosbridge.status",
                level=frame.get("level"),
                msg=frame.get("msg"),
                id=frame.get("id"),
            )
        else:
            self._log.debug("rosbridge.ignored_op", op=op)

    def _deliver(self, frame: dict[str, Any]) -> None:
        topic, msg = frame.get("topic"), frame.get("msg")
        if not isinstance(topic, str) or not isinstance(msg, dict):
            self.bad_frames += 1
            return
        for sub in [s for s in self._subs.values() if s.topic == topic]:
            try:
                sub.callback(msg)
            except Exception as err:  # one bad callback must not kill the link
                # The traceback once per subscription, then a count: a topic at 100 Hz with a
                # broken callback must not spend the loop rendering tracebacks.
                sub.errors += 1
                if sub.errors == 1:
                    self._log.exception(
                        "rosbridge.callback_error", topic=topic, subscription=sub.id
                    )
                elif sub.errors % 1000 == 0:
                    self._log.warning(
                        "rosbridge.callback_error",
                        topic=topic,
                        subscription=sub.id,
                        error=repr(err),
                        errors=sub.errors,
                    )

    def _resolve(self, frame: dict[str, Any]) -> None:
        fut = self._calls.pop(str(frame.get("id")), None)
        if fut is None or fut.done():
            self._log.info(
                "rosbridge.late_response", id=frame.get("id"), service=frame.get("service")
            )
            return
        values = frame.get("values")
        if frame.get("result") is False:
            fut.set_exception(ServiceFailed(f"{frame.get('service')}: {values}"))
        elif values is None:
            fut.set_result({})
        elif isinstance(values, dict):
            fut.set_result(values)
        else:
            fut.set_exception(
                ServiceFailed(f"{frame.get('service')}: unexpected values {values!r}")
            )

    # ------------------------------------------------------------------ outbound

    async def _send(
        self,
        frame: dict[str, Any],
        *,
        fragment_chars: int | None = None,
        binary: bool = False,
        text: str | None = None,
    ) -> int:
        ws = self._ws
        if ws is None:
            raise NotConnected(
                f"rosbridge {self.url} is not connected ({self.last_error or 'connecting'})"
            )
        try:
            return await self._send_texts(
                ws, frame, fragment_chars=fragment_chars, binary=binary, text=text
            )
        except websockets.exceptions.ConnectionClosed as err:
            raise NotConnected(f"rosbridge {self.url}: connection closed ({err})") from None

    async def _send_texts(
        self,
        ws: ClientConnection,
        frame: dict[str, Any],
        *,
        fragment_chars: int | None,
        binary: bool,
        text: str | None = None,
    ) -> int:
        if text is None:
            text = protocol.encode(frame)
        if fragment_chars is not None and len(text) > fragment_chars:
            # ids are global on the real server (one list for every client): make them ours
            fid = f"{self.name}:{frame.get('op')}:{next(self._frag_ids)}"
            texts = [
                protocol.encode(f) for f in protocol.fragments(text, id_=fid, size=fragment_chars)
            ]
        else:
            texts = [text]
        for part in texts:
            await ws.send(part.encode("utf-8") if binary else part)
        return len(text)

    def _advertise_frame(self, adv: _Advertisement) -> dict[str, Any]:
        return protocol.advertise(
            adv.topic, adv.msg_type, id_=adv.id, latch=adv.latch, queue_size=adv.queue_size
        )

    async def advertise(
        self, topic: str, msg_type: str, *, latch: bool = False, queue_size: int = 1
    ) -> None:
        """Declare that we publish ``topic``; restored after every reconnect."""
        adv = self._advs.get(topic)
        if adv is not None and adv.msg_type == msg_type and adv.latch == latch:
            return
        adv = _Advertisement(self._next_id("advertise", topic), topic, msg_type, latch, queue_size)
        self._advs[topic] = adv
        if self._ws is not None:
            with contextlib.suppress(NotConnected):  # the reconnect restores it
                await self._send(self._advertise_frame(adv))

    async def unadvertise(self, topic: str) -> None:
        adv = self._advs.pop(topic, None)
        if adv is not None and self._ws is not None:
            with contextlib.suppress(NotConnected):
                await self._send(protocol.unadvertise(topic, id_=adv.id))

    async def publish(
        self,
        topic: str,
        msg: dict[str, Any],
        *,
        fragment_chars: int | None = None,
        binary: bool = False,
    ) -> int:
        """Publish on an advertised topic; returns the characters sent. No confirmation exists.

        A latched topic remembers ``msg`` and re-publishes it after a reconnect, so it reaches
        the robot even when this call raises :class:`NotConnected`; every publish on it
        carries ``"latch": true``. ``fragment_chars`` splits a larger frame into client
        ``fragment`` frames (sent in order); ``binary`` sends binary websocket frames (see the
        module docstring).

        Raises:
            KeyError: ``topic`` was never advertised (a programming error).
            ValueError: ``msg`` is not JSON-encodable (NaN, infinity): nothing is sent or kept.
            NotConnected: the link is down.
        """
        adv = self._advs[topic]
        frame = protocol.publish(topic, msg, latch=adv.latch)
        text = protocol.encode(frame)  # ValueError (NaN...) before anything is remembered
        if adv.latch:
            adv.last, adv.fragment_chars, adv.binary = msg, fragment_chars, binary
        return await self._send(frame, fragment_chars=fragment_chars, binary=binary, text=text)

    async def subscribe(
        self,
        topic: str,
        msg_type: str,
        callback: MessageCallback,
        *,
        throttle_rate_ms: int = 0,
        queue_length: int = 0,
    ) -> str:
        """Call ``callback(msg)`` for every message on ``topic``; returns the subscription id.

        The callback runs on the event loop and must not block. Subscriptions are restored
        after every reconnect.
        """
        sub = _Subscription(
            self._next_id("subscribe", topic),
            topic,
            msg_type,
            callback,
            throttle_rate_ms,
            queue_length,
        )
        self._subs[sub.id] = sub
        if self._ws is not None:
            with contextlib.suppress(NotConnected):
                await self._send(sub.frame(self.fragment_size))
        return sub.id

    async def unsubscribe(self, sub_id: str) -> None:
        sub = self._subs.pop(sub_id, None)
        if sub is not None and self._ws is not None:
            with contextlib.suppress(NotConnected):
                await self._send(protocol.unsubscribe(sub.topic, id_=sub.id))

    async def call_service(
        self, service: str, args: dict[str, Any] | None = None, *, timeout_s: float
    ) -> dict[str, Any]:
        """Call a ROS service; returns its response ``values``.

        Raises:
            NotConnected: the link is down when the call is made.
            ConnectionLost: the link dropped before the answer came.
            ServiceFailed: the server answered ``result: false`` (message = its error string).
            ServiceTimeout: no answer within ``timeout_s``.
        """
        call_id = self._next_id("call_service", service)
        fut: asyncio.Future[dict[str, Any]] = asyncio.get_running_loop().create_future()
        self._calls[call_id] = fut
        try:
            await self._send(protocol.call_service(service, args, id_=call_id))
            async with asyncio.timeout(timeout_s):
                return await fut
        except TimeoutError:
            raise ServiceTimeout(f"{service}: no response within {timeout_s:g} s") from None
        finally:
            self._calls.pop(call_id, None)

    async def close(self) -> None:
        """Close the websocket (``run`` then reconnects unless it is cancelled too)."""
        ws = self._ws
        if ws is not None:
            await ws.close()
