"""The search engine: iterative-deepening PVS with a transposition table.

* **Search**: negamax principal-variation search, iterative deepening, a transposition table
  (cleared at the start of every :meth:`Engine.search`, so a result depends only on its
  inputs), move ordering by TT move, captures (most pieces first), two killers per ply and
  the history heuristic.
* **Quiescence**: captures are compulsory in checkers, so a position where the side to move
  must capture is never evaluated: the search follows the forced captures until the position
  is quiet. Repetitions along the search path score as a draw.
* **Evaluation** (:func:`evaluate`), from the side to move: material (man 100, king 135 by
  default), men's advancement, the back-rank guard while the opponent still has men, centre
  control, kings off the edges, a light mobility term (steps available to each side), and an
  incentive to trade down when ahead.
* **Budget**: every search has a hard node budget and an optional hard time budget. Nodes are
  the default source of determinism — with only the node budget binding, the same position
  and limits always give the same move (the simulator runs on a virtual clock, where a wall
  time limit would make runs irreproducible). The time budget is a safety net for slow CPUs.

Scores are in hundredths of a man; a won position scores ``WIN - plies to the win``.
"""

from __future__ import annotations

import functools
import time
from collections import defaultdict
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Final, Literal

from emobot.checkers import board as bb
from emobot.checkers.position import Move, Position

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


def evaluate_black(b: int, w: int, k: int, wt: Weights = DEFAULT_WEIGHTS) -> int:
    """Static evaluation from Black's side (positive: Black is better).

    Material (men, kings), men's advancement, the back-rank guard and back row while the
    opponent still has men, men and kings in the centre, kings on the edge, mobility (steps),
    the trade-down bonus for the side ahead and, in the endgame, the leading side's kings'
    distance to the opponent's pieces. Computed by :func:`_evaluator`'s function for ``wt``.
    """
    return _evaluator(wt)(b, w, k)


@functools.lru_cache(maxsize=16)
def _evaluator(wt: Weights) -> Callable[[int, int, int], int]:
    """:func:`evaluate_black` for fixed weights, the weights and masks bound as locals.

    Hand-written for speed (the search calls it at every new quiet leaf): the same integer
    terms as the straightforward version in ``tests/checkers/engine_reference.py``, summed in
    another order (exact: integers), with the king terms skipped when there are no kings.
    """
    man, king, advance, guard, back = wt.man, wt.king, wt.advance, wt.guard, wt.back
    centre_man, centre_king, edge_king = wt.centre_man, wt.centre_king, wt.edge_king
    mobility, trade, hunt = wt.mobility, wt.trade, wt.hunt
    ba0, ba1, ba2, ba3 = _B_ADV
    wa0, wa1, wa2, wa3 = _W_ADV
    b_guard, w_guard, b_back, w_back = _B_GUARD, _W_GUARD, _B_BACK, _W_BACK
    centre, king_centre, edge = _CENTRE, _CENTRE | _NEAR_CENTRE, _EDGE
    full = bb.FULL
    d4, d5, d3 = bb._D4, bb._D5, bb._D3
    u4, u3, u5 = bb._U4, bb._U3, bb._U5

    def ev(b: int, w: int, k: int) -> int:
        empty = full ^ (b | w)
        # Black's pieces all step down; White's all step up.
        mob = (
            (((b & d4) << 4) & empty).bit_count()
            + (((b & d5) << 5) & empty).bit_count()
            + (((b & d3) << 3) & empty).bit_count()
            - (((w & u4) >> 4) & empty).bit_count()
            - (((w & u3) >> 3) & empty).bit_count()
            - (((w & u5) >> 5) & empty).bit_count()
        )
        if k:
            bk = b & k
            wk = w & k
            bm = b ^ bk
            wm = w ^ wk
            nbk = bk.bit_count()
            nwk = wk.bit_count()
            if bk:
                mob += (
                    (((bk & u4) >> 4) & empty).bit_count()
                    + (((bk & u3) >> 3) & empty).bit_count()
                    + (((bk & u5) >> 5) & empty).bit_count()
                )
            if wk:
                mob -= (
                    (((wk & d4) << 4) & empty).bit_count()
                    + (((wk & d5) << 5) & empty).bit_count()
                    + (((wk & d3) << 3) & empty).bit_count()
                )
            score = (
                centre_king * ((bk & king_centre).bit_count() - (wk & king_centre).bit_count())
                - edge_king * ((bk & edge).bit_count() - (wk & edge).bit_count())
            )
        else:
            bk = wk = 0
            bm, wm = b, w
            nbk = nwk = score = 0
        nbm = bm.bit_count()
        nwm = wm.bit_count()
        mat_b = nbm * man + nbk * king
        mat_w = nwm * man + nwk * king
        lead = mat_b - mat_w
        score += lead + mobility * mob + advance * (
            (bm & ba0).bit_count()
            + (bm & ba1).bit_count()
            + (bm & ba2).bit_count()
            + (bm & ba3).bit_count()
            - (wm & wa0).bit_count()
            - (wm & wa1).bit_count()
            - (wm & wa2).bit_count()
            - (wm & wa3).bit_count()
        ) + centre_man * ((bm & centre).bit_count() - (wm & centre).bit_count())
        if nwm:
            score += guard * (bm & b_guard).bit_count() + back * (bm & b_back).bit_count()
        if nbm:
            score -= guard * (wm & w_guard).bit_count() + back * (wm & w_back).bit_count()
        total = nbm + nwm + nbk + nwk
        if lead and total < 24:
            # The same lead is worth more on an emptier board: trading down wins endgames.
            bonus = abs(lead) * trade * (24 - total) // (100 * 4)
            score += bonus if lead > 0 else -bonus  # symmetric rounding
            if total <= 10:
                # Endgame: the side ahead must go and get the rest, or the 40-move rule draws.
                if lead > 0 and bk and w:
                    score -= hunt * _hunt_distance(bk, w)
                elif lead < 0 and wk and b:
                    score += hunt * _hunt_distance(wk, b)
        return score

    return ev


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

    The search visits exactly the tree of the straightforward version kept in
    ``tests/checkers/engine_reference.py`` (same nodes in the same order, so the same move,
    score, depth and node count under every budget); issue 15 made each node cheaper. The
    recursive search is a closure made once per search (:func:`_searcher`), written out by hand
    because Python gives no faster way to run it: locals instead of attribute look-ups, the
    move generation and the move making inlined, the transposition-table move tried before the
    other moves are sorted (it sorts first anyway), and the repetition check a scan of the
    positions with kings on the path instead of a copy of the whole path.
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
        self._tt: dict[tuple[int, int, int, bool], tuple[int, int, int, bb.RawMove]] = {}
        # Static scores are pure functions of the position: safe to keep across searches.
        self._eval_cache: dict[tuple[int, int, int, bool], int] = {}
        self._killers: list[list[bb.RawMove | None]] = []
        #: history heuristic, keyed by the step itself (``(from, to, 0, None)``: one per
        #: from/to pair, as the reference's ``(from, to)`` keys); only steps are counted
        self._history: defaultdict[bb.RawMove, int] = defaultdict(int)
        self._nodes = 0
        self._node_limit = 0
        self._deadline: float | None = None
        self._path: list[tuple[int, int, int, bool]] = []
        #: per search, like the table: each position's (forced, moves), generated once
        self._moves: dict[tuple[int, int, int, bool], tuple[bool, list[bb.RawMove]]] = {}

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
            only = position._wrap(root[0])
            return SearchResult(only, 0, 0, 0, self.time_fn() - start, "only_move", [only])
        run, nodes = _searcher(self)
        best_move = self._order_root(root, None, b, w, k)[0]
        best_score = 0
        done_depth = 0
        stopped: StopReason = "depth"
        for depth in range(1, max_depth + 1):
            try:
                score, move = self._root(run, b, w, k, btm, root, depth, best_move)
            except _Stop:
                stopped = "time" if self._time_out() else "nodes"
                break
            best_score, best_move, done_depth = score, move, depth
            if abs(score) >= WIN_THRESHOLD:
                stopped = "win"
                break
        self._nodes = nodes()
        return SearchResult(
            position._wrap(best_move),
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
        run, nodes = _searcher(self)
        scores: dict[bb.RawMove, int] = {m: 0 for m in root}
        done_depth = 0
        stopped: StopReason = "depth"
        nbtm = not btm
        path = self._path
        for d in range(1, max(1, depth) + 1):
            new: dict[bb.RawMove, int] = {}
            try:
                for m in root:
                    nb, nw, nk = bb.make_move(b, w, k, btm, m)
                    path.append((nb, nw, nk, nbtm))
                    new[m] = -run(nb, nw, nk, nbtm, d - 1, -_INF, _INF, 1)
                    path.pop()
            except _Stop:
                stopped = "time" if self._time_out() else "nodes"
                scores.update(new)
                break
            scores = new
            done_depth = d
        self._nodes = nodes()
        ranked = sorted(root, key=lambda m: -scores[m])
        pairs = [(position._wrap(m), scores[m]) for m in ranked]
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
        self._moves.clear()
        self._history.clear()
        self._killers = [[None, None] for _ in range(128)]
        self._nodes = 0
        self._node_limit = max(1, node_budget)
        self._deadline = None if time_budget_s is None else start + time_budget_s
        self._path = [p.key for p in history]

    def _time_out(self) -> bool:
        return self._deadline is not None and self.time_fn() >= self._deadline

    def _order_root(
        self, moves: list[bb.RawMove], tt_move: bb.RawMove | None, b: int, w: int, k: int
    ) -> list[bb.RawMove]:
        """The root's move order: the move to try first, captures, killers, history."""
        if len(moves) < 2:
            return moves
        killers = self._killers[0]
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
            return -hist.get(m, 0)

        return sorted(moves, key=key)

    def _root(
        self,
        run: _Search,
        b: int,
        w: int,
        k: int,
        btm: bool,
        root: list[bb.RawMove],
        depth: int,
        first: bb.RawMove,
    ) -> tuple[int, bb.RawMove]:
        moves = self._order_root(root, first, b, w, k)
        alpha, beta = -_INF, _INF
        best = moves[0]
        nbtm = not btm
        path = self._path
        for i, m in enumerate(moves):
            nb, nw, nk = bb.make_move(b, w, k, btm, m)
            path.append((nb, nw, nk, nbtm))
            if i == 0:
                score = -run(nb, nw, nk, nbtm, depth - 1, -beta, -alpha, 1)
            else:
                score = -run(nb, nw, nk, nbtm, depth - 1, -alpha - 1, -alpha, 1)
                if score > alpha:
                    score = -run(nb, nw, nk, nbtm, depth - 1, -beta, -alpha, 1)
            path.pop()
            if score > alpha:
                alpha, best = score, m
        self._tt[(b, w, k, btm)] = (depth, _EXACT, alpha, best)
        return alpha, best

    def _pv(self, position: Position, first: bb.RawMove, depth: int) -> list[Move]:
        pv = [position._wrap(first)]
        pos = position.apply(pv[0])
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
            mv = pos._wrap(raw)
            pv.append(mv)
            pos = pos.apply(mv)
        return pv


#: the per-search move cache is cleared when it grows past this (~1 KB an entry; the strong
#: levels' 12,000-node searches generate moves in fewer positions than that)
_MOVES_CACHE_MAX: Final = 16_384

_Search = Callable[[int, int, int, bool, int, int, int, int], int]

# Bulk-shift masks of the move generator (emobot.checkers.board), bound here for the search.
_FULL: Final = bb.FULL
_BCROWN: Final = bb.BLACK_CROWN_ROW
_WCROWN: Final = bb.WHITE_CROWN_ROW


def _searcher(engine: Engine) -> tuple[_Search, Callable[[], int]]:
    """The recursive search of one :meth:`Engine.search`/:meth:`Engine.analyse`, and its node count.

    Hand-written for speed (see :class:`Engine`); node for node it does what the reference
    ``_search`` does:

    1. count the node (stop at the node budget; every 256 nodes check the time budget);
    2. a position with kings that is already on the path (below the current node) or in the
       game's history is a draw (0);
    3. if the side to move must capture, the node is forced: its moves are the captures and a
       depth below 0 counts as 0 (the quiescence extension);
    4. else at depth <= 0 the static score (cached across searches), and with no move at all a
       loss (``-WIN + ply``);
    5. the transposition table may answer; else the moves in order (table move, then captures
       by pieces taken and kings among them, or killers then history), PVS over them, killers
       and history updated at a cut-off, and the result stored.
    """
    tt = engine._tt
    tt_max = engine.tt_max_entries
    cache = engine._eval_cache
    cache_max = engine.eval_cache_max_entries
    killers = engine._killers
    n_killers = len(killers)
    hist = engine._history
    path = engine._path
    limit = engine._node_limit
    deadline = engine._deadline
    time_fn = engine.time_fn
    evaluate = _evaluator(engine.weights)
    generate = _generate
    moves_of = engine._moves
    nodes = 0

    def count() -> int:
        return nodes

    def search(b: int, w: int, k: int, btm: bool, depth: int, alpha: int, beta: int,
               ply: int) -> int:
        nonlocal nodes
        nodes += 1
        if nodes >= limit:
            raise _Stop
        if deadline is not None and not nodes & 255 and time_fn() >= deadline:
            raise _Stop
        key = (b, w, k, btm)
        # A repetition along the path (or of the game's recent history) is a draw. Without
        # kings every move is irreversible, so only positions with kings can repeat; the path
        # ends with this position (its parent put it there), hence "before the last entry".
        if k and ply > 1 and path.index(key) != len(path) - 1:
            return 0
        if depth <= 0:
            # A quiet position evaluated before: its score (the cache holds quiet ones only).
            s = cache.get(key)
            if s is not None:
                return s
        gen = moves_of.get(key)
        if gen is None:
            gen = generate(b, w, k, btm, depth > 0)
            if gen[0] or depth > 0:  # a quiet leaf was generated without its steps: not kept
                if len(moves_of) >= _MOVES_CACHE_MAX:
                    moves_of.clear()
                moves_of[key] = gen
        forced, moves = gen
        if forced:
            if depth < 0:
                depth = 0
        else:
            if depth <= 0:
                s = evaluate(b, w, k)
                if not btm:
                    s = -s
                if len(cache) >= cache_max:
                    cache.clear()
                cache[key] = s
                return s
            if not moves:
                return -WIN + ply
        entry = tt.get(key)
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
        # Move order: the reference sorts all moves by (table move, captures, killers,
        # history), stably. The table move sorts first, so it is tried before the rest is
        # sorted at all: a cut-off on it (the usual case) saves the sort.
        # The history, which orders the steps, may change while the table move is searched;
        # the reference sorted before that, so below a depth of 2 (where no step can cut off
        # in the subtree: its nodes are leaves and forced captures) the sort waits, else the
        # keys are taken now.
        rest: list[bb.RawMove] | None = None
        rest_vals: list[int] | None = None
        if len(moves) > 1:
            if tt_move is not None and tt_move in moves:
                rest = [m for m in moves if m != tt_move]
                order = [tt_move] * (len(moves) - len(rest))
                if not forced and depth > 1 and len(rest) > 1:
                    rest_vals = _step_vals(rest, ply)
            elif forced:
                order = _by_vals(moves, _capture_vals(moves, k))
            else:
                order = _by_vals(moves, _step_vals(moves, ply))
        else:
            order = moves
        best_score = -_INF
        best_move = order[0]
        nbtm = not btm
        # A forced capture does not use up depth: the quiescence extension.
        child_depth = depth if forced and depth == 0 else depth - 1
        crown = _BCROWN if btm else _WCROWN
        i = 0
        while True:
            cut = False
            for m in order:
                f, t, caps, _ = m
                if btm:
                    nb = (b ^ f) | t
                    nw = w & ~caps
                else:
                    nw = (w ^ f) | t
                    nb = b & ~caps
                if k & f:
                    nk = ((k ^ f) | t) & ~caps
                else:
                    nk = k & ~caps
                    if t & crown:
                        nk |= t
                # Only positions with kings can repeat, so only they go on the path.
                if nk:
                    path.append((nb, nw, nk, nbtm))
                if i == 0:
                    score = -search(nb, nw, nk, nbtm, child_depth, -beta, -alpha, ply + 1)
                else:
                    score = -search(nb, nw, nk, nbtm, child_depth, -alpha - 1, -alpha, ply + 1)
                    if alpha < score < beta:
                        score = -search(nb, nw, nk, nbtm, child_depth, -beta, -alpha, ply + 1)
                if nk:
                    path.pop()
                i += 1
                if score > best_score:
                    best_score, best_move = score, m
                    if score > alpha:
                        alpha = score
                        if alpha >= beta:
                            if not caps and ply < n_killers:
                                ks = killers[ply]
                                if ks[0] != m:
                                    ks[1] = ks[0]
                                    ks[0] = m
                                hist[m] += depth * depth
                            cut = True
                            break
            if cut or rest is None:
                break
            if len(rest) < 2:
                order = rest
            elif forced:
                order = _by_vals(rest, _capture_vals(rest, k))
            else:
                order = _by_vals(rest, rest_vals or _step_vals(rest, ply))
            rest = None
        flag = _UPPER if best_score <= alpha0 else _LOWER if best_score >= beta else _EXACT
        if len(tt) >= tt_max:
            tt.clear()
        tt[key] = (depth, flag, best_score, best_move)
        return best_score

    def _step_vals(moves: list[bb.RawMove], ply: int) -> list[int]:
        """Sort keys of steps, higher first: the killers of this ply, then the history."""
        # A missing step reads 0 (and is added with 0: at most 170 steps exist).
        vals = list(map(hist.__getitem__, moves))
        if ply < n_killers:
            k0, k1 = killers[ply]
            if k0 is not None:
                for j, m in enumerate(moves):
                    if m == k0:
                        vals[j] = 1 << 25
                    elif m == k1:
                        vals[j] = 1 << 24
        return vals

    return search, count


def _capture_vals(moves: list[bb.RawMove], k: int) -> list[int]:
    """Sort keys of captures, higher first: pieces taken, then whether a king is among them."""
    return [m[2].bit_count() * 1000 + (100 if k & m[2] else 0) for m in moves]


def _by_vals(moves: list[bb.RawMove], vals: list[int]) -> list[bb.RawMove]:
    """``moves`` stably sorted by ``vals``, higher first (the reference's ascending keys were
    these negated)."""
    if vals.count(vals[0]) == len(vals):
        return moves
    index = sorted(range(len(moves)), key=vals.__getitem__, reverse=True)
    return [moves[j] for j in index]


def _generate(
    b: int, w: int, k: int, btm: bool, steps: bool
) -> tuple[bool, list[bb.RawMove]]:
    """Whether the side to move must capture, and its moves: the captures (``bb.captures``)
    or else the steps (``bb.simple_moves``; none unless ``steps``), in their order (it decides
    ties in the ordering).
    """
    jdl4, jdl3, jdr5, jdr4 = bb._JDL4, bb._JDL3, bb._JDR5, bb._JDR4
    jul4, jul5, jur3, jur4 = bb._JUL4, bb._JUL5, bb._JUR3, bb._JUR4
    captures_of = bb.capture_sequences
    empty = _FULL ^ (b | w)
    # The jumpers of bb.jumpers, each direction's two shifts factored (the same bits).
    if btm:
        o4 = w >> 4
        jumpers = b & (
            (((jdl4 & o4) | (jdl3 & (w >> 3))) & (empty >> 7))
            | (((jdr5 & (w >> 5)) | (jdr4 & o4)) & (empty >> 9))
        )
        up = b & k
        if up:
            o4 = w << 4
            jumpers |= up & (
                (((jul4 & o4) | (jul5 & (w << 5))) & (empty << 9))
                | (((jur3 & (w << 3)) | (jur4 & o4)) & (empty << 7))
            )
    else:
        o4 = b << 4
        jumpers = w & (
            (((jul4 & o4) | (jul5 & (b << 5))) & (empty << 9))
            | (((jur3 & (b << 3)) | (jur4 & o4)) & (empty << 7))
        )
        down = w & k
        if down:
            o4 = b >> 4
            jumpers |= down & (
                (((jdl4 & o4) | (jdl3 & (b >> 3))) & (empty >> 7))
                | (((jdr5 & (b >> 5)) | (jdr4 & o4)) & (empty >> 9))
            )
    if jumpers:
        return True, captures_of(jumpers, b, w, k, btm)
    # Steps only at inner nodes (a leaf without captures is scored, never expanded).
    return False, (bb.simple_moves(b, w, k, btm) if steps else [])
