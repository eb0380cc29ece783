"""The static gate (`.ci/lint`, run by `.ci/run` before the tests) fails the build on a type error,
a lint finding or one driver importing another.

Each case builds a small tree of the three top-level packages under a temporary directory with
the project's own `pyproject.toml` (its `[tool.mypy]` and `[tool.ruff]` sections as they are,
under a project table of its own: two drivers as entry points and one core layer, from which
`.ci/import_contracts.py` derives the tree's contracts), plants one fault and runs the real gate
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

# The tree's own project table: its two drivers are entry points (what makes a subpackage of
# drivers/ a driver for .ci/import_contracts.py) and its one core module is a layer.
_PROJECT = """[project]
name = "gate-probe"
version = "0"

[project.entry-points."emobot.drivers"]
a = "drivers.a:Driver"
b = "drivers.b:Driver"

[tool.emobot.imports]
core_layers = ["core"]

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
    """The project's mypy and ruff tables as they are, under ``_PROJECT``."""
    text = (REPO / "pyproject.toml").read_text()
    tables = re.split(r"(?m)^(?=\[)", text)
    kept = [t for t in tables if re.match(r"\[\[?tool\.(mypy|pydantic-mypy|ruff)\b", t)]
    assert any(t.startswith("[tool.mypy]") for t in kept)
    assert any(t.startswith("[tool.ruff]") for t in kept)
    return _PROJECT + "".join(kept)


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
    assert "static checks passed (ruff, mypy, import contracts)" in done.stderr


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
    assert "static checks failed: import-contracts" in done.stderr


def test_ci_runs_the_gate_before_the_tests() -> None:
    run = (REPO / ".ci" / "run").read_text()
    steps = [line for line in run.splitlines() if line and not line.startswith("#")]
    command = steps[-1]
    assert command.index("bash .ci/lint") < command.index("pytest"), command
    assert "&&" in command.split("bash .ci/lint")[1].split("pytest")[0]  # a failure stops it
