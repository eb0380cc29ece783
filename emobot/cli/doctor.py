"""``emobot doctor``: check the devices and files the configuration names (see emobot.doctor)."""

from __future__ import annotations

import argparse
import asyncio
import sys

from emobot.cli._common import add_config_option, load_config, positive_float
from emobot.errors import UserInputError


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "doctor",
        help="check that the configured devices, broker, models and folders are there",
        description="Check what the configuration enables: plugin configs, the BLE adapter and E4, "
        "the E4 streaming server, cameras, rosbridge and the robot state, the MQTT broker, model "
        "files, the recordings folder. Prints OK/FAIL/SKIP with a fix for each failure; exits 1 "
        "when anything failed.",
    )
    add_config_option(p)
    p.add_argument(
        "--timeout",
        type=positive_float,
        default=5.0,
        metavar="S",
        help="seconds each device check may take (default 5)",
    )
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.add_argument(
        "--only",
        action="append",
        default=[],
        metavar="WORD",
        help="run only checks whose name contains WORD (repeatable), e.g. --only camera",
    )
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from emobot.doctor import build_checks, format_table, results_as_json, run_checks

    if not args.timeout > 0:
        raise UserInputError(f"--timeout must be > 0, got {args.timeout}")
    loaded = load_config(args)
    checks = build_checks(loaded, timeout_s=args.timeout)
    if args.only:
        checks = [c for c in checks if any(w in c.name for w in args.only)]
        if not checks:
            raise UserInputError(f"--only {' '.join(args.only)}: no check matches")
    results = asyncio.run(run_checks(checks))
    out = results_as_json(results) if args.json else format_table(results)
    print(out, file=sys.stdout)
    return 1 if any(r.status == "FAIL" for r in results) else 0
