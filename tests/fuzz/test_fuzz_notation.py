"""Fuzz: FEN and PDN parsing (issue 12). Only ``NotationError`` may come out."""

from __future__ import annotations

import pytest
from hypothesis import given

from emobot.checkers.notation import NotationError, parse_fen, parse_pdn, to_fen
from emobot.testing import fuzz

# Inputs are decoded from hypothesis byte strings (``fuzz.inputs`` / ``fuzz.Decoder``): the same
# shapes as nested strategies would draw, at a fraction of hypothesis's drawing cost.

def _square(d: fuzz.Decoder) -> str:
    tag = d.byte() % 3
    if tag == 0:
        return str(d.int(-5, 40))
    if tag == 1:
        return f"K{d.int(1, 32)}"
    return str(d.pick(["", "K", "1-4", "x", "99999999999999999999"]))


def _squares(d: fuzz.Decoder) -> str:
    return ",".join(d.list(14, _square))


def fen_from(data: bytes) -> str:
    d = fuzz.Decoder(data)
    if d.byte() % 2 == 0:
        return d.text(60)
    return f"{d.pick(['B', 'W', 'X', ''])}:W{_squares(d)}:B{_squares(d)}"


def _move(d: fuzz.Decoder) -> str:
    tag = d.byte() % 3
    if tag == 0:
        return f"{d.int(-1, 40)}-{d.int(-1, 40)}"
    if tag == 1:
        return "x".join(str(d.int(-1, 40)) for _ in range(d.int(2, 4)))
    return str(d.pick(["11-15", "23-19", "8-11", "22-17", "1-0", "*", "{c}", "(", "9-14"]))


def pdn_from(data: bytes) -> str:
    d = fuzz.Decoder(data)
    if d.byte() % 2 == 0:
        return d.text(200)
    tag = fen_from(d.raw(40)) if d.byte() % 2 else None
    moves = d.list(12, _move)
    return ((f'[FEN "{tag}"]\n' if tag is not None else "")
            + " ".join(f"{i // 2 + 1}. {m}" if i % 2 == 0 else m for i, m in enumerate(moves)))


def _fen(text: str) -> None:
    try:
        pos = parse_fen(text)
    except NotationError as err:
        assert str(err)
        return
    assert parse_fen(to_fen(pos)) == pos  # what it accepts it can write back


def _pdn(text: str) -> None:
    try:
        parse_pdn(text)
    except NotationError as err:
        assert str(err)


@fuzz.target("fen")
@fuzz.ci_settings(per_example=fuzz.INPUTS)
@given(fuzz.inputs(120))
def test_fuzz_fen(cases: list[bytes]) -> None:
    for data in fuzz.each(cases):
        _fen(fen_from(data))


@fuzz.target("pdn")
@fuzz.ci_settings(per_example=fuzz.INPUTS)
@given(fuzz.inputs(240))
def test_fuzz_pdn(cases: list[bytes]) -> None:
    for data in fuzz.each(cases):
        _pdn(pdn_from(data))


@pytest.mark.fuzz
@fuzz.nightly_settings(per_example=fuzz.INPUTS)
@given(fuzz.inputs(240))
def test_fuzz_notation_nightly(cases: list[bytes]) -> None:
    for data in cases:
        (_fen(fen_from(data[1:])) if data[:1] < b"\x80" else _pdn(pdn_from(data[1:])))


def test_the_decoders_build_real_notation() -> None:
    """The byte decoders reach the parsers' accepting paths, not only garbage."""
    assert fen_from(bytes([1, 0, 1, 0, 26, 1, 0, 14])) == "B:W21:B9"
    assert to_fen(parse_fen("B:W21:B9")).startswith("B:W21")
    assert pdn_from(bytes([1, 0, 1, 2, 0])).startswith("1. 11-15")
