"""The import graph is a contract (DESIGN §2): .ci/import_contracts.py derives import-linter
contracts from the package tree, and fails on a planted violation (in a temporary copy)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / ".ci" / "import_contracts.py"


def check(root: Path = REPO) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, str(SCRIPT), "--root", str(root)], cwd=root,
                          capture_output=True, text=True, timeout=300)


@pytest.fixture
def tree(tmp_path: Path) -> Path:
    """A copy of the packages and pyproject.toml to plant violations in."""
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "static", "data")
    for name in ("emobot", "drivers", "plugins"):
        shutil.copytree(REPO / name, tmp_path / name, ignore=ignore)
    shutil.copy(REPO / "pyproject.toml", tmp_path / "pyproject.toml")
    return tmp_path


def broken(proc: subprocess.CompletedProcess[str]) -> list[str]:
    return [line.removesuffix(" BROKEN") for line in proc.stdout.splitlines()
            if line.endswith(" BROKEN")]


def test_import_contracts_hold() -> None:
    proc = check()
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:]
    assert " 0 broken" in proc.stdout
    for name in ("drivers never import each other", "plugins never import other plugins",
                 "core layers, one way", "no import cycles anywhere"):
        assert name in proc.stdout


def test_the_contracts_come_from_the_tree() -> None:
    """Every driver with an entry point and every plugin package is in the generated
    independence contracts; drivers.ros (no entry point) is a shared library."""
    out = subprocess.run([sys.executable, str(SCRIPT), "--print"], capture_output=True,
                         text=True, timeout=300).stdout
    drivers = out.split("[importlinter:contract:drivers]")[1].split("[importlinter")[0]
    for name in ("baxter", "camera", "e4", "lsl", "mqtt", "sim"):
        assert f"    drivers.{name}\n" in drivers
    assert "drivers.ros" not in drivers
    plugins = out.split("[importlinter:contract:plugins]")[1].split("[importlinter")[0]
    on_disk = [p.name for p in (REPO / "plugins").iterdir() if (p / "__init__.py").is_file()]
    assert all(f"    plugins.{name}\n" in plugins for name in on_disk)


def test_a_driver_importing_another_fails(tree: Path) -> None:
    (tree / "drivers" / "e4" / "planted.py").write_text("from drivers.camera import opencv\n")
    proc = check(tree)
    assert proc.returncode == 1
    assert broken(proc) == ["drivers never import each other"]


def test_a_new_driver_is_covered_without_editing_any_list(tree: Path) -> None:
    """A driver package added with its entry point is independent of the others at once."""
    new = tree / "drivers" / "gauge"
    new.mkdir()
    (new / "__init__.py").write_text("")
    (new / "driver.py").write_text("def helper():\n    from drivers.e4 import guard\n")
    text = (tree / "pyproject.toml").read_text()
    text = text.replace(
        '[project.entry-points."emobot.drivers"]\n',
        '[project.entry-points."emobot.drivers"]\ngauge = "drivers.gauge.driver:G"\n',
    )
    (tree / "pyproject.toml").write_text(text)
    proc = check(tree)
    assert proc.returncode == 1
    assert broken(proc) == ["drivers never import each other"]


def test_an_import_cycle_fails_even_behind_a_function_level_import(tree: Path) -> None:
    pkg = tree / "emobot" / "checkers"
    (pkg / "planted_a.py").write_text("from emobot.checkers import planted_b\n")
    (pkg / "planted_b.py").write_text("def f():\n    from emobot.checkers import planted_a\n")
    proc = check(tree)
    assert proc.returncode == 1
    assert broken(proc) == ["no import cycles anywhere"]


def test_a_core_layer_imported_upwards_fails(tree: Path) -> None:
    path = tree / "emobot" / "events.py"
    path.write_text(path.read_text() + "\n\ndef _planted():\n    from emobot import bus\n")
    proc = check(tree)
    assert proc.returncode == 1
    assert "core layers, one way (core_layers in pyproject.toml)" in broken(proc)


def test_a_core_module_in_no_layer_is_a_usage_error(tree: Path) -> None:
    (tree / "emobot" / "newthing.py").write_text("")
    proc = check(tree)
    assert proc.returncode == 2
    assert "not placed in any layer: emobot.newthing" in proc.stderr


def test_ci_runs_the_contracts_and_stops_on_a_broken_one() -> None:
    """.ci/run calls the static gate (.ci/lint, which runs the script and fails on a broken
    contract) under ``set -e`` before the tests, so a broken contract fails CI."""
    text = (REPO / ".ci" / "run").read_text()
    assert "set -euo pipefail" in text
    run = next(line for line in text.splitlines()
               if ".ci/lint" in line and not line.startswith("#"))
    assert run.index(".ci/lint") < run.index("pytest") and "&&" in run
    gate = (REPO / ".ci" / "lint").read_text()
    check = next(line for line in gate.splitlines()
                 if "import_contracts.py" in line and not line.startswith("#"))
    assert "failed+=" in check and "exit 1" in gate
