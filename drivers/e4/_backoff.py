"""Jittered exponential backoff shared by the E4 drivers."""

from __future__ import annotations

import random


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
