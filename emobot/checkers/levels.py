"""The difficulty ladder: levels 0 (beginner) .. 7 (strongest), calibrated by self-play.

The weak end samples among the root moves with a softmax over their shallow-search scores,
``p(move) ∝ exp((score - best) / temperature)``: a high temperature plays almost at random,
a low one rarely misses a good move. The strong end plays the engine's best move with a
growing search (node budget, then depth). Each level has a bounded think budget (nodes, the
deterministic budget, and seconds, a safety net).

The ladder was chosen by ``bench/calibrate_levels.py`` (level k against k + 1 from balanced
openings, colours swapped); its table is in ``docs/checkers.md``.
"""

from __future__ import annotations

import math
import random
import threading
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from emobot.checkers.engine import Engine, SearchResult
from emobot.checkers.position import Move, Position


@dataclass(frozen=True)
class Level:
    """One rung of the ladder.

    Attributes:
        index: 0 (weakest) upwards.
        name: a short label for operators.
        depth: search depth (plies; forced captures are followed beyond it).
        temperature: softmax temperature in hundredths of a man over the root scores; None
            plays the best move.
        node_budget: hard node limit per move.
        max_think_s: hard time limit per move (a safety net: the node budget binds first on
            any reasonable CPU, which keeps the choice deterministic).
    """

    index: int
    name: str
    depth: int
    temperature: float | None
    node_budget: int
    max_think_s: float = 2.0


LEVELS: tuple[Level, ...] = (
    Level(0, "beginner", depth=2, temperature=65.0, node_budget=1_500),
    Level(1, "novice", depth=2, temperature=40.0, node_budget=1_500),
    Level(2, "casual", depth=2, temperature=20.0, node_budget=1_500),
    Level(3, "club", depth=3, temperature=25.0, node_budget=3_000),
    Level(4, "intermediate", depth=4, temperature=10.0, node_budget=5_000),
    Level(5, "advanced", depth=5, temperature=None, node_budget=5_000),
    Level(6, "strong", depth=7, temperature=None, node_budget=9_000),
    Level(7, "expert", depth=8, temperature=None, node_budget=12_000),
)


_shared = threading.local()


def _thread_engine() -> Engine:
    """This thread's engine for :func:`think` calls that bring none.

    An engine keeps only its static-score cache from one search to the next (a pure function of
    the position, bounded), so sharing one changes no result; it saves re-scoring the positions
    that successive moves of a game have in common (the simulated user's moves, issue 15). One
    per thread, because an engine is not thread-safe.
    """
    engine: Engine | None = getattr(_shared, "engine", None)
    if engine is None:
        engine = _shared.engine = Engine()
    return engine


def clamp_level(index: int, levels: tuple[Level, ...] = LEVELS) -> int:
    """``index`` clamped to the ladder."""
    return max(0, min(len(levels) - 1, index))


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
        engine: the searcher to use; by default one kept per thread (see
            :func:`_thread_engine`).
        node_budget: lower the level's node budget (never raises it).
        max_think_s: lower the level's time limit (never raises it).
        time_limit: False drops the wall-time limit, leaving only the node budget, so the
            move depends on nothing but the inputs (virtual-clock simulation, calibration).
        history: earlier positions of the game, for repetition awareness.

    Raises:
        ValueError: the side to move has no legal move.
    """
    lv = level if isinstance(level, Level) else LEVELS[clamp_level(level)]
    engine = engine or _thread_engine()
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


def choose_move(
    position: Position, level: Level | int, rng: random.Random | None = None, **kwargs: Any
) -> Move:
    """The move ``level`` plays in ``position`` (see :func:`think` for the options)."""
    move, _ = think(position, level, rng, **kwargs)
    return move
