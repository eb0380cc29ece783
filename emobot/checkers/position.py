"""Positions and moves: the immutable public face of :mod:`emobot.checkers.board`; FEN.

FEN: ``<side>:W<white squares>:B<black squares>``, e.g. ``B:W21,22:BK1,5`` — side to move
``B`` or ``W``, kings prefixed with ``K``, ranges such as ``1-12`` accepted on input, the two
colour fields in either order, an optional trailing ``.``. :func:`parse_fen` reads it (with the
rules' checks), :func:`to_fen` / :meth:`Position.fen` write it (through
:func:`emobot.checkers.squares.pieces_to_fen`, the one FEN writer). PDN is in
:mod:`emobot.checkers.notation`.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Literal, NamedTuple

from emobot.checkers import board as bb
from emobot.checkers import squares
from emobot.errors import UserInputError

Color = Literal["black", "white"]


class NotationError(UserInputError, ValueError):
    """A move, FEN or PDN text that cannot be read (or names an illegal move)."""


class Move(NamedTuple):
    """One legal move: the squares the piece visits and the squares it captures.

    ``path`` runs from the origin through every intermediate landing to the destination
    (1-based squares); ``captures`` lists the captured squares in capture order; ``crown`` is
    True when a man reaches the far row with this move; ``king`` when the mover is a king.
    """

    path: tuple[int, ...]
    captures: tuple[int, ...] = ()
    crown: bool = False
    king: bool = False

    @property
    def origin(self) -> int:
        return self.path[0]

    @property
    def destination(self) -> int:
        return self.path[-1]

    @property
    def is_capture(self) -> bool:
        return bool(self.captures)

    def __str__(self) -> str:
        """Standard notation: ``11-15``, ``22x15``, ``30x23x16``."""
        sep = "x" if self.captures else "-"
        return sep.join(str(s) for s in self.path)

    def raw(self) -> bb.RawMove:
        """The bitboard form used by the engine."""
        caps = 0
        for s in self.captures:
            caps |= 1 << (s - 1)
        path = None if not self.captures else tuple(s - 1 for s in self.path)
        return (1 << (self.path[0] - 1), 1 << (self.path[-1] - 1), caps, path)


def _captured_in_order(raw: bb.RawMove) -> tuple[int, ...]:
    path = raw[3]
    if path is None:
        return ()
    out = []
    for a, b in itertools.pairwise(path):
        # The jumped square is the common diagonal neighbour of two consecutive landings.
        mid = next(
            m for m in bb.NEIGHBOURS[a] if m is not None and b in bb.NEIGHBOURS[m]
        )
        out.append(mid + 1)
    return tuple(out)


@dataclass(frozen=True, slots=True)
class Position:
    """A checkers position: bitboards of both colours, of the kings, and the side to move."""

    black: int
    white: int
    kings: int = 0
    black_to_move: bool = True

    def __post_init__(self) -> None:
        if self.black & self.white:
            raise ValueError("a square holds both a black and a white piece")
        if self.kings & ~(self.black | self.white):
            raise ValueError("a king bit is set on an empty square")
        if (self.black | self.white) & ~bb.FULL:
            raise ValueError("bitboards must fit in 32 bits")

    @classmethod
    def initial(cls) -> Position:
        """The start position: Black on 1..12, White on 21..32, Black to move."""
        return cls(0x00000FFF, 0xFFF00000, 0, True)

    @classmethod
    def from_fen(cls, fen: str) -> Position:
        """Parse a FEN such as ``B:W21,22:BK1,5`` (raises :class:`NotationError`)."""
        return parse_fen(fen)

    def fen(self) -> str:
        """This position as FEN (``B:W21,...:B1,...``, kings prefixed with ``K``)."""
        return squares.pieces_to_fen(self.pieces(), "B" if self.black_to_move else "W")

    @property
    def turn(self) -> Color:
        return "black" if self.black_to_move else "white"

    @property
    def key(self) -> tuple[int, int, int, bool]:
        """Hashable identity used for repetition detection and transposition tables."""
        return (self.black, self.white, self.kings, self.black_to_move)

    def pieces(self) -> str:
        """One character per square 1..32: ``.`` empty, ``b``/``B`` black man/king, ``w``/``W``."""
        return squares.pieces_from_bits(self.black, self.white, self.kings)

    @classmethod
    def from_pieces(cls, pieces: str, black_to_move: bool = True) -> Position:
        """Inverse of :meth:`pieces`."""
        if len(pieces) != 32 or set(pieces) - set(".bBwW"):
            raise NotationError(f"pieces must be 32 characters of '.bBwW', got {pieces!r}")
        black = white = kings = 0
        for i, ch in enumerate(pieces):
            bit = 1 << i
            if ch in "bB":
                black |= bit
            elif ch in "wW":
                white |= bit
            if ch in "BW":
                kings |= bit
        return cls(black, white, kings, black_to_move)

    def count(self, color: Color) -> tuple[int, int]:
        """(men, kings) of ``color``."""
        own = self.black if color == "black" else self.white
        k = (own & self.kings).bit_count()
        return own.bit_count() - k, k

    def _wrap(self, raw: bb.RawMove) -> Move:
        f, t = raw[0], raw[1]
        king = bool(self.kings & f)
        crown_row = bb.BLACK_CROWN_ROW if self.black_to_move else bb.WHITE_CROWN_ROW
        return Move(
            path=bb.move_path(raw),
            captures=_captured_in_order(raw),
            crown=not king and bool(t & crown_row),
            king=king,
        )

    def legal_moves(self) -> list[Move]:
        """Every legal move (only captures when one is available), in a stable order."""
        raws = bb.legal_moves(self.black, self.white, self.kings, self.black_to_move)
        return sorted((self._wrap(r) for r in raws), key=lambda m: (m.path, m.captures))

    def has_capture(self) -> bool:
        return bool(bb.jumpers(self.black, self.white, self.kings, self.black_to_move))

    def play(self, move: Move | str) -> Position:
        """The position after ``move`` (a legal :class:`Move` or its notation).

        Raises:
            NotationError: the move is unreadable or not legal here.
        """
        if isinstance(move, str):
            move = self.parse_move(move)
        elif move not in self.legal_moves():
            raise NotationError(f"{move} is not a legal move in {self.fen()}")
        return self.apply(move)

    def apply(self, move: Move) -> Position:
        """The position after ``move`` without checking that it is legal (engine use)."""
        b, w, k = bb.make_move(self.black, self.white, self.kings, self.black_to_move, move.raw())
        return Position(b, w, k, not self.black_to_move)

    def parse_move(self, text: str) -> Move:
        """The legal move written ``text`` (``11-15``, ``22x15``, ``30x23x16`` or ``30x16``).

        ``-`` and ``x`` are accepted interchangeably; a multi-jump may be abbreviated to its
        origin and destination when that is unambiguous.

        Raises:
            NotationError: unreadable, illegal or ambiguous.
        """
        squares = _parse_squares(text)
        legal = self.legal_moves()
        exact = [m for m in legal if m.path == squares]
        if exact:
            return exact[0]
        if len(squares) == 2:
            ends = [m for m in legal if (m.origin, m.destination) == squares]
            if len(ends) == 1:
                return ends[0]
            if len(ends) > 1:
                options = ", ".join(str(m) for m in ends)
                raise NotationError(f"move {text!r} is ambiguous here: {options}")
        options = ", ".join(str(m) for m in legal) or "none"
        raise NotationError(
            f"{text!r} is not a legal move for {self.turn} in {self.fen()} (legal: {options})"
        )

    def perft(self, depth: int) -> int:
        """Leaf count of the legal-move tree ``depth`` plies deep."""
        return bb.perft(self.black, self.white, self.kings, self.black_to_move, depth)

    def __str__(self) -> str:
        """An 8x8 diagram, square 1 at the top (Black's side)."""
        chars = self.pieces()
        rows = []
        for r in range(8):
            cells = []
            for c in range(8):
                if (r + c) % 2 == 1:
                    cells.append(chars[r * 4 + c // 2])
                else:
                    cells.append(" ")
            rows.append(" ".join(cells))
        return "\n".join(rows) + f"\n{self.turn} to move"


def _parse_squares(text: str) -> tuple[int, ...]:
    cleaned = text.strip().lower().replace(" ", "")
    if not cleaned:
        raise NotationError("empty move")
    parts = cleaned.replace("x", "-").split("-")
    try:
        squares = tuple(int(p) for p in parts)
    except ValueError:
        raise NotationError(f"cannot read move {text!r} (expected e.g. 11-15 or 22x15)") from None
    if len(squares) < 2 or any(not 1 <= s <= 32 for s in squares):
        raise NotationError(f"cannot read move {text!r}: need two or more squares in 1..32")
    return squares


# --------------------------------------------------------------------------- FEN

START_FEN = "B:W21,22,23,24,25,26,27,28,29,30,31,32:B1,2,3,4,5,6,7,8,9,10,11,12"


def _parse_field(field: str, fen: str) -> tuple[int, int]:
    """Pieces of one colour field (without its colour letter): (all bits, king bits)."""
    pieces = kings = 0
    if not field:
        return 0, 0
    for item in field.split(","):
        token = item.strip().upper()
        if not token:
            continue
        king = token.startswith("K")
        if king:
            token = token[1:]
        try:
            if "-" in token:
                lo_s, hi_s = token.split("-", 1)
                lo, hi = int(lo_s), int(hi_s)
                squares = range(lo, hi + 1)
                if lo > hi:
                    raise ValueError
            else:
                squares = range(int(token), int(token) + 1)
        except ValueError:
            raise NotationError(f"FEN {fen!r}: cannot read square {item.strip()!r}") from None
        for s in squares:
            if not 1 <= s <= 32:
                raise NotationError(f"FEN {fen!r}: square {s} is outside 1..32")
            bit = 1 << (s - 1)
            if pieces & bit:
                raise NotationError(f"FEN {fen!r}: square {s} is listed twice")
            pieces |= bit
            if king:
                kings |= bit
    return pieces, kings


def read_fen(fen: str) -> tuple[int, int, int, bool]:
    """The bitboards of a FEN as written — ``(black, white, kings, black_to_move)`` — without
    the rules' checks of :func:`parse_fen` (a layout photo may hold 13 pieces or a man on its
    crown row).

    Raises:
        NotationError: malformed text, or a square outside 1..32 or listed twice.
    """
    text = fen.strip().rstrip(".").strip()
    if text.startswith('"') and text.endswith('"'):
        text = text[1:-1]
    parts = [p.strip() for p in text.split(":")]
    if len(parts) != 3 or parts[0].upper() not in ("B", "W"):
        raise NotationError(
            f"FEN {fen!r}: expected '<B|W>:W<squares>:B<squares>', e.g. 'B:W21,22:BK1,5'"
        )
    fields: dict[str, tuple[int, int]] = {}
    for part in parts[1:]:
        if not part or part[0].upper() not in ("B", "W"):
            raise NotationError(f"FEN {fen!r}: field {part!r} must start with W or B")
        color = part[0].upper()
        if color in fields:
            raise NotationError(f"FEN {fen!r}: colour {color} appears twice")
        fields[color] = _parse_field(part[1:], fen)
    black, bk = fields["B"]
    white, wk = fields["W"]
    return black, white, bk | wk, parts[0].upper() == "B"


def parse_fen(fen: str) -> Position:
    """The position a FEN describes.

    Raises:
        NotationError: malformed text, a square outside 1..32 or listed twice, a square held by
            both colours, more than 12 pieces of a colour, or an uncrowned man on its crown row.
    """
    black, white, kings, black_to_move = read_fen(fen)
    bk, wk = black & kings, white & kings
    both = black & white
    if both:
        raise NotationError(
            f"FEN {fen!r}: square(s) {bb.squares(both)} hold both a black and a white piece"
        )
    for name, own in (("black", black), ("white", white)):
        if own.bit_count() > 12:
            raise NotationError(f"FEN {fen!r}: {name} has {own.bit_count()} pieces (max 12)")
    bad = (black & ~bk & bb.BLACK_CROWN_ROW) | (white & ~wk & bb.WHITE_CROWN_ROW)
    if bad:
        raise NotationError(
            f"FEN {fen!r}: uncrowned man on its crown row at square(s) {bb.squares(bad)}"
        )
    return Position(black, white, kings, black_to_move)


def to_fen(position: Position) -> str:
    """FEN of ``position``: side, White's field, Black's field (squares ascending)."""
    return position.fen()
