"""The checkers engine as it was before the speed work of issue 15 (commit 868dbae): the reference.

Copied from ``emobot/checkers/board.py`` (move generation), ``emobot/checkers/engine.py`` (the
search and the evaluation), ``emobot/checkers/levels.py`` (``think``, ``softmax_pick``) and the
move wrapping of ``emobot/checkers/position.py``, unchanged except that the engine's ``bb`` is
this module and the three ``Position`` methods the engine called (``_wrap``, ``apply``,
``legal_moves``) are functions here. Only the data types (``Position``, ``Move``) and the ladder
(``LEVELS``) come from the package. ``test_engine_identity.py`` and ``bench/bench_engine.py``
compare the optimised engine against this code, so it must not be "improved".
"""

# ruff: noqa: E402, F811, I001
# (the three modules are concatenated as they were, imports and all)
# mypy: ignore-errors
from __future__ import annotations

import itertools
import math
import random
import sys
from collections.abc import Iterable

from emobot.checkers.levels import LEVELS, Level, clamp_level

# ------------------------------------------------------------ board.py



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
    occ = black | white
    empty = FULL ^ occ
    if black_to_move:
        opp, crown = white, BLACK_CROWN_ROW
        men_table = JUMPS_DOWN
        cand = down_jumpers(black, white, empty)
        ok = black & kings
        if ok:
            cand |= up_jumpers(ok, white, empty)
    else:
        opp, crown = black, WHITE_CROWN_ROW
        men_table = JUMPS_UP
        cand = up_jumpers(white, black, empty)
        ok = white & kings
        if ok:
            cand |= down_jumpers(ok, black, empty)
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


# ------------------------------------------------------------ position.py (move wrapping)

def _captured_in_order(raw: bb.RawMove) -> tuple[int, ...]:
    path = raw[3]
    if path is None:
        return ()
    out = []
    for a, b in itertools.pairwise(path):
        # The jumped square is the common diagonal neighbour of two consecutive landings.
        mid = next(
            m for m in NEIGHBOURS[a] if m is not None and b in NEIGHBOURS[m]
        )
        out.append(mid + 1)
    return tuple(out)



def _wrap(self: Position, raw: RawMove) -> Move:
    """``Position._wrap`` as it was (a method there)."""
    f, t = raw[0], raw[1]
    king = bool(self.kings & f)
    crown_row = BLACK_CROWN_ROW if self.black_to_move else WHITE_CROWN_ROW
    return Move(
        path=move_path(raw),
        captures=_captured_in_order(raw),
        crown=not king and bool(t & crown_row),
        king=king,
    )


def legal_move_list(self: Position) -> list[Move]:
    """``Position.legal_moves`` as it was (a method there)."""
    raws = legal_moves(self.black, self.white, self.kings, self.black_to_move)
    return sorted((_wrap(self, r) for r in raws), key=lambda m: (m.path, m.captures))


def _apply(self: Position, raw: RawMove) -> Position:
    """``Position.apply`` as it was, on the raw move (a method there)."""
    b, w, k = make_move(self.black, self.white, self.kings, self.black_to_move, raw)
    return Position(b, w, k, not self.black_to_move)


# ------------------------------------------------------------ engine.py



import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Final, Literal

from emobot.checkers.position import Move, Position

bb = sys.modules[__name__]

WIN: Final = 100_000
_INF: Final = 1_000_000
#: scores beyond this are wins/losses found by the search
WIN_THRESHOLD: Final = WIN - 1000

_EXACT, _LOWER, _UPPER = 0, 1, 2

StopReason = Literal["depth", "nodes", "time", "only_move", "no_moves", "win"]


def _rows(*rows: int) -> int:
    m = 0
    for r in rows:
        m |= 0xF << (4 * r)
    return m


def _sq(*squares: int) -> int:
    m = 0
    for s in squares:
        m |= 1 << (s - 1)
    return m


# Black's men advance with the row index, White's with 7 - row.
_B_ADV: Final = (_rows(3, 4, 5, 6), _rows(4, 5, 6), _rows(5, 6), _rows(6))
_W_ADV: Final = (_rows(4, 3, 2, 1), _rows(3, 2, 1), _rows(2, 1), _rows(1))
_CENTRE: Final = _sq(14, 15, 18, 19)
_NEAR_CENTRE: Final = _sq(10, 11, 22, 23, 13, 16, 17, 20)
_EDGE: Final = _sq(5, 13, 21, 29, 4, 12, 20, 28, 1, 2, 3, 30, 31, 32)
# The classic guard: keeping men on 1 and 3 (White: 30 and 32) stops the opponent crowning.
_B_GUARD: Final = _sq(1, 3)
_W_GUARD: Final = _sq(30, 32)
_B_BACK: Final = _sq(1, 2, 3, 4)
_W_BACK: Final = _sq(29, 30, 31, 32)


@dataclass(frozen=True)
class Weights:
    """Evaluation weights (hundredths of a man)."""

    man: int = 100
    king: int = 135
    advance: int = 3
    guard: int = 8
    back: int = 3
    centre_man: int = 4
    centre_king: int = 6
    edge_king: int = 5
    mobility: int = 2
    #: added per unit of material lead as the board empties (trade down when ahead)
    trade: int = 4
    #: endgame: per square of distance between the leading side's kings and their targets
    hunt: int = 3


DEFAULT_WEIGHTS: Final = Weights()


def _distance_table() -> tuple[tuple[int, ...], ...]:
    coords = [bb._coords(i) for i in range(32)]
    return tuple(
        tuple(max(abs(a[0] - b[0]), abs(a[1] - b[1])) for b in coords) for a in coords
    )


#: Chebyshev distance between squares (0-based indices)
_DIST: Final = _distance_table()


def _hunt_distance(kings: int, targets: int) -> int:
    """Sum over ``kings`` of the distance to the nearest of ``targets``."""
    total = 0
    tlist = [t.bit_length() - 1 for t in bb._bits(targets)]
    for kb in bb._bits(kings):
        row = _DIST[kb.bit_length() - 1]
        total += min(row[t] for t in tlist)
    return total


def _mobility(own_down: int, own_up: int, empty: int) -> int:
    n = 0
    if own_down:
        n = (
            (((own_down & bb._D4) << 4) & empty).bit_count()
            + (((own_down & bb._D5) << 5) & empty).bit_count()
            + (((own_down & bb._D3) << 3) & empty).bit_count()
        )
    if own_up:
        n += (
            (((own_up & bb._U4) >> 4) & empty).bit_count()
            + (((own_up & bb._U3) >> 3) & empty).bit_count()
            + (((own_up & bb._U5) >> 5) & empty).bit_count()
        )
    return n


def evaluate_black(b: int, w: int, k: int, wt: Weights = DEFAULT_WEIGHTS) -> int:
    """Static evaluation from Black's side (positive: Black is better)."""
    bk = b & k
    wk = w & k
    bm = b ^ bk
    wm = w ^ wk
    nbm, nwm, nbk, nwk = bm.bit_count(), wm.bit_count(), bk.bit_count(), wk.bit_count()
    mat_b = nbm * wt.man + nbk * wt.king
    mat_w = nwm * wt.man + nwk * wt.king
    score = mat_b - mat_w
    adv = 0
    for m in _B_ADV:
        adv += (bm & m).bit_count()
    for m in _W_ADV:
        adv -= (wm & m).bit_count()
    score += wt.advance * adv
    if nwm:
        score += wt.guard * (bm & _B_GUARD).bit_count() + wt.back * (bm & _B_BACK).bit_count()
    if nbm:
        score -= wt.guard * (wm & _W_GUARD).bit_count() + wt.back * (wm & _W_BACK).bit_count()
    score += wt.centre_man * ((bm & _CENTRE).bit_count() - (wm & _CENTRE).bit_count())
    score += wt.centre_king * (
        (bk & (_CENTRE | _NEAR_CENTRE)).bit_count() - (wk & (_CENTRE | _NEAR_CENTRE)).bit_count()
    )
    score -= wt.edge_king * ((bk & _EDGE).bit_count() - (wk & _EDGE).bit_count())
    empty = bb.FULL ^ (b | w)
    score += wt.mobility * (_mobility(b, bk, empty) - _mobility(wk, w, empty))
    total = nbm + nwm + nbk + nwk
    lead = mat_b - mat_w
    if lead and total < 24:
        # The same lead is worth more on an emptier board: trading down wins endgames.
        bonus = abs(lead) * wt.trade * (24 - total) // (100 * 4)
        score += bonus if lead > 0 else -bonus  # symmetric rounding
        if total <= 10:
            # Endgame: the side ahead must go and get the rest, or the 40-move rule draws.
            if lead > 0 and bk and w:
                score -= wt.hunt * _hunt_distance(bk, w)
            elif lead < 0 and wk and b:
                score += wt.hunt * _hunt_distance(wk, b)
    return score


def evaluate(position: Position, weights: Weights = DEFAULT_WEIGHTS) -> int:
    """Static evaluation from the side to move's point of view."""
    s = evaluate_black(position.black, position.white, position.kings, weights)
    return s if position.black_to_move else -s


class _Stop(Exception):
    """The budget ran out mid-search (internal)."""


@dataclass
class SearchResult:
    """The outcome of one search.

    Attributes:
        move: the chosen move (None only when the side to move has no legal move).
        score: its score from the mover's side (hundredths of a man; wins near ``WIN``).
        depth: the deepest completed iteration.
        nodes: positions visited.
        elapsed_s: wall time spent (informational; never used for decisions unless a time
            budget was given).
        stopped_by: why the search ended.
        pv: the expected continuation, starting with ``move``.
        root_scores: (move, score) for every root move when :meth:`Engine.analyse` was used.
    """

    move: Move | None
    score: int
    depth: int
    nodes: int
    elapsed_s: float
    stopped_by: StopReason
    pv: list[Move] = field(default_factory=list)
    root_scores: list[tuple[Move, int]] = field(default_factory=list)


class Engine:
    """A reusable searcher. Not thread-safe: use one per thread.

    Args:
        weights: evaluation weights.
        time_fn: seconds clock for the optional time budget (``time.perf_counter``).
        tt_max_entries: the transposition table is cleared when it grows past this.
        eval_cache_max_entries: the static-score cache, which lives across searches, is cleared
            when it grows past this. It is bounded on its own and well below the table: one
            entry costs ~250 bytes and a daemon's engine lives for months, so at the table's
            400,000 it held ~100 MB after a day of games (issue 11); 65,536 (~16 MB) still
            holds several of the largest searches (12,000 nodes).
    """

    def __init__(
        self,
        weights: Weights = DEFAULT_WEIGHTS,
        *,
        time_fn: Callable[[], float] = time.perf_counter,
        tt_max_entries: int = 400_000,
        eval_cache_max_entries: int = 65_536,
    ) -> None:
        self.weights = weights
        self.time_fn = time_fn
        self.tt_max_entries = tt_max_entries
        self.eval_cache_max_entries = eval_cache_max_entries
        self._tt: dict[tuple[int, int, int, bool], tuple[int, int, int, bb.RawMove | None]] = {}
        # Static scores are pure functions of the position: safe to keep across searches.
        self._eval_cache: dict[tuple[int, int, int, bool], int] = {}
        self._killers: list[list[bb.RawMove | None]] = []
        self._history: dict[tuple[int, int], int] = {}
        self._nodes = 0
        self._node_limit = 0
        self._deadline: float | None = None
        self._path: list[tuple[int, int, int, bool]] = []

    # ------------------------------------------------------------------ public API

    def search(
        self,
        position: Position,
        *,
        max_depth: int = 64,
        node_budget: int = 50_000,
        time_budget_s: float | None = None,
        history: Iterable[Position] = (),
    ) -> SearchResult:
        """Best move by iterative deepening within the budgets.

        Args:
            position: the position to move in.
            max_depth: deepest iteration (plies, not counting forced-capture extensions).
            node_budget: hard limit on visited positions (the deterministic budget).
            time_budget_s: optional hard wall-time limit.
            history: earlier positions of the game since the last irreversible move; reaching
                one of them again scores as a draw.
        """
        start = self.time_fn()
        self._begin(node_budget, time_budget_s, start, history)
        b, w, k, btm = position.key
        root = bb.legal_moves(b, w, k, btm)
        if not root:
            return SearchResult(None, -WIN, 0, 0, 0.0, "no_moves")
        if len(root) == 1:
            only = _wrap(position, root[0])
            return SearchResult(only, 0, 0, 0, self.time_fn() - start, "only_move", [only])
        best_move = self._order(root, None, 0, b, w, k, btm)[0]
        best_score = 0
        done_depth = 0
        stopped: StopReason = "depth"
        for depth in range(1, max_depth + 1):
            try:
                score, move = self._root(b, w, k, btm, root, depth, best_move)
            except _Stop:
                stopped = "time" if self._time_out() else "nodes"
                break
            best_score, best_move, done_depth = score, move, depth
            if abs(score) >= WIN_THRESHOLD:
                stopped = "win"
                break
        return SearchResult(
            _wrap(position, best_move),
            best_score,
            done_depth,
            self._nodes,
            self.time_fn() - start,
            stopped,
            self._pv(position, best_move, done_depth),
        )

    def analyse(
        self,
        position: Position,
        *,
        depth: int,
        node_budget: int = 50_000,
        time_budget_s: float | None = None,
        history: Iterable[Position] = (),
    ) -> SearchResult:
        """Score *every* root move by a full-window search ``depth`` plies deep.

        Used by the weak levels, which sample among root moves. If the budget runs out, the
        moves not yet scored get the score of the shallower completed pass (depth 1 always
        completes unless the budget is below the number of root moves).
        """
        start = self.time_fn()
        self._begin(node_budget, time_budget_s, start, history)
        b, w, k, btm = position.key
        root = bb.legal_moves(b, w, k, btm)
        if not root:
            return SearchResult(None, -WIN, 0, 0, 0.0, "no_moves")
        scores: dict[bb.RawMove, int] = {m: 0 for m in root}
        done_depth = 0
        stopped: StopReason = "depth"
        nbtm = not btm
        for d in range(1, max(1, depth) + 1):
            new: dict[bb.RawMove, int] = {}
            try:
                for m in root:
                    nb, nw, nk = bb.make_move(b, w, k, btm, m)
                    self._path.append((nb, nw, nk, nbtm))
                    try:
                        new[m] = -self._search(nb, nw, nk, nbtm, d - 1, -_INF, _INF, 1)
                    finally:
                        self._path.pop()
            except _Stop:
                stopped = "time" if self._time_out() else "nodes"
                scores.update(new)
                break
            scores = new
            done_depth = d
        ranked = sorted(root, key=lambda m: -scores[m])
        pairs = [(_wrap(position, m), scores[m]) for m in ranked]
        return SearchResult(
            pairs[0][0],
            pairs[0][1],
            done_depth,
            self._nodes,
            self.time_fn() - start,
            stopped,
            [pairs[0][0]],
            pairs,
        )

    # ------------------------------------------------------------------ internals

    def _begin(
        self,
        node_budget: int,
        time_budget_s: float | None,
        start: float,
        history: Iterable[Position],
    ) -> None:
        self._tt.clear()
        self._history.clear()
        self._killers = [[None, None] for _ in range(128)]
        self._nodes = 0
        self._node_limit = max(1, node_budget)
        self._deadline = None if time_budget_s is None else start + time_budget_s
        self._path = [p.key for p in history]

    def _time_out(self) -> bool:
        return self._deadline is not None and self.time_fn() >= self._deadline

    def _tick(self) -> None:
        self._nodes += 1
        if self._nodes >= self._node_limit:
            raise _Stop
        if (
            self._deadline is not None
            and not self._nodes & 255
            and self.time_fn() >= self._deadline
        ):
            raise _Stop

    def _order(
        self,
        moves: list[bb.RawMove],
        tt_move: bb.RawMove | None,
        ply: int,
        b: int,
        w: int,
        k: int,
        btm: bool,
    ) -> list[bb.RawMove]:
        if len(moves) < 2:
            return moves
        killers = self._killers[ply] if ply < len(self._killers) else (None, None)
        hist = self._history

        def key(m: bb.RawMove) -> int:
            if m == tt_move:
                return -(1 << 40)
            if m[2]:
                return -(1 << 30) - m[2].bit_count() * 1000 - bool(k & m[2]) * 100
            if m == killers[0]:
                return -(1 << 25)
            if m == killers[1]:
                return -(1 << 24)
            return -hist.get((m[0], m[1]), 0)

        return sorted(moves, key=key)

    def _root(
        self,
        b: int,
        w: int,
        k: int,
        btm: bool,
        root: list[bb.RawMove],
        depth: int,
        first: bb.RawMove,
    ) -> tuple[int, bb.RawMove]:
        moves = self._order(root, first, 0, b, w, k, btm)
        alpha, beta = -_INF, _INF
        best = moves[0]
        nbtm = not btm
        for i, m in enumerate(moves):
            nb, nw, nk = bb.make_move(b, w, k, btm, m)
            self._path.append((nb, nw, nk, nbtm))
            try:
                if i == 0:
                    score = -self._search(nb, nw, nk, nbtm, depth - 1, -beta, -alpha, 1)
                else:
                    score = -self._search(nb, nw, nk, nbtm, depth - 1, -alpha - 1, -alpha, 1)
                    if score > alpha:
                        score = -self._search(nb, nw, nk, nbtm, depth - 1, -beta, -alpha, 1)
            finally:
                self._path.pop()
            if score > alpha:
                alpha, best = score, m
        self._tt[(b, w, k, btm)] = (depth, _EXACT, alpha, best)
        return alpha, best

    def _search(
        self, b: int, w: int, k: int, btm: bool, depth: int, alpha: int, beta: int, ply: int
    ) -> int:
        self._tick()
        key = (b, w, k, btm)
        # A repetition along the path (or of the game's recent history) is a draw. Without
        # kings every move is irreversible, so only positions with kings can repeat.
        if k and ply > 1 and key in self._path[:-1]:
            return 0
        forced = bool(bb.jumpers(b, w, k, btm))
        if forced:
            moves = bb.captures(b, w, k, btm)
            if depth < 0:
                depth = 0
        else:
            if depth <= 0:
                cache = self._eval_cache
                s = cache.get(key)
                if s is None:
                    s = evaluate_black(b, w, k, self.weights)
                    if not btm:
                        s = -s
                    if len(cache) >= self.eval_cache_max_entries:
                        cache.clear()
                    cache[key] = s
                return s
            moves = bb.simple_moves(b, w, k, btm)
            if not moves:
                return -WIN + ply
        entry = self._tt.get(key)
        tt_move = None
        if entry is not None:
            e_depth, e_flag, e_score, tt_move = entry
            if e_depth >= depth:
                if e_flag == _EXACT:
                    return e_score
                if e_flag == _LOWER and e_score >= beta:
                    return e_score
                if e_flag == _UPPER and e_score <= alpha:
                    return e_score
        alpha0 = alpha
        moves = self._order(moves, tt_move, ply, b, w, k, btm)
        best_score = -_INF
        best_move = moves[0]
        nbtm = not btm
        # A forced capture does not use up depth: the quiescence extension.
        child_depth = depth if forced and depth == 0 else depth - 1
        path = self._path
        for i, m in enumerate(moves):
            nb, nw, nk = bb.make_move(b, w, k, btm, m)
            path.append((nb, nw, nk, nbtm))
            try:
                if i == 0:
                    score = -self._search(nb, nw, nk, nbtm, child_depth, -beta, -alpha, ply + 1)
                else:
                    score = -self._search(
                        nb, nw, nk, nbtm, child_depth, -alpha - 1, -alpha, ply + 1
                    )
                    if alpha < score < beta:
                        score = -self._search(
                            nb, nw, nk, nbtm, child_depth, -beta, -alpha, ply + 1
                        )
            finally:
                path.pop()
            if score > best_score:
                best_score, best_move = score, m
                if score > alpha:
                    alpha = score
                    if alpha >= beta:
                        if not m[2] and ply < len(self._killers):
                            ks = self._killers[ply]
                            if ks[0] != m:
                                ks[1] = ks[0]
                                ks[0] = m
                            hk = (m[0], m[1])
                            self._history[hk] = self._history.get(hk, 0) + depth * depth
                        break
        flag = _UPPER if best_score <= alpha0 else _LOWER if best_score >= beta else _EXACT
        if len(self._tt) >= self.tt_max_entries:
            self._tt.clear()
        self._tt[key] = (depth, flag, best_score, best_move)
        return best_score

    def _pv(self, position: Position, first: bb.RawMove, depth: int) -> list[Move]:
        pv = [_wrap(position, first)]
        pos = _apply(position, first)
        seen = {position.key}
        for _ in range(max(0, depth - 1)):
            if pos.key in seen:
                break
            seen.add(pos.key)
            entry = self._tt.get(pos.key)
            if entry is None or entry[3] is None:
                break
            raw = entry[3]
            legal = bb.legal_moves(*pos.key)
            if raw not in legal:
                break
            mv = _wrap(pos, raw)
            pv.append(mv)
            pos = _apply(pos, raw)
        return pv


# ------------------------------------------------------------ levels.py

def softmax_pick(
    scored: list[tuple[Move, int]], temperature: float, rng: random.Random
) -> Move:
    """Sample a move with probability proportional to ``exp((score - best) / temperature)``."""
    best = max(s for _, s in scored)
    weights = [math.exp((s - best) / temperature) for _, s in scored]
    return rng.choices([m for m, _ in scored], weights=weights, k=1)[0]


def think(
    position: Position,
    level: Level | int,
    rng: random.Random | None = None,
    *,
    engine: Engine | None = None,
    node_budget: int | None = None,
    max_think_s: float | None = None,
    time_limit: bool = True,
    history: Iterable[Position] = (),
) -> tuple[Move, SearchResult]:
    """The move ``level`` plays in ``position`` and the search behind it.

    Args:
        position: a position with at least one legal move.
        level: a :class:`Level` or its index (clamped).
        rng: randomness for the sampling levels; None seeds one from the position, so the
            choice is still reproducible.
        engine: reuse a searcher (saves allocations); a new one otherwise.
        node_budget: lower the level's node budget (never raises it).
        max_think_s: lower the level's time limit (never raises it).
        time_limit: False drops the wall-time limit, leaving only the node budget, so the
            move depends on nothing but the inputs (virtual-clock simulation, calibration).
        history: earlier positions of the game, for repetition awareness.

    Raises:
        ValueError: the side to move has no legal move.
    """
    lv = level if isinstance(level, Level) else LEVELS[clamp_level(level)]
    engine = engine or Engine()
    nodes = lv.node_budget if node_budget is None else min(lv.node_budget, node_budget)
    think_s: float | None = (
        lv.max_think_s if max_think_s is None else min(lv.max_think_s, max_think_s)
    )
    if not time_limit:
        think_s = None
    history = list(history)
    if lv.temperature is None:
        result = engine.search(
            position, max_depth=lv.depth, node_budget=nodes, time_budget_s=think_s,
            history=history,
        )
        if result.move is None:
            raise ValueError(f"no legal move in {position.fen()}")
        return result.move, result
    result = engine.analyse(
        position, depth=lv.depth, node_budget=nodes, time_budget_s=think_s, history=history
    )
    if result.move is None:
        raise ValueError(f"no legal move in {position.fen()}")
    if rng is None:
        rng = random.Random(hash(position.key))
    return softmax_pick(result.root_scores, lv.temperature, rng), result


