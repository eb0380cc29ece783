"""The batched engine inside the study: `emobot study --engine batched`, records, report, export."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from emobot import spaces
from emobot.cli import main
from emobot.learning import dataset, study
from emobot.learning.batched import BatchedEngine
from emobot.learning.batched.trainer import FUSABLE, LOSS_NAMES, MemberData, run_group
from emobot.learning.engines import (
    ALGOS,
    HyperParams,
    Member,
    Schedule,
    get_engine,
    member_seed,
)
from emobot.learning.report import write_report

GRID = [
    {"lr": 0.01, "batch_size": 8, "layers": 1, "units": 8, "activation": "relu"},
    {"lr": 0.001, "batch_size": 16, "layers": 2, "units": 32, "activation": "tanh"},
]


@pytest.fixture(scope="module")
def batched_study(synthetic_csv: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("batched")
    grid = root / "grid.json"
    grid.write_text(json.dumps(GRID))
    out = root / "out"
    args = [
        "--log-level",
        "warning",
        "study",
        str(synthetic_csv),
        "-o",
        str(out),
        "--grid",
        str(grid),
        "--steps",
        "400",
        "--eval-every",
        "200",
        "--engine",
        "batched",
        "--no-progress",
    ]
    assert main(args) == 0
    return out


def test_study_with_the_batched_engine_stores_every_run(batched_study: Path) -> None:
    store = study.ResultsStore(batched_study)
    runs = store.runs()
    assert len(runs) == len(ALGOS) * len(GRID) * 3
    for r in runs:
        assert r["engine"] == "batched"
        assert r["seed"] == member_seed(0, r["algo"], r["config_id"], r["fold"])
        assert r["steps"] == [200, 400]
        assert set(r["losses"]) == set(LOSS_NAMES[r["algo"]])
        assert r["primary_loss"] in r["losses"]
        assert r["best"] is not None and np.isfinite(r["best"]["v_hat"])
        # one stack per algorithm, the four Q-family algorithms fused into one: all their
        # members of the study trained together
        per_algo = len(GRID) * 3
        fused = len(FUSABLE) if r["algo"] in FUSABLE else 1
        assert r["extra"]["stack_size"] == per_algo * fused


def test_report_renders_a_batched_study(batched_study: Path, tmp_path: Path) -> None:
    write_report(batched_study, tmp_path / "report")
    assert any((tmp_path / "report").rglob("*.md"))
    assert any((tmp_path / "report").rglob("*.png"))


def test_plan_hands_out_one_stack_per_algorithm_heaviest_first() -> None:
    members = study.plan_members(list(ALGOS), study.paper_grid()[:2], 3, 0)
    units = BatchedEngine(fuse=False).plan(members)
    assert units[0][0].algo == "DiscreteSAC"
    assert sorted(len(u) for u in units) == [6] * len(ALGOS)
    assert all(len({m.algo for m in u}) == 1 for u in units)


def test_plan_puts_the_q_family_in_one_unit() -> None:
    """With fusion (the default) NFQ, DQN, DoubleDQN and CQL form one unit, trained as one stack."""
    members = study.plan_members(list(ALGOS), study.paper_grid()[:2], 3, 0)
    units = get_engine("batched").plan(members)
    kinds = sorted(tuple(sorted({m.algo for m in u})) for u in units)
    assert kinds == [
        ("DQN", "DiscreteCQL", "DoubleDQN", "NFQ"),
        ("DiscreteBCQ",),
        ("DiscreteSAC",),
    ]


def test_member_streams_are_its_own(synthetic_csv: Path) -> None:
    """Non-matching mode: a member's run depends on its seed alone, not on its stack-mates."""
    ds = dataset.load(synthetic_csv)
    f = study.fold_data(ds, study.make_folds(ds, 3, 0)[1])
    hp = HyperParams(1e-2, 8, 2, 16, "relu")
    a, b = Member("DoubleDQN", hp, 1, 5), Member("DoubleDQN", hp, 1, 6)
    eng = BatchedEngine()
    res = {}
    for ms in ([a], [a, b], [b]):
        (g,) = eng.groups(ms, [MemberData(f.train, f.test_initial_states)] * len(ms), 0.99)
        out = run_group(g, 200, 100)
        for i, m in enumerate(g.members):
            res.setdefault(m.seed, []).append(out.v_hat[i])
    np.testing.assert_allclose(res[5][0], res[5][1], rtol=1e-6)
    np.testing.assert_allclose(res[6][0], res[6][1], rtol=1e-6)
    assert res[5][0] != res[6][0]


def test_train_model_exports_the_greedy_network(synthetic_csv: Path) -> None:
    """train_model (policy export) gives the network the stack trains, for every greedy rule."""
    ds = dataset.load(synthetic_csv)
    for algo in ("DQN", "DiscreteBCQ", "DiscreteSAC"):
        m = Member(algo, HyperParams(1e-3, 16, 1, 16, "tanh"), 0, 3)
        model = BatchedEngine().train_model(m, ds, 200, 0.99)
        (g,) = BatchedEngine().groups([m], [MemberData(ds, np.zeros(0, np.int64))], 0.99)
        run_group(g, 200, 200)
        values = g.values()[0, :18]
        q = model.qnet.q_table()
        greedy = model.qnet.action(spaces.all_observations())
        np.testing.assert_allclose(q[np.arange(18), greedy], values, rtol=1e-6, atol=1e-7)


def test_unknown_grouping_is_a_user_error() -> None:
    from emobot.errors import UserInputError

    with pytest.raises(UserInputError, match="grouping"):
        BatchedEngine(grouping="bogus")  # type: ignore[arg-type]


def test_cli_match_d3rlpy_reproduces_the_d3rlpy_run(synthetic_csv: Path, tmp_path: Path) -> None:
    """`--engine batched --match-d3rlpy` stores the run the d3rlpy engine stores, to rounding."""
    run_id = "DoubleDQN/lr1e-02_b8_l2_u16_relu/fold1"
    records = {}
    for name, extra in (("d3rlpy", []), ("batched", ["--match-d3rlpy"])):
        out = tmp_path / name
        args = [
            "--log-level",
            "warning",
            "study",
            str(synthetic_csv),
            "-o",
            str(out),
            "--steps",
            "400",
            "--eval-every",
            "200",
            "--engine",
            name,
            "--only",
            run_id,
            "--no-progress",
            *extra,
        ]
        assert main(args) == 0
        (records[name],) = study.ResultsStore(out).runs()
    ref, ours = records["d3rlpy"], records["batched"]
    assert ours["extra"]["match_d3rlpy"] is True and ours["seed"] == ref["seed"]
    np.testing.assert_allclose(ours["v_hat"], ref["v_hat"], rtol=1e-5)
    np.testing.assert_allclose(ours["losses"]["loss"], ref["losses"]["loss"], rtol=1e-5)
    assert ours["best"]["step"] == ref["best"]["step"]


def test_cli_match_d3rlpy_needs_the_batched_engine(synthetic_csv: Path, tmp_path: Path) -> None:
    args = [
        "study",
        str(synthetic_csv),
        "-o",
        str(tmp_path / "x"),
        "--engine",
        "d3rlpy",
        "--match-d3rlpy",
        "--no-progress",
    ]
    assert main(args) == 2


def test_plan_for_a_pool_gives_each_worker_a_balanced_set_of_stacks() -> None:
    """Small stacks: whole stacks (a split would pay a fixed cost again), the best assignment."""
    import itertools

    from emobot.learning.batched.engine import _cost, unit_cost

    members = study.plan_members(list(ALGOS), study.paper_grid()[:2], 3, 0)
    units = BatchedEngine(fuse=False).plan(members, workers=2)
    assert len(units) == 2
    assert sorted(m.run_id for u in units for m in u) == sorted(m.run_id for m in members)
    for u in units:
        by_algo: dict[str, list] = {}
        for m in u:
            by_algo.setdefault(m.algo, []).append(m)
        assert all(len(st) == 6 for st in by_algo.values())  # whole stacks
    stacks = [[m for m in members if m.algo == a] for a in ALGOS]
    best = min(
        max(sum(_cost(st) for st, b in zip(stacks, assign, strict=True) if b == w) for w in (0, 1))
        for assign in itertools.product((0, 1), repeat=len(stacks))
    )
    assert max(unit_cost(u, fuse=False) for u in units) == pytest.approx(best)


def test_plan_for_the_paper_study_on_two_workers() -> None:
    """Fused: SAC on one worker, the Q family's 576 members as one stack on the other, BCQ split.

    By the measured costs the Q family (trained one part per width) is the cheaper stack, so
    part of BCQ moves beside it (the piece pays BCQ's fixed cost again, and still shortens
    the longer worker); SAC and the family stay whole.
    """
    from emobot.learning.batched.engine import unit_cost

    members = study.plan_members(list(ALGOS), study.paper_grid(), 3, 0)
    units = get_engine("batched").plan(members, workers=2)
    assert len(units) == 2
    assert sorted(m.run_id for u in units for m in u) == sorted(m.run_id for m in members)
    family = {"NFQ", "DQN", "DoubleDQN", "DiscreteCQL"}
    kinds = [{m.algo for m in u} for u in units]
    assert {"DiscreteSAC", "DiscreteBCQ"} in kinds
    assert family | {"DiscreteBCQ"} in kinds
    for u in units:  # whole stacks of SAC and of the family
        algos = [m.algo for m in u]
        assert algos.count("DiscreteSAC") in (0, 144)
        assert sum(a in family for a in algos) in (0, 576)
    loads = [unit_cost(u) for u in units]
    assert max(loads) / min(loads) < 1.05


def test_plan_splits_a_stack_where_that_shortens_the_longest_worker() -> None:
    """A paper-size SAC stack beside a small BCQ one: part of SAC moves over, shapes spread."""
    from emobot.learning.batched.engine import unit_cost

    members = study.plan_members(["DiscreteSAC"], study.paper_grid(), 3, 0)
    members += study.plan_members(["DiscreteBCQ"], study.paper_grid()[:2], 3, 0)
    units = get_engine("batched").plan(members, workers=2)
    assert len(units) == 2
    assert sorted(m.run_id for u in units for m in u) == sorted(m.run_id for m in members)
    loads = [unit_cost(u) for u in units]
    assert max(loads) / min(loads) < 1.05
    sac = [[m for m in u if m.algo == "DiscreteSAC"] for u in units]
    assert all(sac)  # the SAC stack is split
    for piece in sac:  # each piece keeps the stack's mix of widths and depths
        assert {m.config.units for m in piece} == {8, 16, 32}
        assert {m.config.layers for m in piece} == {1, 2}


def test_plan_halves_a_lone_stack_so_that_no_worker_idles() -> None:
    members = study.plan_members(["DiscreteSAC"], study.paper_grid()[:4], 3, 0)
    units = get_engine("batched").plan(members, workers=2)
    assert sorted(len(u) for u in units) == [6, 6]


def test_training_reports_every_member_step(synthetic_csv: Path) -> None:
    data = dataset.load(synthetic_csv)
    folds = study.make_folds(data, 3, 0)
    fdata = {f.index: study.fold_data(data, f) for f in folds}
    members = study.plan_members(["DQN", "DiscreteSAC"], study.paper_grid()[:2], 3, 0)
    calls: list[int] = []
    stacks: list[list[str]] = []
    res = get_engine("batched").train(
        members,
        fdata,
        Schedule(100, 50),
        progress=calls.append,
        on_results=lambda rs: stacks.append([r.member.algo for r in rs]),
    )
    assert sum(calls) == len(members) * 100
    assert len(calls) > 2  # during training, not once at the end
    # results arrive per stack, the heaviest (SAC) first, and are also returned
    assert [set(s) for s in stacks] == [{"DiscreteSAC"}, {"DQN"}]
    assert sorted(r.member.run_id for r in res) == sorted(m.run_id for m in members)


@pytest.mark.parametrize("workers", [1, 2])
def test_progress_bar_counts_training_steps_of_all_members(
    workers: int, synthetic_csv: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = dataset.load(synthetic_csv)
    hps = [HyperParams.from_json(g) for g in GRID]
    stored: list[str] = []
    study.run_study(
        data,
        tmp_path / "out",
        algos=["DQN", "NFQ"],
        grid=hps,
        schedule=Schedule(200, 100),
        workers=workers,
        progress=True,
        on_result=lambda rec: stored.append(rec["run_id"]),
    )
    err = capsys.readouterr().err
    n = 2 * len(hps) * 3
    assert len(stored) == n
    # tqdm's last frame: every member-step done, and every run stored
    assert f"{n * 200 / 1000:.2f}k/{n * 200 / 1000:.2f}k" in err
    assert f"runs {n}/{n}" in err
    frames = [f for f in err.replace("\r", "\n").split("\n") if "step" in f]
    assert len(frames) >= 2


def _cuda_available() -> bool:
    import torch

    return bool(torch.cuda.is_available())


@pytest.mark.skipif(not _cuda_available(), reason="no CUDA device on this machine")
def test_cuda_runs_the_same_stacks_as_the_cpu(synthetic_csv: Path) -> None:
    data = dataset.load(synthetic_csv)
    folds = study.make_folds(data, 3, 0)
    fdata = {f.index: study.fold_data(data, f) for f in folds}
    members = study.plan_members(list(ALGOS), [HyperParams.from_json(g) for g in GRID], 3, 0)
    sched = Schedule(200, 100)
    cpu = BatchedEngine(device="cpu").train(members, fdata, sched)
    gpu = BatchedEngine(device="cuda").train(members, fdata, sched)
    for a, b in zip(cpu, gpu, strict=True):
        assert a.member == b.member
        np.testing.assert_allclose(b.v_hat, a.v_hat, rtol=1e-3, atol=1e-4)


def test_device_is_checked_before_any_work(synthetic_csv: Path, tmp_path: Path) -> None:
    base = ["study", str(synthetic_csv), "-o", str(tmp_path / "o"), "--no-progress"]
    assert main([*base, "--device", "tpu"]) == 2
    assert main([*base, "--device", "cuda", "--engine", "d3rlpy"]) == 2
    if not _cuda_available():
        assert main([*base, "--device", "cuda", "--algos", "DQN", "--steps", "200"]) == 2
    assert not list((tmp_path / "o").glob("runs/*/*/*.json"))
