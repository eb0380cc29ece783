"""Helpers shared by CLI commands."""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

from emobot.config import LoadedConfig, load


def add_config_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", "-c", type=Path, default=None,
                   help="config file (default: $EMOBOT_CONFIG or ./config.toml)")


def config_path(args: argparse.Namespace) -> Path:
    if getattr(args, "config", None):
        return Path(args.config)
    return Path(os.environ.get("EMOBOT_CONFIG", "config.toml"))


def load_config(args: argparse.Namespace, overrides: dict[str, Any] | None = None) -> LoadedConfig:
    return load(config_path(args), overrides=overrides)
