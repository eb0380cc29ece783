"""Which of the paper's conclusions hold across seeds and simulator datasets (issue 18)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from emobot.cli import main
from emobot.learning import conclusions

GRID = [
    {"lr": 0.01, "batch_size": 8, "layers": 1, "units": 8, "activation": "relu"},
    {"lr": 0.001, "batch_size": 16, "layers": 1, "units": 16, "activation": "tanh"},
]


def _algos(**kv: tuple[float, float]) -> dict[str, dict[str, float]]:
    return {a: {"n_configs": 2, "mean_abs_error": e, "std": s} for a, (e, s) in kv.items()}


def test_each_conclusion_on_known_numbers() -> None:
    paper_like = _algos(NFQ=(30.0, 51.5), DDQN=(0.5, 0.10), BCQ=(0.6, 0.14), CQL=(0.2, 0.3),
                        DQN=(1.0, 0.9))
    c = conclusions.evaluate_unit(paper_like)
    assert (
        c["cql_closest"]["holds"] and c["nfq_diverges"]["holds"] and c["ddqn_bcq_robust"]["holds"]
    )
    flipped = _algos(NFQ=(0.1, 0.05), DDQN=(0.5, 0.5), BCQ=(0.6, 0.14), CQL=(0.2, 9.0))
    c = conclusions.evaluate_unit(flipped)
    assert c["cql_closest"]["holds"] is False and c["cql_closest"]["closest"] == "NFQ"
    assert c["nfq_diverges"]["holds"] is False and c["nfq_diverges"]["highest_std"] == "CQL"
    assert c["ddqn_bcq_robust"]["holds"] is False
    assert c["ddqn_bcq_robust"]["lowest_two_std"] == ["NFQ", "BCQ"]
    c = conclusions.evaluate_unit(_algos(DDQN=(0.5, 0.1), BCQ=(0.6, 0.2)))
    assert c["cql_closest"]["holds"] is None and c["nfq_diverges"]["holds"] is None
    one = {a: {**v, "n_configs": 1} for a, v in paper_like.items()}
    assert conclusions.evaluate_unit(one)["nfq_diverges"]["holds"] is None


def _short_sim(tmp_path: Path) -> Path:
    text = (Path(__file__).parents[2] / "config.toml").read_text()
    for old, new in (("games_per_session = 3", "games_per_session = 1"),
                     ("max_plies = 64", "max_plies = 16")):
        assert old in text
        text = text.replace(old, new)
    path = tmp_path / "short.toml"
    path.write_text(text)
    return path


def test_conclusions_over_two_simulator_datasets_and_two_seeds(tmp_path: Path, capsys) -> None:
    """2 simulator seeds × --seeds 2 = 4 units; the section counts each conclusion over them and
    agrees with the per-unit numbers; a rerun reuses the datasets and the finished studies."""
    (tmp_path / "grid.json").write_text(json.dumps(GRID))
    out = tmp_path / "out"
    args = ["--log-level", "warning", "conclusions", "-o", str(out), "--sim-seeds", "3,4",
            "--sim-config", str(_short_sim(tmp_path)), "--subjects", "3", "--grid",
            str(tmp_path / "grid.json"), "--steps", "200", "--eval-every", "100", "--seeds", "2"]
    assert main(args) == 0
    result = json.loads((out / "conclusions.json").read_text())
    assert len(result["units"]) == 4
    assert {(Path(u["study"]).name, u["seed_index"]) for u in result["units"]} == {
        ("c0-seed3", 0), ("c0-seed3", 1), ("c0-seed4", 0), ("c0-seed4", 1)}
    for s in result["summary"]:
        verdicts = [u["conclusions"][s["conclusion"]]["holds"] for u in result["units"]]
        assert s["tested"] == 4 and s["holds"] == sum(bool(v) for v in verdicts)
    for u in result["units"]:
        errs = {a: v["mean_abs_error"] for a, v in u["algorithms"].items()}
        assert set(errs) == {"NFQ", "DDQN", "BCQ", "CQL"}
        assert u["conclusions"]["cql_closest"]["holds"] == (min(errs, key=errs.get) == "CQL")
    md = (out / "conclusions.md").read_text()
    assert "## Conclusions across seeds and datasets" in md
    cell = conclusions.CONCLUSIONS[0][1].replace("|", "\\|")
    assert f"| {cell} | {result['summary'][0]['holds']} of 4 |" in md
    # the two seeds' datasets differ; the study of each is resumable (nothing rerun)
    csvs = sorted((out / "data").glob("*/transitions.csv"))
    assert len(csvs) == 2 and csvs[0].read_bytes() != csvs[1].read_bytes()
    before = {p: p.stat().st_mtime_ns for p in (out / "studies").rglob("fold*.json")}
    assert main(args) == 0
    assert {p: p.stat().st_mtime_ns for p in (out / "studies").rglob("fold*.json")} == before
    # one study alone: its seed repetitions are the units
    capsys.readouterr()
    study = out / "studies" / "c0-seed3"
    assert main(["report", str(study), "--conclusions", "-o", str(tmp_path / "rep")]) == 0
    one = json.loads((tmp_path / "rep" / "conclusions.json").read_text())
    assert len(one["units"]) == 2


@pytest.mark.parametrize("argv, message", [
    (["conclusions", "-o", "{tmp}/o"], "either --studies"),
    (["conclusions", "-o", "{tmp}/o", "--sim-seeds", "1,x"], "not a list of integers"),
    (["conclusions", "-o", "{tmp}/o", "--studies", "{tmp}"], "not a study"),
    (["conclusions", "-o", "{tmp}/o", "--sim-seeds", "1", "--sim-config", "{tmp}/none.toml"],
     "no such file"),
])
def test_conclusions_user_mistakes(argv: list[str], message: str, tmp_path: Path, capsys) -> None:
    assert main([a.format(tmp=tmp_path) for a in argv]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
