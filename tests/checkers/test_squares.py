"""emobot.checkers.squares: the one square geometry, pieces string and FEN writer."""

from __future__ import annotations

import random

import pytest

from drivers.baxter.planning import square_rc
from emobot.checkers import Position, parse_fen, squares
from emobot.checkers.notation import to_fen
from emobot.perception import board as perception_board


def test_square_cells_are_the_dark_cells_and_invert() -> None:
    cells = [squares.square_cell(s) for s in range(1, 33)]
    assert len(set(cells)) == 32 and all((r + c) % 2 == 1 for r, c in cells)
    assert cells[0] == (0, 1) and cells[3] == (0, 7) and cells[4] == (1, 0) and cells[31] == (7, 6)
    assert all(squares.cell_square(r, c) == s for s, (r, c) in enumerate(cells, 1))
    assert squares.cell_square(0, 0) is None and squares.cell_square(8, 1) is None
    with pytest.raises(ValueError, match=r"1\.\.32"):
        squares.square_cell(0)


def test_perception_and_planning_use_the_same_geometry() -> None:
    """The reader, the renderer's table and Baxter's planning agree with squares, square by
    square (one definition, re-exported)."""
    assert perception_board.square_cell is squares.square_cell
    assert perception_board.cell_square is squares.cell_square
    assert perception_board.pieces_to_fen is squares.pieces_to_fen
    assert perception_board.PIECE_CHARS == squares.PIECE_CHARS
    for s in range(1, 33):
        assert square_rc(s) == squares.square_cell(s)
        assert tuple(perception_board.SQUARE_CELLS[s - 1]) == squares.square_cell(s)


def test_one_fen_writer_for_positions_and_readings() -> None:
    """Position.fen() is pieces_to_fen of its pieces; parse_fen reads it back; the board
    reader's fen_to_pieces inverts it (random positions reached by play)."""
    rng = random.Random(3)
    for _ in range(40):
        pos = Position.initial()
        for _ in range(rng.randrange(0, 40)):
            moves = pos.legal_moves()
            if not moves:
                break
            pos = pos.apply(rng.choice(moves))
        side = "B" if pos.black_to_move else "W"
        fen = pos.fen()
        assert fen == squares.pieces_to_fen(pos.pieces(), side) == to_fen(pos)
        assert parse_fen(fen) == pos
        assert perception_board.fen_to_pieces(fen) == pos.pieces()
        assert squares.pieces_from_bits(pos.black, pos.white, pos.kings) == pos.pieces()


def test_fen_to_pieces_keeps_layouts_the_rules_reject() -> None:
    """A calibration layout need not be a game position (13 kings, a man on its crown row)."""
    layout = perception_board.fen_to_pieces("W:W1:B" + ",".join(f"K{s}" for s in range(2, 15)))
    assert layout.count("B") == 13 and layout[0] == "w"
    with pytest.raises(ValueError, match="twice"):
        perception_board.fen_to_pieces("B:W1:B1")
