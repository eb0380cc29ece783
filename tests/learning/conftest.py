"""Shared fixtures of the learning tests: small datasets written the way ``emobot run`` does."""

from __future__ import annotations

from pathlib import Path

import pytest

from emobot.learning import dataset
from emobot.learning.synthetic import synthetic_dataset


@pytest.fixture(scope="session")
def synthetic_csv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """5 subjects × 3 games of 4–7 steps, as transitions.csv."""
    path = tmp_path_factory.mktemp("data") / "transitions.csv"
    dataset.write_csv(
        synthetic_dataset(n_subjects=5, games_per_subject=3, steps_per_game=(4, 7), seed=3), path
    )
    return path
