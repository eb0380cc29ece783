"""Pytest plugin: count the fuzz cases really run per target and hold the suite to its budget.

Loaded by ``tests/conftest.py``. Every test marked ``@fuzz.target(NAME)`` (``emobot.testing.fuzz``)
feeds its inputs through ``fuzz.each``; this plugin tells ``each`` which target is running, prints
``fuzz cases per target`` in the terminal summary, writes the counts as JSON when
``EMOBOT_FUZZ_COUNTS=FILE`` is set (``bench/bench_faults.py --suite-counts FILE`` reads it), and
fails the session when a target whose every collected test passed was fed fewer than
:data:`emobot.testing.fuzz.CI_CASES` inputs. A run of a subset (``-k``, one file of two) checks
only the targets it ran completely, so a partial run never fails for the budget.
"""

from __future__ import annotations

import json
import os
from collections import defaultdict
from collections.abc import Generator
from pathlib import Path

import pytest

from emobot.testing import fuzz

_ITEMS: dict[str, set[str]] = defaultdict(set)
_PASSED: dict[str, set[str]] = defaultdict(set)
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
        for name, ids in _ITEMS.items():
            if report.nodeid in ids:
                _PASSED[name].add(report.nodeid)


def shortfalls() -> dict[str, int]:
    """Targets whose every ordinary test passed in this run but that got under the budget."""
    return {name: fuzz.COUNTS[name] for name, ids in _ITEMS.items()
            if ids and _PASSED[name] == ids and fuzz.COUNTS[name] < fuzz.CI_CASES}


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    out = os.environ.get("EMOBOT_FUZZ_COUNTS")
    if out and fuzz.COUNTS:
        Path(out).write_text(
            json.dumps(
                {
                    "budget": fuzz.CI_CASES,
                    "cases": dict(sorted(fuzz.COUNTS.items())),
                    "complete": sorted(n for n, ids in _ITEMS.items() if ids and _PASSED[n] == ids),
                }
            )
            + "\n"
        )
    if shortfalls() and session.exitstatus == 0:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    if not fuzz.COUNTS:
        return
    tr = terminalreporter
    tr.section("fuzz cases per target")
    for name in sorted(fuzz.COUNTS):
        complete = bool(_ITEMS[name]) and _PASSED[name] == _ITEMS[name]
        note = "" if complete else "  (not every test of this target ran)"
        tr.line(f"{name:>22}: {fuzz.COUNTS[name]:>7,}{note}")
    for name, got in shortfalls().items():
        tr.line(f"FUZZ BUDGET: {name} got {got:,} cases, under {fuzz.CI_CASES:,}", red=True)
