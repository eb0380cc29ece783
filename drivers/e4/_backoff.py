"""Jittered exponential backoff shared by the E4 drivers."""

from __future__ import annotations

import random
from collections.abc import Awaitable, Callable
from typing import Any

from emobot.errors import DeviceUnavailable


class Backoff:
    """Delays for reconnect attempt 1, 2, ...: ``initial * 2**(n-1)`` capped at ``maximum``.

    Each delay is drawn uniformly from its upper half ("equal jitter"), so two drivers that
    lost the same server do not retry in lock-step yet never retry immediately. Seeded from
    the run seed, so a run's retry schedule is reproducible.
    """

    __slots__ = ("_rng", "attempt", "initial_s", "maximum_s")

    def __init__(self, initial_s: float, maximum_s: float, *, seed: int = 0) -> None:
        self.initial_s = initial_s
        self.maximum_s = max(initial_s, maximum_s)
        self.attempt = 0
        self._rng = random.Random(seed)

    def next_delay(self) -> float:
        """Count one more failed attempt and return how long to wait before the next one."""
        self.attempt += 1
        cap = min(self.maximum_s, self.initial_s * 2 ** min(self.attempt - 1, 30))
        return self._rng.uniform(cap / 2, cap)

    def reset(self) -> None:
        """A connection succeeded: the next failure starts from ``initial_s`` again."""
        self.attempt = 0


async def reconnect_forever(
    session: Callable[[Backoff], Awaitable[None]],
    backoff: Backoff,
    *,
    max_attempts: int,
    target: str,
    status: Callable[..., None],
    sleep: Callable[[float], Awaitable[None]],
    log: Any,
    log_event: str,
) -> None:
    """Run ``session`` again after each ``DeviceUnavailable``, waiting out ``backoff``.

    Each retry is reported (``restarting`` with the attempt and delay); after ``max_attempts``
    consecutive failures (0: never) it reports ``failed`` and raises ``DeviceUnavailable``,
    handing over to the runtime's own restart.
    """
    while True:
        try:
            await session(backoff)
        except DeviceUnavailable as err:
            delay = backoff.next_delay()
            if max_attempts and backoff.attempt >= max_attempts:
                status(
                    "failed",
                    f"giving up after {backoff.attempt} attempt(s): {err}",
                    attempt=backoff.attempt,
                )
                raise DeviceUnavailable(
                    f"{target}: gave up after {backoff.attempt} attempt(s): {err}"
                ) from err
            log.warning(
                log_event, reason=str(err), attempt=backoff.attempt, delay_s=round(delay, 3)
            )
            status("restarting", f"{err}; retrying in {delay:.1f} s", attempt=backoff.attempt)
            await sleep(delay)
