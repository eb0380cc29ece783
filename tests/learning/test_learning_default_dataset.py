"""Issue 7's acceptance run: the study on the dataset of the default ``emobot run``.

The default configuration's simulated study (5 subjects) → ``emobot study`` with a reduced grid
(2 configurations, 3 folds, all six algorithms, 400 steps, V̂ every 200) → ``emobot report``.
"""

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

# Subprocess studies that take minutes on a loaded 2-core machine (the coordinator's runs beside
# stress-ng): the hang guard is generous here; the tests wait on the work itself.
pytestmark = pytest.mark.timeout(1800)

REPO = Path(__file__).resolve().parents[2]
GRID = [
    {"lr": 0.01, "batch_size": 8, "layers": 1, "units": 8, "activation": "relu"},
    {"lr": 0.001, "batch_size": 16, "layers": 2, "units": 16, "activation": "tanh"},
]


def emobot(*args: str, timeout: int = 900) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "emobot.cli", "--log-level", "warning", *args],
                          capture_output=True, text=True, timeout=timeout, cwd=REPO, check=False)


@pytest.mark.slow  # the whole default simulated study (≈ 1 min) and a reduced offline-RL study
@pytest.mark.parametrize("engine", ["batched", "d3rlpy"])
def test_reduced_study_on_the_default_run_dataset(tmp_path_factory, engine):
    data = tmp_path_factory.getbasetemp() / "default-run"
    if not (data / "transitions.csv").exists():
        run = emobot("run", "--out", str(data), "--quiet")
        assert run.returncode == 0, run.stderr[-3000:]
    grid = tmp_path_factory.mktemp("grid") / "grid.json"
    grid.write_text(json.dumps(GRID))
    out = tmp_path_factory.mktemp(f"study-{engine}")
    study = emobot("study", str(data / "transitions.csv"), "-o", str(out), "--grid", str(grid),
                   "--steps", "400", "--eval-every", "200", "--folds", "3", "--engine", engine,
                   "--workers", "2", "--no-progress")
    assert study.returncode == 0, study.stderr[-3000:]
    runs = list((out / "runs").glob("*/*/fold*.json"))
    assert len(runs) == 6 * 2 * 3
    report = emobot("report", str(out))
    assert report.returncode == 0, report.stderr[-3000:]
    rep = out / "report"
    for table in ("table2", "table3"):
        for ext in ("md", "csv", "tex"):
            assert (rep / f"{table}.{ext}").stat().st_size > 0
        rows = list(csv.DictReader((rep / f"{table}.csv").read_text().splitlines()))
        assert len(rows) == 6
    for fig in ("visitation", "reward_by_subject", "v_hat_distribution", "loss_curves"):
        assert (rep / f"{fig}.png").stat().st_size > 10_000
