"""The MDP of the paper (DESIGN §5) — the single source of truth for state/action encodings.

* GS = [winning, losing, drawing] (the user's side); FE = [angry, happy, neutral];
  PA = [absent, present]. ``state = GS*6 + FE*2 + PA`` (18 states).
* Observation: 8 floats, one-hot per component ``[GS(3), FE(3), PA(2)]``. (The paper says 8
  elements but names a single PA slot, which adds up to 7; two PA slots give 8.)
* FD = [angry, happy, neutral]; DA = [harder, easier, constant]; ``action = FD*3 + DA`` (9).
* GameScore = +1 when the user is losing, -1 winning, 0 drawing; FEScore = +1 happy, -1 angry,
  0 neutral; EmoScore = FEScore * (1 - e^-n) with n the SCR peaks of the step;
  ``r = (GameScore + 2*EmoScore) / 3`` in [-1, 1].

Datasets depend on these orders: change them only with :data:`SPACES_VERSION`.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Final, NamedTuple

import numpy as np

if TYPE_CHECKING:  # type names only: the study's workers import this without pydantic
    from emobot.events import DifficultyChange, FaceLabel, GameSituation

SPACES_VERSION: Final = 1

GS: Final[tuple[GameSituation, ...]] = ("winning", "losing", "drawing")
FE: Final[tuple[FaceLabel, ...]] = ("angry", "happy", "neutral")
PA: Final[tuple[str, ...]] = ("absent", "present")
FD: Final[tuple[FaceLabel, ...]] = ("angry", "happy", "neutral")
DA: Final[tuple[DifficultyChange, ...]] = ("harder", "easier", "constant")

N_STATES: Final = len(GS) * len(FE) * len(PA)  # 18
N_ACTIONS: Final = len(FD) * len(DA)  # 9
OBS_SIZE: Final = len(GS) + len(FE) + len(PA)  # 8


class State(NamedTuple):
    gs: GameSituation
    fe: FaceLabel
    pa: str


class Action(NamedTuple):
    fd: FaceLabel
    da: DifficultyChange


def state_index(gs: str, fe: str, pa: str | bool) -> int:
    """Index of the state (GS, FE, PA); ``pa`` may be a bool (present)."""
    pa_name = ("present" if pa else "absent") if isinstance(pa, bool) else pa
    try:
        return GS.index(gs) * 6 + FE.index(fe) * 2 + PA.index(pa_name)
    except ValueError:
        raise ValueError(f"not a state: gs={gs!r} fe={fe!r} pa={pa!r}") from None


def state_components(index: int) -> State:
    """(GS, FE, PA) of a state index."""
    if not 0 <= index < N_STATES:
        raise ValueError(f"state index {index} out of range 0..{N_STATES - 1}")
    return State(GS[index // 6], FE[(index // 2) % 3], PA[index % 2])


def action_index(fd: str, da: str) -> int:
    """Index of the action (FD, DA)."""
    try:
        return FD.index(fd) * 3 + DA.index(da)
    except ValueError:
        raise ValueError(f"not an action: fd={fd!r} da={da!r}") from None


def action_components(index: int) -> Action:
    """(FD, DA) of an action index."""
    if not 0 <= index < N_ACTIONS:
        raise ValueError(f"action index {index} out of range 0..{N_ACTIONS - 1}")
    return Action(FD[index // 3], DA[index % 3])


def observation(state: int) -> np.ndarray:
    """The one-hot 8-float observation of a state index."""
    gs, fe, pa = state_components(state)
    obs = np.zeros(OBS_SIZE, dtype=np.float32)
    obs[GS.index(gs)] = 1.0
    obs[3 + FE.index(fe)] = 1.0
    obs[6 + PA.index(pa)] = 1.0
    return obs


def all_observations() -> np.ndarray:
    """The (18, 8) matrix of every state's observation, in index order."""
    return np.stack([observation(s) for s in range(N_STATES)])


def state_from_observation(obs: np.ndarray) -> int:
    """Inverse of :func:`observation` (argmax per one-hot block)."""
    o = np.asarray(obs).reshape(-1)
    if o.shape[0] != OBS_SIZE:
        raise ValueError(f"observation must have {OBS_SIZE} elements, got {o.shape[0]}")
    return int(np.argmax(o[:3])) * 6 + int(np.argmax(o[3:6])) * 2 + int(np.argmax(o[6:]))


def situation(score: float) -> GameSituation:
    """GS from the score (user pieces - robot pieces): > 0 winning, < 0 losing, 0 drawing."""
    if score > 0:
        return "winning"
    if score < 0:
        return "losing"
    return "drawing"


def game_score(gs: str) -> int:
    """+1 when the user is losing, -1 when winning, 0 when drawing."""
    return {"losing": 1, "winning": -1, "drawing": 0}[gs]


def fe_score(fe: str) -> int:
    """+1 happy, -1 angry, 0 neutral."""
    return {"happy": 1, "angry": -1, "neutral": 0}[fe]


def emo_score(fe: str, n_scr: int) -> float:
    """FEScore * (1 - e^-n)."""
    if n_scr < 0:
        raise ValueError(f"SCR count must be >= 0, got {n_scr}")
    return fe_score(fe) * (1.0 - math.exp(-n_scr))


def reward(gs: str, fe: str, n_scr: int) -> float:
    """r = (GameScore + 2*EmoScore) / 3, in [-1, 1]."""
    return (game_score(gs) + 2.0 * emo_score(fe, n_scr)) / 3.0
