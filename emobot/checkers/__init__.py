"""American checkers: rules on 32-bit bitboards, notation, a search engine and difficulty levels.

Pure Python with no runtime dependencies. The public API:

* :class:`Position`, :class:`Move` — immutable position and legal move (``str(move)`` gives
  standard notation such as ``11-15``, ``22x15`` or ``30x23x16``);
* :class:`Game`, :class:`DrawRules` — history, result and the draw rules;
* :func:`parse_fen`, :func:`to_fen` (FEN, in ``position``), :func:`parse_pdn`,
  :func:`to_pdn` (PDN, in ``notation``);
* :mod:`emobot.checkers.squares` — square geometry, the pieces string, FEN writing;
* :mod:`emobot.checkers.engine` — the search; :mod:`emobot.checkers.levels` — the ladder.

The bitboard layer (:mod:`emobot.checkers.board`) is what the engine and ``perft`` use.
"""

from __future__ import annotations

from emobot.checkers.game import DrawRules, Game, Result
from emobot.checkers.notation import parse_pdn, to_pdn
from emobot.checkers.position import (
    START_FEN,
    Color,
    Move,
    NotationError,
    Position,
    parse_fen,
    to_fen,
)

__all__ = [
    "START_FEN",
    "Color",
    "DrawRules",
    "Game",
    "Move",
    "NotationError",
    "Position",
    "Result",
    "parse_fen",
    "parse_pdn",
    "to_fen",
    "to_pdn",
]
