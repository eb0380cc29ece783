"""Random playouts cross-checked against pydraughts' ``english`` variant (MIT; test oracle)."""

from __future__ import annotations

import random

import pytest

from emobot.checkers import Game, Position

draughts = pytest.importorskip("draughts")


def _key(
    origin: int, dest: int, caps: list[int] | tuple[int, ...]
) -> tuple[int, int, frozenset[int]]:
    # Compare by effect: pydraughts lists both routes of a king loop that takes the same
    # pieces; we list that move once (see emobot.checkers.board.captures).
    return (origin, dest, frozenset(caps))


def _oracle_moves(board: object) -> dict[tuple[int, int, frozenset[int]], object]:
    out = {}
    for m in board.legal_moves():  # type: ignore[attr-defined]
        steps = list(m.steps_move)
        out[_key(steps[0], steps[-1], [c for c in m.captures if c is not None])] = m
    return out


def test_legal_moves_match_pydraughts_along_random_games() -> None:
    """At every ply of 50 seeded random games both libraries give the same legal moves."""
    rng = random.Random(20261213)
    plies = kings_seen = multi_jumps = 0
    for _ in range(50):
        game = Game()
        board = draughts.Board(variant="english")
        for _ in range(60):
            ours = {_key(m.origin, m.destination, m.captures): m for m in game.legal_moves()}
            theirs = _oracle_moves(board)
            assert set(ours) == set(theirs), f"moves differ in {game.position.fen()}"
            if not ours:
                break
            choice = rng.choice(sorted(ours, key=lambda k: str(ours[k])))
            move = ours[choice]
            kings_seen += move.king
            multi_jumps += len(move.captures) > 1
            game.play(move)
            board.push(theirs[choice])
            assert Position.from_fen(board.fen) == game.position, "positions diverged"
            plies += 1
            if game.over:
                break
    assert plies > 1500
    assert kings_seen > 0 and multi_jumps > 0, "the playouts never exercised kings/multi-jumps"


def test_perft_from_king_positions_matches_pydraughts() -> None:
    """Small perfts from positions with kings and multi-jumps agree with the oracle."""

    def oracle_perft(board: object, depth: int) -> int:
        if depth == 0:
            return 1
        total = 0
        for m in _oracle_moves(board).values():
            child = board.copy()  # type: ignore[attr-defined]
            child.push(m)
            total += oracle_perft(child, depth - 1)
        return total

    for fen in ["W:W14,15,18,19,22,K30:B6,7,10,11,K23", "B:WK9,K27,20:BK18,K1,3,12"]:
        pos = Position.from_fen(fen)
        assert pos.perft(3) == oracle_perft(draughts.Board(variant="english", fen=fen), 3)
