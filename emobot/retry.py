"""The one backoff of emobot: capped exponential delays with full jitter, on the injected clock.

Every retry loop (the runtime's restart of a failing component, the E4, rosbridge and MQTT
reconnects) uses :class:`Backoff`::

    backoff = ctx.backoff(initial_s=0.5, maximum_s=30.0)      # seeded from the run's RNG
    while True:
        try:
            await connect_and_serve()
            backoff.reset()
        except ConnectionError:
            if backoff.exhausted:
                raise
            await backoff.wait(ctx.clock)

* **Full jitter** (AWS Architecture Blog, "Exponential Backoff And Jitter", 2015): the delay for
  attempt *n* is drawn uniformly from ``[0, min(maximum, initial * multiplier**(n-1))]``; of the
  schemes compared there it spreads competing clients best and wastes the least time.
* **Seeded**: the draws come from a ``random.Random`` the caller passes (the runtime derives one
  per component from the run's master seed), so a simulated run's retry schedule is
  reproducible and never touches the global RNG.
* **The clock's sleep**: :meth:`Backoff.wait` sleeps through the given :class:`~emobot.clock.Clock`,
  so on the virtual clock a retry costs no wall time.
* **No overflow** at any attempt count: the exponent stops growing once the ceiling reaches
  ``maximum`` (a plain ``2 ** (attempt - 1)`` overflows a float after 1,024 attempts).

Written here rather than taken from ``tenacity``/``backoff``: both wrap a callable and sleep
with ``asyncio.sleep``/``time.sleep`` and their own global RNG, while our loops need the
injected clock, a seeded RNG and the attempt count for their ``DriverStatus`` reports — the
whole policy is the dozen lines below.
"""

from __future__ import annotations

import math
import random
from typing import Protocol


class _Sleeper(Protocol):
    async def sleep(self, seconds: float) -> None: ...


class Backoff:
    """Delays for retry attempt 1, 2, …: ``uniform(0, min(maximum, initial * multiplier**(n-1)))``.

    Args:
        initial_s: ceiling of the first delay (> 0).
        maximum_s: the largest ceiling (>= ``initial_s``; smaller values are raised to it).
        rng: the source of jitter; an ``int`` seeds a private ``random.Random``.
        multiplier: growth of the ceiling per attempt (> 1).
        limit: attempts after which :attr:`exhausted` is true (0: never).
    """

    __slots__ = ("_kmax", "_rng", "attempt", "initial_s", "limit", "maximum_s", "multiplier")

    def __init__(self, initial_s: float, maximum_s: float, *, rng: random.Random | int = 0,
                 multiplier: float = 2.0, limit: int = 0) -> None:
        if not (math.isfinite(initial_s) and initial_s > 0):
            raise ValueError(f"backoff initial_s must be a finite number > 0, got {initial_s!r}")
        if not (math.isfinite(maximum_s) and maximum_s > 0):
            raise ValueError(f"backoff maximum_s must be a finite number > 0, got {maximum_s!r}")
        if not (math.isfinite(multiplier) and multiplier > 1):
            raise ValueError(f"backoff multiplier must be a finite number > 1, got {multiplier!r}")
        if limit < 0:
            raise ValueError(f"backoff limit must be >= 0, got {limit!r}")
        self.initial_s = float(initial_s)
        self.maximum_s = max(self.initial_s, float(maximum_s))
        self.multiplier = float(multiplier)
        self.limit = limit
        self.attempt = 0
        self._rng = rng if isinstance(rng, random.Random) else random.Random(rng)
        # The exponent from which the ceiling is pinned at maximum_s (never overflows).
        self._kmax = math.ceil(math.log(self.maximum_s / self.initial_s, self.multiplier)) + 1

    def ceiling(self, attempt: int | None = None) -> float:
        """The upper bound of the delay for ``attempt`` (default: the current one)."""
        n = self.attempt if attempt is None else attempt
        k = min(max(n - 1, 0), self._kmax)
        return min(self.maximum_s, self.initial_s * self.multiplier**k)

    def next_delay(self) -> float:
        """Count one more failed attempt and draw how long to wait before the next try."""
        self.attempt += 1
        return self.delay_for(self.attempt)

    def delay_for(self, attempt: int) -> float:
        """Draw the delay after failed ``attempt`` (1, 2, …) without counting it: for a loop
        that keeps its own attempt count (e.g. in a worker thread). Same draws as
        :meth:`next_delay`."""
        return self._rng.uniform(0.0, self.ceiling(attempt))

    async def wait(self, clock: _Sleeper) -> float:
        """:meth:`next_delay`, then sleep it on ``clock``; returns the delay slept."""
        delay = self.next_delay()
        await clock.sleep(delay)
        return delay

    @property
    def exhausted(self) -> bool:
        """True once ``limit`` attempts failed (never when ``limit`` is 0)."""
        return bool(self.limit) and self.attempt >= self.limit

    def reset(self) -> None:
        """A try succeeded (or ran long enough): the next failure starts from ``initial_s``."""
        self.attempt = 0

    def __repr__(self) -> str:
        return (f"Backoff(initial_s={self.initial_s}, maximum_s={self.maximum_s}, "
                f"multiplier={self.multiplier}, limit={self.limit}, attempt={self.attempt})")


def derive_rng(seed: int, name: str) -> random.Random:
    """A private RNG for ``name`` derived from the run's master ``seed``.

    The same seed and name always give the same stream, whatever else drew random numbers
    before (so one component's retries never shift another's, nor the simulation's).
    """
    return random.Random(f"emobot.retry:{int(seed)}:{name}")
