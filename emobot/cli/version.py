"""``emobot version``."""

from __future__ import annotations

import argparse
import platform

from emobot import __version__
from emobot.spaces import SPACES_VERSION


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("version", help="print the software version")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    print(f"emobot {__version__} (spaces v{SPACES_VERSION}, Python {platform.python_version()})")
    return 0
