"""Fuzz: FEN and PDN parsing (issue 12). Only ``NotationError`` may come out."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from emobot.checkers.notation import NotationError, parse_fen, parse_pdn, to_fen
from emobot.testing import fuzz

_squares = st.lists(
    st.one_of(
        st.integers(-5, 40).map(str),
        st.integers(1, 32).map(lambda n: f"K{n}"),
        st.sampled_from(["", "K", "1-4", "x", "99999999999999999999"]),
    ),
    max_size=14,
).map(",".join)
_fens = st.one_of(
    st.text(max_size=60),
    st.tuples(st.sampled_from(["B", "W", "X", ""]), _squares, _squares).map(
        lambda t: f"{t[0]}:W{t[1]}:B{t[2]}"),
)
_moves = st.lists(st.one_of(
    st.tuples(st.integers(-1, 40), st.integers(-1, 40)).map(lambda t: f"{t[0]}-{t[1]}"),
    st.lists(st.integers(-1, 40), min_size=2, max_size=4).map(lambda xs: "x".join(map(str, xs))),
    st.sampled_from(["11-15", "23-19", "8-11", "22-17", "1-0", "*", "{c}", "(", "9-14"]),
), max_size=12)
_pdns = st.one_of(
    st.text(max_size=200),
    st.tuples(st.one_of(st.none(), _fens), _moves).map(lambda t: (
        (f'[FEN "{t[0]}"]\n' if t[0] is not None else "")
        + " ".join(f"{i // 2 + 1}. {m}" if i % 2 == 0 else m for i, m in enumerate(t[1])))),
)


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
@fuzz.ci_settings()
@given(fuzz.batch(_fens))
def test_fuzz_fen(cases: list[str]) -> None:
    for text in fuzz.each(cases):
        _fen(text)


@fuzz.target("pdn")
@fuzz.ci_settings()
@given(fuzz.batch(_pdns))
def test_fuzz_pdn(cases: list[str]) -> None:
    for text in fuzz.each(cases):
        _pdn(text)


@pytest.mark.fuzz
@fuzz.nightly_settings()
@given(fuzz.batch(st.one_of(_fens.map(lambda f: ("fen", f)), _pdns.map(lambda p: ("pdn", p)))))
def test_fuzz_notation_nightly(cases: list[tuple[str, str]]) -> None:
    for kind, text in cases:
        (_fen if kind == "fen" else _pdn)(text)
