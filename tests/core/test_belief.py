"""The affect belief filter: exact forward filtering, honest evidence, beats the mode label."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from emobot.belief import (
    EMOTIONS,
    AffectModel,
    BeliefFilter,
    latent_index,
    marginals,
    observation,
)


def test_forward_recursion_matches_brute_force_enumeration() -> None:
    """b_T equals P(z_T | evidence) computed by summing over every latent path."""
    model = AffectModel(emotion_stay=0.6, arousal_stay=0.75)
    steps = [({"happy": 3, "neutral": 1}, 0, 30.0), ({"angry": 2}, 2, 45.0), ({}, 1, 20.0)]
    f = BeliefFilter(model)
    for faces, n, dt in steps:
        b = f.step(faces, n, dt)
    t = model.transition()
    prior = np.asarray(model.prior)
    joint = np.zeros(6)
    for path in itertools.product(range(6), repeat=len(steps)):
        p = prior[path[0]]
        for k in range(1, len(path)):
            p *= t[path[k - 1], path[k]]
        for z, (faces, n, dt) in zip(path, steps, strict=True):
            p *= model.face_likelihood(faces)[z // 2] * model.scr_likelihood(n, dt)[z % 2]
        joint[path[-1]] += p
    assert np.allclose(b, joint / joint.sum(), atol=1e-12)


def test_evidence_moves_the_belief_the_right_way() -> None:
    f = BeliefFilter()
    b = f.step({"happy": 10}, 3, 40.0)
    (pa, ph, pn), (calm, aroused) = marginals(b)
    assert ph > 0.6 and ph > pa and ph > pn
    assert aroused > 0.9 and math.isclose(calm + aroused, 1.0)
    # No face and a stale EDA stream: the belief only diffuses toward uniform.
    before = f.belief.copy()
    after = f.step({}, 0, 40.0, eda_ok=False)
    assert np.allclose(after, model_transition_applied(f, before))
    assert np.isclose(after.sum(), 1.0)


def model_transition_applied(f: BeliefFilter, b: np.ndarray) -> np.ndarray:
    return f.model.transition().T @ b


def test_observation_keeps_eight_slots() -> None:
    b = np.zeros(6)
    b[latent_index("neutral", True)] = 1.0
    obs = observation(1, b)
    assert obs.shape == (8,)
    assert obs.tolist() == [0, 1, 0, 0, 0, 1, 0, 1]
    with pytest.raises(ValueError):
        observation(3, b)


@pytest.mark.parametrize(
    "kwargs",
    [{"confusion": ((1, 0, 0), (0, 1, 0), (0, 0, 0.5))}, {"emotion_stay": 1.5},
     {"scr_rate_calm_per_min": math.inf}, {"prior": (1.0,) * 6}],
)
def test_bad_models_are_refused(kwargs) -> None:
    with pytest.raises(ValueError):
        AffectModel(**kwargs)


def test_filter_tracks_a_simulated_hmm_better_than_the_mode_label() -> None:
    """On data drawn from the model, the belief's argmax beats the paper's FE/PA reading."""
    model = AffectModel()
    rng = np.random.default_rng(42)
    t = model.transition()
    conf = np.asarray(model.confusion)
    z = int(rng.integers(6))
    f = BeliefFilter(model)
    right_belief = right_mode = right_pa_belief = right_pa_mode = 0
    n_steps = 3000
    for _ in range(n_steps):
        z = int(rng.choice(6, p=t[z]))
        e, a = divmod(z, 2)
        labels = [EMOTIONS[int(rng.choice(3, p=conf[e]))] for _ in range(int(rng.integers(1, 6)))]
        dt = 40.0
        rate = (model.scr_rate_calm_per_min, model.scr_rate_aroused_per_min)[a]
        n = int(rng.poisson((model.hit_rate * rate + model.false_per_min) * dt / 60))
        b = f.step(labels, n, dt)
        pe, pa = marginals(b)
        counts = {lbl: labels.count(lbl) for lbl in EMOTIONS}
        mode = max(EMOTIONS, key=lambda lbl: (counts[lbl], -EMOTIONS.index(lbl)))
        right_belief += int(np.argmax(pe)) == e
        right_mode += EMOTIONS.index(mode) == e
        right_pa_belief += int(np.argmax(pa)) == a
        right_pa_mode += int(n >= 1) == a
    assert right_belief > right_mode
    assert right_pa_belief >= right_pa_mode
    assert right_belief / n_steps > 0.6
