"""Table IV end to end: a reduced study, OPE of the chosen policies, their simulator truth."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from emobot.cli import main
from emobot.learning import evaluation

GRID = [{"lr": 0.001, "batch_size": 16, "layers": 1, "units": 16, "activation": "relu"}]


@pytest.fixture(scope="module")
def small_study(synthetic_csv: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("ope-study")
    (root / "grid.json").write_text(json.dumps(GRID))
    out = root / "study"
    assert main([
        "--log-level", "warning", "study", str(synthetic_csv), "-o", str(out), "--grid",
        str(root / "grid.json"), "--steps", "400", "--eval-every", "200", "--no-progress",
        "--algos", "DQN,CQL,BCQ",
    ]) == 0
    return out


def test_report_ope_writes_table4_with_cis(small_study: Path, capsys) -> None:
    assert main(["--log-level", "warning", "report", str(small_study), "--ope"]) == 0
    text = capsys.readouterr().out
    assert "Table IV" in text
    rep = small_study / "report"
    for name in ("table4.md", "table4.csv", "table4.tex", "ope.json"):
        assert (rep / name).stat().st_size > 0
    summary = json.loads((rep / "ope.json").read_text())
    assert {r["algorithm"] for r in summary["rows"]} == {"DQN", "CQL", "BCQ"}
    for r in summary["rows"]:
        for k in ("fqe", "pdwis", "wdr"):
            assert r[k]["ci_low"] <= r[k]["value"] <= r[k]["ci_high"]
        assert 0 <= r["ess"] <= r["n_test_games"] and len(r["greedy"]) == 18


def _short_sim_config(tmp_path: Path) -> Path:
    """The default simulator, cut to one short game per subject (the test pays for two runs)."""
    text = (Path(__file__).parents[2] / "config.toml").read_text()
    text = text.replace("games_per_session = 3", "games_per_session = 1")
    text = text.replace("max_plies = 64", "max_plies = 16")
    assert "games_per_session = 1" in text and "max_plies = 16" in text
    path = tmp_path / "short.toml"
    path.write_text(text)
    return path


def test_ground_truth_by_simulation_is_reproducible_by_seed(
    small_study: Path, tmp_path: Path
) -> None:
    """The simulator's true value of a policy: same seed, same number; the table gains it."""
    cfg = _short_sim_config(tmp_path)
    summary = evaluation.evaluate_study(
        small_study, algos=["DQN"], truth_subjects=1, truth_seed=5, workdir=tmp_path / "a",
        n_boot=50, sim_config=cfg,
    )
    again = evaluation.simulate_policy(
        tmp_path / "a" / "DQN.onnx", subjects=1, seed=5, gamma=0.99, workdir=tmp_path / "b",
        config=cfg,
    )
    truth = summary["rows"][0]["true_value"]
    assert truth["value"] == pytest.approx(again.value, abs=1e-12)
    assert truth["n_games"] >= 1
    paths = evaluation.write_table4(summary, tmp_path / "rep")
    assert (tmp_path / "rep" / "ope_vs_truth.png") in paths
    assert "True value" in (tmp_path / "rep" / "table4.md").read_text()
    crit = {c["criterion"]: c for c in summary["criteria"]}
    assert crit["fqe"]["regret"] == 0.0  # one policy: whatever is selected is the best


def test_spearman() -> None:
    assert evaluation.spearman([1, 2, 3], [10, 20, 30]) == pytest.approx(1.0)
    assert evaluation.spearman([1, 2, 3], [3, 2, 1]) == pytest.approx(-1.0)
    assert evaluation.spearman([1, 2], [1, 2]) is None
    assert evaluation.spearman([1, 1, 1], [1, 2, 3]) is None


def test_ope_user_mistakes(tmp_path: Path, small_study: Path, capsys) -> None:
    assert main(["report", str(tmp_path), "--ope"]) == 2
    assert main(["report", str(small_study), "--ope", "--truth-subjects", "-1"]) == 2
    assert (
        main(["report", str(small_study), "--ope", "--sim-config", str(tmp_path / "no.toml")]) == 2
    )
