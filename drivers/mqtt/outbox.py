"""The bridge's bounded outbox: what waits for the broker, and what it cost to wait.

Two queues share one sequence counter so messages leave in the order they were put:

* QoS 0 (sensor streams) — a ring: when full the oldest is dropped and counted. Losing sensor
  samples while the broker is away is expected; they are in the recording anyway.
* QoS 1 (decisions, transitions, faults, status) — bounded too, because memory is, but every
  drop is counted *and* remembered (first and last event id) so the bridge can report it as a
  ``Fault``: a QoS 1 message is never lost silently.

Messages handed to the broker but not yet acknowledged are the bridge's business (its
in-flight table); after a lost connection it gives them back with :meth:`Outbox.requeue`, which
puts them in front, in their original order, even past the bound (they were admitted once).
"""

from __future__ import annotations

import asyncio
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field


@dataclass(slots=True)
class OutMessage:
    """One MQTT publish waiting to go out."""

    topic: str
    payload: bytes
    qos: int
    retain: bool = False
    event_id: str = ""
    #: messages with the same key replace each other while queued (latest-value summaries)
    key: str | None = None
    seq: int = field(default=0, compare=False)


class Outbox:
    """Two bounded FIFO queues (QoS 0 and QoS 1) drained in put order (see module doc)."""

    def __init__(self, qos1_size: int, qos0_size: int) -> None:
        if qos1_size < 1 or qos0_size < 1:
            raise ValueError("outbox sizes must be >= 1")
        self.qos1_size = qos1_size
        self.qos0_size = qos0_size
        self._q0: deque[OutMessage] = deque()
        self._q1: deque[OutMessage] = deque()
        self._seq = 0
        self._nonempty = asyncio.Event()
        self._keyed: dict[str, OutMessage] = {}
        #: QoS 0 messages dropped because the ring was full
        self.dropped_qos0 = 0
        #: QoS 1 messages dropped because the queue was full (each one reported as a Fault)
        self.dropped_qos1 = 0
        #: event ids of the first and the latest dropped QoS 1 message
        self.first_dropped_qos1: str | None = None
        self.last_dropped_qos1: str | None = None

    def __len__(self) -> int:
        return len(self._q0) + len(self._q1)

    @property
    def pending_qos0(self) -> int:
        return len(self._q0)

    @property
    def pending_qos1(self) -> int:
        return len(self._q1)

    def put(self, msg: OutMessage) -> OutMessage | None:
        """Queue ``msg``; returns the message dropped to make room, if any.

        A message with a ``key`` already queued under that key replaces it in place (no drop):
        the bridge's own status and overflow reports are summaries, only the latest matters,
        and this keeps them from crowding out, or being displaced by, each other.
        """
        if msg.key is not None:
            queued = self._keyed.get(msg.key)
            if queued is not None:
                queued.topic, queued.payload, queued.event_id = msg.topic, msg.payload, msg.event_id
                return None
            self._keyed[msg.key] = msg
        self._seq += 1
        msg.seq = self._seq
        dropped: OutMessage | None = None
        if msg.qos == 0:
            if len(self._q0) >= self.qos0_size:
                dropped = self._forget(self._q0.popleft())
                self.dropped_qos0 += 1
            self._q0.append(msg)
        else:
            if len(self._q1) >= self.qos1_size:
                # Drop the oldest: a dashboard wants the present, and the recording keeps all.
                dropped = self._forget(self._q1.popleft())
                self.dropped_qos1 += 1
                if self.first_dropped_qos1 is None:
                    self.first_dropped_qos1 = dropped.event_id
                self.last_dropped_qos1 = dropped.event_id
            self._q1.append(msg)
        self._nonempty.set()
        return dropped

    def pop(self) -> OutMessage | None:
        """The message put earliest, or None when both queues are empty."""
        q0, q1 = self._q0, self._q1
        if q0 and (not q1 or q0[0].seq < q1[0].seq):
            msg = q0.popleft()
        elif q1:
            msg = q1.popleft()
        else:
            return None
        if not q0 and not q1:
            self._nonempty.clear()
        return self._forget(msg)

    def _forget(self, msg: OutMessage) -> OutMessage:
        if msg.key is not None and self._keyed.get(msg.key) is msg:
            del self._keyed[msg.key]
        return msg

    def requeue(self, msgs: Iterable[OutMessage]) -> None:
        """Put unacknowledged messages back in front, oldest first, ignoring the bound."""
        for msg in sorted(msgs, key=lambda m: m.seq, reverse=True):
            (self._q0 if msg.qos == 0 else self._q1).appendleft(msg)
        if self._q0 or self._q1:
            self._nonempty.set()

    async def wait(self) -> None:
        """Return once something is queued."""
        await self._nonempty.wait()
