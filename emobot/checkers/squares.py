"""The 32 playable squares: their place on the 8x8 board, the pieces string, FEN writing.

The one definition of the board geometry for the rules (:mod:`emobot.checkers.board`), the
board reader and renderer (:mod:`emobot.perception.board`), Baxter's arm planning
(``drivers.baxter.planning``) and the simulator:

* squares are numbered 1..32 in standard checkers notation, four per row; row ``r = (s-1)//4``
  (row 0 holds 1-4, Black's home row) and column ``2·((s-1) % 4) + (1 if r is even else 0)``,
  so square 1 is in column 1 and square 4 in column 7 of row 0; the dark (playable) cells are
  those with ``row + col`` odd;
* the **pieces string** has one character per square 1..32: ``.`` empty, ``b``/``B`` black
  man/king, ``w``/``W`` white man/king (``BoardObserved.pieces``, ``Position.pieces()``);
* **FEN writing**: ``<B|W>:W<white squares>:B<black squares>``, kings prefixed with ``K``,
  squares ascending (``B:W21,22,K30:B1,2,3``). Reading FEN, with the rules' checks, is
  :func:`emobot.checkers.position.parse_fen`.

A leaf module: it imports nothing from emobot, so every layer can use it.
"""

from __future__ import annotations

from typing import Final, Literal

#: characters of the pieces string: empty, black man/king, white man/king
PIECE_CHARS: Final = ".bBwW"
#: the start position as a pieces string
START_PIECES: Final = "b" * 12 + "." * 8 + "w" * 12


def square_cell(square: int) -> tuple[int, int]:
    """(row, col) of ``square`` (1..32) on the 8x8 board: row 0 is Black's home row."""
    if not 1 <= square <= 32:
        raise ValueError(f"square must be 1..32, got {square}")
    row, k = divmod(square - 1, 4)
    return row, 2 * k + (1 if row % 2 == 0 else 0)


def cell_square(row: int, col: int) -> int | None:
    """The square number (1..32) of a board cell, or None for a light (unplayable) cell."""
    if not (0 <= row < 8 and 0 <= col < 8) or (row + col) % 2 == 0:
        return None
    return row * 4 + col // 2 + 1


#: (row, col) of squares 1..32, index square-1
SQUARE_CELLS: Final = tuple(square_cell(s) for s in range(1, 33))


def validate_pieces(pieces: str) -> str:
    """``pieces`` if it is a 32-character ``.bBwW`` string, else ``ValueError``."""
    if len(pieces) != 32 or any(ch not in PIECE_CHARS for ch in pieces):
        raise ValueError(f"pieces must be 32 characters of {PIECE_CHARS!r}, got {pieces!r}")
    return pieces


def pieces_from_bits(black: int, white: int, kings: int) -> str:
    """The pieces string of bitboards (square ``s`` is bit ``s - 1``)."""
    out = []
    for i in range(32):
        bit = 1 << i
        if black & bit:
            out.append("B" if kings & bit else "b")
        elif white & bit:
            out.append("W" if kings & bit else "w")
        else:
            out.append(".")
    return "".join(out)


def pieces_to_fen(pieces: str, turn: Literal["B", "W"] = "B") -> str:
    """FEN of a pieces string, e.g. ``B:W21,22,K30:B1,2,3`` (see the module docstring).

    The side to move cannot be seen on a board, hence ``turn``.
    """
    validate_pieces(pieces)
    white = [("K" if ch == "W" else "") + str(i + 1) for i, ch in enumerate(pieces) if ch in "wW"]
    black = [("K" if ch == "B" else "") + str(i + 1) for i, ch in enumerate(pieces) if ch in "bB"]
    return f"{turn}:W{','.join(white)}:B{','.join(black)}"
