"""End to end: `emobot study` (killed, then resumed) → `emobot report` → `emobot policy export`.

The reduced grid of the issue's acceptance: 2 configurations × 3 folds × all six algorithms,
``--steps 400 --eval-every 200``, on a synthetic dataset of 5 subjects × 3 games.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from emobot import spaces
from emobot.cli import main
from emobot.learning.engines import ALGOS, member_seed
from emobot.learning.study import ResultsStore

# Subprocess studies that take minutes on a loaded 2-core machine (the coordinator's runs beside
# stress-ng): the hang guard is generous here; the tests wait on the work itself.
pytestmark = pytest.mark.timeout(1800)

GRID = [
    {"lr": 0.01, "batch_size": 8, "layers": 1, "units": 8, "activation": "relu"},
    {"lr": 0.001, "batch_size": 16, "layers": 2, "units": 16, "activation": "tanh"},
]
N_RUNS = len(ALGOS) * len(GRID) * 3


def _args(csv_path: Path, out: Path, grid: Path) -> list[str]:
    return [
        "study",
        str(csv_path),
        "-o",
        str(out),
        "--grid",
        str(grid),
        "--steps",
        "400",
        "--eval-every",
        "200",
        "--no-progress",
        "--engine",
        "d3rlpy",  # the reference engine of issue 7 (batched is the default)
    ]


def _snapshot(out: Path) -> dict[str, tuple[int, bytes]]:
    return {
        str(p.relative_to(out)): (p.stat().st_mtime_ns, p.read_bytes())
        for p in (out / "runs").glob("*/*/fold*.json")
    }


@pytest.fixture(scope="module")
def study_run(synthetic_csv: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Start the study in a subprocess, SIGKILL it after a few runs, then resume it here."""
    root = tmp_path_factory.mktemp("study")
    grid = root / "grid.json"
    grid.write_text(json.dumps(GRID))
    out = root / "out"
    log = root / "stderr.txt"
    with log.open("wb") as err:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "emobot.cli",
                "--log-level",
                "warning",
                *_args(synthetic_csv, out, grid),
            ],
            stdout=subprocess.DEVNULL,
            stderr=err,
        )
        try:
            deadline = time.monotonic() + 1200  # generous: ends at the 5th run
            while (len(_snapshot(out)) if out.exists() else 0) < 5:
                assert proc.poll() is None, log.read_text()
                assert time.monotonic() < deadline, "the study made no progress"
                time.sleep(0.2)
        finally:
            proc.kill()
            proc.wait()
    before = _snapshot(out)
    assert 5 <= len(before) < N_RUNS
    # resume through the worker pool (2 processes, one torch thread each)
    assert main(["--log-level", "warning", *_args(synthetic_csv, out, grid), "--workers", "2"]) == 0
    return {
        "out": out,
        "before": before,
        "after": _snapshot(out),
        "csv": synthetic_csv,
        "grid": grid,
    }


def test_interrupted_study_resumes_only_the_missing_runs(study_run: dict) -> None:
    """Runs finished before the kill are left untouched; the rerun completes the rest."""
    before, after = study_run["before"], study_run["after"]
    assert len(after) == N_RUNS
    for name, (mtime, content) in before.items():
        assert after[name] == (mtime, content), name


def test_run_records_follow_the_protocol(study_run: dict) -> None:
    """Each run: its recorded seed, V̂ and loss every 200 steps, scored at its lowest sq. error."""
    store = ResultsStore(study_run["out"])
    manifest = store.manifest()
    truth = {f["index"]: f["ground_truth"] for f in manifest["folds"]}
    assert sorted(s for f in manifest["folds"] for s in f["test_subjects"]) == [
        "S01",
        "S02",
        "S03",
        "S04",
        "S05",
    ]
    runs = store.runs()
    assert {r["algo"] for r in runs} == set(ALGOS)
    for r in runs:
        assert r["seed"] == member_seed(0, r["algo"], r["config_id"], r["fold"])
        assert r["steps"] == [200, 400] and len(r["v_hat"]) == 2
        assert r["ground_truth"] == truth[r["fold"]]
        assert all(len(v) == 2 for v in r["losses"].values()) and r["primary_loss"] in r["losses"]
        if r["best"] is not None:
            errs = [(v - r["ground_truth"]) ** 2 for v in r["v_hat"]]
            assert r["best"]["index"] == int(np.argmin(errs))


def test_a_run_reruns_alone_with_its_recorded_seed(study_run: dict) -> None:
    """`--only RUN_ID` retrains one run from its seed and reproduces its curve exactly."""
    out = study_run["out"]
    store = ResultsStore(out)
    path = store.run_path("DoubleDQN", "lr1e-02_b8_l1_u8_relu", 1)
    old = json.loads(path.read_text())
    args = _args(study_run["csv"], out, study_run["grid"])
    assert main(["--log-level", "warning", *args, "--only", old["run_id"]]) == 0
    new = json.loads(path.read_text())
    assert new["v_hat"] == old["v_hat"] and new["losses"] == old["losses"]


def test_report_writes_every_table_and_figure(
    study_run: dict, capsys: pytest.CaptureFixture[str]
) -> None:
    """Tables II and III as Markdown, CSV and LaTeX, and the four PNG figures."""
    import matplotlib.image

    out = study_run["out"]
    assert main(["report", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "Table II" in printed and "Table III" in printed
    rep = out / "report"
    for table in ("table2", "table3"):
        rows = list(csv.DictReader((rep / f"{table}.csv").read_text().splitlines()))
        assert sorted(r["algorithm"] for r in rows) == ["BCQ", "CQL", "DDQN", "DQN", "NFQ", "SAC"]
        assert (rep / f"{table}.md").read_text().count("\n") == 2 + 2 + 6  # caption, blank, head
        assert "\\begin{tabular}" in (rep / f"{table}.tex").read_text()
    t3 = {r["algorithm"]: r for r in csv.DictReader((rep / "table3.csv").read_text().splitlines())}
    assert t3["DQN"]["config_id"] in {"lr1e-02_b8_l1_u8_relu", "lr1e-03_b16_l2_u16_tanh"}
    for fig in ("visitation", "reward_by_subject", "v_hat_distribution", "loss_curves"):
        img = matplotlib.image.imread(rep / f"{fig}.png")
        assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 200
        assert img.std() > 0.01  # not blank


@pytest.mark.parametrize("algo", ["DQN", "BCQ", "SAC"])
def test_exported_onnx_equals_the_trained_torch_model(
    study_run: dict, tmp_path: Path, algo: str
) -> None:
    """onnxruntime gives the torch model's Q values and greedy actions on all 18 states."""
    import onnxruntime as ort
    import torch

    from emobot.learning.export import export_policy

    out = tmp_path / "policy.onnx"
    path, sidecar, model = export_policy(study_run["out"], algo, out)
    assert path == out and out.with_name("policy.onnx.json").exists()
    side = json.loads(out.with_name("policy.onnx.json").read_text())
    assert side == sidecar
    assert side["spaces_version"] == spaces.SPACES_VERSION and side["seed"] > 0
    assert side["hyper_parameters"]["lr"] in (0.01, 0.001) and len(side["dataset_sha256"]) == 64
    assert side["check"]["reproduced_v_hat"] == pytest.approx(
        side["check"]["recorded_v_hat"], rel=1e-5, abs=1e-6
    )

    obs = spaces.all_observations()
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["obs"] and [
        o.name for o in sess.get_outputs()
    ] == ["q", "action"]
    q_onnx, a_onnx = sess.run(None, {"obs": obs})
    algo_obj = model.native
    with torch.no_grad():
        q_torch = np.stack(
            [algo_obj.predict_value(obs, np.full(18, a)) for a in range(spaces.N_ACTIONS)], axis=1
        )
    assert q_onnx.shape == (18, 9) and q_onnx.dtype == np.float32
    np.testing.assert_allclose(q_onnx, q_torch, rtol=1e-5, atol=1e-6)
    assert np.array_equal(a_onnx, algo_obj.predict(obs))


@pytest.mark.slow  # a simulated game through the real interpreters: ≈ 20-45 s
def test_a_session_with_the_exported_policy_takes_its_greedy_actions(
    study_run: dict, tmp_path: Path
) -> None:
    """The loop: study → export → `emobot run --policy onnx`; every logged action is argmax q."""
    import os

    import onnxruntime as ort

    from emobot.learning import dataset
    from emobot.learning.export import export_policy

    onnx_path, sidecar, _ = export_policy(study_run["out"], "DDQN", tmp_path / "policy.onnx")
    assert sidecar["greedy"] == "argmax_q"
    config = Path(__file__).resolve().parents[2] / "config.toml"
    env = {**os.environ, "EMOBOT__SESSION__GAMES_PER_SESSION": "1"}
    cmd = [sys.executable, "-m", "emobot.cli", "--log-level", "warning", "run",
           "--config", str(config), "--out", str(tmp_path / "run"), "--subjects", "1",
           "--seed", "3", "--policy", "onnx",
           "--policy-model", str(onnx_path), "--quiet"]  # fmt: skip
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    ds = dataset.load(tmp_path / "run" / "transitions.csv")
    assert len(ds) > 3
    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    q, _ = sess.run(None, {"obs": spaces.all_observations()})
    np.testing.assert_array_equal(ds.action, np.argmax(q[ds.state], axis=1))
