"""The batched engine against d3rlpy 2.8.1, run for run, and the exactness of its padding.

Seed-for-seed mode: each member is trained by d3rlpy ``fit()`` (the reference engine's own
``_fit``) and by the batched engine inside a stack of members of other shapes; after a few
hundred steps their Q tables over the 18 states, their V̂(s0) curves and their losses must
agree to float32 rounding (1e-4 relative to |Q| is the bar; we see ~1e-6).
"""

from __future__ import annotations

import numpy as np
import pytest

from emobot import spaces
from emobot.events import Transition
from emobot.learning import study
from emobot.learning.batched import trainer
from emobot.learning.batched.engine import BatchedEngine, to_qnet
from emobot.learning.batched.net import WidthStack, part_widths
from emobot.learning.batched.trainer import FUSED, LOSS_NAMES, MemberData, run_group
from emobot.learning.dataset import TransitionsDataset, from_transitions
from emobot.learning.engines import ALGOS, HyperParams, Member, member_seed

STEPS = 200
EVAL_EVERY = 100
REL_TOL = 1e-4
#: |Q| beyond the largest return a reward in [-1, 1] allows (1/(1-gamma) = 100): a diverging run,
#: where float32 rounding differences grow chaotically (NFQ at lr 1e-2 does this).
DIVERGED = 100.0

#: Mixed shapes in one stack: both activations, depths, learning rates and batch sizes, and
#: every width.
CONFIGS = [
    HyperParams(1e-2, 8, 2, 16, "relu"),
    HyperParams(1e-3, 16, 1, 8, "tanh"),
    HyperParams(1e-3, 8, 2, 32, "tanh"),
]


def make_dataset(n_subjects: int = 6, games: int = 3, seed: int = 11) -> TransitionsDataset:
    """Games over the 18 one-hot states and 9 actions: random walks, rewards in [-1, 1]."""
    rng = np.random.default_rng(seed)
    out = []
    for si in range(n_subjects):
        for game in range(games):
            n = int(rng.integers(3, 8))
            state = int(rng.integers(spaces.N_STATES))
            for step in range(n):
                nxt = int(rng.integers(spaces.N_STATES))
                out.append(
                    Transition(
                        t_ns=0,
                        source="test",
                        event_id=f"{si}:{game}:{step}",
                        subject=f"P{si:02d}",
                        game_id=game,
                        step=step,
                        state=state,
                        action=int(rng.integers(spaces.N_ACTIONS)),
                        reward=float(np.round(rng.uniform(-1, 1), 3)),
                        next_state=nxt,
                        terminal=step == n - 1,
                        behaviour_prob=1 / 9,
                        level=3,
                        game_score=0,
                        fe_score=0,
                        n_scr=0,
                    )
                )
                state = nxt
    return from_transitions(out, sources=["test"])


@pytest.fixture(scope="module")
def folds() -> dict[int, study.FoldData]:
    ds = make_dataset()
    return {f.index: study.fold_data(ds, f) for f in study.make_folds(ds, 3, seed=0)}


def _members(algo: str) -> list[Member]:
    return [
        Member(algo, hp, k % 3, member_seed(7, algo, hp.id, k % 3)) for k, hp in enumerate(CONFIGS)
    ]


def _compare_with_d3rlpy(members: list[Member], folds: dict[int, study.FoldData]) -> str:
    """Train ``members`` as one stack (seed for seed) and each with d3rlpy; assert they agree.

    Returns the stack's ``algo``.
    """
    from emobot.learning.engines.d3rlpy_engine import D3rlpyEngine, InitialValueEvaluator
    from emobot.learning.engines.d3rlpy_engine import to_qnet as d3rlpy_qnet

    eng = BatchedEngine(match_d3rlpy=True)
    data = [MemberData(folds[m.fold].train, folds[m.fold].test_initial_states) for m in members]
    (group,) = eng.groups(members, data, 0.99)
    res = run_group(group, STEPS, EVAL_EVERY)
    reference = D3rlpyEngine()
    compared, diverged = [], []
    for i, m in enumerate(group.members):
        algo = m.algo
        fold = folds[m.fold]
        ev = {"v_hat": InitialValueEvaluator(fold.test_initial_states)}
        d_algo, history = reference._fit(m, fold.train, STEPS, EVAL_EVERY, 0.99, ev)
        q_ref = d3rlpy_qnet(algo, d_algo, m.config.activation).q_table()
        q_ours = to_qnet(m, group.export(i)).q_table()
        scale = max(1.0, float(np.abs(q_ref).max()))
        v_ref = np.array([h[1]["v_hat"] for h in history])
        if scale > DIVERGED:
            # chaotic: rounding differences grow without bound; the curves still start together
            diverged.append((m.run_id, scale))
            assert abs(res.v_hat[i][0] - v_ref[0]) <= REL_TOL * max(1.0, abs(v_ref[0])), m.run_id
            continue
        rel = float(np.abs(q_ref - q_ours).max()) / scale
        assert rel <= REL_TOL, f"{m.run_id}: max|dQ|/|Q| = {rel:.2e}"
        np.testing.assert_allclose(res.v_hat[i], v_ref, rtol=0, atol=REL_TOL * scale)
        ref_losses = {k for k in history[0][1] if k != "v_hat" and not k.startswith("time_")}
        assert ref_losses == set(LOSS_NAMES[algo]) == set(res.losses[i])
        for k in ref_losses:
            np.testing.assert_allclose(
                res.losses[i][k], [h[1][k] for h in history], rtol=REL_TOL, atol=1e-6
            )
        compared.append(m)
    # only NFQ diverges in this set-up (its lr=1e-2 member); the others are all compared
    assert all(r.startswith("NFQ/") for r, _ in diverged), diverged
    assert len(diverged) <= sum(m.algo == "NFQ" for m in members) // 3, diverged
    return group.algo


@pytest.mark.timeout(900)  # a hang guard, generous for a loaded machine
@pytest.mark.parametrize("algo", ALGOS)
def test_seed_for_seed_equals_d3rlpy(algo: str, folds: dict[int, study.FoldData]) -> None:
    assert _compare_with_d3rlpy(_members(algo), folds) == algo


@pytest.mark.timeout(900)
def test_fused_q_family_stack_equals_d3rlpy(folds: dict[int, study.FoldData]) -> None:
    """NFQ, DQN, DoubleDQN and DiscreteCQL in one stack: each member still equals its d3rlpy run."""
    members = [m for algo in ("NFQ", "DQN", "DoubleDQN", "DiscreteCQL") for m in _members(algo)]
    assert _compare_with_d3rlpy(members, folds) == FUSED


def test_fused_stack_equals_one_stack_per_algorithm(folds: dict[int, study.FoldData]) -> None:
    """Fusing the Q-family stacks changes no member's numbers (own streams, fused Adam)."""
    members = [
        Member(algo, hp, k % 3, member_seed(3, algo, hp.id, k % 3))
        for algo in ("NFQ", "DQN", "DoubleDQN", "DiscreteCQL")
        for k, hp in enumerate(study.paper_grid()[1::7])
    ]
    data = [MemberData(folds[m.fold].train, folds[m.fold].test_initial_states) for m in members]
    (fused,) = BatchedEngine(fuse=True).groups(members, data, 0.99)
    apart = BatchedEngine(fuse=False).groups(members, data, 0.99)
    assert fused.algo == FUSED and len(apart) == 4
    got = run_group(fused, 300, 100)
    by_run = {m.run_id: (got.v_hat[i], got.losses[i]) for i, m in enumerate(fused.members)}
    for g in apart:
        ref = run_group(g, 300, 100)
        for i, m in enumerate(g.members):
            v, losses = by_run[m.run_id]
            np.testing.assert_allclose(v, ref.v_hat[i], rtol=1e-5, atol=1e-6)
            assert set(losses) == set(LOSS_NAMES[m.algo])
            for k in losses:
                np.testing.assert_allclose(losses[k], ref.losses[i][k], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("algo", ["DQN", "DiscreteBCQ", "DiscreteSAC"])
def test_padding_is_exact(algo: str, folds: dict[int, study.FoldData]) -> None:
    """A member alone (no padding) equals itself in a stack of other widths, depths, activations."""
    grid = study.paper_grid()
    others = [
        Member(algo, hp, k % 3, member_seed(1, algo, hp.id, k % 3))
        for k, hp in enumerate(grid[::3])
    ]
    eng = BatchedEngine(match_d3rlpy=False)

    def data(ms: list[Member]) -> list[MemberData]:
        return [MemberData(folds[m.fold].train, folds[m.fold].test_initial_states) for m in ms]

    (stack,) = eng.groups(others, data(others), 0.99)
    run_group(stack, 150, 150)
    tables = {m.run_id: to_qnet(m, stack.export(i)).q_table() for i, m in enumerate(stack.members)}
    for m in others[::5]:
        (alone,) = eng.groups([m], data([m]), 0.99)
        run_group(alone, 150, 150)
        q_alone = to_qnet(m, alone.export(0)).q_table()
        np.testing.assert_allclose(
            tables[m.run_id], q_alone, rtol=2e-6, atol=2e-6 * np.abs(q_alone).max()
        )


@pytest.mark.timeout(900)
@pytest.mark.parametrize(
    "algos", [("NFQ", "DQN", "DoubleDQN", "DiscreteCQL"), ("DiscreteBCQ",), ("DiscreteSAC",)]
)
def test_width_parts_equal_d3rlpy(
    algos: tuple[str, ...], folds: dict[int, study.FoldData], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Stacks trained one part per width (as the large Q-family stack is): still d3rlpy's runs."""
    monkeypatch.setattr(trainer, "SPLIT_WIDTHS_MIN_MEMBERS", 1)
    members = [m for algo in algos for m in _members(algo)]
    (g,) = BatchedEngine(match_d3rlpy=False).groups(
        members,
        [MemberData(folds[m.fold].train, folds[m.fold].test_initial_states) for m in members],
        0.99,
    )
    assert (
        g.widths is None
        and len(g.impl.net.parts if hasattr(g.impl, "net") else g.impl.critic.parts) == 3
    )
    assert _compare_with_d3rlpy(members, folds) == (FUSED if len(algos) > 1 else algos[0])


@pytest.mark.parametrize("algo", ["DQN", "DiscreteSAC"])
def test_width_parts_equal_padded_stack(
    algo: str, folds: dict[int, study.FoldData], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The same members in one padded stack and in one part per width: the same numbers to
    float32 rounding (the matmuls differ only in shape)."""
    grid = study.paper_grid()
    members = [
        Member(algo, hp, k % 3, member_seed(2, algo, hp.id, k % 3))
        for k, hp in enumerate(grid[::4])
    ]
    data = [MemberData(folds[m.fold].train, folds[m.fold].test_initial_states) for m in members]
    eng = BatchedEngine(match_d3rlpy=False)
    (padded,) = eng.groups(members, data, 0.99)
    monkeypatch.setattr(trainer, "SPLIT_WIDTHS_MIN_MEMBERS", 1)
    (parts,) = eng.groups(members, data, 0.99)
    assert padded.widths is not None and parts.widths is None
    a, b = run_group(padded, 150, 50), run_group(parts, 150, 50)
    by_run = {m.run_id: i for i, m in enumerate(parts.members)}
    for i, m in enumerate(padded.members):
        j = by_run[m.run_id]
        np.testing.assert_allclose(a.v_hat[i], b.v_hat[j], rtol=2e-6, atol=2e-6)
        q_pad = to_qnet(m, padded.export(i)).q_table()
        q_parts = to_qnet(m, parts.export(j)).q_table()
        np.testing.assert_allclose(q_parts, q_pad, rtol=2e-6, atol=2e-6 * np.abs(q_pad).max())


def test_part_widths_and_contiguous_parts() -> None:
    units = np.array([8, 16, 32, 8])
    assert part_widths(units, None).tolist() == [8, 16, 32, 8]
    assert part_widths(units, (16, 32)).tolist() == [16, 16, 32, 16]
    assert part_widths(units, (1 << 30,)).tolist() == [1 << 30] * 4
    with pytest.raises(ValueError, match="one contiguous run"):
        WidthStack(units, [1, 1, 1, 1], [True] * 4)
    ws = WidthStack([8, 8, 32], [1, 2, 1], [True, False, True])
    assert [(a, b) for a, b, _, _ in ws.parts] == [(0, 2), (2, 3)]
    # no padding across parts: every element is a real parameter
    assert bool(ws.real_mask().all())
    assert ws.size == sum(p.size for *_, p in ws.parts)


@pytest.mark.parametrize("match_d3rlpy", [False, True])
def test_padded_weights_stay_exactly_zero(
    match_d3rlpy: bool, folds: dict[int, study.FoldData]
) -> None:
    """In a padded stack (widths 8/16/32 in one), every padding element starts at 0, gets a
    gradient of exactly 0 and is still exactly 0 after training (either Adam form)."""
    members = [
        Member(algo, hp, k % 3, member_seed(4, algo, hp.id, k % 3))
        for algo in ("DiscreteBCQ", "DiscreteSAC")
        for k, hp in enumerate(study.paper_grid()[::5])
    ]
    data = [MemberData(folds[m.fold].train, folds[m.fold].test_initial_states) for m in members]
    for g in BatchedEngine(match_d3rlpy=match_d3rlpy).groups(members, data, 0.99):
        assert g.widths is not None and len({m.config.units for m in g.members}) == 3
        nets = (
            [
                (g.impl.critic, g.impl.theta_c, g.impl.grad_c),
                (g.impl.policy, g.impl.theta_p, g.impl.grad_p),
            ]
            if g.algo == "DiscreteSAC"
            else [(g.impl.net, g.impl.theta, g.impl.grad)]
        )
        pads = [~net.real_mask() for net, _, _ in nets]
        assert all(int(p.sum()) > 0 for p in pads)
        assert all(bool((theta[p] == 0).all()) for (_, theta, _), p in zip(nets, pads, strict=True))
        run_group(g, 60, 30)
        for (_, theta, grad), p in zip(nets, pads, strict=True):
            assert bool((grad[p] == 0).all())  # the last step's gradient
            assert bool((theta[p] == 0).all())
            assert bool((theta[~p] != 0).any())
