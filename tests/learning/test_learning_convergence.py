"""Sanity of the evaluation path: one-step games with a constant reward r give V̂(s0) ≈ r.

Every game is a single terminal step with reward r, so the TD target of every logged pair is
r and a working Q(s0, π(s0)) must reach r. The data is the easy case for each method:

* NFQ, DQN, DoubleDQN, DiscreteSAC, DiscreteBCQ: every action logged in the start states, so
  no Q value the greedy action can pick is left to extrapolation;
* DiscreteCQL: one logged action per start state, the setting CQL is built for. With several
  logged actions its conservative term keeps a non-zero per-sample gradient at the optimum,
  Adam keeps Q(s, ·) jittering by O(lr), and the greedy max sits 0.05–0.1 above r (measured
  with lr 1e-3…1e-2, batch 16…256, 300–1000 steps).
"""

from __future__ import annotations

import pytest

from emobot import spaces
from emobot.events import Transition
from emobot.learning import dataset, study
from emobot.learning.engines import ALGOS, FoldData, HyperParams, Member, Schedule, get_engine

R = 0.5
STARTS = (4, 13)


def _one_step_games(subject: str, pairs: list[tuple[int, int]]) -> dataset.TransitionsDataset:
    return dataset.from_transitions(
        [
            Transition(
                t_ns=0,
                source="t",
                event_id=f"{subject}{g}",
                subject=subject,
                game_id=g,
                step=0,
                state=s,
                action=a,
                reward=R,
                next_state=s,
                terminal=True,
                behaviour_prob=1 / 9,
                level=0,
                game_score=0,
                fe_score=0,
                n_scr=0,
            )
            for g, (s, a) in enumerate(pairs)
        ]
    )


def _fold(every_action: bool) -> FoldData:
    actions = range(spaces.N_ACTIONS) if every_action else (0,)
    train = _one_step_games(
        "A", [(s, a) for s in STARTS for a in actions] * (4 if every_action else 8)
    )
    test = _one_step_games("B", [(s, 0) for s in STARTS] * 3)
    return FoldData(0, train, study.initial_states(test), study.ground_truth(test))


@pytest.mark.parametrize("algo", ALGOS)
def test_constant_reward_single_step_converges_to_r(algo: str) -> None:
    """V̂(s0) within 0.05 of r after 300 steps at lr 1e-2, for each of the six algorithms."""
    fold = _fold(every_action=algo != "DiscreteCQL")
    assert fold.ground_truth == pytest.approx(R)
    member = Member(algo, HyperParams(1e-2, 16, 1, 16, "relu"), 0, seed=11)
    (res,) = get_engine("d3rlpy").train([member], {0: fold}, Schedule(n_steps=300, eval_every=150))
    assert res.steps == [150, 300]
    assert abs(res.v_hat[-1] - R) < 0.05, res.v_hat
