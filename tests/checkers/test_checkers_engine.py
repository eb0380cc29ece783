"""The search engine and the difficulty ladder."""

from __future__ import annotations

import random

import pytest

from emobot.checkers import Game, Position
from emobot.checkers.engine import WIN_THRESHOLD, Engine, evaluate
from emobot.checkers.levels import LEVELS, choose_move, clamp_level, softmax_pick, think


def mirror(pos: Position) -> Position:
    """The same position with the board turned round and the colours swapped."""

    def flip(bits: int) -> int:
        out = 0
        for i in range(32):
            if bits >> i & 1:
                out |= 1 << (31 - i)
        return out

    return Position(flip(pos.white), flip(pos.black), flip(pos.kings), not pos.black_to_move)


def midgame(seed: int, plies: int = 20) -> Position:
    rng = random.Random(seed)
    game = Game()
    while game.ply < plies and not game.over:
        game.play(rng.choice(game.legal_moves()))
    return game.position


def test_evaluation_is_colour_symmetric() -> None:
    """Turning the board round and swapping colours leaves the side-to-move score unchanged."""
    for seed in range(20):
        pos = midgame(seed, plies=10 + seed * 3)
        assert evaluate(pos) == evaluate(mirror(pos))
    assert evaluate(Position.initial()) == 0


def test_search_is_deterministic_under_a_node_budget() -> None:
    """Same position and budget: same move, score and node count, even on a fresh engine."""
    pos = midgame(3)
    a = Engine().search(pos, node_budget=3000)
    b = Engine().search(pos, node_budget=3000)
    engine = Engine()
    engine.search(midgame(4), node_budget=2000)  # a reused engine must not carry state over
    c = engine.search(pos, node_budget=3000)
    assert (a.move, a.score, a.nodes, a.depth) == (b.move, b.score, b.nodes, b.depth)
    assert (c.move, c.score, c.nodes) == (a.move, a.score, a.nodes)
    assert a.nodes <= 3000 and a.stopped_by == "nodes" and a.move in pos.legal_moves()


def test_mirrored_search_plays_the_mirrored_move() -> None:
    """The engine has no colour bias: the mirrored position gets the mirrored move."""
    pos = midgame(8)
    a = Engine().search(pos, node_budget=2000)
    b = Engine().search(mirror(pos), node_budget=2000)
    assert a.move is not None and b.move is not None
    assert tuple(33 - s for s in a.move.path) == b.move.path and a.score == b.score


def test_time_budget_is_hard() -> None:
    """A time budget stops the search (fake clock) and a legal move still comes back."""
    ticks = iter(range(10**9))
    engine = Engine(time_fn=lambda: next(ticks) * 0.1)
    pos = midgame(5)
    result = engine.search(pos, node_budget=10**9, time_budget_s=1.0)
    assert result.stopped_by == "time" and result.move in pos.legal_moves()
    assert result.nodes < 10 * 256 + 256


def test_only_move_and_no_move() -> None:
    """A single legal move is returned at once; no legal move gives None."""
    only = Engine().search(Position.from_fen("B:W14:B1,10"), node_budget=1000)
    assert str(only.move) == "10x17" and only.stopped_by == "only_move" and only.nodes == 0
    none = Engine().search(Position.from_fen("B:W32:B28"))
    assert none.move is None and none.stopped_by == "no_moves"


def test_quiescence_sees_a_hanging_man() -> None:
    """At depth 1 the forced recapture is still seen: the safe move scores a man better."""
    scores = dict((str(m), s) for m, s in Engine().analyse(
        Position.from_fen("B:W22:B13,14"), depth=1).root_scores)
    assert scores["14-17"] - max(scores["13-17"], scores["14-18"]) > 80


def test_engine_wins_three_kings_against_one() -> None:
    """The search converts a won king ending (the hunt term drives it to the lone king)."""
    game = Game.from_fen("B:WK28:BK14,K15,K19")
    engine = Engine()
    while not game.over and game.ply < 80:
        result = engine.search(game.position, node_budget=3000,
                               history=game.positions[-(game.quiet_plies + 1):])
        game.play(result.move)
    assert game.result == "black"


def test_engine_finds_a_forced_win() -> None:
    """A position won by force scores as a win and the PV is a legal line."""
    pos = Position.from_fen("B:W32:BK14,K15,K19")
    result = Engine().search(pos, node_budget=20000)
    assert result.score >= WIN_THRESHOLD and result.stopped_by == "win"
    for move in result.pv:
        assert move in pos.legal_moves()
        pos = pos.apply(move)


def test_ladder_shape() -> None:
    """About eight levels, ordered, each with a bounded think budget."""
    assert len(LEVELS) == 8 and [lv.index for lv in LEVELS] == list(range(8))
    assert all(lv.node_budget <= 20_000 and 0 < lv.max_think_s <= 2.0 for lv in LEVELS)
    assert clamp_level(-3) == 0 and clamp_level(42) == 7


@pytest.mark.parametrize("level", range(len(LEVELS)))
def test_every_level_plays_legal_reproducible_moves(level: int) -> None:
    """choose_move returns a legal move, the same one for the same rng seed."""
    pos = midgame(level + 30, plies=12)
    a = choose_move(pos, level, random.Random(1), node_budget=2000)
    assert a in pos.legal_moves()
    assert choose_move(pos, level, random.Random(1), node_budget=2000) == a
    # rng None: seeded from the position, still reproducible
    assert choose_move(pos, level, node_budget=2000) == choose_move(pos, level, node_budget=2000)


def test_weak_levels_vary_and_strong_levels_do_not() -> None:
    """The sampling levels pick different moves for different seeds; the top level never."""
    pos = Position.initial()
    weak = {choose_move(pos, 0, random.Random(s)) for s in range(30)}
    strong = {choose_move(pos, 7, random.Random(s), node_budget=1500) for s in range(3)}
    assert len(weak) >= 4 and len(strong) == 1


def test_softmax_pick_follows_the_temperature() -> None:
    """Cold sampling takes the best move; hot sampling spreads over all moves."""
    moves = Position.initial().legal_moves()
    scored = [(m, -100 * i) for i, m in enumerate(moves)]
    rng = random.Random(0)
    assert {softmax_pick(scored, 1.0, rng) for _ in range(50)} == {moves[0]}
    assert len({softmax_pick(scored, 10_000.0, rng) for _ in range(200)}) == len(moves)


def test_budget_overrides_only_lower_a_level() -> None:
    """node_budget/max_think_s passed to think() cap the level's budget, never raise it."""
    pos = midgame(2)
    _, result = think(pos, LEVELS[7], node_budget=500)
    assert result.nodes <= 500
    _, result = think(pos, LEVELS[6], node_budget=10**9)
    assert result.nodes <= LEVELS[6].node_budget


def test_stronger_level_beats_the_weakest() -> None:
    """Level 4 beats level 0 in two games (colours swapped; a 3-piece lead decides)."""
    engine = Engine()
    points = 0.0
    for strong_is_black in (True, False):
        rng = random.Random(9)
        game = Game()
        while not game.over and game.ply < 200:
            lead = game.position.black.bit_count() - game.position.white.bit_count()
            if abs(lead) >= 3:
                break
            level = 4 if game.position.black_to_move == strong_is_black else 0
            game.play(choose_move(game.position, level, rng, engine=engine))
        lead = game.position.black.bit_count() - game.position.white.bit_count()
        strong_lead = lead if strong_is_black else -lead
        points += 1.0 if strong_lead > 0 else 0.5 if strong_lead == 0 else 0.0
    assert points == 2.0


def test_time_limit_can_be_dropped_for_determinism() -> None:
    """time_limit=False leaves only the node budget, whatever the wall clock does."""
    ticks = iter(range(10**9))
    engine = Engine(time_fn=lambda: next(ticks) * 100.0)  # every clock read: 100 s later
    pos = midgame(6)
    _, limited = think(pos, LEVELS[7], engine=engine, node_budget=3000)
    _, free = think(pos, LEVELS[7], engine=engine, node_budget=3000, time_limit=False)
    assert limited.stopped_by == "time" and free.stopped_by == "nodes"
    assert free.move == Engine().search(pos, max_depth=LEVELS[7].depth, node_budget=3000).move


def test_eval_cache_is_bounded_across_searches_and_changes_no_result() -> None:
    """A daemon's engine lives for months (issue 11): its static-score cache, kept across
    searches, stays under its own bound, and a tiny bound plays exactly the same moves."""
    rng = random.Random(5)
    game = Game()
    small, default = Engine(eval_cache_max_entries=64), Engine()
    for _ in range(40):
        moves = game.position.legal_moves()
        if not moves:
            break
        a = small.search(game.position, node_budget=3000)
        b = default.search(game.position, node_budget=3000)
        assert (a.move, a.score, a.nodes) == (b.move, b.score, b.nodes)
        assert len(small._eval_cache) <= 64
        assert len(default._eval_cache) <= default.eval_cache_max_entries
        game.play(rng.choice(moves))
    assert default.eval_cache_max_entries == 65_536 < default.tt_max_entries
