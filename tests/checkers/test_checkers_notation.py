"""Move notation, FEN and PDN: round-trips and clear errors."""

from __future__ import annotations

import random

import pytest

from emobot.checkers import (
    START_FEN,
    Game,
    NotationError,
    Position,
    parse_fen,
    parse_pdn,
    to_fen,
    to_pdn,
)
from emobot.cli import main as cli_main
from emobot.errors import UserInputError


def _random_game(seed: int, plies: int = 120) -> Game:
    rng = random.Random(seed)
    game = Game()
    while not game.over and game.ply < plies:
        game.play(rng.choice(game.legal_moves()))
    return game


def test_move_notation_round_trips_through_parse_move() -> None:
    """str(move) reads back as the same move, in every position of several random games."""
    for seed in range(5):
        game = _random_game(seed)
        for pos in game.positions:
            for move in pos.legal_moves():
                assert pos.parse_move(str(move)) == move


def test_multi_jump_notation_and_abbreviation() -> None:
    """A multi-jump is written with every landing; origin x destination is read when unambiguous."""
    pos = Position.from_fen("B:W8,14,22:B3,10")
    move = pos.parse_move("10x26")
    assert str(move) == "10x17x26" and move.captures == (14, 22)
    assert pos.parse_move("10X17X26") == move
    with pytest.raises(NotationError, match="not a legal move"):
        pos.parse_move("10x17")


def test_ambiguous_abbreviation_is_refused() -> None:
    """Two routes with the same ends but different captures need the full path."""
    pos = Position.from_fen("B:W6,7,14,15:B2")
    assert {str(m) for m in pos.legal_moves()} == {"2x9x18", "2x11x18"}
    with pytest.raises(NotationError, match="ambiguous"):
        pos.parse_move("2x18")
    assert pos.parse_move("2x11x18").captures == (7, 15)


def test_king_routes_with_the_same_effect_are_one_move() -> None:
    """A king loop taking the same pieces in either order is listed once."""
    pos = Position.from_fen("B:W6,7,14,15:BK2")
    (move,) = pos.legal_moves()
    assert move.origin == move.destination == 2 and sorted(move.captures) == [6, 7, 14, 15]
    assert pos.apply(move).fen() == "W:W:BK2"


@pytest.mark.parametrize("text", ["", "11", "11-", "a-b", "11-15-", "0-4", "33-28", "11/15"])
def test_unreadable_moves_raise_notation_errors(text: str) -> None:
    """Malformed move text raises a NotationError (a UserInputError) naming the text."""
    with pytest.raises(NotationError) as info:
        Position.initial().parse_move(text)
    assert isinstance(info.value, UserInputError)


def test_fen_round_trips() -> None:
    """FEN out and back gives the same position, for every position of random games."""
    assert Position.initial().fen() == START_FEN
    for seed in range(10, 15):
        for pos in _random_game(seed).positions:
            assert parse_fen(to_fen(pos)) == pos


def test_fen_reading_accepts_ranges_kings_any_field_order_and_a_full_stop() -> None:
    """The FEN forms in use (ranges, K prefixes, B field first, trailing '.') are read."""
    pos = parse_fen("W:B1-3,K9:WK21,30.")
    assert pos.black_to_move is False
    assert pos.pieces()[0:3] == "bbb" and pos.pieces()[8] == "B"
    assert pos.pieces()[20] == "W" and pos.pieces()[29] == "w"
    assert pos.fen() == "W:WK21,30:B1,2,3,K9"
    assert parse_fen("B:W21,22:BK1,5").fen() == "B:W21,22:BK1,5"


@pytest.mark.parametrize(
    "fen,fragment",
    [
        ("", "expected"),
        ("X:W1:B2", "expected"),
        ("B:W21,22", "expected"),
        ("B:W21,x:B1", "cannot read square"),
        ("B:W21,40:B1", "outside 1..32"),
        ("B:W21,21:B1", "listed twice"),
        ("B:W21:B21", "both a black and a white"),
        ("B:W21:W22", "appears twice"),
        ("B:Q21:B1", "must start with W or B"),
        ("B:W21:B1-13", "max 12"),
        ("B:W21:B30", "crown row"),
        ("B:W3:B12", "crown row"),
        ("B:W21:B5-3", "cannot read square"),
    ],
)
def test_bad_fen_errors_name_the_problem(fen: str, fragment: str) -> None:
    """Every kind of bad FEN raises a NotationError whose message says what is wrong."""
    with pytest.raises(NotationError, match=fragment):
        parse_fen(fen)


def test_cli_perft_prints_the_count(capsys: pytest.CaptureFixture[str]) -> None:
    """`emobot checkers perft` prints the leaf count (from a FEN too)."""
    assert cli_main(["checkers", "perft", "--depth", "5"]) == 0
    assert capsys.readouterr().out.strip() == "7361"
    assert cli_main(["checkers", "perft", "--depth", "1", "--fen", "B:W14:B1,10"]) == 0
    assert capsys.readouterr().out.strip() == "1"


def test_cli_perft_bad_fen_exits_2_without_traceback(capsys: pytest.CaptureFixture[str]) -> None:
    """A bad --fen is a user error: exit status 2 and a one-line message."""
    assert cli_main(["checkers", "perft", "--depth", "2", "--fen", "B:W99:B1"]) == 2
    err = capsys.readouterr().err
    assert "outside 1..32" in err and "Traceback" not in err


def test_pdn_round_trip_keeps_moves_tags_and_result() -> None:
    """A finished random game written as PDN reads back to the same moves and result."""
    for seed in range(20, 26):
        game = _random_game(seed, plies=400)
        game.tags["Black"] = "robot"
        text = to_pdn(game)
        back = parse_pdn(text)
        assert back.moves == game.moves
        assert back.position == game.position
        assert back.result == game.result
        assert back.tags["Black"] == "robot"


def test_pdn_round_trip_from_a_fen_with_white_to_move() -> None:
    """A game starting from a FEN (White to move) keeps its start and move numbering."""
    game = Game.from_fen("W:WK32,21:BK1,12")
    for move in ["21-17", "1-5", "17-13"]:
        game.play(move)
    text = to_pdn(game)
    assert '[FEN "W:W21,K32:BK1,12"]' in text and "1... 21-17 2. 1-5 17-13 *" in text
    assert parse_pdn(text).moves == game.moves


def test_pdn_reader_skips_comments_variations_and_marks() -> None:
    """Comments, variations, NAGs and !? marks are ignored; draughts-style results are read."""
    text = """[Event "club"]
[Result "2-0"]
1. 11-15 {the Old Faithful} 23-19 (22-18 15x22) 2. 8-11! $1 22-17?! 2-0
"""
    game = parse_pdn(text)
    assert [str(m) for m in game.moves] == ["11-15", "23-19", "8-11", "22-17"]
    assert game.result == "black" and game.reason == "declared"
    assert game.tags["Event"] == "club"


def test_pdn_illegal_move_names_the_ply() -> None:
    """An illegal move in PDN raises a NotationError naming its ply."""
    with pytest.raises(NotationError, match="ply 2"):
        parse_pdn("1. 11-15 11-15 *")
    with pytest.raises(NotationError, match="no game"):
        parse_pdn("")
