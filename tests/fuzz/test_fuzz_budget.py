"""The fuzz budget is checked, not assumed: ``emobot.testing.fuzzcount`` counts the cases each
target really ran and fails a complete run of a target that got fewer than 10,000 (issue 12)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

from emobot.testing import fuzz

_TESTS = textwrap.dedent('''
    from hypothesis import given
    from emobot.testing import fuzz

    @fuzz.target("fen")
    @fuzz.ci_settings(per_example=fuzz.INPUTS)
    @given(fuzz.inputs(8))
    def test_full_budget(cases):
        for data in fuzz.each(cases):
            assert isinstance(data, bytes)

    @fuzz.target("pdn")
    @fuzz.ci_settings(0.001, per_example=fuzz.INPUTS)
    @given(fuzz.inputs(8))
    def test_short_budget(cases):
        for data in fuzz.each(cases):
            pass
''')


def _pytest(tmp_path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    (tmp_path / "test_targets.py").write_text(_TESTS)
    counts = tmp_path / "counts.json"
    env = {**os.environ, "EMOBOT_FUZZ_COUNTS": str(counts)}
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p",
         "emobot.testing.fuzzcount", "--rootdir", str(tmp_path), str(tmp_path), *args],
        capture_output=True, text=True, cwd=tmp_path, env=env, timeout=600, check=False)


def test_a_target_under_its_budget_fails_the_run_and_counts_are_printed(tmp_path: Path) -> None:
    proc = _pytest(tmp_path)
    out = proc.stdout
    assert proc.returncode == 1, out  # every test passed, but pdn got 40 cases, not 10,000
    assert "2 passed" in out
    assert "fuzz cases per target" in out
    assert f"fen: {fuzz.CI_CASES + 200:,}" in " ".join(out.split())
    assert "FUZZ BUDGET: pdn got 40 cases, under 10,000" in out
    import json

    written = json.loads((tmp_path / "counts.json").read_text())
    assert written["cases"] == {"fen": fuzz.CI_CASES + 200, "pdn": 40}
    assert written["budget"] == fuzz.CI_CASES


def test_under_xdist_the_workers_counts_reach_the_controller(tmp_path: Path) -> None:
    """``-n 2`` (the stress runs): cases are counted in the workers, judged in the controller."""
    proc = _pytest(tmp_path, "-n", "2")
    out = proc.stdout
    assert proc.returncode == 1, out
    assert "2 passed" in out
    assert f"fen: {fuzz.CI_CASES + 200:,}" in " ".join(out.split())
    assert "not every test of this target ran" not in out
    assert "FUZZ BUDGET: pdn got 40 cases, under 10,000" in out
    import json

    assert json.loads((tmp_path / "counts.json").read_text())["cases"] == {
        "fen": fuzz.CI_CASES + 200, "pdn": 40}


def test_a_partial_run_is_not_held_to_the_budget(tmp_path: Path) -> None:
    proc = _pytest(tmp_path, "-k", "full_budget")
    assert proc.returncode == 0, proc.stdout
    assert "FUZZ BUDGET" not in proc.stdout


def test_every_fuzz_target_is_fed_by_the_suite() -> None:
    """Each name of ``fuzz.TARGETS`` is marked on at least one test of the suite."""
    root = Path(__file__).parents[1]
    text = "\n".join(p.read_text() for p in root.rglob("test_*.py"))
    missing = [t for t in fuzz.TARGETS if f'fuzz.target("{t}")' not in text]
    assert missing == []
