"""Shared test set-up: hardware tests are opt-in, fuzz budgets, structlog reset around each test.

Fuzzing convention (issue 12), for every area:

* Hypothesis profiles are registered here. ``ci`` is the default (no deadline: the machine is shared
  and slow; the too-slow health check is off for the same reason). ``fuzz`` is the nightly profile:
  ``pytest --fuzz`` (or ``HYPOTHESIS_PROFILE=fuzz``) loads it, and every ``@given`` test without an
  explicit ``max_examples`` then runs :data:`emobot.testing.fuzz.NIGHTLY_CASES` cases.
* A fuzz target in the ordinary suite feeds :data:`emobot.testing.fuzz.CI_CASES` (10,000)
  inputs over the suite: ``@fuzz.ci_settings(share)`` on ``@given(fuzz.batch(strategy))``
  tests (ten inputs per example) whose shares add up to 1.
* Tests marked ``@pytest.mark.fuzz`` are the long nightly runs (``@fuzz.nightly_settings()``,
  :data:`emobot.testing.fuzz.NIGHTLY_CASES` inputs): deselected unless ``--fuzz`` (or ``-m fuzz``).
"""

from __future__ import annotations

import os
import tempfile

import pytest
import structlog
from hypothesis import HealthCheck, settings

from emobot.lsl import loopback_config
from emobot.testing import fuzz

pytest_plugins = ("emobot.testing.fuzzcount",)

settings.register_profile(
    "ci", deadline=None, suppress_health_check=[HealthCheck.too_slow], print_blob=True)
settings.register_profile(
    "fuzz", parent=settings.get_profile("ci"), max_examples=fuzz.NIGHTLY_CASES)

# Keep every Lab Streaming Layer packet on this machine. liblsl reads LSLAPICFG once, on first
# use in the process, so it is set before any test runs.
os.environ["LSLAPICFG"] = str(loopback_config(tempfile.mkdtemp(prefix="emobot-lsl-")))


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--hardware", action="store_true", default=False,
                     help="run tests that need a real E4, Baxter or camera")
    parser.addoption(
        "--fuzz",
        action="store_true",
        default=False,
        help="run the nightly fuzz tests (marker 'fuzz') with the 'fuzz' hypothesis profile",
    )


def pytest_configure(config: pytest.Config) -> None:
    wants_fuzz = config.getoption("--fuzz") or "fuzz" in (config.getoption("-m") or "")
    settings.load_profile("fuzz" if wants_fuzz else os.environ.get("HYPOTHESIS_PROFILE", "ci"))


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    wants_fuzz = config.getoption("--fuzz") or "fuzz" in (config.getoption("-m") or "")
    if not wants_fuzz:
        # The marker, not ``item.keywords``: those also hold directory names (tests/fuzz).
        nightly = [item for item in items if item.get_closest_marker("fuzz") is not None]
        if nightly:
            config.hook.pytest_deselected(items=nightly)
            items[:] = [item for item in items if item.get_closest_marker("fuzz") is None]
    if config.getoption("--hardware"):
        return
    skip = pytest.mark.skip(reason="needs real hardware: run with --hardware")
    for item in items:
        if "hardware" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(autouse=True)
def _reset_structlog():
    structlog.reset_defaults()
    yield
    structlog.reset_defaults()
