"""``state.encoding = "belief"`` end to end: the dataset's belief columns, a belief study, its
exported policy and that policy acting on the session's belief in a simulated run (issue 20)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest

from emobot import belief, spaces
from emobot.cli import main
from emobot.errors import UserInputError
from emobot.events import RobotAction, SimLatentAffect, StepStarted
from emobot.learning import dataset, evaluation
from emobot.learning.synthetic import synthetic_dataset
from emobot.recording.reader import read_recording
from emobot.recording.transitions import COLUMNS, LEGACY_COLUMNS

GRID = [{"lr": 0.001, "batch_size": 16, "layers": 1, "units": 16, "activation": "relu"}]


@pytest.fixture(scope="module")
def belief_csv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("belief-data") / "transitions.csv"
    dataset.write_csv(
        synthetic_dataset(n_subjects=4, games_per_subject=2, steps_per_game=(4, 6), seed=5,
                          with_belief=True),
        path,
    )
    return path


def test_csv_carries_both_encodings(belief_csv: Path, tmp_path: Path) -> None:
    """The belief columns round-trip exactly; one file gives both observations."""
    assert belief_csv.read_text().splitlines()[0] == ",".join(COLUMNS)
    ds = dataset.load(belief_csv)
    assert ds.has_belief and ds.encoding == "onehot"
    onehot, _ = ds.observations()
    np.testing.assert_array_equal(onehot, spaces.all_observations()[ds.state])
    b = ds.with_encoding("belief")
    obs, nxt = b.observations()
    assert obs.shape == (len(ds), 8)
    np.testing.assert_array_equal(obs[:, :3], onehot[:, :3])  # GS one-hot kept
    np.testing.assert_allclose(obs[:, 3:6].sum(axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(obs[:, 6:8].sum(axis=1), 1.0, atol=1e-6)
    assert not np.allclose(obs, onehot)  # beliefs are not one-hot
    np.testing.assert_allclose(obs[3], belief.observation(int(ds.state[3]) // 6, ds.belief[3]))
    # chained: the next observation of a step is the observation of the next step
    ep = ds.episodes()[0].rows
    np.testing.assert_allclose(nxt[ep[0]], obs[ep[1]])
    back = tmp_path / "again.csv"
    dataset.write_csv(b, back)
    assert back.read_bytes() == belief_csv.read_bytes()


def test_legacy_csv_loads_onehot_only(tmp_path: Path) -> None:
    """A transitions.csv from before the belief filter: one-hot works, belief is refused clearly."""
    path = tmp_path / "old.csv"
    ds = synthetic_dataset(n_subjects=3, games_per_subject=1, steps_per_game=(3, 3), seed=1)
    with path.open("w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(LEGACY_COLUMNS)
        for t in ds.transitions():
            w.writerow(dataset.row(t)[: len(LEGACY_COLUMNS)])
    old = dataset.load(path)
    assert not old.has_belief and old.sha256() == ds.sha256()
    with pytest.raises(UserInputError, match="carry no belief"):
        old.with_encoding("belief")


def test_bad_belief_cell_names_file_and_line(belief_csv: Path, tmp_path: Path, capsys) -> None:
    lines = belief_csv.read_text().splitlines()
    cells = lines[2].split(",")
    cells[COLUMNS.index("belief")] = "0.5|0.5|0.5|0|0|0"
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join([lines[0], lines[1], ",".join(cells), *lines[3:]]) + "\n")
    assert main(["dataset", "stats", str(bad)]) == 2
    err = capsys.readouterr().err
    assert f"{bad}:3: belief: must be 6 probabilities" in err and "Traceback" not in err


def test_batched_engine_refuses_belief(belief_csv: Path, tmp_path: Path, capsys) -> None:
    (tmp_path / "grid.json").write_text(json.dumps(GRID))
    assert main(["study", str(belief_csv), "-o", str(tmp_path / "s"), "--grid",
                 str(tmp_path / "grid.json"), "--encoding", "belief", "--engine", "batched",
                 "--steps", "100", "--eval-every", "100", "--no-progress"]) == 2
    assert "--encoding belief needs --engine d3rlpy" in capsys.readouterr().err


@pytest.fixture(scope="module")
def belief_study(belief_csv: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("belief-study")
    (root / "grid.json").write_text(json.dumps(GRID))
    out = root / "study"
    assert main([
        "--log-level", "warning", "study", str(belief_csv), "-o", str(out), "--grid",
        str(root / "grid.json"), "--steps", "200", "--eval-every", "100", "--no-progress",
        "--algos", "DQN", "--folds", "2", "--encoding", "belief",
    ]) == 0
    return out


def test_belief_study_trains_and_exports(
    belief_study: Path, belief_csv: Path, tmp_path: Path
) -> None:
    """The study records its encoding; the exported network takes the belief observation and
    reproduces the study's V̂(s0) on the belief observations of the test games."""
    manifest = json.loads((belief_study / "manifest.json").read_text())
    assert manifest["protocol"]["encoding"] == "belief"
    # the same data as one-hot is a different study: refused in the same directory
    assert main(["study", str(belief_csv), "-o", str(belief_study), "--engine", "d3rlpy",
                 "--steps", "200", "--eval-every", "100", "--no-progress", "--algos", "DQN",
                 "--folds", "2"]) == 2
    model = tmp_path / "dqn.onnx"
    assert main(["policy", "export", str(belief_study), "--algo", "DQN", "-o", str(model)]) == 0
    side = json.loads((tmp_path / "dqn.onnx.json").read_text())
    assert side["encoding"] == "belief" and "belief" in side["inputs"]["obs"]
    assert abs(side["check"]["reproduced_v_hat"] - side["check"]["recorded_v_hat"]) < 1e-4


def _short_config(tmp_path: Path, encoding: str) -> Path:
    text = (Path(__file__).parents[2] / "config.toml").read_text()
    text = text.replace("games_per_session = 3", "games_per_session = 1")
    text = text.replace("max_plies = 64", "max_plies = 16")
    text = text.replace("[clock]", f'[state]\nencoding = "{encoding}"\n\n[clock]')
    path = tmp_path / f"short-{encoding}.toml"
    path.write_text(text)
    return path


def test_belief_policy_acts_on_the_sessions_belief(
    belief_study: Path, tmp_path: Path, capsys
) -> None:
    """In a simulated session with ``[state] encoding = "belief"`` every action is the network's
    on that step's belief observation; the simulator records its latent affect beside it; a
    one-hot config refuses the belief model."""
    model = tmp_path / "dqn.onnx"
    assert main(["policy", "export", str(belief_study), "--algo", "DQN", "-o", str(model)]) == 0
    out = tmp_path / "run"
    assert (
        main(
            [
                "--log-level",
                "warning",
                "run",
                "--config",
                str(_short_config(tmp_path, "belief")),
                "--policy",
                "onnx",
                "--policy-model",
                str(model),
                "--subjects",
                "1",
                "--seed",
                "4",
                "--out",
                str(out),
                "-q",
            ]
        )
        == 0
    )
    sess = ort.InferenceSession(str(model), providers=["CPUExecutionProvider"])
    steps, actions, latent = {}, {}, {}
    rec = evaluation.recordings_in(out)
    assert rec
    for ev in read_recording(rec[0]):
        key = (getattr(ev, "game_id", None), getattr(ev, "step", None))
        if isinstance(ev, StepStarted) and not ev.terminal:
            steps[key] = ev
        elif isinstance(ev, RobotAction):
            actions[key] = ev.action
        elif isinstance(ev, SimLatentAffect):
            latent[key] = ev
    assert steps and set(actions) == set(steps)
    assert set(steps) <= set(latent)
    for key, st in steps.items():
        x = belief.observation(spaces.GS.index(st.gs), st.belief)[None, :]
        a = int(sess.run(["action"], {"obs": x})[0][0])
        assert actions[key] == a
    # the ground truth the report scores the filter against
    tracking = evaluation.belief_tracking(rec)
    assert tracking is not None and tracking["n_decisions"] >= len(steps)
    for k in ("belief_emotion_acc", "label_emotion_acc", "belief_arousal_acc"):
        assert 0.0 <= tracking[k]["ci_low"] <= tracking[k]["value"] <= tracking[k]["ci_high"] <= 1.0
    capsys.readouterr()
    assert main(["run", "--config", str(_short_config(tmp_path, "onehot")), "--policy", "onnx",
                 "--policy-model", str(model), "--subjects", "1", "--out", str(tmp_path / "r2"),
                 "-q"]) == 2
    err = capsys.readouterr().err
    assert "trained on the belief encoding but state.encoding is onehot" in err
    assert "Traceback" not in err


def test_report_compares_the_encodings_with_cis_and_tracking(
    belief_study: Path, belief_csv: Path, tmp_path: Path, capsys
) -> None:
    """``report ONEHOT --ope --truth-subjects 1 --compare BELIEF``: both chosen policies run in
    the simulator; encodings.md sets their true values side by side with the difference's CI
    and the filter's tracking of the latent affect."""
    (tmp_path / "grid.json").write_text(json.dumps(GRID))
    onehot = tmp_path / "onehot"
    assert main(["--log-level", "warning", "study", str(belief_csv), "-o", str(onehot), "--grid",
                 str(tmp_path / "grid.json"), "--steps", "200", "--eval-every", "100",
                 "--no-progress", "--algos", "DQN", "--folds", "2"]) == 0
    out = tmp_path / "rep"
    assert main(["--log-level", "warning", "report", str(onehot), "-o", str(out), "--ope",
                 "--truth-subjects", "1", "--truth-seed", "6", "--sim-config",
                 str(_short_config(tmp_path, "onehot")), "--compare", str(belief_study)]) == 0
    cmp = json.loads((out / "encodings.json").read_text())
    (row,) = cmp["rows"]
    assert row["algorithm"] == "DQN"
    d = row["diff"]
    assert d["value"] == pytest.approx(row["belief"]["value"] - row["onehot"]["value"])
    assert d["ci_low"] <= d["value"] <= d["ci_high"]
    n = min(row["onehot"]["n_games"], row["belief"]["n_games"])
    assert row["verdict"] in (("too few games for a CI",) if n < 2 else
                              ("belief better", "one-hot better", "no significant difference"))
    assert cmp["belief_tracking"]["n_decisions"] >= 1
    md = (out / "encodings.md").read_text()
    assert "| DQN |" in md and "Belief accuracy" in md
    # the belief study's Table IV: per-step OPE, its truth from belief-observing runs
    ope_json = json.loads((out / "compare" / "ope.json").read_text())
    assert ope_json["encoding"] == "belief" and "belief_tracking" in ope_json
    assert ope_json["rows"][0]["true_value"]["n_games"] >= 1
    assert main(["report", str(onehot), "--compare", str(belief_study)]) == 2
    assert "--compare needs --ope --truth-subjects" in capsys.readouterr().err


def test_compare_encodings_verdicts() -> None:
    def summary(encoding: str, returns: list[float]) -> dict:
        tv = {"value": float(np.mean(returns)), "ci_low": 0.0, "ci_high": 0.0,
              "n_games": len(returns), "returns": returns}
        return {"encoding": encoding, "rows": [{"algorithm": "DQN", "true_value": tv}]}

    low, high = [0.1, 0.2, 0.3, 0.1], [0.9, 1.0, 0.8, 0.95]
    (row,) = evaluation.compare_encodings(summary("onehot", low), summary("belief", high))["rows"]
    assert row["verdict"] == "belief better" and row["diff"]["value"] == pytest.approx(0.7375)
    assert 0 < row["diff"]["ci_low"] <= 0.7375 <= row["diff"]["ci_high"]
    # the order of the arguments does not matter: belief − one-hot either way
    (again,) = evaluation.compare_encodings(summary("belief", high), summary("onehot", low))["rows"]
    assert again["diff"] == row["diff"]
    (worse,) = evaluation.compare_encodings(summary("onehot", high), summary("belief", low))["rows"]
    assert worse["verdict"] == "one-hot better"
    (same,) = evaluation.compare_encodings(summary("onehot", low), summary("belief", low[::-1]))[
        "rows"
    ]
    assert same["verdict"] == "no significant difference"
    (one,) = evaluation.compare_encodings(summary("onehot", low), summary("belief", [0.9]))["rows"]
    assert one["verdict"] == "too few games for a CI"
    with pytest.raises(UserInputError, match="one one-hot and one belief"):
        evaluation.compare_encodings(summary("onehot", low), summary("onehot", high))
