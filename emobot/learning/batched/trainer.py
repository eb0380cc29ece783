"""One stack of members of one algorithm, trained together (the update rules of d3rlpy 2.8.1).

Every algorithm works on Q tables: each network is evaluated on the 19 observations
(:mod:`emobot.learning.batched.net`), the minibatch gathers its rows, and the gradient of the
member's loss with respect to the table is scattered back and pushed through the network by a
hand-written backward pass. The losses are d3rlpy's:

* TD error: Huber (beta 1) between Q(s, a) and r + γ·(1 - terminal)·target, mean over the
  minibatch; the target of NFQ is the current network (d3rlpy syncs NFQ's target every step),
  of DQN max_a Q_target(s', a), of DoubleDQN/CQL Q_target(s', argmax_a Q(s', a)), of BCQ
  Q_target(s', BCQ's greedy action); targets are hard-synced after the update of every grad
  step with ``step % 8000 == 0`` counted from 0 (the first update and the 8001st).
* DiscreteCQL adds alpha·mean(logsumexp_a Q(s, a) - Q(s, a_data)), alpha = 1.
* DiscreteBCQ's imitator is a second head on the Q network's encoder, trained in the same Adam:
  NLL of the data action plus beta·mean(logp²) (beta 0.5) on the normalised log-probabilities;
  its greedy action is argmax of (Q - min Q + 1e-5) over the actions with
  logp - max logp > log(0.3).
* DiscreteSAC: two critics (target: E_π[min_k Q_target,k(s', ·) - α log π(·|s')]), then the
  temperature (log α, initial 0, lr 3e-4, loss -α·mean(E_π[log π] + 0.98·log 9)), then the
  actor (mean E_π[α log π - min_k Q_k(s, ·)] with the just-updated critics and α).

Evaluation: V̂(s0) = mean over the member's test-fold initial states of Q(s0, greedy(s0)),
Q being the mean of the critics, greedy the algorithm's own rule (argmax Q; BCQ's masked
argmax; SAC's actor argmax) — d3rlpy's ``predict``/``predict_value``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from emobot import spaces
from emobot.learning.batched.adam import StackedAdam
from emobot.learning.batched.init import initial
from emobot.learning.batched.net import N_OBS_ROWS, ZERO_OBS, Layout, MlpStack
from emobot.learning.dataset import TransitionsDataset
from emobot.learning.engines import Member

NA = spaces.N_ACTIONS
TARGET_UPDATE_INTERVAL = 8000
CQL_ALPHA = 1.0
BCQ_BETA = 0.5
BCQ_ACTION_FLEXIBILITY = 0.3
SAC_TEMP_LR = 3e-4
SAC_TARGET_ENTROPY = 0.98 * (-math.log(1 / NA))

#: Losses each algorithm reports, d3rlpy's names (means over the evaluation interval).
LOSS_NAMES: dict[str, tuple[str, ...]] = {
    "NFQ": ("loss",),
    "DQN": ("loss",),
    "DoubleDQN": ("loss",),
    "DiscreteCQL": ("loss", "td_loss", "conservative_loss"),
    "DiscreteBCQ": ("loss", "td_loss", "imitator_loss"),
    # d3rlpy's DiscreteSAC computes temp/temp_loss but its update returns only these two
    "DiscreteSAC": ("critic_loss", "actor_loss"),
}


@dataclass
class MemberData:
    """The training rows of a member's fold and its evaluation states."""

    train: TransitionsDataset
    initial_states: np.ndarray


@dataclass
class Batch:
    """One step's minibatch for every member, padded to the largest batch size."""

    sa: torch.Tensor  # long (M, Bmax): s*9 + a
    sn: torch.Tensor  # long (M, Bmax): next observation row (ZERO_OBS after a terminal step)
    r: torch.Tensor  # float (M, Bmax)
    nt: torch.Tensor  # float (M, Bmax): 1 - terminal
    cnt: torch.Tensor  # float (M, 19): sum of w over the items of each state


def _first_argmax(x: torch.Tensor) -> torch.Tensor:
    """argmax over the last dim (first index on ties), long with keepdim."""
    return x.argmax(-1, keepdim=True)


def _huber(y: torch.Tensor, q: torch.Tensor, mask: torch.Tensor, inv_b: torch.Tensor,
           w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """(mean Huber loss per row, d loss / d q) — d3rlpy's ``compute_huber_loss`` + mean."""
    diff = y - q
    ad = diff.abs()
    cond = ad < 1.0
    loss = torch.where(cond, 0.5 * diff * diff, ad - 0.5)
    mean = (loss * mask).sum(1) * inv_b
    grad = torch.where(cond, diff, torch.sign(diff)).mul_(w).neg_()
    return mean, grad


class Group:
    """Members of one algorithm sharing one padded shape, trained in lock step."""

    def __init__(self, members: Sequence[Member], data: Sequence[MemberData], gamma: float,
                 match_d3rlpy: bool) -> None:  # fmt: skip
        self.members = list(members)
        self.algo = members[0].algo
        if any(m.algo != self.algo for m in members):
            raise ValueError("a group holds members of one algorithm")
        self.m = m_count = len(members)
        self.gamma32 = torch.tensor(gamma, dtype=torch.float32)
        hps = [m.config for m in members]
        self.units = np.array([h.units for h in hps])
        self.layers = np.array([h.layers for h in hps])
        self.relu = np.array([h.activation == "relu" for h in hps])
        self.lr = np.array([h.lr for h in hps], dtype=np.float64)
        self.bsz = np.array([h.batch_size for h in hps])
        self.bmax = int(self.bsz.max())
        ar = np.arange(self.bmax)
        self.mask = torch.from_numpy((ar[None, :] < self.bsz[:, None]).astype(np.float32))
        self.inv_b = torch.from_numpy((1.0 / self.bsz).astype(np.float32))
        self.w = self.mask * self.inv_b[:, None]  # exact: batch sizes are powers of two here or not, 1/B rounds once

        # training rows of every member's fold, concatenated (index offsets per member)
        self._data = list(data)
        arrays = []
        offsets = []
        off = 0
        cache: dict[int, int] = {}
        for d in data:
            key = id(d.train)
            if key not in cache:
                tr = d.train
                nxt = np.where(tr.terminal, ZERO_OBS, tr.next_state).astype(np.int64)
                arrays.append((tr.state.astype(np.int64) * NA + tr.action.astype(np.int64), nxt,
                               tr.reward.astype(np.float32), (~tr.terminal.astype(bool)).astype(np.float32),
                               tr.state.astype(np.int64)))  # fmt: skip
                cache[key] = off
                off += len(tr)
            offsets.append(cache[key])
        self._sa_all = np.concatenate([a[0] for a in arrays])
        self._sn_all = np.concatenate([a[1] for a in arrays])
        self._r_all = np.concatenate([a[2] for a in arrays])
        self._nt_all = np.concatenate([a[3] for a in arrays])
        self._s_all = np.concatenate([a[4] for a in arrays])
        self._offsets = np.array(offsets, dtype=np.int64)
        self._n = np.array([len(d.train) for d in data])
        if (self._n < 1).any():
            raise ValueError("a member has no training transitions")

        inits = [initial(mem, int(n), gamma, match_d3rlpy) for mem, n in zip(members, self._n, strict=True)]
        self._rngs = [i[2] for i in inits]
        self.h = int(self.units.max())
        self.depth = int(self.layers.max())
        self.impl = _IMPLS[self.algo](self, [i[0] for i in inits], np.array([i[1] for i in inits]))
        self.step_count = 0

    # -- minibatches
    def draw(self, n_steps: int) -> list[Batch]:
        """Minibatch indices for the next ``n_steps`` of every member, from its own stream."""
        idx = np.zeros((n_steps, self.m, self.bmax), dtype=np.int64)
        for i, rng in enumerate(self._rngs):
            b = int(self.bsz[i])
            idx[:, i, :b] = rng.randint(int(self._n[i]), size=(n_steps, b))
        gidx = idx + self._offsets[None, :, None]
        sa = torch.from_numpy(self._sa_all[gidx])
        sn = torch.from_numpy(self._sn_all[gidx])
        r = torch.from_numpy(self._r_all[gidx])
        nt = torch.from_numpy(self._nt_all[gidx])
        s = torch.from_numpy(self._s_all[gidx])
        cnt = torch.zeros(n_steps, self.m, N_OBS_ROWS).scatter_add_(2, s, self.w.expand(n_steps, -1, -1).contiguous())
        return [Batch(sa[t], sn[t], r[t], nt[t], cnt[t]) for t in range(n_steps)]

    def step(self, batch: Batch) -> dict[str, torch.Tensor]:
        out = self.impl.step(batch, self.step_count)
        self.step_count += 1
        return out

    def values(self) -> np.ndarray:
        """Q(s, greedy(s)) on the 19 observation rows, float32 (M, 19)."""
        with torch.no_grad():
            return self.impl.values().numpy()

    def v_hat(self) -> list[float]:
        vals = self.values()
        out = []
        for i, d in enumerate(self._data):
            s0 = np.asarray(d.initial_states, dtype=np.int64)
            # float32 mean, as np.mean over d3rlpy's float32 predict_value output
            out.append(float(np.mean(vals[i, s0])) if len(s0) else float("nan"))
        return out


def _stack_params(layout: Layout, params: Sequence[dict[str, np.ndarray]]) -> torch.Tensor:
    return torch.from_numpy(np.stack([layout.pack(p) for p in params]))


class _QFamily:
    """NFQ, DQN, DoubleDQN, DiscreteCQL and DiscreteBCQ (one Q network, one Adam)."""

    def __init__(self, g: Group, nets: Sequence[dict[str, dict[str, np.ndarray]]], log_temp: np.ndarray) -> None:
        self.g = g
        self.algo = g.algo
        self.bcq = g.algo == "DiscreteBCQ"
        self.layout = Layout(g.h, g.depth, NA, NA if self.bcq else 0)
        self.net = MlpStack(self.layout, g.relu, g.layers)
        self.theta = _stack_params(self.layout, [n["q"] for n in nets])
        self.opt = StackedAdam(self.theta, g.lr, self.layout.real_mask(g.units, g.layers))
        self.targ = self.theta.clone()
        self._refresh_target()

    def _refresh_target(self) -> None:
        if self.algo == "NFQ":
            return
        t = self.net.forward(self.targ, keep=False).out
        self.t_table = t
        self.t_max = t.amax(-1)

    def _bcq_action(self, q: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
        lp = logits - torch.logsumexp(logits, -1, keepdim=True)
        ratio = lp - lp.amax(-1, keepdim=True)
        allowed = ratio > math.log(BCQ_ACTION_FLEXIBILITY)
        norm = q - q.amin(-1, keepdim=True) + 1e-5
        return _first_argmax(norm * allowed)

    def step(self, b: Batch, k: int) -> dict[str, torch.Tensor]:
        g, m = self.g, self.g.m
        c = self.net.forward(self.theta)
        q_tab = c.out
        if self.algo == "NFQ":
            tv_s = q_tab.amax(-1)
        elif self.algo == "DQN":
            tv_s = self.t_max
        else:
            a_star = self._bcq_action(q_tab, c.extra) if self.bcq else _first_argmax(q_tab)
            tv_s = self.t_table.gather(2, a_star).squeeze(2)
        y = b.r + self.gamma * tv_s.gather(1, b.sn) * b.nt
        q_flat = q_tab.reshape(m, N_OBS_ROWS * NA)
        q = q_flat.gather(1, b.sa)
        td, gq = _huber(y, q, g.mask, g.inv_b, g.w)
        out: dict[str, torch.Tensor] = {}
        d_extra = None
        if self.algo == "DiscreteCQL":
            lse = torch.logsumexp(q_tab, -1, keepdim=True)
            cons = (b.cnt * lse.squeeze(2)).sum(1) - (q * g.w).sum(1)
            d_flat = torch.zeros(m, N_OBS_ROWS * NA).scatter_add_(1, b.sa, gq - g.w)
            d_q = d_flat.view(m, N_OBS_ROWS, NA).add_(b.cnt.unsqueeze(2) * torch.exp(q_tab - lse))
            out = {"loss": td + CQL_ALPHA * cons, "td_loss": td, "conservative_loss": cons}
        else:
            d_q = torch.zeros(m, N_OBS_ROWS * NA).scatter_add_(1, b.sa, gq).view(m, N_OBS_ROWS, NA)
            if self.bcq:
                logits = c.extra
                lp = logits - torch.logsumexp(logits, -1, keepdim=True)
                p = torch.exp(lp)
                nll = -(lp.reshape(m, -1).gather(1, b.sa) * g.w).sum(1)
                pen = BCQ_BETA / NA * (b.cnt * (lp * lp).sum(-1)).sum(1)
                imi = nll + pen
                gl = (2 * BCQ_BETA / NA) * b.cnt.unsqueeze(2) * lp
                gl = gl.view(m, -1).scatter_add_(1, b.sa, -g.w).view(m, N_OBS_ROWS, NA)
                d_extra = gl - p * gl.sum(-1, keepdim=True)
                out = {"loss": td + imi, "td_loss": td, "imitator_loss": imi}
            else:
                out = {"loss": td}
        grad = self.net.backward(self.theta, c, d_q, d_extra)
        self.opt.step(grad)
        if self.algo != "NFQ" and k % TARGET_UPDATE_INTERVAL == 0:
            self.targ.copy_(self.theta)
            self._refresh_target()
        return out

    @property
    def gamma(self) -> torch.Tensor:
        return self.g.gamma32

    def values(self) -> torch.Tensor:
        c = self.net.forward(self.theta, keep=False)
        if self.bcq:
            return c.out.gather(2, self._bcq_action(c.out, c.extra)).squeeze(2)
        return c.out.amax(-1)

    def export(self, i: int) -> dict[str, Any]:
        g = self.g
        p = self.layout.unpack(self.theta[i].numpy(), int(g.units[i]), int(g.layers[i]))
        return {"q": p}


class _DiscreteSAC:
    """Two critics (stacked as 2M rows), a categorical actor and a temperature per member."""

    def __init__(self, g: Group, nets: Sequence[dict[str, dict[str, np.ndarray]]], log_temp: np.ndarray) -> None:
        self.g = g
        m = g.m
        self.layout = Layout(g.h, g.depth, NA)
        two = np.concatenate
        self.critic = MlpStack(self.layout, two([g.relu, g.relu]), two([g.layers, g.layers]))
        self.policy = MlpStack(self.layout, g.relu, g.layers)
        self.theta_c = _stack_params(self.layout, [n["critic0"] for n in nets] + [n["critic1"] for n in nets])
        self.theta_p = _stack_params(self.layout, [n["policy"] for n in nets])
        real_c = self.layout.real_mask(two([g.units, g.units]), two([g.layers, g.layers]))
        self.opt_c = StackedAdam(self.theta_c, two([g.lr, g.lr]), real_c)
        self.opt_p = StackedAdam(self.theta_p, g.lr, self.layout.real_mask(g.units, g.layers))
        self.log_temp = torch.from_numpy(np.asarray(log_temp, dtype=np.float32).reshape(m, 1).copy())
        self.opt_t = StackedAdam(self.log_temp, np.full(m, SAC_TEMP_LR))
        self.targ_c = self.theta_c.clone()
        self.w2 = torch.cat([g.w, g.w])
        self.mask2 = torch.cat([g.mask, g.mask])
        self.inv_b2 = torch.cat([g.inv_b, g.inv_b])
        self._refresh_target()

    def _refresh_target(self) -> None:
        t = self.critic.forward(self.targ_c, keep=False).out
        m = self.g.m
        self.t_min = torch.minimum(t[:m], t[m:])

    def step(self, b: Batch, k: int) -> dict[str, torch.Tensor]:
        g, m = self.g, self.g.m
        cp = self.policy.forward(self.theta_p)
        logits = cp.out
        lp = logits - torch.logsumexp(logits, -1, keepdim=True)
        p = torch.exp(lp)
        temp0 = self.log_temp.exp().unsqueeze(2)
        tv_s = (p * (self.t_min - temp0 * lp)).sum(-1)
        y = b.r + self.g.gamma32 * tv_s.gather(1, b.sn) * b.nt
        # critics
        cc = self.critic.forward(self.theta_c)
        sa2 = torch.cat([b.sa, b.sa])
        q = cc.out.reshape(2 * m, -1).gather(1, sa2)
        td, gq = _huber(torch.cat([y, y]), q, self.mask2, self.inv_b2, self.w2)
        critic_loss = td[:m] + td[m:]
        d_q = torch.zeros(2 * m, N_OBS_ROWS * NA).scatter_add_(1, sa2, gq).view(2 * m, N_OBS_ROWS, NA)
        self.opt_c.step(self.critic.backward(self.theta_c, cc, d_q))
        # temperature (the actor's distribution before its update)
        targ_temp = (b.cnt * ((p * lp).sum(-1) + SAC_TARGET_ENTROPY)).sum(1, keepdim=True)
        temp_loss = -(self.log_temp.exp() * targ_temp)
        self.opt_t.step(temp_loss)  # d/d log_temp of -exp(log_temp)*c is the loss itself
        temp1 = self.log_temp.exp()
        # actor, against the updated critics and temperature
        qn = self.critic.forward(self.theta_c, keep=False).out
        q_t = torch.minimum(qn[:m], qn[m:])
        f = temp1.unsqueeze(2) * lp - q_t
        per_state = (p * f).sum(-1)
        actor_loss = (b.cnt * per_state).sum(1)
        d_logits = b.cnt.unsqueeze(2) * p * (f - per_state.unsqueeze(2))
        self.opt_p.step(self.policy.backward(self.theta_p, cp, d_logits))
        if k % TARGET_UPDATE_INTERVAL == 0:
            self.targ_c.copy_(self.theta_c)
            self._refresh_target()
        return {"critic_loss": critic_loss, "temp_loss": temp_loss.squeeze(1), "temp": temp1.squeeze(1),
                "actor_loss": actor_loss}  # fmt: skip

    def values(self) -> torch.Tensor:
        m = self.g.m
        qc = self.critic.forward(self.theta_c, keep=False).out
        q_mean = (qc[:m] + qc[m:]) / 2
        probs = torch.softmax(self.policy.forward(self.theta_p, keep=False).out, -1)
        return q_mean.gather(2, _first_argmax(probs)).squeeze(2)

    def export(self, i: int) -> dict[str, Any]:
        g, m = self.g, self.g.m
        u, d = int(g.units[i]), int(g.layers[i])
        return {
            "critic0": self.layout.unpack(self.theta_c[i].numpy(), u, d),
            "critic1": self.layout.unpack(self.theta_c[m + i].numpy(), u, d),
            "policy": self.layout.unpack(self.theta_p[i].numpy(), u, d),
            "log_temp": float(self.log_temp[i, 0]),
        }


_IMPLS: dict[str, Any] = {
    "NFQ": _QFamily, "DQN": _QFamily, "DoubleDQN": _QFamily, "DiscreteCQL": _QFamily,
    "DiscreteBCQ": _QFamily, "DiscreteSAC": _DiscreteSAC,
}  # fmt: skip


@dataclass
class GroupResult:
    steps: list[int]
    v_hat: list[list[float]]  # per member
    losses: list[dict[str, list[float]]]
    wall_s: float


def run_group(g: Group, n_steps: int, eval_every: int) -> GroupResult:
    """Train ``g`` for ``n_steps``, evaluating after every ``eval_every`` steps."""
    t0 = time.perf_counter()
    names = LOSS_NAMES[g.algo]
    steps: list[int] = []
    v_hat: list[list[float]] = [[] for _ in g.members]
    losses: list[dict[str, list[float]]] = [{k: [] for k in names} for _ in g.members]
    with torch.no_grad():
        for start in range(0, n_steps, eval_every):
            batches = g.draw(eval_every)
            logs: dict[str, list[torch.Tensor]] = {k: [] for k in names}
            for b in batches:
                out = g.step(b)
                for k in names:
                    logs[k].append(out[k])
            steps.append(start + eval_every)
            means = {k: torch.stack(v).to(torch.float64).mean(0).tolist() for k, v in logs.items()}
            for i, v in enumerate(g.v_hat()):
                v_hat[i].append(v)
                for k in names:
                    losses[i][k].append(means[k][i])
    return GroupResult(steps, v_hat, losses, time.perf_counter() - t0)


def member_data(train: TransitionsDataset, initial_states: np.ndarray) -> MemberData:
    return MemberData(train, np.asarray(initial_states, dtype=np.int64))


def data_by_fold(folds: Mapping[int, Any]) -> dict[int, MemberData]:
    return {k: member_data(f.train, f.test_initial_states) for k, f in folds.items()}
