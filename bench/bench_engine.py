"""Engine speed per difficulty level: this checkout's search against the reference (one JSON line).

    .venv/bin/python bench/bench_engine.py [--positions 40] [--repeat 3] [--seed 1]

The reference is the engine as it was before issue 15, kept in
``tests/checkers/engine_reference.py`` (the identity tests compare against the same code). The
positions come from seeded games (random openings of 4-40 plies, every fifth a king endgame),
as the simulator's games reach them. For each level both engines run ``think`` on every
position with the level's own budgets and no wall-time limit (as on the virtual clock), a fresh
engine per search (as the simulated user's moves), alternating which engine goes first; each
figure is the best of ``--repeat`` CPU-time passes. ``identical`` says whether every search gave
the same move, score, depth and node count.

Printed: per level ``new_ms`` and ``reference_ms`` per search, ``ratio`` (reference / new) and
``nodes`` per search, then ``all_levels`` (the mean over levels of the per-search times, and its
ratio). CPU time, on a possibly shared machine: compare the ratio, which both sides share.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import platform
import random
import statistics
import sys
import time
from pathlib import Path
from types import ModuleType
from typing import Any

from emobot.checkers import Game, Position
from emobot.checkers.engine import Engine
from emobot.checkers.levels import LEVELS, think

REFERENCE = Path(__file__).resolve().parent.parent / "tests" / "checkers" / "engine_reference.py"


def load_reference() -> ModuleType:
    spec = importlib.util.spec_from_file_location("engine_reference", REFERENCE)
    if spec is None or spec.loader is None:
        raise SystemExit(f"bench_engine: cannot load the reference engine {REFERENCE}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def king_endgame(rng: random.Random) -> Position:
    while True:
        squares = rng.sample(range(32), rng.randrange(4, 9))
        half = len(squares) // 2
        black = sum(1 << s for s in squares[:half])
        white = sum(1 << s for s in squares[half:])
        kings = ((black | white) & rng.getrandbits(32)) | (black & -black) | (white & -white)
        kings |= (black & 0xF0000000) | (white & 0x0000000F)
        pos = Position(black, white, kings, rng.random() < 0.5)
        if len(pos.legal_moves()) >= 2:
            return pos


def positions(n: int, seed: int) -> list[Position]:
    rng = random.Random(seed)
    out: list[Position] = []
    while len(out) < n:
        if len(out) % 5 == 4:
            out.append(king_endgame(rng))
            continue
        game = Game()
        for _ in range(rng.randrange(4, 41)):
            if game.over:
                break
            game.play(rng.choice(game.legal_moves()))
        # A single legal move is answered without searching.
        if not game.over and len(game.legal_moves()) >= 2:
            out.append(game.position)
    return out


def one_pass(
    fn: Any, engine_cls: Any, level: int, pos_list: list[Position]
) -> tuple[float, list[Any]]:
    results = []
    t0 = time.process_time()
    for i, pos in enumerate(pos_list):
        move, res = fn(pos, LEVELS[level], random.Random(i), engine=engine_cls(),
                       time_limit=False)
        results.append((move, res.score, res.depth, res.nodes))
    return time.process_time() - t0, results


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--positions", type=int, default=40)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--levels", default=",".join(str(lv.index) for lv in LEVELS),
                    help="comma-separated level indices (default: all)")
    args = ap.parse_args(argv)
    if args.positions < 1 or args.repeat < 1:
        ap.error("--positions and --repeat must be >= 1")
    try:
        levels = [int(x) for x in args.levels.split(",")]
    except ValueError:
        ap.error(f"--levels: expected comma-separated integers, got {args.levels!r}")
    if any(not 0 <= lv < len(LEVELS) for lv in levels):
        ap.error(f"--levels: each level must be in 0..{len(LEVELS) - 1}")
    ref = load_reference()
    pos_list = positions(args.positions, args.seed)
    rows: list[dict[str, Any]] = []
    identical = True
    for level in levels:
        new_t, ref_t = [], []
        for rep in range(args.repeat):
            order = [(think, Engine, new_t), (ref.think, ref.Engine, ref_t)]
            for fn, cls, sink in order if rep % 2 == 0 else order[::-1]:
                secs, res = one_pass(fn, cls, level, pos_list)
                sink.append((secs, res))
        new_s = min(s for s, _ in new_t)
        ref_s = min(s for s, _ in ref_t)
        same = all(r == new_t[0][1] for _, r in new_t + ref_t)
        identical &= same
        nodes = [r[3] for r in new_t[0][1]]
        rows.append({
            "level": level,
            "name": LEVELS[level].name,
            "new_ms": round(new_s / len(pos_list) * 1000, 3),
            "reference_ms": round(ref_s / len(pos_list) * 1000, 3),
            "ratio": round(ref_s / new_s, 3),
            "nodes": round(statistics.mean(nodes), 1),
            "identical": same,
        })
    new_mean = statistics.mean(r["new_ms"] for r in rows)
    ref_mean = statistics.mean(r["reference_ms"] for r in rows)
    out = {
        "bench": "engine",
        "python": platform.python_version(),
        "positions": len(pos_list),
        "repeat": args.repeat,
        "seed": args.seed,
        "clock": "process CPU time, best of repeats",
        "identical": identical,
        "levels": rows,
        "all_levels": {"new_ms": round(new_mean, 3), "reference_ms": round(ref_mean, 3),
                       "ratio": round(ref_mean / new_mean, 3)},
    }
    print(json.dumps(out))
    return 0 if identical else 1


if __name__ == "__main__":
    raise SystemExit(main())
