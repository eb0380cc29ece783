"""docs/architecture.md names every package and every core layer the tree has."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
DOC = (REPO / "docs" / "architecture.md").read_text(encoding="utf-8")


def test_every_driver_and_plugin_package_is_in_the_picture() -> None:
    for root in ("drivers", "plugins"):
        for pkg in (REPO / root).iterdir():
            if (pkg / "__init__.py").is_file():
                assert pkg.name in DOC, f"{root}/{pkg.name} missing from docs/architecture.md"


def test_the_drawn_layers_are_the_checked_ones() -> None:
    """The layer rows of the drawing are pyproject's core_layers, in order."""
    layers = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["emobot"]["imports"][
        "core_layers"]
    rows = [re.split(r"\s{3,}", line.strip("│ "))[0] for line in DOC.splitlines()
            if line.strip().startswith("│") and line.strip().endswith("│")]
    assert [r for r in rows if r] == layers
