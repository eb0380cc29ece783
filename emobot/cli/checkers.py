"""``emobot checkers``: rules tools (``perft``)."""

from __future__ import annotations

import argparse
import time

from emobot.errors import UserInputError


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("checkers", help="checkers rules tools (perft)")
    csub = p.add_subparsers(dest="checkers_command", metavar="ACTION", required=True)
    pp = csub.add_parser("perft", help="count the leaf nodes of the move tree (rules self-test)")
    pp.add_argument("--depth", type=int, required=True, help="plies to search (1..)")
    pp.add_argument("--fen", default=None, help="start position (default: the initial one)")
    pp.add_argument("--divide", action="store_true", help="also print the count per root move")
    pp.add_argument("--time", action="store_true", help="print the elapsed seconds to stderr")
    pp.set_defaults(func=_perft)


def _perft(args: argparse.Namespace) -> int:
    import sys

    from emobot.checkers import Position

    if args.depth < 0:
        raise UserInputError(f"--depth must be >= 0, got {args.depth}")
    pos = Position.from_fen(args.fen) if args.fen else Position.initial()
    start = time.perf_counter()
    if args.divide:
        total = 0
        for move in pos.legal_moves():
            n = pos.apply(move).perft(args.depth - 1) if args.depth > 0 else 1
            total += n
            print(f"{move}: {n}")
        print(total)
    else:
        print(pos.perft(args.depth))
    if args.time:
        print(f"{time.perf_counter() - start:.3f} s", file=sys.stderr)
    return 0
