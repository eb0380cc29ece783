"""Off-policy evaluation of a greedy policy on logged episodes: FQE, PDWIS, WDR, with bootstrap CIs.

The paper ranks policies by V̂(s0) = E[Q(s0, π(s0))] of the Q-function each algorithm learned,
which measures how well Q fits the *logged* behaviour. These estimators ask the other question:
what return would the greedy policy π itself collect? All three take the logged behaviour
probability μ(a|s) of every step (1/9 under uniform data collection; whatever actually applied
at a Wizard-of-Oz step) and a target policy π given as an 18×9 matrix of action probabilities
(a deterministic greedy policy is one-hot rows).

* **FQE** — fitted Q evaluation (Le, Voloshin & Yue 2019, "Batch Policy Learning under
  Constraints"): iterate ``Q ← r + γ (1 − terminal) Σ_a' π(a'|s') Q(s', a')`` on the logged
  transitions. With 18 states and 9 actions the natural function class is the table itself, so
  each regression is an average per (s, a) and the iteration is policy evaluation on the
  empirical MDP; unvisited (s, a) pairs keep Q = 0. The estimate is the mean of
  ``Σ_a π(a|s0) Q(s0, a)`` over the episodes' first states.
* **PDWIS** — per-decision weighted importance sampling (Precup, Sutton & Singh 2000):
  ``Σ_t γ^t Σ_i w_{i,t} r_{i,t} / Σ_i w_{i,t}`` with ``w_{i,t} = Π_{k≤t} π(a_k|s_k)/μ(a_k|s_k)``.
  Episodes that ended before t take part with reward 0 and their last weight. Biased, consistent,
  and far lower variance than ordinary IS.
* **WDR** — weighted doubly robust (Thomas & Brunskill 2016, "Data-Efficient Off-Policy Policy
  Evaluation for Reinforcement Learning"; per-decision DR of Jiang & Li 2016) with the FQE model
  as the control variate: ``Σ_t γ^t Σ_i [ŵ_{i,t} (r_{i,t} − Q̂(s_t, a_t)) + ŵ_{i,t−1} V̂(s_t)]`` where
  ``ŵ`` are the per-step normalised weights (``ŵ_{i,−1} = 1/n``) and ``V̂(s) = Σ_a π(a|s) Q̂(s, a)``.

**A policy over belief observations** (``state.encoding = "belief"``) acts on each step's own
observation, not on the 18 states. The importance weights then take the target's probability
per logged step (``LoggedEpisodes.target``, [n, T, 9]): PDWIS stays exact, since importance
sampling needs only π(a_t | what the policy saw at t). FQE stays tabular over the 18 states
with the target averaged per state (``π̄(a|s)``, the fraction of the state's logged steps at
which π picks a): an approximation — it treats the belief-driven policy as a stochastic policy
of the state — which WDR then corrects with the exact per-step weights and
``V̂_t = Σ_a π(a|o_t) Q̂(s_t, a)``.

Confidence intervals: percentile bootstrap over episodes (``n_boot`` resamples, seeded), the
FQE model refitted on each resample. The effective sample size of the full-trajectory weights,
``(Σ w)² / Σ w²``, says how many logged episodes the importance weights really use: with
uniform behaviour over 9 actions and a deterministic target, an episode of length L keeps weight
only if all L actions agree with π (probability 9^−L), so ESS collapses fast on long games —
the report prints it beside every IS-based figure.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from emobot import spaces
from emobot.learning.dataset import TransitionsDataset

N_STATES = spaces.N_STATES
N_ACTIONS = spaces.N_ACTIONS


@dataclass(frozen=True)
class LoggedEpisodes:
    """Episodes padded to one length ``T``: arrays of shape [n, T]; ``mask`` marks real steps."""

    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_states: np.ndarray
    terminals: np.ndarray
    behaviour: np.ndarray
    mask: np.ndarray
    #: per-step target probabilities [n, T, 9] of a policy over observations (the belief
    #: encoding); None: the target is a function of the state (the 18×9 matrix)
    target: np.ndarray | None = None

    @property
    def n(self) -> int:
        return int(self.states.shape[0])

    def take(self, idx: np.ndarray) -> LoggedEpisodes:
        return LoggedEpisodes(
            **{f: getattr(self, f)[idx] for f in _FIELDS},
            target=None if self.target is None else self.target[idx],
        )

    def with_target(self, target: np.ndarray) -> LoggedEpisodes:
        """These episodes with per-step target probabilities ([n, T, 9], rows sum to 1)."""
        t = np.asarray(target, dtype=np.float64)
        if t.shape != (*self.states.shape, N_ACTIONS):
            raise ValueError(
                f"target must have shape {(*self.states.shape, N_ACTIONS)}, got {t.shape}"
            )
        return LoggedEpisodes(**{f: getattr(self, f) for f in _FIELDS}, target=t)

    def state_average(self) -> np.ndarray:
        """``π̄(a|s)``: the per-step target averaged over each state's logged steps (18×9;
        uniform for a state never logged)."""
        if self.target is None:
            raise ValueError("no per-step target")
        m = self.mask > 0
        pi = np.zeros((N_STATES, N_ACTIONS))
        np.add.at(pi, self.states[m], self.target[m])
        n = pi.sum(axis=1, keepdims=True)
        average: np.ndarray = np.divide(pi, n, out=np.full_like(pi, 1.0 / N_ACTIONS), where=n > 0)
        return average

    @classmethod
    def from_lists(
        cls, episodes: Sequence[Sequence[tuple[int, int, float, int, bool, float]]]
    ) -> LoggedEpisodes:
        """From ``[(s, a, r, s', terminal, μ(a|s)), ...]`` per episode."""
        if not episodes or any(len(e) == 0 for e in episodes):
            raise ValueError("OPE needs at least one non-empty episode")
        n, t = len(episodes), max(len(e) for e in episodes)
        arr = {f: np.zeros((n, t)) for f in _FIELDS}
        for i, ep in enumerate(episodes):
            for k, (s, a, r, s2, term, mu) in enumerate(ep):
                if not 0 < mu <= 1:
                    raise ValueError(
                        f"episode {i} step {k}: behaviour probability {mu} not in (0, 1]"
                    )
                arr["states"][i, k], arr["actions"][i, k], arr["rewards"][i, k] = s, a, r
                arr["next_states"][i, k], arr["terminals"][i, k] = s2, float(term)
                arr["behaviour"][i, k], arr["mask"][i, k] = mu, 1.0
        ints = ("states", "actions", "next_states")
        return cls(**{f: (v.astype(np.int64) if f in ints else v) for f, v in arr.items()})


_FIELDS = ("states", "actions", "rewards", "next_states", "terminals", "behaviour", "mask")


def greedy_matrix(actions: Sequence[int]) -> np.ndarray:
    """The 18×9 one-hot matrix of a deterministic policy ``state -> action``."""
    a = np.asarray(actions, dtype=np.int64)
    if a.shape != (N_STATES,) or a.min() < 0 or a.max() >= N_ACTIONS:
        raise ValueError(
            f"a greedy policy names one action in 0..{N_ACTIONS - 1} for each of {N_STATES} states"
        )
    pi = np.zeros((N_STATES, N_ACTIONS))
    pi[np.arange(N_STATES), a] = 1.0
    return pi


def importance_weights(ep: LoggedEpisodes, pi: np.ndarray) -> np.ndarray:
    """Cumulative per-decision weights ``w_{i,t}`` [n, T] (carried past an episode's end)."""
    p_target = (
        pi[ep.states, ep.actions]
        if ep.target is None
        else np.take_along_axis(ep.target, ep.actions[..., None], axis=2)[..., 0]
    )
    ratio = p_target / np.where(ep.mask > 0, ep.behaviour, 1.0)
    ratio = np.where(ep.mask > 0, ratio, 1.0)
    return np.cumprod(ratio, axis=1)


def fqe(
    ep: LoggedEpisodes, pi: np.ndarray, gamma: float, *, iters: int = 1000, tol: float = 1e-10
) -> np.ndarray:
    """Tabular fitted Q evaluation: the 18×9 Q-table of ``pi`` on the logged transitions."""
    m = ep.mask > 0
    sa = ep.states[m] * N_ACTIONS + ep.actions[m]
    r, s2, cont = ep.rewards[m], ep.next_states[m], gamma * (1.0 - ep.terminals[m])
    size = N_STATES * N_ACTIONS
    count = np.bincount(sa, minlength=size).astype(float)
    seen = count > 0
    q = np.zeros(size)
    for _ in range(iters):
        v = (pi * q.reshape(N_STATES, N_ACTIONS)).sum(axis=1)
        total = np.bincount(sa, weights=r + cont * v[s2], minlength=size)
        new = np.divide(total, count, out=np.zeros(size), where=seen)
        done = np.max(np.abs(new - q)) < tol
        q = new
        if done:
            break
    return q.reshape(N_STATES, N_ACTIONS)


def _v_steps(ep: LoggedEpisodes, pi: np.ndarray, q: np.ndarray) -> np.ndarray:
    """``V̂_t = Σ_a π(a | step t) Q̂(s_t, a)`` [n, T]."""
    v: np.ndarray
    if ep.target is None:
        v = (pi * q).sum(axis=1)[ep.states]
    else:
        v = (ep.target * q[ep.states]).sum(axis=2)
    return v


def fqe_value(ep: LoggedEpisodes, pi: np.ndarray, gamma: float) -> float:
    q = fqe(ep, pi, gamma)
    return float(_v_steps(ep, pi, q)[:, 0].mean())


def pdwis(ep: LoggedEpisodes, pi: np.ndarray, gamma: float) -> float:
    w = importance_weights(ep, pi)
    disc = gamma ** np.arange(ep.states.shape[1])
    norm = w.sum(axis=0)
    num = (w * ep.rewards * ep.mask).sum(axis=0)
    per_t = np.divide(num, norm, out=np.zeros_like(num), where=norm > 0)
    return float((disc * per_t).sum())


def wdr(ep: LoggedEpisodes, pi: np.ndarray, gamma: float, q: np.ndarray | None = None) -> float:
    if q is None:
        q = fqe(ep, pi, gamma)
    w = importance_weights(ep, pi)
    norm = w.sum(axis=0)
    wn = np.divide(w, norm, out=np.zeros_like(w), where=norm > 0)
    wn_prev = np.concatenate([np.full((ep.n, 1), 1.0 / ep.n), wn[:, :-1]], axis=1)
    disc = gamma ** np.arange(ep.states.shape[1])
    q_sa = q[ep.states, ep.actions]
    v_s = _v_steps(ep, pi, q)
    terms = (wn * (ep.rewards - q_sa) + wn_prev * v_s) * ep.mask
    return float((disc * terms.sum(axis=0)).sum())


def ess(ep: LoggedEpisodes, pi: np.ndarray) -> float:
    """Effective sample size of the full-trajectory weights (0 when every weight is 0)."""
    w = importance_weights(ep, pi)[:, -1]
    total = w.sum()
    return float(total**2 / (w**2).sum()) if total > 0 else 0.0


@dataclass(frozen=True)
class Estimate:
    value: float
    ci_low: float
    ci_high: float

    def to_json(self) -> dict[str, float]:
        return {"value": self.value, "ci_low": self.ci_low, "ci_high": self.ci_high}


@dataclass(frozen=True)
class OpeResult:
    fqe: Estimate
    pdwis: Estimate
    wdr: Estimate
    ess: float
    n_episodes: int

    def to_json(self) -> dict[str, object]:
        return {
            "fqe": self.fqe.to_json(), "pdwis": self.pdwis.to_json(), "wdr": self.wdr.to_json(),
            "ess": self.ess, "n_episodes": self.n_episodes,
        }


def evaluate(
    ep: LoggedEpisodes, pi: np.ndarray, gamma: float = 0.99, *, n_boot: int = 200,
    level: float = 0.95, seed: int = 0,
) -> OpeResult:
    """All three estimates with percentile-bootstrap CIs over episodes.

    With per-step targets (``ep.target``) ``pi`` is ignored: FQE uses each sample's
    :meth:`LoggedEpisodes.state_average` (see the module docstring).
    """
    def point(sample: LoggedEpisodes) -> tuple[float, float, float]:
        p = pi if sample.target is None else sample.state_average()
        q = fqe(sample, p, gamma)
        v_fqe = float(_v_steps(sample, p, q)[:, 0].mean())
        return v_fqe, pdwis(sample, p, gamma), wdr(sample, p, gamma, q)

    values = point(ep)
    rng = np.random.default_rng(seed)
    boots = np.array([point(ep.take(rng.integers(0, ep.n, ep.n))) for _ in range(n_boot)])
    lo, hi = (1 - level) / 2 * 100, (1 + level) / 2 * 100
    est = [
        Estimate(
            values[k], float(np.percentile(boots[:, k], lo)), float(np.percentile(boots[:, k], hi))
        )
        for k in range(3)
    ]
    return OpeResult(est[0], est[1], est[2], ess(ep, pi), ep.n)


def step_targets(
    ds: TransitionsDataset, ep_rows: Sequence[Sequence[int]], actions: np.ndarray
) -> np.ndarray:
    """Per-step one-hot targets [n, T, 9] of a deterministic policy that chose ``actions[i]``
    at dataset row i, for the episodes' rows ``ep_rows`` (as :func:`episode_rows` gives)."""
    n, t = len(ep_rows), max(len(r) for r in ep_rows)
    out = np.zeros((n, t, N_ACTIONS))
    out[:, :, :] = 1.0 / N_ACTIONS  # padding: never weighted (mask 0)
    for i, rows in enumerate(ep_rows):
        for k, row_i in enumerate(rows):
            out[i, k] = 0.0
            out[i, k, int(actions[row_i])] = 1.0
    return out


def episodes_from_dataset(
    ds: TransitionsDataset, *, exclude_flags: Sequence[str] = ()
) -> LoggedEpisodes:
    """:class:`LoggedEpisodes` of a transitions dataset, one per game.

    A step flagged with any of ``exclude_flags`` (e.g. ``operator_override``) ends its episode
    there: the weights after it would rest on a behaviour probability nobody logged.
    """
    episodes = [
        [
            (
                int(ds.state[i]), int(ds.action[i]), float(ds.reward[i]), int(ds.next_state[i]),
                bool(ds.terminal[i]), float(ds.behaviour_prob[i]),
            )
            for i in rows
        ]
        for rows in episode_rows(ds, exclude_flags=exclude_flags)
    ]
    return LoggedEpisodes.from_lists(episodes)


def episode_rows(ds: TransitionsDataset, *, exclude_flags: Sequence[str] = ()) -> list[list[int]]:
    """The dataset rows of each OPE episode (a game, cut before its first excluded step)."""
    banned = set(exclude_flags)
    out = []
    for e in ds.episodes():
        rows = []
        for i in e.rows.tolist():
            if banned & set(ds.flags[i]):
                break
            rows.append(i)
        if rows:
            out.append(rows)
    return out
