"""Fuzzing the E4 parsers (issue 12): ≥ 10,000 cases per target over the suite, zero crashes.

Targets: the streaming-server path (line reassembly, parsing, grouping, the guard) and the BLE
path (every decoder under every layout, counters, the guard). Each takes arbitrary bytes and
structured near-valid input, so both the refusals and the accepting paths are exercised.
"""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.e4 import protocol as p
from drivers.e4.fuzz import fuzz_e4_ble, fuzz_e4_tcp
from emobot.testing import fuzz

_SPECIAL_NUMBERS = ["nan", "inf", "-inf", "1e308", "1e-320", "3,25", "", "-0", "0x10", "1_0"]
_TOKENS = [
    "E4_Gsr", "E4_Bvp", "E4_Acc", "E4_Temperature", "E4_Temp", "E4_Ibi", "E4_Hr", "E4_Battery",
    "E4_Tag", "E4_", "R", "R device_list", "R device_subscribe gsr", "R connection lost to device",
    "R device", "|", "OK", "ERR",
]  # fmt: skip


def _word(d: fuzz.Decoder) -> str:
    tag = d.byte() % 5
    if tag == 0:
        return str(d.pick(_TOKENS))
    if tag == 1:
        return repr(d.float())
    if tag == 2:
        return str(d.int(-(10**30), 10**30))
    if tag == 3:
        return str(d.pick(_SPECIAL_NUMBERS))
    return d.text(8)


def lines_from(data: bytes) -> list[str]:
    """Up to 12 lines of real tokens and hostile numbers, decoded from ``data``."""
    d = fuzz.Decoder(data)
    return [" ".join(d.list(7, _word)) for _ in range(d.int(0, 12))]


# Batched (``fuzz.inputs``: forty byte strings per hypothesis example; ``fuzz.batch``: ten)
# and counted per target
# (``fuzz.target`` / ``fuzz.each``): each target gets its 10,000 cases over these tests.


@fuzz.target("e4_tcp")
@given(fuzz.inputs(600))
@fuzz.ci_settings(0.4, per_example=fuzz.INPUTS)
def test_tcp_bytes(cases: list[bytes]) -> None:
    for data in fuzz.each(cases):
        fuzz_e4_tcp(data)


def _near_valid(lines: list[str]) -> None:
    for line in lines:
        try:
            message = p.parse_line(line)
        except p.ProtocolError:
            continue
        t = getattr(message, "device_t_s", None)
        assert t is None or (math.isfinite(t) and 0 <= t <= p.MAX_UNIX_S)
    fuzz_e4_tcp("\n".join(lines).encode("utf-8", "surrogatepass"))


@fuzz.target("e4_tcp")
@given(fuzz.inputs(400))
@fuzz.ci_settings(0.6, per_example=fuzz.INPUTS)
def test_tcp_near_valid_lines(cases: list[bytes]) -> None:
    """Lines from real tokens and hostile numbers: each parses or raises ProtocolError only."""
    for data in fuzz.each(cases):
        _near_valid(lines_from(data))


def test_the_line_decoder_builds_real_lines() -> None:
    lines = lines_from(bytes([1, 2, 0, 0, 3, 0]))
    assert lines[0].startswith("E4_Gsr nan")


@fuzz.target("e4_ble")
@given(fuzz.inputs(30))
@fuzz.ci_settings(0.4, per_example=fuzz.INPUTS)
def test_ble_bytes(cases: list[bytes]) -> None:
    for data in fuzz.each(cases):
        fuzz_e4_ble(data)


@fuzz.target("e4_ble")
@given(fuzz.batch(st.tuples(st.integers(0, 255), st.binary(min_size=20, max_size=20))))
@fuzz.ci_settings(0.5)
def test_ble_full_size_packets(cases: list[tuple[int, bytes]]) -> None:
    """20-byte packets (the real size) on every stream and layout reach the guard and counters."""
    for selector, payload in fuzz.each(cases):
        fuzz_e4_ble(bytes([selector]) + payload)


@fuzz.target("e4_ble")
@given(fuzz.batch(st.tuples(st.integers(0, 255), st.binary(min_size=12, max_size=12))))
@fuzz.ci_settings(0.1)
def test_ble_twelve_byte_temperature_packets(cases: list[tuple[int, bytes]]) -> None:
    for selector, payload in fuzz.each(cases):
        fuzz_e4_ble(bytes([selector]) + payload)


@pytest.mark.fuzz
@given(st.binary(max_size=2000))
@fuzz.nightly_settings()
def test_nightly_tcp(data: bytes) -> None:
    fuzz_e4_tcp(data)


@pytest.mark.fuzz
@given(st.binary(max_size=40))
@fuzz.nightly_settings()
def test_nightly_ble(data: bytes) -> None:
    fuzz_e4_ble(data)
