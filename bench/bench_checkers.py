"""Checkers speed: perft, engine nodes per second, think time per difficulty level (JSON).

    .venv/bin/python bench/bench_checkers.py [--perft-depth 8] [--repeat 3] [--positions 8]

* ``perft``: best of ``--repeat`` runs of perft(``--perft-depth``) from the start position,
  its leaf count (checked against the published one) and leaves per second, next to the
  reference figure quoted for py-draughts (its American board made capture-compulsory:
  8.0 s for perft(8) on the project machine; measured there, not here — never install
  py-draughts beside pydraughts).
* ``engine``: nodes per second of a fixed-budget search over ``--positions`` midgame positions
  from seeded random games.
* ``levels``: per level, mean and max seconds and nodes per move over the same positions, with
  the level's own budgets (the time limit is left on: these are the robot's real think times).

Timings are wall time on a possibly shared CPU; run it on a quiet machine for numbers to quote.
"""

from __future__ import annotations

import argparse
import json
import platform
import random
import statistics
import time
from typing import Any

from emobot.checkers import Game, Position
from emobot.checkers.engine import Engine
from emobot.checkers.levels import LEVELS, think

PERFT_COUNTS = {
    1: 7, 2: 49, 3: 302, 4: 1469, 5: 7361, 6: 36768, 7: 179740, 8: 845931, 9: 3963680,
    10: 18391564,
}  # fmt: skip
#: py-draughts' AmericanBoard (capture made compulsory), perft(8), as quoted in issue 3
PY_DRAUGHTS_PERFT8_S = 8.0


def positions(n: int, seed: int = 1) -> list[Position]:
    rng = random.Random(seed)
    out: list[Position] = []
    while len(out) < n:
        game = Game()
        plies = rng.randrange(8, 30)
        while game.ply < plies and not game.over:
            game.play(rng.choice(game.legal_moves()))
        # Skip forced positions: a single legal move is answered without searching.
        if not game.over and len(game.legal_moves()) >= 2:
            out.append(game.position)
    return out


def bench_perft(depth: int, repeat: int) -> dict[str, Any]:
    pos = Position.initial()
    times = []
    count = 0
    for _ in range(repeat):
        t0 = time.perf_counter()
        count = pos.perft(depth)
        times.append(time.perf_counter() - t0)
    best = min(times)
    out: dict[str, Any] = {
        "depth": depth,
        "leaves": count,
        "expected": PERFT_COUNTS.get(depth),
        "correct": PERFT_COUNTS.get(depth) == count,
        "seconds_best": round(best, 4),
        "seconds_all": [round(t, 4) for t in times],
        "leaves_per_s": round(count / best),
    }
    if depth == 8:
        out["py_draughts_reference_s"] = PY_DRAUGHTS_PERFT8_S
        out["speedup_vs_py_draughts"] = round(PY_DRAUGHTS_PERFT8_S / best, 2)
        out["target_s"] = 1.5
        out["meets_target"] = best <= 1.5
    return out


def bench_engine(pos_list: list[Position], node_budget: int) -> dict[str, Any]:
    engine = Engine()
    nodes = 0
    t0 = time.perf_counter()
    depths = []
    for pos in pos_list:
        result = engine.search(pos, node_budget=node_budget)
        nodes += result.nodes
        depths.append(result.depth)
    elapsed = time.perf_counter() - t0
    return {
        "positions": len(pos_list),
        "node_budget": node_budget,
        "nodes": nodes,
        "seconds": round(elapsed, 3),
        "nodes_per_s": round(nodes / elapsed),
        "mean_depth": round(statistics.mean(depths), 2),
    }


def bench_levels(pos_list: list[Position]) -> list[dict[str, Any]]:
    engine = Engine()
    rows = []
    for level in LEVELS:
        secs, nodes = [], []
        rng = random.Random(level.index)
        for pos in pos_list:
            t0 = time.perf_counter()
            _, result = think(pos, level, rng, engine=engine)
            secs.append(time.perf_counter() - t0)
            nodes.append(result.nodes)
        rows.append(
            {
                "level": level.index,
                "name": level.name,
                "depth": level.depth,
                "temperature": level.temperature,
                "node_budget": level.node_budget,
                "max_think_s": level.max_think_s,
                "mean_s_per_move": round(statistics.mean(secs), 4),
                "max_s_per_move": round(max(secs), 4),
                "mean_nodes_per_move": round(statistics.mean(nodes), 1),
            }
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--perft-depth", type=int, default=8)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--positions", type=int, default=8)
    parser.add_argument("--engine-nodes", type=int, default=20_000)
    args = parser.parse_args(argv)
    pos_list = positions(args.positions)
    out = {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "perft": bench_perft(args.perft_depth, args.repeat),
        "engine": bench_engine(pos_list, args.engine_nodes),
        "levels": bench_levels(pos_list),
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
