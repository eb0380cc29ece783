"""The static gate (`.ci/lint`, run by `.ci/run` before the tests) fails the build on a type error,
a lint finding or one driver importing another.

Each case builds a small tree of the three top-level packages under a temporary directory with
the project's own `pyproject.toml` (its `[tool.mypy]` and `[tool.ruff]` sections as they are;
the import-linter section replaced by one contract over the tree's two drivers, since the real
contracts name modules the small tree does not have), plants one fault and runs the real gate
script with the real tools on it. A clean tree passes, so each failure is the planted fault's.
"""

from __future__ import annotations

import os
import re
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
GATE = REPO / ".ci" / "lint"

_CONTRACT = """
[tool.importlinter]
root_packages = ["emobot", "drivers", "plugins"]

[[tool.importlinter.contracts]]
name = "drivers never import each other"
type = "independence"
modules = ["drivers.a", "drivers.b"]
"""

_CLEAN = {
    "emobot/__init__.py": "",
    "emobot/core.py": 'def greeting(name: str) -> str:\n    return f"hello {name}"\n',
    "drivers/__init__.py": "",
    "drivers/a/__init__.py": "from emobot.core import greeting\n\nWHO = greeting(\"a\")\n",
    "drivers/b/__init__.py": "from emobot.core import greeting\n\nWHO = greeting(\"b\")\n",
    "plugins/__init__.py": "",
}


def _pyproject() -> str:
    """The project's pyproject.toml with its import-linter tables replaced by ``_CONTRACT``."""
    text = (REPO / "pyproject.toml").read_text()
    kept = re.sub(r"(?ms)^\[\[?tool\.importlinter[^\n]*\n.*?(?=^\[(?!\[?tool\.importlinter))",
                  "", text)
    assert "importlinter" not in kept, "the import-linter tables were not all removed"
    assert "[tool.mypy]" in kept and "[tool.ruff" in kept
    return kept + _CONTRACT


def _tree(root: Path, **changes: str) -> Path:
    (root / "pyproject.toml").write_text(_pyproject())
    for rel, body in {**_CLEAN, **changes}.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(body)
    return root


def _gate(root: Path, cache: Path) -> subprocess.CompletedProcess[str]:
    # one mypy cache for every case: the standard library is analysed once
    env = {**os.environ, "MYPY_CACHE_DIR": str(cache)}
    return subprocess.run(["bash", str(GATE), str(root)], capture_output=True, text=True,
                          env=env, timeout=280, check=False)


@pytest.fixture(scope="module")
def mypy_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("mypy-cache")


def test_a_clean_tree_passes(tmp_path: Path, mypy_cache: Path) -> None:
    done = _gate(_tree(tmp_path), mypy_cache)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "static checks passed (ruff, mypy, lint-imports)" in done.stderr


def test_a_type_error_fails_the_gate(tmp_path: Path, mypy_cache: Path) -> None:
    planted = 'def greeting(name: str) -> str:\n    return len(name)\n'
    done = _gate(_tree(tmp_path, **{"emobot/core.py": planted}), mypy_cache)
    out = done.stdout + done.stderr
    assert done.returncode == 1, out
    assert re.search(r"emobot/core\.py:2: error: Incompatible return value type .*\[return-value\]",
                     out), out
    assert "static checks failed: mypy" in done.stderr


def test_an_untyped_function_fails_the_gate(tmp_path: Path, mypy_cache: Path) -> None:
    """Strict mode: a function without annotations is an error, not silently Any."""
    planted = 'def greeting(name):\n    return f"hello {name}"\n'
    done = _gate(_tree(tmp_path, **{"emobot/core.py": planted}), mypy_cache)
    out = done.stdout + done.stderr
    assert done.returncode == 1, out
    assert "[no-untyped-def]" in out
    assert "static checks failed: mypy" in done.stderr


def test_a_lint_finding_fails_the_gate(tmp_path: Path, mypy_cache: Path) -> None:
    planted = 'import os\n\n\ndef greeting(name: str) -> str:\n    return f"hello {name}"\n'
    done = _gate(_tree(tmp_path, **{"emobot/core.py": planted}), mypy_cache)
    out = done.stdout + done.stderr
    assert done.returncode == 1, out
    assert "F401" in out and "emobot/core.py" in out
    assert "static checks failed: ruff" in done.stderr


def test_one_driver_importing_another_fails_the_gate(tmp_path: Path, mypy_cache: Path) -> None:
    planted = "from drivers.a import WHO\n\nALSO = WHO\n"
    done = _gate(_tree(tmp_path, **{"drivers/b/__init__.py": planted}), mypy_cache)
    out = done.stdout + done.stderr
    assert done.returncode == 1, out
    assert "drivers.b -> drivers.a" in out
    assert "static checks failed: lint-imports" in done.stderr


def test_ci_runs_the_gate_before_the_tests() -> None:
    run = (REPO / ".ci" / "run").read_text()
    steps = [line for line in run.splitlines() if line and not line.startswith("#")]
    command = steps[-1]
    assert command.index("bash .ci/lint") < command.index("pytest"), command
    assert "&&" in command.split("bash .ci/lint")[1].split("pytest")[0]  # a failure stops it
