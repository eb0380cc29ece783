"""The study's start-up (issue 15): a light parent, workers forked from a preloaded fork server.

* the parent of ``emobot study --workers 2`` never imports torch, d3rlpy, scikit-learn, scipy,
  pandas or the runtime's modules (the workers do the training, the fold split helper imports
  scikit-learn; the CLI parses with the study command's module only), checked in
  a fresh interpreter; there the bar is drawn before the parent imports the study's modules
  (numpy included), and shows each start-up phase before the first step;
* the workers are forks of a fork server that already imported torch and the batched trainer
  (and not pydantic's event models, which a batched worker does not use);
* the fold split helper gives the folds scikit-learn gives in this process, and its errors;
  a resumed study takes its folds from its manifest (no helper used);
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

from emobot.learning import dataset, foldsplit, study, study_pool
from emobot.learning.engines import HyperParams, Schedule

# A subprocess study and a fork server importing torch: minutes on a loaded 2-core machine
# (the hang guard is generous; the tests wait on the work itself).
pytestmark = pytest.mark.timeout(1800)

GRID = [{"lr": 0.01, "batch_size": 8, "layers": 2, "units": 8, "activation": "tanh"}]
GRID_ID = HyperParams.from_json(GRID[0]).id

_PARENT = """
import json, sys

class Watch:
    # writes a marker to stderr when one of these modules is first imported
    names = {"numpy", "torch", "sklearn", "emobot.learning.study"}

    def find_spec(self, name, path=None, target=None):
        if name in self.names:
            self.names.discard(name)
            sys.stderr.write(f"\\nIMPORT {name}\\n")
            sys.stderr.flush()
        return None

sys.meta_path.insert(0, Watch())
from emobot.cli import main
rc = main(sys.argv[1:])
heavy = sorted(m for m in ("torch", "d3rlpy", "pandas", "sklearn", "scipy", "emobot.plugin")
               if m in sys.modules)
print(json.dumps({"rc": rc, "heavy_in_parent": heavy}))
"""


def test_parent_stays_light_and_the_bar_comes_first(synthetic_csv: Path, tmp_path: Path) -> None:
    grid = tmp_path / "grid.json"
    grid.write_text(json.dumps(GRID))
    out = tmp_path / "study"
    args = ["--log-level", "warning", "study", str(synthetic_csv), "-o", str(out), "--grid",
            str(grid), "--algos", "DQN,SAC", "--steps", "20", "--eval-every", "10",
            "--workers", "2"]  # fmt: skip
    proc = subprocess.run(
        [sys.executable, "-c", _PARENT, *args], capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report == {"rc": 0, "heavy_in_parent": []}
    assert len(list((out / "runs").glob("*/*/fold*.json"))) == 2 * 3
    frames = [f for f in proc.stderr.replace("\r", "\n").split("\n") if f.strip()]
    first = {}
    for i, f in enumerate(frames):
        for key in ("IMPORT emobot.learning.study", "IMPORT numpy", "study: starting",
                    "study: loading", "study: reading the dataset", "splitting the folds",
                    "starting the workers", "building the first stacks", "runs 0/"):  # fmt: skip
            if key in f:
                first.setdefault(key, i)
    # the bar is up before this process imports the study's modules (numpy among them)
    assert first["study: starting"] < first["IMPORT numpy"]
    assert first["study: starting"] < first["IMPORT emobot.learning.study"]
    # and then shows each phase in turn before the first step (its postfix: runs stored)
    phases = ["study: starting", "study: loading", "study: reading the dataset",
              "splitting the folds", "building the first stacks", "runs 0/"]  # fmt: skip
    assert [first[p] for p in phases] == sorted(first[p] for p in phases)


def _loaded(q: multiprocessing.Queue, names: list[str]) -> None:  # type: ignore[type-arg]
    q.put(sorted(m for m in names if m in sys.modules))


def test_workers_fork_from_a_server_that_imported_torch() -> None:
    study_pool.start_early("batched")
    # in this test process the fork server may have been started by an earlier test, for
    # either engine (start_early is once per process): it holds torch and that engine's modules
    engine = study_pool._started[0]
    wanted = sorted(m for m in study_pool.WORKER_MODULES[engine] if m != "__main__")
    assert "torch" in wanted and "emobot.learning.study" in wanted
    ctx = study_pool.context()
    assert ctx.get_start_method() == "forkserver"  # Linux
    q = ctx.Queue()
    p = ctx.Process(target=_loaded, args=(q, wanted))
    p.start()
    try:
        assert q.get(timeout=300) == wanted
    finally:
        p.join(timeout=60)


def test_the_batched_workers_preload_imports_no_event_models() -> None:
    # pydantic's event models cost the fork server ~0.1-0.2 s before the first step, and the
    # batched trainer only needs the dataset's arrays: none of its modules imports them
    mods = [m for m in study_pool.WORKER_MODULES["batched"] if m != "__main__"]
    unwanted = ("pydantic", "emobot.events", "emobot.recording.reader", "sklearn")
    code = (
        "import importlib, json, sys\n"
        f"for m in {mods!r}: importlib.import_module(m)\n"
        f"print(json.dumps(sorted(m for m in {unwanted!r} if m in sys.modules)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert json.loads(out.stdout) == []
    # and what the parent then needs is still there, where it is used
    from emobot.recording import SCHEMA, read_recording

    assert SCHEMA == "emobot.recording" and callable(read_recording)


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


def _random_split_input(seed: int) -> tuple[list[int], list[int]]:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(30, 200))
    return rng.integers(-1, 2, n).tolist(), rng.integers(0, int(rng.integers(3, 9)), n).tolist()


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_fold_split_helper_gives_the_folds_of_this_process(seed: int) -> None:
    y, groups = _random_split_input(seed)
    here = foldsplit.split_indices(y, groups, 3, seed)
    with foldsplit.Splitter() as helper:
        there = helper.split(y, groups, 3, seed)
        assert helper.used
    assert there == here
    assert sorted(i for fold in here for i in fold) == list(range(len(y)))


def test_fold_split_helper_raises_what_scikit_learn_raises() -> None:
    y, groups = [0, 1, 0, 1], [0, 0, 1, 1]  # 2 rows of each reward sign, 3 folds
    with pytest.raises(ValueError) as here:
        foldsplit.split_indices(y, groups, 3, 0)
    with foldsplit.Splitter() as helper, pytest.raises(ValueError) as there:
        helper.split(y, groups, 3, 0)
    assert str(there.value) == str(here.value)
    assert "n_splits=3" in str(here.value)


def test_a_closed_helper_is_stopped_and_cannot_split() -> None:
    helper = foldsplit.Splitter()
    proc = helper._proc
    assert proc is not None
    helper.close()
    assert proc.poll() is not None
    with pytest.raises(foldsplit.SplitError, match="already used or closed"):
        helper.split([0, 1], [0, 1], 2, 0)


def test_make_folds_with_the_helper_equals_in_process(synthetic_csv: Path) -> None:
    data = dataset.load(synthetic_csv)
    with foldsplit.Splitter() as helper:
        assert study.make_folds(data, 3, 5, splitter=helper) == study.make_folds(data, 3, 5)


def test_a_resumed_study_takes_its_folds_from_its_manifest(
    synthetic_csv: Path, tmp_path: Path
) -> None:
    data = dataset.load(synthetic_csv)
    kw = {"algos": ["DQN"], "grid": [HyperParams.from_json(GRID[0])],
          "schedule": Schedule(10, 10), "progress": False}  # fmt: skip
    first = foldsplit.Splitter()
    study.run_study(data, tmp_path / "s", splitter=first, only=None, **kw)
    assert first.used
    manifest = (tmp_path / "s" / "manifest.json").read_text()
    (tmp_path / "s" / "runs" / "DQN" / GRID_ID / "fold1.json").unlink()  # an interrupted study
    again = foldsplit.Splitter()
    plan = study.run_study(data, tmp_path / "s", splitter=again, **kw)
    assert [m.run_id for m in plan.todo] == [f"DQN/{GRID_ID}/fold1"]
    assert not again.used  # closed unused by run_study
    assert again._proc is None
    assert (tmp_path / "s" / "manifest.json").read_text() == manifest


def test_the_cli_builds_one_commands_parser_when_it_can() -> None:
    from emobot import cli

    assert cli._command(["--log-level", "info", "study", "d.csv"]) == "study"
    assert cli._command(["--log-format=json", "study"]) == "study"
    assert cli._command(["-h", "study"]) is None  # the top-level help lists every command
    assert cli._command(["--log-level", "info"]) is None
    assert cli._choices(cli.build_parser("study")) == {"study"}
    everything = cli._choices(cli.build_parser(None))
    assert {"study", "run", "dataset", "replay"} <= everything
    # a word that is no command's module: every command (argparse then names the mistake)
    assert cli._choices(cli.build_parser("studdy")) == everything
