"""American checkers (ACF/WCDF) on 32-bit bitboards: geometry, move generation, perft.

Squares are numbered 1..32 in the standard way: Black's men start on 1..12 (the top of the
usual diagram) and move towards 29..32; White's start on 21..32 and move towards 1..4. Square
``s`` is bit ``s - 1`` of a board.

Rows 0..7 hold four squares each (1-4, 5-8, ...). In even rows (1-4, 9-12, ...) the dark
squares are the columns 1, 3, 5, 7; in odd rows they are 0, 2, 4, 6. A step towards higher
numbers is therefore +4 from every square, plus +5 (even rows) or +3 (odd rows) for the other
diagonal; a jump always lands 7 or 9 squares away. Every mask below is computed from that
geometry at import time, so the fast bulk formulas and the per-square tables cannot disagree.

The raw engine works on four ints: ``black``, ``white``, ``kings`` (both colours) and
``black_to_move``. A raw move is a tuple ``(from_bit, to_bit, captured_bits, path)`` where
``path`` is the tuple of 0-based square indices a capturing piece visits (``None`` for a
simple move). Rules implemented here: mandatory capture (any capture, not the maximum), a
multi-jump must be completed, men move and capture forward only, a man that reaches the far
row is crowned and the move ends there, kings step and jump one square in every diagonal
direction, and captured pieces leave the board only after the whole move (so a piece is never
jumped twice and its square cannot be landed on during the same move).
"""

from __future__ import annotations

from typing import Final

from emobot.checkers.squares import cell_square, square_cell

FULL: Final = 0xFFFFFFFF
#: the far rows: Black crowns on 29..32, White on 1..4
BLACK_CROWN_ROW: Final = 0xF0000000
WHITE_CROWN_ROW: Final = 0x0000000F

# Directions as (row delta, column delta); Black's men move "down" (+row).
_DIRS: Final = ((1, -1), (1, 1), (-1, -1), (-1, 1))


def _coords(i: int) -> tuple[int, int]:
    return square_cell(i + 1)


def _index(r: int, c: int) -> int | None:
    s = cell_square(r, c)
    return None if s is None else s - 1


def _neighbour(i: int, d: tuple[int, int]) -> int | None:
    r, c = _coords(i)
    return _index(r + d[0], c + d[1])


#: NEIGHBOURS[i][d] = 0-based index of the diagonal neighbour of square i in direction d
NEIGHBOURS: Final = tuple(tuple(_neighbour(i, d) for d in _DIRS) for i in range(32))


def _jump_table(dirs: tuple[int, ...]) -> tuple[tuple[tuple[int, int, int], ...], ...]:
    table = []
    for i in range(32):
        entries = []
        for d in dirs:
            mid = NEIGHBOURS[i][d]
            if mid is None:
                continue
            land = NEIGHBOURS[mid][d]
            if land is None:
                continue
            entries.append((1 << mid, 1 << land, land))
        table.append(tuple(entries))
    return tuple(table)


#: per square: (captured bit, landing bit, landing index) for the jumps towards higher numbers
JUMPS_DOWN: Final = _jump_table((0, 1))
JUMPS_UP: Final = _jump_table((2, 3))
JUMPS_ALL: Final = _jump_table((0, 1, 2, 3))


def _step_mask(d: int, shift: int) -> int:
    mask = 0
    for i in range(32):
        n = NEIGHBOURS[i][d]
        if n is not None and n - i == shift:
            mask |= 1 << i
    return mask


def _jump_mask(d: int, mid_shift: int) -> int:
    mask = 0
    for i in range(32):
        m = NEIGHBOURS[i][d]
        if m is None or m - i != mid_shift:
            continue
        if NEIGHBOURS[m][d] is not None:
            mask |= 1 << i
    return mask


# Simple steps. "+4" is one of the two forward diagonals from every square not on the last row.
_D4: Final = _step_mask(0, 4) | _step_mask(1, 4)  # towards higher numbers, shift 4
_D5: Final = _step_mask(1, 5)
_D3: Final = _step_mask(0, 3)
_U4: Final = _step_mask(2, -4) | _step_mask(3, -4)
_U3: Final = _step_mask(3, -3)
_U5: Final = _step_mask(2, -5)
# Jumps: (mask of squares that can jump that way, shift to the captured square); the landing
# is always 7 (down-left), 9 (down-right), -9 (up-left) or -7 (up-right) squares away.
_JDL4: Final = _jump_mask(0, 4)
_JDL3: Final = _jump_mask(0, 3)
_JDR5: Final = _jump_mask(1, 5)
_JDR4: Final = _jump_mask(1, 4)
_JUL4: Final = _jump_mask(2, -4)
_JUL5: Final = _jump_mask(2, -5)
_JUR3: Final = _jump_mask(3, -3)
_JUR4: Final = _jump_mask(3, -4)

# The geometry gives exactly these bulk shifts; a wrong table would break this at import.
assert _D4 | _D5 | _D3 == 0x0FFFFFFF and _U4 | _U3 | _U5 == 0xFFFFFFF0
assert _D4 == 0x0FFFFFFF and _U4 == 0xFFFFFFF0

RawMove = tuple[int, int, int, "tuple[int, ...] | None"]


def _bits(x: int) -> list[int]:
    out = []
    while x:
        low = x & -x
        out.append(low)
        x ^= low
    return out


def down_jumpers(p: int, opp: int, empty: int) -> int:
    """Pieces of ``p`` that can capture towards higher square numbers."""
    e7 = empty >> 7
    e9 = empty >> 9
    return (
        (p & _JDL4 & (opp >> 4) & e7)
        | (p & _JDL3 & (opp >> 3) & e7)
        | (p & _JDR5 & (opp >> 5) & e9)
        | (p & _JDR4 & (opp >> 4) & e9)
    )


def up_jumpers(p: int, opp: int, empty: int) -> int:
    """Pieces of ``p`` that can capture towards lower square numbers."""
    e9 = empty << 9
    e7 = empty << 7
    return (
        (p & _JUL4 & (opp << 4) & e9)
        | (p & _JUL5 & (opp << 5) & e9)
        | (p & _JUR3 & (opp << 3) & e7)
        | (p & _JUR4 & (opp << 4) & e7)
    )


def jumpers(black: int, white: int, kings: int, black_to_move: bool) -> int:
    """The side to move's pieces that have at least one capture."""
    empty = FULL ^ (black | white)
    if black_to_move:
        j = down_jumpers(black, white, empty)
        bk = black & kings
        if bk:
            j |= up_jumpers(bk, white, empty)
        return j
    j = up_jumpers(white, black, empty)
    wk = white & kings
    if wk:
        j |= down_jumpers(wk, black, empty)
    return j


def _extend(
    i: int,
    opp: int,
    empty: int,
    table: tuple[tuple[tuple[int, int, int], ...], ...],
    stop: int,
    fbit: int,
    caps: int,
    path: tuple[int, ...],
    out: list[RawMove],
) -> bool:
    """Continue a capture from square ``i``; append every completed sequence to ``out``.

    Returns whether any jump was possible from ``i`` (if not, the caller's sequence is complete).
    """
    found = False
    for mid, land, j in table[i]:
        if opp & mid and empty & land:
            found = True
            ncaps = caps | mid
            npath = (*path, j)
            # ``stop``: a man reaching the crown row ends the move there (ACF rule).
            if land & stop or not _extend(
                j, opp ^ mid, empty, table, stop, fbit, ncaps, npath, out
            ):
                out.append((fbit, land, ncaps, npath))
    return found


def captures(black: int, white: int, kings: int, black_to_move: bool) -> list[RawMove]:
    """Every complete capture sequence of the side to move (empty if it has none)."""
    empty = FULL ^ (black | white)
    if black_to_move:
        cand = down_jumpers(black, white, empty)
        ok = black & kings
        if ok:
            cand |= up_jumpers(ok, white, empty)
    else:
        cand = up_jumpers(white, black, empty)
        ok = white & kings
        if ok:
            cand |= down_jumpers(ok, black, empty)
    return capture_sequences(cand, black, white, kings, black_to_move)


def capture_sequences(
    cand: int, black: int, white: int, kings: int, black_to_move: bool
) -> list[RawMove]:
    """The complete capture sequences of the pieces ``cand`` of the side to move.

    ``cand`` is :func:`jumpers` (or a subset); the search computes it first to learn whether
    the position is forced, then passes it here instead of computing it twice.
    """
    empty = FULL ^ (black | white)
    if black_to_move:
        opp, crown = white, BLACK_CROWN_ROW
        men_table = JUMPS_DOWN
    else:
        opp, crown = black, WHITE_CROWN_ROW
        men_table = JUMPS_UP
    out: list[RawMove] = []
    king_moves = False
    while cand:
        f = cand & -cand
        cand ^= f
        i = f.bit_length() - 1
        # The mover's own square is vacated for the whole move (a king may come back to it).
        if f & kings:
            king_moves = True
            _extend(i, opp, empty | f, JUMPS_ALL, 0, f, 0, (i,), out)
        else:
            _extend(i, opp, empty | f, men_table, crown, f, 0, (i,), out)
    if king_moves and len(out) > 1:
        # A king can take the same pieces along two routes: one move, not two.
        seen: set[tuple[int, int, int]] = set()
        unique = []
        for m in out:
            key = (m[0], m[1], m[2])
            if key not in seen:
                seen.add(key)
                unique.append(m)
        out = unique
    return out


def simple_moves(black: int, white: int, kings: int, black_to_move: bool) -> list[RawMove]:
    """Every non-capturing step of the side to move (ignores the capture obligation)."""
    empty = FULL ^ (black | white)
    out: list[RawMove] = []
    if black_to_move:
        down, up = black, black & kings
    else:
        down, up = white & kings, white
    if down:
        for s, m in ((4, _D4), (5, _D5), (3, _D3)):
            t = ((down & m) << s) & empty
            while t:
                low = t & -t
                t ^= low
                out.append((low >> s, low, 0, None))
    if up:
        for s, m in ((4, _U4), (3, _U3), (5, _U5)):
            t = ((up & m) >> s) & empty
            while t:
                low = t & -t
                t ^= low
                out.append((low << s, low, 0, None))
    return out


def legal_moves(black: int, white: int, kings: int, black_to_move: bool) -> list[RawMove]:
    """The legal moves: the captures if there are any (capture is mandatory), else the steps."""
    caps = captures(black, white, kings, black_to_move)
    if caps:
        return caps
    return simple_moves(black, white, kings, black_to_move)


def count_moves(black: int, white: int, kings: int, black_to_move: bool) -> int:
    """Number of legal moves, counting steps with popcounts instead of generating them."""
    empty = FULL ^ (black | white)
    if black_to_move:
        down, up, opp = black, black & kings, white
        if down_jumpers(down, opp, empty) or (up and up_jumpers(up, opp, empty)):
            return len(captures(black, white, kings, True))
    else:
        down, up, opp = white & kings, white, black
        if up_jumpers(up, opp, empty) or (down and down_jumpers(down, opp, empty)):
            return len(captures(black, white, kings, False))
    n = 0
    if down:
        n = (
            (((down & _D4) << 4) & empty).bit_count()
            + (((down & _D5) << 5) & empty).bit_count()
            + (((down & _D3) << 3) & empty).bit_count()
        )
    if up:
        n += (
            (((up & _U4) >> 4) & empty).bit_count()
            + (((up & _U3) >> 3) & empty).bit_count()
            + (((up & _U5) >> 5) & empty).bit_count()
        )
    return n


def make_move(
    black: int, white: int, kings: int, black_to_move: bool, move: RawMove
) -> tuple[int, int, int]:
    """Board after ``move`` by the side to move: ``(black, white, kings)``."""
    f, t, caps = move[0], move[1], move[2]
    if black_to_move:
        black = (black & ~f) | t
        white &= ~caps
        crown = BLACK_CROWN_ROW
    else:
        white = (white & ~f) | t
        black &= ~caps
        crown = WHITE_CROWN_ROW
    if kings & f:
        kings = ((kings & ~f) | t) & ~caps
    else:
        kings &= ~caps
        if t & crown:
            kings |= t
    return black, white, kings


def perft(black: int, white: int, kings: int, black_to_move: bool, depth: int) -> int:
    """Number of leaf nodes of the legal-move tree ``depth`` plies deep."""
    if depth <= 0:
        return 1
    if depth == 1:
        return count_moves(black, white, kings, black_to_move)
    return _perft(black, white, kings, black_to_move, depth)


def _perft(b: int, w: int, k: int, btm: bool, depth: int) -> int:
    moves = captures(b, w, k, btm) or simple_moves(b, w, k, btm)
    nbtm = not btm
    total = 0
    if depth == 2:
        for f, t, caps, _ in moves:
            # Inlined make_move: this loop is most of perft's time.
            if btm:
                nb = (b & ~f) | t
                nw = w & ~caps
                crown = BLACK_CROWN_ROW
            else:
                nw = (w & ~f) | t
                nb = b & ~caps
                crown = WHITE_CROWN_ROW
            if k & f:
                nk = ((k & ~f) | t) & ~caps
            else:
                nk = k & ~caps
                if t & crown:
                    nk |= t
            total += count_moves(nb, nw, nk, nbtm)
        return total
    for m in moves:
        nb, nw, nk = make_move(b, w, k, btm, m)
        total += _perft(nb, nw, nk, nbtm, depth - 1)
    return total


def squares(bits: int) -> list[int]:
    """The 1-based square numbers of the set bits, ascending."""
    return [low.bit_length() for low in _bits(bits)]


def square_bit(square: int) -> int:
    """The bit of a 1-based square number."""
    return 1 << (square - 1)


def move_path(move: RawMove) -> tuple[int, ...]:
    """1-based squares visited by a raw move (from, [intermediate landings,] to)."""
    path = move[3]
    if path is None:
        return (move[0].bit_length(), move[1].bit_length())
    return tuple(i + 1 for i in path)
