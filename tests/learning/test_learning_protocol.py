"""The study's protocol on hand-computed data: folds, ground truth, scoring, Tables II/III."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from emobot.errors import UserInputError
from emobot.events import Transition
from emobot.learning import dataset, report, study
from emobot.learning.engines import HyperParams, Member, MemberResult, Schedule, member_seed
from emobot.learning.synthetic import synthetic_dataset


def _ep(subject: str, game: int, rewards: list[float]) -> list[Transition]:
    return [
        Transition(
            t_ns=0,
            source="t",
            event_id=f"{subject}{game}{i}",
            subject=subject,
            game_id=game,
            step=i,
            state=0,
            action=0,
            reward=r,
            next_state=0,
            terminal=i == len(rewards) - 1,
            behaviour_prob=1 / 9,
            level=0,
            game_score=0,
            fe_score=0,
            n_scr=0,
        )
        for i, r in enumerate(rewards)
    ]


def test_ground_truth_is_the_mean_discounted_return_of_the_games() -> None:
    """Games [1, 0, -1] and [0.5]: (1 + 0 - 0.99² + 0.5) / 2 = 0.25995."""
    ds = dataset.from_transitions(_ep("A", 0, [1.0, 0.0, -1.0]) + _ep("B", 0, [0.5]))
    assert study.ground_truth(ds, 0.99) == pytest.approx((1 - 0.9801 + 0.5) / 2)
    assert study.ground_truth(ds, 0.5) == pytest.approx((1 - 0.25 + 0.5) / 2)


def test_best_step_is_the_lowest_squared_error_earliest_on_ties() -> None:
    """Scored at min (V̂ - truth)²; NaN/inf never win; all non-finite → no score."""
    assert study.best_index([3.0, 0.3, 0.2, float("nan")], 0.26) == 1
    assert study.best_index([0.5, 0.0, 0.5], 0.25) == 0
    assert study.best_index([float("inf"), -5.0], 0.0) == 1
    assert study.best_index([float("nan")], 0.0) is None


def test_run_record_scores_a_run_on_its_fold() -> None:
    """The stored record names the scored step, V̂ and errors, and keeps every curve."""
    hp = HyperParams(1e-2, 8, 1, 8, "relu")
    fold = study.Fold(0, ["A"], ["B"], ground_truth=-1.0, n_test_episodes=2)
    res = MemberResult(
        Member("DQN", hp, 0, 7),
        [200, 400, 600],
        [0.0, -1.2, -0.5],
        {"loss": [1.0, 0.5, 0.25]},
        1.0,
        "d3rlpy",
    )
    rec = study.run_record(res, fold, Schedule(600, 200))
    assert rec["best"] == {
        "index": 1,
        "step": 400,
        "v_hat": -1.2,
        "sq_error": pytest.approx(0.04),
        "abs_error": pytest.approx(0.2),
    }
    assert (
        rec["seed"] == 7
        and rec["primary_loss"] == "loss"
        and rec["run_id"] == "DQN/lr1e-02_b8_l1_u8_relu/fold0"
    )


def test_folds_are_subject_disjoint_seeded_and_cover_everyone() -> None:
    """StratifiedGroupKFold(3): every subject is tested exactly once; the seed fixes the split."""
    ds = synthetic_dataset(n_subjects=7, games_per_subject=2, seed=2)
    folds = study.make_folds(ds, 3, seed=4)
    assert len(folds) == 3
    tested = [s for f in folds for s in f.test_subjects]
    assert sorted(tested) == ds.subjects
    for f in folds:
        assert not set(f.train_subjects) & set(f.test_subjects)
        assert f.ground_truth == pytest.approx(study.ground_truth(ds.subset(f.test_subjects)))
    assert study.make_folds(ds, 3, seed=4) == folds
    with pytest.raises(UserInputError, match="2 subjects cannot make 3"):
        study.make_folds(ds.subset(ds.subjects[:2]), 3)


def test_paper_grid_and_grid_files(tmp_path: Path) -> None:
    """48 distinct points; a grid file may be axes or a list; mistakes name the file."""
    grid = study.paper_grid()
    assert len(grid) == 48 and len({g.id for g in grid}) == 48
    axes = tmp_path / "axes.json"
    axes.write_text(json.dumps({**study.PAPER_GRID_AXES, "units": [8]}))
    assert len(study.load_grid(axes)) == 16
    bad = tmp_path / "bad.json"
    bad.write_text(
        json.dumps([{"lr": 0.1, "batch_size": 8, "layers": 1, "units": 8, "activation": "gelu"}])
    )
    with pytest.raises(UserInputError, match=r"bad\.json.*activation"):
        study.load_grid(bad)


def test_member_seeds_are_stable_and_distinct() -> None:
    """Per-run seeds depend only on (study seed, algo, config, fold): a subset keeps its seeds."""
    a = member_seed(0, "DQN", "x", 0)
    assert a == member_seed(0, "DQN", "x", 0) and 0 <= a < 2**31
    assert len({member_seed(0, al, "x", k) for al in ("DQN", "NFQ") for k in range(3)}) == 6


def test_tables_aggregate_folds_then_configs() -> None:
    """Table II: stats over fold-averaged V̂; Table III: the lowest |mean V̂ - mean truth|."""
    runs = []
    for cid, vs in (("c1", [1.0, 3.0]), ("c2", [0.0, 0.4]), ("c3", [5.0, None])):
        for k, v in enumerate(vs):
            runs.append(
                {
                    "algo": "DQN",
                    "config_id": cid,
                    "config": {
                        "lr": 0.01,
                        "batch_size": 8,
                        "layers": 1,
                        "units": 8,
                        "activation": "relu",
                    },
                    "fold": k,
                    "run_id": f"DQN/{cid}/fold{k}",
                    "ground_truth": [0.0, 1.0][k],
                    "best": None if v is None else {"v_hat": v},
                }
            )
    scores, diverged = report.config_scores(runs, n_folds=2)
    assert diverged == ["DQN/c3/fold1"]
    by = {s.config_id: s for s in scores}
    assert by["c1"].v_hat == 2.0 and by["c2"].v_hat == pytest.approx(0.2) and by["c3"].v_hat == 5.0
    (t2,) = report.table2(scores)
    assert t2["algorithm"] == "DQN" and t2["mean"] == pytest.approx((2 + 0.2 + 5) / 3)
    assert t2["std"] == pytest.approx(np.std([2, 0.2, 5], ddof=1)) and (t2["min"], t2["max"]) == (
        0.2,
        5.0,
    )
    (t3,) = report.table3(scores)
    # truths: c1, c2 average 0.5; c3 only its fold 0 (truth 0.0) → errors 1.5, 0.3, 5.0
    assert t3["config_id"] == "c2" and t3["error"] == pytest.approx(0.3)
    assert "| DQN | 0.01 | 8 | 1 | 8 | ReLU | 0.30 |" in report.to_markdown([t3], report._T3)


def test_batched_initial_value_equals_d3rlpy_evaluator() -> None:
    """Our one-batch V̂(s0) is d3rlpy's InitialStateValueEstimationEvaluator, every greedy rule."""
    from emobot.learning._d3rlpy import import_d3rlpy
    from emobot.learning.engines.d3rlpy_engine import InitialValueEvaluator, make_config

    d3rlpy = import_d3rlpy()
    ds = synthetic_dataset(n_subjects=3, games_per_subject=2, seed=8)
    buf = dataset.replay_buffer(dataset.d3rlpy_episodes(ds))
    ours = InitialValueEvaluator(study.initial_states(ds))
    theirs = d3rlpy.metrics.InitialStateValueEstimationEvaluator()
    for algo in ("DQN", "DiscreteSAC", "DiscreteBCQ"):
        d3rlpy.seed(1)
        a = make_config(algo, HyperParams(1e-2, 8, 1, 8, "tanh")).create(device="cpu:0")
        a.build_with_dataset(buf)
        for _ in range(20):
            a.update(buf.sample_transition_batch(8))
        assert ours(a, buf) == pytest.approx(theirs(a, buf), rel=1e-6, abs=1e-7)
