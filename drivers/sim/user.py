"""The simulated user: checkers skill, a small emotional state, expressions and SCRs.

This is a *plausible toy*, not a claim about humans. It exists so that the whole pipeline —
real SCR counting, the face interpreter's confusion matrix, the session step machine, the
policy — can run end to end and produce a dataset with the paper's shape. Every number below
is a parameter of :class:`SubjectParams` (``[drivers.sim.defaults]`` / ``[[drivers.sim.subject]]``
in the config); change them to explore.

State
    ``valence`` v ∈ [-1, 1] (displeasure … pleasure) and ``arousal`` a ∈ [0, 1].
    Between events both relax exponentially toward a target: v toward
    ``baseline_valence + game_weight * tanh(score / 2)`` (score = user pieces − robot
    pieces) with time constant ``valence_tau_s``; a toward ``baseline_arousal`` with
    ``arousal_tau_s``.

Impulses (all scaled by ``reactivity``)
    * the user captures k pieces: v += 0.25 k, a += 0.20;
      the user loses k pieces: v −= 0.30 k, a += 0.25;
    * the robot's displayed face: happy (empathy) v += ``empathy``; angry (annoyance)
      v −= ``annoyance``, a += 0.10; neutral nothing;
    * difficulty, d = robot level − ``skill_level``, at each robot move: too hard (d ≥ 2):
      frustration v −= 0.05 (d − 1), a += 0.05; too easy (d ≤ −2): boredom v −= 0.03 (−d − 1),
      a −= 0.05;
    * game over: win v += 0.6, loss v −= 0.6, either a += 0.3.

Outputs
    * facial expression, re-drawn every ``expression_hold_s`` on average, from a softmax over
      logits angry = −k v − 0.5 + a·[v<0], happy = k v − 0.3, neutral = 0 with
      k = 3 × ``expressiveness``;
    * skin-conductance responses as a Poisson process of rate
      ``scr_rate_calm + (scr_rate_aroused − scr_rate_calm) × a`` per minute, amplitudes
      log-normal around ``scr_amplitude_us`` (all above the 0.05 µS detection threshold in
      expectation, some below — as in real data);
    * moves through the engine at ``skill_level``, after a log-normal think time (median
      ``think_median_s``, longer with more legal moves).
"""

from __future__ import annotations

import math
import random

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from emobot.events import FaceLabel

FACES: tuple[FaceLabel, ...] = ("angry", "happy", "neutral")


class SubjectParams(BaseModel):
    """Parameters of one simulated subject (all optional: defaults apply)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    skill_level: int = Field(default=3, ge=0, le=7)
    baseline_valence: float = Field(default=0.05, ge=-1, le=1)
    baseline_arousal: float = Field(default=0.15, ge=0, le=1)
    game_weight: float = Field(default=0.35, ge=0, le=100)
    valence_tau_s: float = Field(default=90.0, gt=0, le=86400)
    arousal_tau_s: float = Field(default=60.0, gt=0, le=86400)
    reactivity: float = Field(default=1.0, ge=0, le=100)
    expressiveness: float = Field(default=1.0, ge=0, le=100)
    empathy: float = Field(default=0.08, ge=0, le=100)
    annoyance: float = Field(default=0.12, ge=0, le=100)
    expression_hold_s: float = Field(default=6.0, gt=0, le=3600)
    scr_rate_calm: float = Field(default=0.3, ge=0, le=60, description="SCRs per minute at a = 0")
    scr_rate_aroused: float = Field(
        default=3.5, ge=0, le=60, description="SCRs per minute at a = 1"
    )
    scr_amplitude_us: float = Field(default=0.25, gt=0, le=10)
    tonic_us: float = Field(default=2.0, gt=0, le=100)
    think_median_s: float = Field(default=28.0, gt=0, le=3600)
    think_sigma: float = Field(default=0.45, ge=0, le=5)
    move_s: float = Field(default=3.0, gt=0, le=600, description="hand over the board while moving")


def jitter(params: SubjectParams, rng: np.random.Generator, spread: float) -> SubjectParams:
    """A subject drawn around ``params``: each continuous trait scaled by exp(N(0, spread))."""
    if spread <= 0:
        return params
    data = params.model_dump()
    for key in ("reactivity", "expressiveness", "scr_rate_calm", "scr_rate_aroused",
                "scr_amplitude_us", "think_median_s", "empathy", "annoyance"):
        data[key] = float(data[key] * math.exp(rng.normal(0.0, spread)))
    data["baseline_valence"] = float(
        np.clip(data["baseline_valence"] + rng.normal(0, spread / 3), -1, 1)
    )
    data["tonic_us"] = float(data["tonic_us"] * math.exp(rng.normal(0, spread)))
    data["skill_level"] = int(np.clip(data["skill_level"] + rng.integers(-1, 2), 0, 7))
    return SubjectParams.model_validate(data)


class UserModel:
    """The emotional state of one simulated subject, advanced in clock time."""

    def __init__(self, params: SubjectParams, rng: np.random.Generator) -> None:
        self.p = params
        self.rng = rng
        self.valence = params.baseline_valence
        self.arousal = params.baseline_arousal
        self.score = 0.0
        self.t_s = 0.0
        self.expression: FaceLabel = "neutral"
        self._next_expression_s = 0.0

    # -- dynamics

    def advance(self, t_s: float) -> None:
        """Relax the state to time ``t_s``."""
        dt = max(0.0, t_s - self.t_s)
        self.t_s = max(self.t_s, t_s)
        if dt == 0:
            return
        target_v = self.p.baseline_valence + self.p.game_weight * math.tanh(self.score / 2)
        self.valence = target_v + (self.valence - target_v) * math.exp(-dt / self.p.valence_tau_s)
        self.arousal = self.p.baseline_arousal + (
            self.arousal - self.p.baseline_arousal
        ) * math.exp(-dt / self.p.arousal_tau_s)

    def _kick(self, dv: float = 0.0, da: float = 0.0) -> None:
        r = self.p.reactivity
        self.valence = float(np.clip(self.valence + r * dv, -1.0, 1.0))
        self.arousal = float(np.clip(self.arousal + r * da, 0.0, 1.0))

    def on_material(
        self, t_s: float, *, captured_by_user: int, lost_by_user: int, score: float
    ) -> None:
        self.advance(t_s)
        self.score = score
        if captured_by_user:
            self._kick(0.25 * captured_by_user, 0.20)
        if lost_by_user:
            self._kick(-0.30 * lost_by_user, 0.25)

    def on_robot_face(self, t_s: float, face: str) -> None:
        self.advance(t_s)
        if face == "happy":
            self._kick(self.p.empathy, 0.0)
        elif face == "angry":
            self._kick(-self.p.annoyance, 0.10)

    def on_robot_move(self, t_s: float, robot_level: int) -> None:
        self.advance(t_s)
        d = robot_level - self.p.skill_level
        if d >= 2:
            self._kick(-0.05 * (d - 1), 0.05)
        elif d <= -2:
            self._kick(-0.03 * (-d - 1), -0.05)

    def on_game_over(self, t_s: float, result: str | None) -> None:
        self.advance(t_s)
        if result == "user_win":
            self._kick(0.6, 0.3)
        elif result == "robot_win":
            self._kick(-0.6, 0.3)
        else:
            self._kick(0.0, 0.15)
        self.score = 0.0

    # -- outputs

    def _expression_probs(self, v: float, a: float) -> np.ndarray:
        k = 3.0 * self.p.expressiveness
        logits = np.array([-k * v - 0.5 + (a if v < 0 else 0.0), k * v - 0.3, 0.0])
        probs: np.ndarray = np.exp(logits - logits.max())
        probs /= probs.sum()
        return probs

    def latent_at(self, t_s: float) -> tuple[float, float, np.ndarray]:
        """Valence, arousal and the expression distribution at ``t_s``, without changing the
        state (simulator ground truth for the belief filter; see ``SimLatentAffect``)."""
        dt = max(0.0, t_s - self.t_s)
        target_v = self.p.baseline_valence + self.p.game_weight * math.tanh(self.score / 2)
        v = target_v + (self.valence - target_v) * math.exp(-dt / self.p.valence_tau_s)
        a = self.p.baseline_arousal + (self.arousal - self.p.baseline_arousal) * math.exp(
            -dt / self.p.arousal_tau_s)
        return v, a, self._expression_probs(v, a)

    def expression_at(self, t_s: float) -> FaceLabel:
        """The expression shown now (held for a while, then re-drawn from the state)."""
        self.advance(t_s)
        if t_s >= self._next_expression_s:
            probs = self._expression_probs(self.valence, self.arousal)
            self.expression = FACES[int(self.rng.choice(3, p=probs))]
            self._next_expression_s = t_s + float(self.rng.exponential(self.p.expression_hold_s))
        return self.expression

    def arousal_at(self, t_s: float) -> float:
        """The arousal at ``t_s`` without changing the state: relaxed forward from the state's
        time, or back to an earlier ``t_s`` (exact while no kick came between the two, which
        the simulator's E4 ensures by catching up before every kick)."""
        base = self.p.baseline_arousal
        return base + (self.arousal - base) * math.exp((self.t_s - t_s) / self.p.arousal_tau_s)

    def scr_rate_per_s(self, arousal: float | None = None) -> float:
        """SCRs per second at ``arousal`` (default: the state's)."""
        p = self.p
        a = self.arousal if arousal is None else arousal
        return (p.scr_rate_calm + (p.scr_rate_aroused - p.scr_rate_calm) * a) / 60.0

    def scr_amplitude(self, rng: np.random.Generator | None = None) -> float:
        """An SCR's amplitude, log-normal, drawn from ``rng`` (default: the user's)."""
        draw = self.rng if rng is None else rng
        return float(self.p.scr_amplitude_us * math.exp(draw.normal(0.0, 0.5)))

    def think_time_s(self, n_moves: int) -> float:
        extra = 1.0 + 0.15 * math.log1p(max(0, n_moves - 1))
        return float(
            self.p.think_median_s * extra * math.exp(self.rng.normal(0.0, self.p.think_sigma))
        )

    def move_rng(self) -> random.Random:
        return random.Random(int(self.rng.integers(2**31)))
