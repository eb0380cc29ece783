"""A seeded synthetic transitions dataset shaped like the paper's (tests, benchmarks, docs).

Not a user model (the simulator in ``drivers/sim`` is that): a small Markov chain over the 18
states with uniformly random actions (behaviour probability 1/9), where the reward of a step is
the paper's r = (GameScore + 2·EmoScore)/3 evaluated on the *next* decision's situation, face
and SCR count, as the session machine logs it (DESIGN §4).
"""

from __future__ import annotations

import numpy as np

from emobot import spaces
from emobot.events import Transition
from emobot.learning.dataset import TransitionsDataset, from_transitions


def synthetic_dataset(
    n_subjects: int = 5,
    games_per_subject: int = 4,
    steps_per_game: tuple[int, int] = (8, 14),
    seed: int = 0,
    with_belief: bool = False,
) -> TransitionsDataset:
    """Subjects ``S01..``, each with ``games_per_subject`` terminated games.

    Args:
        n_subjects: number of pseudonymous subjects.
        games_per_subject: games (episodes) each.
        steps_per_game: inclusive range of the number of decisions per game.
        seed: numpy seed; the same arguments give the same dataset.
        with_belief: also fill ``belief``/``next_belief`` by running the affect filter
            (:class:`emobot.belief.BeliefFilter`) on each step's face label and SCR count, one
            decision per 30 s (the random draws, and so the rows, stay the same).
    """
    from emobot.belief import BeliefFilter

    rng = np.random.default_rng(seed)
    out: list[Transition] = []
    for si in range(n_subjects):
        subject = f"S{si + 1:02d}"
        # per-subject tendencies, so folds differ the way real subjects do
        p_happy = rng.uniform(0.2, 0.6)
        p_angry = rng.uniform(0.1, 0.4) * (1 - p_happy)
        scr_rate = rng.uniform(0.3, 1.5)
        for game in range(games_per_subject):
            n_steps = int(rng.integers(steps_per_game[0], steps_per_game[1] + 1))
            score = 0
            state = spaces.state_index("drawing", "neutral", "absent")
            level = 3
            filt = BeliefFilter()
            b = tuple(float(x) for x in filt.belief) if with_belief else None
            for step in range(n_steps):
                action = int(rng.integers(spaces.N_ACTIONS))
                da = spaces.action_components(action).da
                level = max(0, min(7, level + {"harder": 1, "easier": -1, "constant": 0}[da]))
                score += int(
                    rng.choice([-1, 0, 1], p=[0.15 + 0.1 * level / 7, 0.6, 0.25 - 0.1 * level / 7])
                )
                gs = spaces.situation(score)
                fe = str(
                    rng.choice(
                        ["angry", "happy", "neutral"], p=[p_angry, p_happy, 1 - p_happy - p_angry]
                    )
                )
                n_scr = int(rng.poisson(scr_rate))
                next_state = spaces.state_index(gs, fe, n_scr >= 1)
                nb = (
                    tuple(float(x) for x in filt.step({fe: 1}, n_scr, 30.0))
                    if with_belief
                    else None
                )
                out.append(
                    Transition(
                        t_ns=0,
                        source="synthetic",
                        event_id=f"{subject}:{game}:{step}",
                        subject=subject,
                        game_id=game,
                        step=step,
                        state=state,
                        action=action,
                        reward=spaces.reward(gs, fe, n_scr),
                        next_state=next_state,
                        terminal=step == n_steps - 1,
                        behaviour_prob=1 / spaces.N_ACTIONS,
                        level=level,
                        game_score=spaces.game_score(gs),
                        fe_score=spaces.fe_score(fe),
                        n_scr=n_scr,
                        belief=b,
                        next_belief=nb,
                    )
                )
                state, b = next_state, nb
    return from_transitions(out, sources=[f"synthetic(seed={seed})"])
