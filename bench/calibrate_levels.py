"""Calibrate the difficulty ladder: level k against level k+1, colours swapped, printed as JSON.

Every step plays ``--games`` games (an even number: each opening twice, once with each level
as Black). Openings are balanced 3-ply starts: every position three plies from the initial
one whose short engine search scores within ``--balance`` hundredths of a man, shuffled with
``--seed``. A game ends by the rules (no moves, threefold repetition, 40-move rule), at
``--max-plies`` (a draw), or by adjudication when one side leads by ``--adjudicate`` pieces
(0: never) — a lead that large is decisive between engines and it saves most of the CPU.

The output gives, per step, wins/draws/losses of the upper level, its score and the Elo gap
``400 log10(s / (1 - s))`` with a 95 % interval from the per-game variance; and the
cumulative Elo of every level relative to level 0.

    .venv/bin/python bench/calibrate_levels.py --games 40 --workers 2 > calib.json

The levels' node budgets are their own (``emobot.checkers.levels.LEVELS``); the time limits
are switched off here so the run is reproducible on a shared, noisy CPU.
"""

from __future__ import annotations

import argparse
import json
import math
import random
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict
from typing import Any

from emobot.checkers import Game, Position
from emobot.checkers.engine import Engine
from emobot.checkers.levels import LEVELS, Level, think


def balanced_openings(balance: int, seed: int, node_budget: int = 600) -> list[list[str]]:
    """3-ply opening lines whose engine score (Black's side) is within ``balance``."""
    engine = Engine()
    lines: list[list[str]] = []

    def walk(pos: Position, line: list[str], depth: int) -> None:
        if depth == 0:
            result = engine.search(pos, node_budget=node_budget)
            if result.move is None:
                return
            black_score = result.score if pos.black_to_move else -result.score
            if abs(black_score) <= balance:
                lines.append(line)
            return
        for move in pos.legal_moves():
            walk(pos.apply(move), [*line, str(move)], depth - 1)

    walk(Position.initial(), [], 3)
    random.Random(seed).shuffle(lines)
    return lines


def _pieces_lead(pos: Position) -> int:
    """Black's pieces minus White's (men and kings alike)."""
    return pos.black.bit_count() - pos.white.bit_count()


def play_game(
    task: tuple[tuple[Level, ...], int, int, list[str], int, int, int]
) -> dict[str, Any]:
    """One game of level ``lower + 1`` against ``lower``; returns the upper level's points."""
    ladder, lower, index, opening, seed, max_plies, adjudicate = task
    upper = lower + 1
    upper_is_black = index % 2 == 0
    rng = random.Random(seed * 1_000_003 + lower * 10_007 + index)
    engine = Engine()
    game = Game()
    for move in opening:
        game.play(move)
    started = time.perf_counter()
    nodes = {lower: 0, upper: 0}
    moves = {lower: 0, upper: 0}
    reason = ""
    winner: str | None = None
    while True:
        if game.over:
            winner = None if game.result == "draw" else game.result
            reason = game.reason or ""
            break
        if game.ply >= max_plies:
            reason = "max_plies"
            break
        lead = _pieces_lead(game.position)
        if adjudicate and abs(lead) >= adjudicate:
            winner = "black" if lead > 0 else "white"
            reason = "adjudicated"
            break
        black_turn = game.position.black_to_move
        level = upper if black_turn == upper_is_black else lower
        recent = game.positions[-(game.quiet_plies + 1) :]
        move, result = think(
            game.position, ladder[level], rng, engine=engine, time_limit=False, history=recent
        )
        nodes[level] += result.nodes
        moves[level] += 1
        game.play(move)
    if winner is None:
        points = 0.5
    else:
        points = 1.0 if (winner == "black") == upper_is_black else 0.0
    return {
        "lower": lower,
        "index": index,
        "opening": " ".join(opening),
        "upper_color": "black" if upper_is_black else "white",
        "points": points,
        "reason": reason,
        "plies": game.ply,
        "seconds": round(time.perf_counter() - started, 3),
        "nodes_per_move": {
            str(lv): round(nodes[lv] / moves[lv], 1) if moves[lv] else 0.0 for lv in nodes
        },
    }


def elo(score: float) -> float:
    """Elo difference that gives ``score`` in expectation."""
    return 400.0 * math.log10(score / (1.0 - score))


def summarise(lower: int, games: list[dict[str, Any]]) -> dict[str, Any]:
    n = len(games)
    pts = [g["points"] for g in games]
    wins = sum(p == 1.0 for p in pts)
    draws = sum(p == 0.5 for p in pts)
    score = sum(pts) / n
    # Clip away from 0 and 1 so a clean sweep still gives a finite (lower-bound) gap.
    clipped = min(max(score, 0.5 / n), 1 - 0.5 / n)
    sd = math.sqrt(sum((p - score) ** 2 for p in pts) / max(1, n - 1)) / math.sqrt(n)
    lo = min(max(score - 1.96 * sd, 0.5 / n), 1 - 0.5 / n)
    hi = min(max(score + 1.96 * sd, 0.5 / n), 1 - 0.5 / n)
    reasons: dict[str, int] = {}
    for g in games:
        reasons[g["reason"]] = reasons.get(g["reason"], 0) + 1
    return {
        "step": f"{lower}->{lower + 1}",
        "games": n,
        "upper_wins": wins,
        "draws": draws,
        "upper_losses": n - wins - draws,
        "upper_score": round(score, 3),
        "elo_gap": round(elo(clipped), 1),
        "elo_gap_ci95": [round(elo(lo), 1), round(elo(hi), 1)],
        "mean_plies": round(sum(g["plies"] for g in games) / n, 1),
        "end_reasons": reasons,
        "seconds": round(sum(g["seconds"] for g in games), 1),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--games", type=int, default=40, help="games per step (even)")
    parser.add_argument("--workers", type=int, default=2, help="worker processes")
    parser.add_argument("--steps", default="", help="lower levels to test, e.g. '0,3' (all)")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--max-plies", type=int, default=240)
    parser.add_argument("--adjudicate", type=int, default=3, help="piece lead that ends a game")
    parser.add_argument("--balance", type=int, default=25, help="opening balance, 1/100 man")
    parser.add_argument("--games-out", default="", help="also write every game as JSON here")
    parser.add_argument(
        "--ladder", default="", help="JSON list of Level fields to try instead of LEVELS"
    )
    args = parser.parse_args(argv)
    ladder = LEVELS
    if args.ladder:
        with open(args.ladder, encoding="utf-8") as fh:
            ladder = tuple(Level(index=i, **{k: v for k, v in d.items() if k != "index"})
                           for i, d in enumerate(json.load(fh)))
    if args.games < 2 or args.games % 2:
        parser.error("--games must be an even number >= 2")
    steps = (
        [int(s) for s in args.steps.split(",") if s.strip()]
        if args.steps
        else list(range(len(ladder) - 1))
    )
    for s in steps:
        if not 0 <= s < len(ladder) - 1:
            parser.error(f"step {s} outside 0..{len(ladder) - 2}")
    started = time.perf_counter()
    openings = balanced_openings(args.balance, args.seed)
    needed = args.games // 2
    if len(openings) < needed:
        print(f"only {len(openings)} balanced openings; reusing some", file=sys.stderr)
    tasks = [
        (ladder, s, i, openings[(i // 2) % len(openings)], args.seed, args.max_plies,
         args.adjudicate)
        for s in steps
        for i in range(args.games)
    ]
    # Expensive steps first so the pool stays busy to the end.
    tasks.sort(key=lambda t: -t[1])
    with ProcessPoolExecutor(max_workers=max(1, args.workers)) as pool:
        results = list(pool.map(play_game, tasks, chunksize=1))
    by_step: dict[int, list[dict[str, Any]]] = {}
    for r in results:
        by_step.setdefault(r["lower"], []).append(r)
    table = [summarise(s, sorted(by_step[s], key=lambda g: g["index"])) for s in sorted(by_step)]
    cumulative = [0.0]
    if steps == list(range(len(ladder) - 1)):
        for row in table:
            cumulative.append(round(cumulative[-1] + row["elo_gap"], 1))
    out = {
        "games_per_step": args.games,
        "seed": args.seed,
        "adjudicate_pieces": args.adjudicate,
        "max_plies": args.max_plies,
        "balanced_openings": len(openings),
        "levels": [asdict(lv) for lv in ladder],
        "steps": table,
        "elo_vs_level0": cumulative if len(cumulative) == len(ladder) else None,
        "all_steps_at_least_60pct": all(row["upper_score"] >= 0.6 for row in table),
        "wall_s": round(time.perf_counter() - started, 1),
    }
    print(json.dumps(out, indent=2))
    if args.games_out:
        with open(args.games_out, "w", encoding="utf-8") as fh:
            json.dump(results, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
