"""The study's start-up (issue 15): a light parent, workers forked from a preloaded fork server.

* the parent of ``emobot study --workers 2`` never imports torch, d3rlpy or pandas (the
  workers do the training; scipy comes in with scikit-learn's fold split), checked in a fresh
  interpreter;
* the workers are forks of a fork server that already imported torch and the batched trainer;
* the first minibatches drawn apart (so the first step comes at once) change no number: a stack
  run for 6 steps equals the same stack run with its first draw split.
"""

from __future__ import annotations

import json
import multiprocessing
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from emobot.learning import study, study_pool

# A subprocess study and a fork server importing torch: minutes on a loaded 2-core machine
# (the hang guard is generous; the tests wait on the work itself).
pytestmark = pytest.mark.timeout(1800)

GRID = [{"lr": 0.01, "batch_size": 8, "layers": 2, "units": 8, "activation": "tanh"}]

_PARENT = """
import json, sys
from emobot.cli import main
rc = main(sys.argv[1:])
heavy = sorted(m for m in ("torch", "d3rlpy", "pandas") if m in sys.modules)
print(json.dumps({"rc": rc, "heavy_in_parent": heavy}))
"""


def test_parent_stays_light_and_the_study_completes(synthetic_csv: Path, tmp_path: Path) -> None:
    grid = tmp_path / "grid.json"
    grid.write_text(json.dumps(GRID))
    out = tmp_path / "study"
    args = ["study", str(synthetic_csv), "-o", str(out), "--grid", str(grid), "--algos",
            "DQN,SAC", "--steps", "20", "--eval-every", "10", "--workers", "2",
            "--no-progress"]  # fmt: skip
    proc = subprocess.run(
        [sys.executable, "-c", _PARENT, *args], capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report == {"rc": 0, "heavy_in_parent": []}
    assert len(list((out / "runs").glob("*/*/fold*.json"))) == 2 * 3


def _loaded(q: multiprocessing.Queue) -> None:  # type: ignore[type-arg]
    q.put(sorted(m for m in ("torch", "emobot.learning.batched.trainer") if m in sys.modules))


def test_workers_fork_from_a_server_that_imported_torch() -> None:
    study_pool.start_early("batched")
    ctx = study_pool.context()
    assert ctx.get_start_method() == "forkserver"  # Linux
    q = ctx.Queue()
    p = ctx.Process(target=_loaded, args=(q,))
    p.start()
    try:
        # in this test process the fork server may have been started by an earlier test with
        # the same preload (start_early is once per process): either way it holds both
        assert q.get(timeout=300) == ["emobot.learning.batched.trainer", "torch"]
    finally:
        p.join(timeout=60)


def test_first_draw_apart_changes_no_number(synthetic_csv: Path) -> None:
    from emobot.learning import dataset
    from emobot.learning.batched import BatchedEngine, trainer
    from emobot.learning.engines import ALGOS

    data = dataset.load(synthetic_csv)
    folds = study.make_folds(data, 3, 0)
    fdata = trainer.data_by_fold({f.index: study.fold_data(data, f) for f in folds})
    grid = study.grid_from_axes(
        {"lr": [1e-2], "batch_size": [8, 16], "layers": [1, 2], "units": [8],
         "activation": ["relu"]}
    )
    members = study.plan_members(ALGOS, grid, 3, 0)
    eng = BatchedEngine()

    def values(first: int) -> list[np.ndarray]:
        old = trainer.FIRST_DRAW
        trainer.FIRST_DRAW = first
        try:
            out = []
            for g in eng.groups(members, fdata, 0.99):
                res = trainer.run_group(g, 6, 6)
                out.append(np.array(res.v_hat))
                out.append(g.values())
            return out
        finally:
            trainer.FIRST_DRAW = old

    split, whole = values(2), values(100)
    assert len(split) == len(whole) == 6  # QFamily, SAC and BCQ stacks: V-hat and Q tables
    for a, b in zip(split, whole, strict=True):
        np.testing.assert_array_equal(a, b)
