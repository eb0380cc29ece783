"""Fuzz budgets and the shared fuzz-target convention (issue 12).

Every wire parser, file reader and command-line entry point is fuzzed with hypothesis. The budgets
live here so that tests, ``bench/bench_faults.py`` and the nightly run agree:

* :data:`CI_CASES` cases per target over the ordinary suite (``tests/conftest.py`` loads the ``ci``
  profile);
* :data:`NIGHTLY_CASES` per test under the ``fuzz`` profile (``pytest --fuzz``, marker ``fuzz``).

Each fuzz test is marked ``@fuzz.target(NAME)`` (one of :data:`TARGETS`) and feeds its inputs
through ``for case in fuzz.each(cases)``; the pytest plugin :mod:`emobot.testing.fuzzcount` counts
the inputs that really ran per target, prints them at the end of the run, and fails the run when a
target whose tests all ran got fewer than :data:`CI_CASES`.

A *fuzz entry point* is a plain function ``fuzz_<target>(data: bytes) -> None`` that feeds the bytes
to one parser and returns normally when the parser either accepted them or refused them with its own
protocol error; anything else escaping is a crash. The bench drives those functions with random
inputs, so an area exposes one to have its counts in the bench's JSON line.
"""

from __future__ import annotations

import builtins
import math
from collections import Counter
from collections.abc import Iterable, Iterator
from typing import Any, TypeVar

import pytest
from hypothesis import settings
from hypothesis import strategies as st

T = TypeVar("T")

#: inputs fed to each target over the ordinary suite
CI_CASES = 10_000
#: inputs per nightly (``@pytest.mark.fuzz``) test
NIGHTLY_CASES = 200_000
#: inputs per hypothesis example. Hypothesis spends ~1 ms of bookkeeping per example on this
#: machine whatever the input; drawing ten inputs per example makes a case ~4x cheaper, which
#: is what keeps 10,000 cases per target inside a CI run.
BATCH = 10


#: every fuzz target of the ordinary suite (issue 12); each must be fed :data:`CI_CASES` inputs.
#: Replay reads its lines with the recording reader (``recording_reader`` covers them) and plans
#: from the header's configuration (``replay_header_config``).
TARGETS = (
    "recording_reader", "replay_header_config", "config_loader", "cli_args",
    "mqtt_commands", "fen", "pdn", "e4_tcp", "e4_ble", "rosbridge_frames",
    "fragment_reassembly", "baxter_messages",
)
#: inputs that finished (accepted or refused with the target's own error) per target, this process
COUNTS: Counter[str] = Counter()
#: the target of the test running now (set by :mod:`emobot.testing.fuzzcount` from its marker)
current: str | None = None


def target(name: str) -> pytest.MarkDecorator:
    """Mark a test as feeding fuzz target ``name``; inside it, iterate inputs with :func:`each`."""
    if name not in TARGETS:
        raise ValueError(f"unknown fuzz target {name!r} (known: {', '.join(TARGETS)})")
    return pytest.mark.fuzz_target(name)


def each(cases: Iterable[T]) -> Iterator[T]:
    """Yield ``cases`` and count each one that finished toward the running test's target.

    A case counts only once the loop body returned for it (accepted, or refused with the
    target's own error), so the counts are cases really run, not cases asked for.
    """
    name = current
    if name is None:
        raise RuntimeError("fuzz.each() outside a test marked with fuzz.target(...)")
    for case in cases:
        yield case
        COUNTS[name] += 1


def batch(strategy: st.SearchStrategy[T]) -> st.SearchStrategy[list[T]]:
    """:data:`BATCH` inputs from ``strategy`` per example (iterate over them in the test)."""
    return st.lists(strategy, min_size=BATCH, max_size=BATCH)


def ci_settings(share: float = 1.0, *, per_example: int = BATCH, **kwargs: Any) -> settings:
    """Settings for one batched test that feeds ``share`` of a target's :data:`CI_CASES`.

    Rounded up, and 2 % over: hypothesis may stop an example early when a draw is rejected,
    and the counter (:mod:`emobot.testing.fuzzcount`) checks the cases really run.
    """
    examples = max(1, math.ceil(CI_CASES * share * 1.02 / per_example))
    return settings(max_examples=examples, deadline=None, database=None, **kwargs)


def nightly_settings(*, per_example: int = BATCH, **kwargs: Any) -> settings:
    """Settings for a batched ``@pytest.mark.fuzz`` test: :data:`NIGHTLY_CASES` inputs."""
    return settings(max_examples=NIGHTLY_CASES // per_example, deadline=None, **kwargs)


#: byte-string inputs per hypothesis example (:func:`inputs`; pass it to ``ci_settings`` as
#: ``per_example``): a byte string is cheap to draw, so the per-example bookkeeping dominates
INPUTS = 40


def inputs(max_size: int = 200) -> st.SearchStrategy[list[bytes]]:
    """:data:`INPUTS` byte strings per example, each decoded into one structured input with
    :class:`Decoder`; use with ``ci_settings(share, per_example=fuzz.INPUTS)``.

    Why bytes and not nested strategies: on the shared CI machine hypothesis spends ~5-15 ms
    drawing one structured case (lists of ``one_of`` of texts...), and the targets themselves
    take well under a millisecond; one ``binary()`` draw per case costs a few microseconds, and
    hypothesis still shrinks the byte string (so the decoded input) on a failure.
    """
    return st.lists(st.binary(max_size=max_size), min_size=INPUTS, max_size=INPUTS)


class Decoder:
    """Structured values read deterministically from a byte string (past its end: zeros)."""

    def __init__(self, data: bytes) -> None:
        self.data = data
        self.i = 0

    def byte(self) -> builtins.int:
        b = self.data[self.i] if self.i < len(self.data) else 0
        self.i += 1
        return b

    def int(self, lo: builtins.int, hi: builtins.int) -> builtins.int:
        """An integer in ``[lo, hi]`` (from as many bytes as the range needs)."""
        span = hi - lo + 1
        value, n = 0, 0
        while (1 << (8 * n)) < span:
            value = value << 8 | self.byte()
            n += 1
        return lo + value % span if span > 1 else lo

    def pick(self, seq: Any) -> Any:
        return seq[self.byte() % len(seq)]

    def raw(self, max_size: builtins.int) -> bytes:
        n = self.int(0, max_size)
        out = self.data[self.i : self.i + n]
        self.i += n
        return out

    def text(self, max_size: builtins.int) -> str:
        """Text of up to ``max_size`` bytes, undecodable bytes as U+FFFD.

        Any code point can occur.
        """
        return self.raw(max_size).decode("utf-8", "replace")

    def float(self) -> builtins.float:
        import struct

        tag = self.byte() % 4
        if tag == 0:
            special: builtins.float = self.pick(
                [math.inf, -math.inf, math.nan, 1e308, -0.0, 5e-324, 1e-320, 2.0**63])
            return special
        if tag == 1:
            return float(self.int(-(2**31), 2**31))
        raw = bytes(self.byte() for _ in range(8))
        value: builtins.float = struct.unpack("<d", raw)[0]
        return value

    def list(self, max_size: builtins.int, item: Any) -> list[Any]:
        return [item(self) for _ in range(self.int(0, max_size))]
