"""Off-policy estimators on a small MDP whose value under the target policy is known exactly."""

from __future__ import annotations

import numpy as np
import pytest

from emobot.learning.ope import (
    LoggedEpisodes,
    evaluate,
    fqe,
    greedy_matrix,
    importance_weights,
    pdwis,
    wdr,
)

GAMMA = 0.9


def _mdp_rollouts(n: int, seed: int, target: np.ndarray) -> tuple[LoggedEpisodes, float]:
    """A 2-state MDP inside the 18-state space, uniform behaviour over 9 actions.

    From state 0 action a gives reward ``R[a]``; an even a moves to state 1, an odd one ends the
    game. From state 1 every action a gives reward 1 - a/8 and ends the game. The true value of
    a deterministic target (a0, a1) is R[a0] + γ (1 - a1/8) for even a0, else R[a0].
    """
    rng = np.random.default_rng(seed)
    R = np.linspace(-1, 1, 9)
    eps = []
    for _ in range(n):
        a = int(rng.integers(9))
        if a % 2 == 0:
            b = int(rng.integers(9))
            r0, r1 = R[a] + rng.normal(0, 0.3), 1 - b / 8 + rng.normal(0, 0.3)
            eps.append([(0, a, float(r0), 1, False, 1 / 9), (1, b, float(r1), 1, True, 1 / 9)])
        else:
            eps.append([(0, a, float(R[a] + rng.normal(0, 0.3)), 0, True, 1 / 9)])
    a0, a1 = int(np.argmax(target[0])), int(np.argmax(target[1]))
    truth = float(R[a0]) + ((GAMMA * (1 - a1 / 8)) if a0 % 2 == 0 else 0.0)
    return LoggedEpisodes.from_lists(eps), truth


def _target(a0: int, a1: int) -> np.ndarray:
    acts = [0] * 18
    acts[0], acts[1] = a0, a1
    return greedy_matrix(acts)


@pytest.mark.parametrize("a0,a1", [(8, 0), (7, 3), (2, 8)])
def test_each_estimator_lands_within_its_ci_of_the_true_value(a0: int, a1: int) -> None:
    pi = _target(a0, a1)
    ep, truth = _mdp_rollouts(3000, seed=a0 * 10 + a1, target=pi)
    res = evaluate(ep, pi, GAMMA, n_boot=200, seed=1)
    for name in ("fqe", "pdwis", "wdr"):
        est = getattr(res, name)
        assert est.ci_low <= truth <= est.ci_high, (name, est, truth)
        assert abs(est.value - truth) < 0.2, (name, est.value, truth)
    assert 0 < res.ess < ep.n


def test_importance_weights_with_a_deterministic_target() -> None:
    """w is 9^k while the logged actions agree with π, then 0 for ever; carried past the end."""
    pi = _target(3, 5)
    ep = LoggedEpisodes.from_lists([
        [(0, 3, 0.0, 0, False, 1 / 9), (0, 3, 0.0, 1, False, 1 / 9), (1, 5, 1.0, 1, True, 1 / 9)],
        [(0, 3, 0.0, 0, False, 1 / 9), (0, 4, 0.0, 0, False, 1 / 9)],
    ])
    w = importance_weights(ep, pi)
    assert w[0].tolist() == pytest.approx([9, 81, 729])
    assert w[1].tolist() == pytest.approx([9, 0, 0])
    # The second episode ends at step 1 with weight 0: only the first counts from then on.
    assert pdwis(ep, pi, 1.0) == pytest.approx(1.0)


def test_fqe_is_exact_policy_evaluation_on_the_empirical_mdp() -> None:
    pi = _target(0, 0)
    ep = LoggedEpisodes.from_lists([[(0, 0, 0.5, 1, False, 1 / 9), (1, 0, 2.0, 1, True, 1 / 9)]])
    q = fqe(ep, pi, 0.5)
    assert q[1, 0] == pytest.approx(2.0)
    assert q[0, 0] == pytest.approx(0.5 + 0.5 * 2.0)
    assert wdr(ep, pi, 0.5) == pytest.approx(1.5)


def test_bad_inputs() -> None:
    with pytest.raises(ValueError):
        LoggedEpisodes.from_lists([])
    with pytest.raises(ValueError, match="behaviour probability"):
        LoggedEpisodes.from_lists([[(0, 0, 0.0, 0, True, 0.0)]])
    with pytest.raises(ValueError):
        greedy_matrix([9] * 18)


def test_per_step_targets_equal_the_state_policy_they_encode() -> None:
    """A belief-driven policy is given per step; when its choices happen to be a function of the
    state, every estimate equals the 18×9 matrix's, and IS weights follow the per-step choice."""
    from emobot.learning import ope
    from emobot.learning.synthetic import synthetic_dataset

    ds = synthetic_dataset(n_subjects=4, games_per_subject=3, steps_per_game=(3, 6), seed=2)
    rng = np.random.default_rng(1)
    greedy = rng.integers(0, 9, 18)
    pi = ope.greedy_matrix(greedy)
    ep = ope.episodes_from_dataset(ds)
    rows = ope.episode_rows(ds)
    per_step = ep.with_target(ope.step_targets(ds, rows, greedy[ds.state]))
    np.testing.assert_array_equal(per_step.state_average()[np.unique(ds.state)],
                                  pi[np.unique(ds.state)])
    a = ope.evaluate(ep, pi, 0.9, n_boot=20, seed=3)
    b = ope.evaluate(per_step, pi, 0.9, n_boot=20, seed=3)
    for k in ("fqe", "pdwis", "wdr"):
        assert getattr(b, k).value == pytest.approx(getattr(a, k).value, abs=1e-12)
    assert b.ess == pytest.approx(a.ess)
    # a choice that differs from the state policy at one logged step zeroes that step's weight
    acts = greedy[ds.state].copy()
    i = rows[0][0]
    acts[i] = (ds.action[i] + 1) % 9 if acts[i] == ds.action[i] else ds.action[i]
    w = ope.importance_weights(ep.with_target(ope.step_targets(ds, rows, acts)), pi)
    expected = 9.0 if acts[i] == ds.action[i] else 0.0
    assert w[0, 0] == pytest.approx(expected)
