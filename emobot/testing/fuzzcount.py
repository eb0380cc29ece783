"""Pytest plugin: count the fuzz cases really run per target and hold the suite to its budget.

Loaded by ``tests/conftest.py``. Every test marked ``@fuzz.target(NAME)`` (``emobot.testing.fuzz``)
feeds its inputs through ``fuzz.each``; this plugin tells ``each`` which target is running, prints
``fuzz cases per target`` in the terminal summary, writes the counts as JSON when
``EMOBOT_FUZZ_COUNTS=FILE`` is set (``bench/bench_faults.py --suite-counts FILE`` reads it), and
fails the session when a target whose every collected test passed was fed fewer than
:data:`emobot.testing.fuzz.CI_CASES` inputs. A run of a subset (``-k``, one file of two) checks
only the targets it ran completely, so a partial run never fails for the budget.

Under pytest-xdist (``-n 2``, as the stress runs use it) the cases are counted in the workers:
each worker hands its counts to the controller through ``workeroutput`` when it finishes, and
the controller, which sees every test report, sums them before it judges the budget.
"""

from __future__ import annotations

import json
import os
from collections import defaultdict
from collections.abc import Generator
from pathlib import Path
from typing import Any

import pytest

from emobot.testing import fuzz

_ITEMS: dict[str, set[str]] = defaultdict(set)
#: node ids of every test that passed (a set, not per target: an xdist controller learns the
#: targets' tests only when the workers finish)
_PASSED_IDS: set[str] = set()
_KEY = pytest.StashKey[list[str]]()


def _target(item: pytest.Item) -> str | None:
    marker = item.get_closest_marker("fuzz_target")
    return str(marker.args[0]) if marker is not None else None


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", "fuzz_target(name): the test feeds fuzz target NAME (emobot.testing.fuzz)")


@pytest.hookimpl(trylast=True)
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        name = _target(item)
        if name is not None and item.get_closest_marker("fuzz") is None:
            _ITEMS[name].add(item.nodeid)


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item: pytest.Item) -> Generator[None, None, None]:
    fuzz.current = _target(item)
    try:
        return (yield)
    finally:
        fuzz.current = None


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    if report.when == "call" and report.passed:
        _PASSED_IDS.add(report.nodeid)


def _complete(name: str) -> bool:
    """Every collected ordinary test of target ``name`` passed in this run."""
    ids = _ITEMS[name]
    return bool(ids) and ids <= _PASSED_IDS


def shortfalls() -> dict[str, int]:
    """Targets whose every ordinary test passed in this run but that got under the budget."""
    return {name: fuzz.COUNTS[name] for name in list(_ITEMS)
            if _complete(name) and fuzz.COUNTS[name] < fuzz.CI_CASES}


def _is_xdist_worker(config: pytest.Config) -> bool:
    return hasattr(config, "workeroutput")


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node: Any, error: object) -> None:
    """xdist controller: add a finished worker's counts and collected targets to this process's
    (the controller collects nothing itself but sees every report; the hook exists only with
    xdist loaded)."""
    output = getattr(node, "workeroutput", {})
    for name, got in output.get("emobot_fuzz_counts", {}).items():
        fuzz.COUNTS[name] += int(got)
    for name, ids in output.get("emobot_fuzz_items", {}).items():
        _ITEMS[name].update(ids)


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    if _is_xdist_worker(session.config):
        output = session.config.workeroutput  # type: ignore[attr-defined]  # set by xdist on workers only
        output["emobot_fuzz_counts"] = dict(fuzz.COUNTS)
        output["emobot_fuzz_items"] = {name: sorted(ids) for name, ids in _ITEMS.items()}
        return
    out = os.environ.get("EMOBOT_FUZZ_COUNTS")
    if out and fuzz.COUNTS:
        Path(out).write_text(
            json.dumps(
                {
                    "budget": fuzz.CI_CASES,
                    "cases": dict(sorted(fuzz.COUNTS.items())),
                    "complete": sorted(n for n in list(_ITEMS) if _complete(n)),
                }
            )
            + "\n"
        )
    if shortfalls() and session.exitstatus == 0:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    if _is_xdist_worker(terminalreporter.config) or not fuzz.COUNTS:
        return
    tr = terminalreporter
    tr.section("fuzz cases per target")
    for name in sorted(fuzz.COUNTS):
        note = "" if _complete(name) else "  (not every test of this target ran)"
        tr.line(f"{name:>22}: {fuzz.COUNTS[name]:>7,}{note}")
    for name, got in shortfalls().items():
        tr.line(f"FUZZ BUDGET: {name} got {got:,} cases, under {fuzz.CI_CASES:,}", red=True)
