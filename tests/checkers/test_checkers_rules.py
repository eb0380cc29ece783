"""The ACF rules, position by position, and perft from the start position."""

from __future__ import annotations

import pytest

from emobot.checkers import DrawRules, Game, Position
from emobot.checkers.board import perft

PERFT = [7, 49, 302, 1469, 7361, 36768, 179740]


def legal(fen: str) -> set[str]:
    return {str(m) for m in Position.from_fen(fen).legal_moves()}


@pytest.mark.parametrize("depth,expected", list(enumerate(PERFT, start=1)))
def test_perft_from_the_start_matches_the_published_counts(depth: int, expected: int) -> None:
    """Leaf counts of the move tree are exactly the published ones for depths 1-7."""
    assert Position.initial().perft(depth) == expected


def test_perft_counting_shortcut_agrees_with_generated_moves() -> None:
    """The popcount leaf count equals the length of the generated move list, captures included."""
    fen = "W:W14,15,18,19,22,K30:B6,7,10,11,K23"
    pos = Position.from_fen(fen)
    assert pos.perft(1) == len(pos.legal_moves())
    total = sum(pos.apply(m).perft(2) for m in pos.legal_moves())
    assert pos.perft(3) == total
    assert perft(pos.black, pos.white, pos.kings, pos.black_to_move, 0) == 1


def test_start_position_moves() -> None:
    """Black moves first and has exactly the seven standard opening moves."""
    assert legal(Position.initial().fen()) == {
        "9-13", "9-14", "10-14", "10-15", "11-15", "11-16", "12-16",
    }


def test_capture_is_mandatory() -> None:
    """With a capture on the board, no simple move is legal."""
    assert legal("B:W14:B1,10") == {"10x17"}


def test_capture_need_not_be_the_maximum_but_must_be_completed() -> None:
    """Any capture may be chosen (not only the longest), but a started multi-jump continues."""
    moves = legal("B:W8,14,22:B3,10")
    assert moves == {"10x17x26", "3x12"}
    assert "10x17" not in moves


def test_men_do_not_capture_backwards() -> None:
    """A black man with an enemy man behind it may only step forwards."""
    assert legal("B:W14:B18") == {"18-22", "18-23"}
    assert legal("W:W18:B23") == {"18-14", "18-15"}


def test_kings_capture_backwards_and_step_in_all_directions() -> None:
    """A king jumps backwards too, and steps to every empty diagonal neighbour."""
    assert legal("B:W14:BK18") == {"18x9"}
    assert legal("B:W32:BK18") == {"18-14", "18-15", "18-22", "18-23"}


def test_multi_jump_changes_direction_and_king_continues() -> None:
    """A king's multi-jump follows every available continuation, including backwards."""
    assert legal("B:W26,27:BK22") == {"22x31x24"}


def test_crowning_ends_the_move() -> None:
    """A man crowned by a jump stops there even if, as a king, it could jump on."""
    pos = Position.from_fen("B:W26,27:B22")
    (move,) = pos.legal_moves()
    assert str(move) == "22x31" and move.crown and not move.king
    after = pos.apply(move)
    assert after.pieces()[30] == "B"
    assert after.fen() == "W:W27:BK31"


def test_white_men_move_towards_square_one_and_crown_there() -> None:
    """White's men move to lower numbers and are crowned on 1..4."""
    pos = Position.from_fen("W:W6:B20")
    assert {str(m) for m in pos.legal_moves()} == {"6-1", "6-2"}
    assert all(m.crown for m in pos.legal_moves())


def test_side_without_pieces_or_moves_loses() -> None:
    """No legal move (blocked or no pieces) is a loss for the side to move."""
    blocked = Game.from_fen("B:W32:B28")
    assert blocked.over and blocked.result == "white" and blocked.reason == "no_moves"
    empty = Game.from_fen("W:W:B1")
    assert empty.result == "black"
    assert blocked.legal_moves() == []


def test_game_ends_when_last_piece_is_captured() -> None:
    """Capturing the last enemy piece wins the game."""
    game = Game.from_fen("B:W14:B10")
    game.play("10x17")
    assert game.over and game.result == "black" and game.reason == "no_moves"


def test_threefold_repetition_draws() -> None:
    """The same position with the same side to move a third time is a draw."""
    game = Game.from_fen("B:WK32:BK1")
    shuffle = ["1-5", "32-28", "5-1", "28-32"]
    for move in shuffle:
        game.play(move)
    assert not game.over and game.repetitions() == 2
    for move in shuffle:
        game.play(move)
    assert game.over and game.result == "draw" and game.reason == "repetition"


def test_repetition_rule_is_configurable() -> None:
    """repetitions=0 switches the repetition rule off."""
    game = Game.from_fen("B:WK32:BK1", rules=DrawRules(repetitions=0, quiet_moves_each=0))
    for _ in range(5):
        for move in ["1-5", "32-28", "5-1", "28-32"]:
            game.play(move)
    assert not game.over


def test_forty_move_rule_counts_quiet_king_moves_of_each_side() -> None:
    """N king moves each with no capture and no man move draw; a man move resets the count."""
    rules = DrawRules(repetitions=0, quiet_moves_each=2)
    game = Game.from_fen("B:WK32,21:BK1,12", rules=rules)
    for move in ["1-5", "32-28", "12-16"]:
        game.play(move)
    assert game.quiet_plies == 0  # the man move reset the count
    for move in ["28-32", "5-1", "32-28"]:
        game.play(move)
    assert not game.over and game.quiet_plies == 3
    game.play("1-5")
    assert game.over and game.reason == "quiet_moves" and game.result == "draw"


def test_forty_move_rule_default() -> None:
    """The default rule is 40 moves each: 80 quiet plies."""
    game = Game.from_fen("B:WK32:BK1", rules=DrawRules(repetitions=0))
    path_b = ["1-5", "5-1"]
    path_w = ["32-28", "28-32"]
    for i in range(79):
        game.play(path_b[(i // 2) % 2] if i % 2 == 0 else path_w[(i // 2) % 2])
    assert not game.over
    game.play(path_b[(79 // 2) % 2] if 79 % 2 == 0 else path_w[(79 // 2) % 2])
    assert game.over and game.reason == "quiet_moves"


def test_illegal_moves_are_rejected_and_leave_the_game_unchanged() -> None:
    """Playing an illegal move raises and changes nothing."""
    game = Game()
    with pytest.raises(ValueError, match="not a legal move"):
        game.play("11-16-20")
    with pytest.raises(ValueError, match="not a legal move"):
        game.play("21-17")  # White's move, but Black is to move
    assert game.ply == 0 and game.position == Position.initial()


def test_draw_rules_validate() -> None:
    """Nonsense draw-rule values are refused."""
    with pytest.raises(ValueError):
        DrawRules(repetitions=1)
    with pytest.raises(ValueError):
        DrawRules(quiet_moves_each=-1)
