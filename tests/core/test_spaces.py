"""The MDP encodings and the reward formula, exhaustively."""

import math

import numpy as np
import pytest

from emobot import spaces


def test_every_state_round_trips_through_components_and_observation():
    seen = set()
    for gs in spaces.GS:
        for fe in spaces.FE:
            for pa in spaces.PA:
                s = spaces.state_index(gs, fe, pa)
                assert s == spaces.GS.index(gs) * 6 + spaces.FE.index(fe) * 2 + spaces.PA.index(pa)
                assert spaces.state_components(s) == (gs, fe, pa)
                obs = spaces.observation(s)
                assert obs.shape == (8,) and obs.dtype == np.float32
                assert obs.sum() == 3
                assert obs[spaces.GS.index(gs)] == 1
                assert obs[3 + spaces.FE.index(fe)] == 1
                assert obs[6 + spaces.PA.index(pa)] == 1
                assert spaces.state_from_observation(obs) == s
                seen.add(s)
    assert seen == set(range(18))
    assert spaces.all_observations().shape == (18, 8)


def test_documented_orders():
    assert spaces.state_index("winning", "angry", "absent") == 0
    assert spaces.state_index("drawing", "neutral", "present") == 17
    assert spaces.state_index("losing", "happy", True) == 6 + 2 + 1
    assert spaces.action_index("angry", "harder") == 0
    assert spaces.action_index("neutral", "constant") == 8
    assert spaces.action_index("happy", "easier") == 4


def test_every_action_round_trips():
    assert [spaces.action_index(*spaces.action_components(a)) for a in range(9)] == list(range(9))


@pytest.mark.parametrize("bad", [-1, 18])
def test_state_out_of_range(bad):
    with pytest.raises(ValueError, match="out of range"):
        spaces.state_components(bad)


def test_unknown_component_names_are_refused():
    with pytest.raises(ValueError):
        spaces.state_index("winning", "sad", "absent")
    with pytest.raises(ValueError):
        spaces.action_index("happy", "faster")


@pytest.mark.parametrize("gs", spaces.GS)
@pytest.mark.parametrize("fe", spaces.FE)
@pytest.mark.parametrize("n", [0, 1, 2, 5])
def test_reward_formula(gs, fe, n):
    game = {"losing": 1, "winning": -1, "drawing": 0}[gs]
    fes = {"happy": 1, "angry": -1, "neutral": 0}[fe]
    expected = (game + 2 * fes * (1 - math.exp(-n))) / 3
    r = spaces.reward(gs, fe, n)
    assert r == pytest.approx(expected, abs=1e-12)
    assert -1 <= r <= 1


def test_reward_extremes_and_no_arousal():
    assert spaces.reward("winning", "happy", 0) == pytest.approx(-1 / 3)
    assert spaces.reward("losing", "happy", 50) == pytest.approx(1.0, abs=1e-12)
    assert spaces.reward("winning", "angry", 50) == pytest.approx(-1.0, abs=1e-12)
    with pytest.raises(ValueError):
        spaces.reward("drawing", "happy", -1)


def test_situation_from_score():
    assert spaces.situation(2) == "winning"
    assert spaces.situation(-0.5) == "losing"
    assert spaces.situation(0) == "drawing"
