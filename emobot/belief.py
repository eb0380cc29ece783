"""A belief over the user's latent affect: the paper's POMDP future work, as an option.

The paper observes FE (the most frequent face label since the last decision) and PA (an SCR
since then) and treats them as the state. Both are noisy readings of a latent affect: the face
classifier confuses expressions (its confusion matrix), and the SCR counter misses responses
and sees spurious ones. This module filters them into a belief over the latent affect

    z = (emotion e ∈ {angry, happy, neutral}) × (arousal a ∈ {calm, aroused}),  6 states,

with a hidden Markov model evaluated at each decision point t:

* **transition** ``P(z_t | z_{t-1})``: emotion and arousal persist independently with
  probabilities ``emotion_stay`` and ``arousal_stay`` and otherwise move to a uniformly drawn
  other value (the affect drifts between decisions that lie tens of seconds apart);
* **face emission**: the frames since the last decision are pooled into one soft observation —
  their label frequencies f — with likelihood ``Σ_o C[e, o] f_o`` (C the classifier's confusion
  matrix, rows true). Consecutive frames of one face are far from independent, so multiplying
  their likelihoods would make the belief certain after a few seconds of video;
* **SCR emission**: the count n of detected SCRs over the interval Δt is Poisson with mean
  ``(hit_rate · rate_a + false_per_min) · Δt / 60`` (``rate_a`` the SCR rate of calm/aroused
  skin, ``hit_rate`` the counter's detection probability, ``false_per_min`` its spurious
  detections); a stale EDA stream contributes no SCR evidence.

The belief is propagated by the forward recursion ``b_t ∝ L_t ⊙ (Tᵀ b_{t-1})``, a few lines of
numpy: hmmlearn fits HMMs to data, which is not needed here — the model's numbers come from the
face classifier's confusion and the SCR counter's measured rates — and it offers no online filter
with per-step soft observations.

The policy's *belief observation* keeps the one-hot observation's 8 slots: ``[GS one-hot (3),
P(emotion) (3), P(calm), P(aroused)]`` (:func:`observation`), so the same networks, study and
export take either encoding (``state.encoding = "onehot" | "belief"``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from emobot import spaces

EMOTIONS: tuple[str, ...] = ("angry", "happy", "neutral")
AROUSAL: tuple[str, ...] = ("calm", "aroused")
N_LATENT = len(EMOTIONS) * len(AROUSAL)

_Row = tuple[float, float, float]
#: A 3×3 confusion matrix: rows the true emotion, columns the reading (order of EMOTIONS).
Confusion = tuple[_Row, _Row, _Row]

#: The simulator's face-interpreter confusion (plugins.facial_emotion's default; rows true).
DEFAULT_CONFUSION: Confusion = (
    (0.56, 0.06, 0.38),
    (0.03, 0.86, 0.11),
    (0.22, 0.20, 0.58),
)


def latent_index(emotion: str, aroused: bool) -> int:
    """Index of (emotion, arousal) in the 6-vector: ``emotion * 2 + aroused``."""
    return EMOTIONS.index(emotion) * 2 + int(aroused)


@dataclass(frozen=True)
class AffectModel:
    """The HMM's numbers (see the module docstring)."""

    confusion: tuple[tuple[float, float, float], ...] = DEFAULT_CONFUSION
    emotion_stay: float = 0.7
    arousal_stay: float = 0.8
    scr_rate_calm_per_min: float = 0.3
    scr_rate_aroused_per_min: float = 3.5
    hit_rate: float = 0.85
    false_per_min: float = 0.05
    prior: tuple[float, ...] = field(default=(1 / N_LATENT,) * N_LATENT)

    def __post_init__(self) -> None:
        c = np.asarray(self.confusion, dtype=float)
        if c.shape != (3, 3) or np.any(c < 0) or not np.allclose(c.sum(axis=1), 1.0, atol=1e-6):
            raise ValueError("confusion must be 3x3 with rows that are distributions")
        for name in ("emotion_stay", "arousal_stay", "hit_rate"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1], got {v}")
        rates = (self.scr_rate_calm_per_min, self.scr_rate_aroused_per_min, self.false_per_min)
        if any(not math.isfinite(r) or r < 0 for r in rates):
            raise ValueError("SCR rates must be finite and >= 0")
        p = np.asarray(self.prior, dtype=float)
        if p.shape != (N_LATENT,) or np.any(p < 0) or not math.isclose(p.sum(), 1.0, abs_tol=1e-6):
            raise ValueError(f"prior must be {N_LATENT} probabilities summing to 1")

    def transition(self) -> np.ndarray:
        """``T[i, j] = P(z_t = j | z_{t-1} = i)`` (6×6, rows sum to 1)."""

        def persist(n: int, stay: float) -> np.ndarray:
            m = np.full((n, n), (1.0 - stay) / (n - 1))
            np.fill_diagonal(m, stay)
            return m

        return np.kron(persist(3, self.emotion_stay), persist(2, self.arousal_stay))

    def face_likelihood(self, counts: Mapping[str, int] | Sequence[str | None]) -> np.ndarray:
        """``P(face evidence | emotion)`` for the pooled frames (ones when there is none)."""
        if isinstance(counts, Mapping):
            freq = np.array([float(counts.get(lbl, 0)) for lbl in EMOTIONS])
        else:
            freq = np.array([float(sum(1 for x in counts if x == lbl)) for lbl in EMOTIONS])
        if freq.sum() <= 0:
            return np.ones(3)
        freq /= freq.sum()
        likelihood: np.ndarray = np.asarray(self.confusion, dtype=float) @ freq
        return likelihood

    def scr_likelihood(self, n_scr: int, interval_s: float) -> np.ndarray:
        """``P(n_scr | calm), P(n_scr | aroused)`` over ``interval_s`` (Poisson)."""
        dt_min = max(interval_s, 0.0) / 60.0
        out = []
        for rate in (self.scr_rate_calm_per_min, self.scr_rate_aroused_per_min):
            mu = (self.hit_rate * rate + self.false_per_min) * dt_min
            if mu <= 0:
                out.append(1.0 if n_scr == 0 else 0.0)
            else:
                out.append(math.exp(n_scr * math.log(mu) - mu - math.lgamma(n_scr + 1)))
        return np.array(out)


class BeliefFilter:
    """Forward filtering of the latent affect, one step per decision point."""

    def __init__(self, model: AffectModel | None = None) -> None:
        self.model = model or AffectModel()
        self._t = self.model.transition()
        self.belief = np.asarray(self.model.prior, dtype=float).copy()
        self._first = True

    def reset(self) -> None:
        """Back to the prior (a new session: nothing is known of the next subject)."""
        self.belief = np.asarray(self.model.prior, dtype=float).copy()
        self._first = True

    def step(
        self,
        faces: Mapping[str, int] | Sequence[str | None],
        n_scr: int,
        interval_s: float,
        *,
        eda_ok: bool = True,
    ) -> np.ndarray:
        """Update with one decision interval's evidence; returns the new 6-vector belief."""
        predicted = self.belief if self._first else self._t.T @ self.belief
        self._first = False
        like = np.repeat(self.model.face_likelihood(faces), 2)
        if eda_ok:
            like = like * np.tile(self.model.scr_likelihood(n_scr, interval_s), 3)
        post = predicted * like
        total = post.sum()
        # Evidence impossible under the model (e.g. SCRs with every rate 0): keep the prediction.
        self.belief = post / total if total > 0 and math.isfinite(total) else predicted
        return self.belief.copy()


def marginals(belief: Sequence[float]) -> tuple[tuple[float, float, float], tuple[float, float]]:
    """``P(emotion)`` and ``P(calm), P(aroused)`` of a 6-vector belief."""
    b = np.asarray(belief, dtype=float).reshape(3, 2)
    e = b.sum(axis=1)
    a = b.sum(axis=0)
    return (float(e[0]), float(e[1]), float(e[2])), (float(a[0]), float(a[1]))


def observation(gs: int, belief: Sequence[float]) -> np.ndarray:
    """The 8-float belief observation ``[GS one-hot, P(emotion), P(calm), P(aroused)]``."""
    if not 0 <= gs < len(spaces.GS):
        raise ValueError(f"gs index {gs} out of range")
    e, a = marginals(belief)
    out = np.zeros(8, dtype=np.float32)
    out[gs] = 1.0
    out[3:6] = e
    out[6:8] = a
    return out


def observations(states: np.ndarray, beliefs: np.ndarray) -> np.ndarray:
    """:func:`observation` for many rows: ``states`` (n,) state indices (their GS is used),
    ``beliefs`` (n, 6); returns float32 (n, 8)."""
    st = np.asarray(states, dtype=np.int64)
    b = np.asarray(beliefs, dtype=np.float64).reshape(-1, 3, 2)
    if b.shape[0] != st.shape[0]:
        raise ValueError(f"{st.shape[0]} states but {b.shape[0]} beliefs")
    out = np.zeros((st.shape[0], 8), dtype=np.float32)
    out[np.arange(st.shape[0]), st // (len(spaces.FE) * len(spaces.PA))] = 1.0
    out[:, 3:6] = b.sum(axis=2)
    out[:, 6:8] = b.sum(axis=1)
    return out
