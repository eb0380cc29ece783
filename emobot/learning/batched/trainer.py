"""One stack of members of one algorithm, trained together (the update rules of d3rlpy 2.8.1).

Every algorithm works on Q tables: each network is evaluated on the 19 observations
(:mod:`emobot.learning.batched.net`), the minibatch gathers its rows, and the gradient of the
member's loss with respect to the table is scattered back and pushed through the network by a
hand-written backward pass. The losses are d3rlpy's:

* TD error: Huber (beta 1) between Q(s, a) and r + gamma·(1 - terminal)·target, mean over the
  minibatch; the target of NFQ is the current network (d3rlpy syncs NFQ's target every step),
  of DQN max_a Q_target(s', a), of DoubleDQN/CQL Q_target(s', argmax_a Q(s', a)), of BCQ
  Q_target(s', BCQ's greedy action); targets are hard-synced after the update of every grad
  step with ``step % 8000 == 0`` counted from 0 (the first update and the 8001st).
* DiscreteCQL adds alpha·mean(logsumexp_a Q(s, a) - Q(s, a_data)), alpha = 1.
* DiscreteBCQ's imitator is a second head on the Q network's encoder, trained in the same Adam:
  NLL of the data action plus beta·mean(logp²) (beta 0.5) on the normalised log-probabilities;
  its greedy action is argmax of (Q - min Q + 1e-5) over the actions with
  logp - max logp > log(0.3).
* DiscreteSAC: two critics (target: E_pi[min_k Q_target,k(s', ·) - alpha log pi(·|s')]), then the
  temperature (log alpha, initial 0, lr 3e-4, loss -alpha·mean(E_pi[log pi] + 0.98·log 9)), then the
  actor (mean E_pi[alpha log pi - min_k Q_k(s, ·)] with the just-updated critics and alpha).

Evaluation: V̂(s0) = mean over the member's test-fold initial states of Q(s0, greedy(s0)),
Q being the mean of the critics, greedy the algorithm's own rule (argmax Q; BCQ's masked
argmax; SAC's actor argmax) — d3rlpy's ``predict``/``predict_value``.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from emobot import spaces
from emobot.learning.batched.adam import StackedAdam
from emobot.learning.batched.init import initial
from emobot.learning.batched.net import N_OBS_ROWS, ZERO_OBS, WidthStack, part_widths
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

#: Algorithms whose Q networks can share one stack (same shapes, one Adam, the same TD loss):
#: their targets differ only in which table the greedy action and its value are read from,
#: and CQL adds a term, so one stack of all their members runs one set of ops for all
#: (:class:`_QFamily`, rows told apart by masks). BCQ (a second head) and SAC do not fuse.
FUSABLE = frozenset({"NFQ", "DQN", "DoubleDQN", "DiscreteCQL"})
#: ``Group.algo`` of a stack holding members of several :data:`FUSABLE` algorithms.
FUSED = "QFamily"


@dataclass
class MemberData:
    """The training rows of a member's fold and its evaluation states."""

    train: TransitionsDataset
    initial_states: np.ndarray


@dataclass
class Batch:
    """One step's minibatch for every member, padded to the largest batch size."""

    i_sa: torch.Tensor  # long (M, Bmax): index a*19 + s into a flattened (9, 19) table
    sn: torch.Tensor  # long (M, Bmax): next observation (ZERO_OBS after a terminal step)
    r: torch.Tensor  # float (M, Bmax)
    nt: torch.Tensor  # float (M, Bmax): 1 - terminal
    cnt: torch.Tensor  # float (M, 1, 19): per state, sum over its items of 1/batch_size


def _argmax_a(x: torch.Tensor) -> torch.Tensor:
    """argmax over the actions (dim 1) of (R, 9, 19), first index on ties, keepdim."""
    return torch.max(x, 1, keepdim=True).indices


def _huber(
    y: torch.Tensor, q: torch.Tensor, mask: torch.Tensor, inv_b: torch.Tensor, w: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(mean Huber loss per row, d loss / d q) — d3rlpy's ``compute_huber_loss`` + mean."""
    diff = y - q
    ad = diff.abs()
    cond = ad < 1.0
    loss = torch.where(cond, 0.5 * diff * diff, ad - 0.5)
    mean = (loss * mask).sum(1) * inv_b
    grad = torch.where(cond, diff, torch.sign(diff)).mul_(w).neg_()
    return mean, grad


def _scatter(rows: int, index: torch.Tensor, src: torch.Tensor) -> torch.Tensor:
    """(rows, 9, 19) table of zeros with ``src`` added at the flat ``index`` (a*19 + s)."""
    return torch.zeros(rows, NA * N_OBS_ROWS).scatter_add_(1, index, src).view(rows, NA, N_OBS_ROWS)


#: Stacks of at least this many members train each width in a part of its own (no padding);
#: smaller ones pad every row to the widest (fewer ops). Measured on the paper's stacks
#: (``WidthStack``): the 576-member Q family ~12 % faster split, SAC and BCQ (144) ~7-14 %
#: slower.
SPLIT_WIDTHS_MIN_MEMBERS = 288


def stack_widths(n_members: int) -> tuple[int, ...] | None:
    """``WidthStack`` parts for a stack of ``n_members``: None (one per width) or one padded."""
    return None if n_members >= SPLIT_WIDTHS_MIN_MEMBERS else (1 << 30,)


def _sort_key(m: Member, widths: tuple[int, ...] | None) -> tuple[Any, ...]:
    hp = m.config
    # one run per part of the WidthStack, in it 1-layer rows first (its layout), then runs of
    # equal activation and runs of equal learning rate (one fused-Adam view per rate)
    part = int(part_widths(np.array([hp.units]), widths)[0])
    return (
        part, hp.layers, hp.activation != "relu", hp.lr, hp.units, hp.batch_size, m.algo, m.fold,
        m.seed,
    )  # fmt: skip


class Group:
    """Members trained in lock step as one stack (ordered by :func:`_sort_key`).

    The members are of one algorithm, or of several :data:`FUSABLE` ones (``algo`` is then
    :data:`FUSED`; ``algos`` always says each member's).
    """

    def __init__(
        self,
        members: Sequence[Member],
        data: Sequence[MemberData],
        gamma: float,
        match_d3rlpy: bool,
        device: str = "cpu",
    ) -> None:
        self.device = torch.device(device)
        #: the WidthStack parts (see :func:`stack_widths`)
        self.widths = stack_widths(len(members))
        order = sorted(range(len(members)), key=lambda i: _sort_key(members[i], self.widths))
        members = [members[i] for i in order]
        data = [data[i] for i in order]
        self.members = members
        self.algos = [m.algo for m in members]
        kinds = set(self.algos)
        if len(kinds) > 1 and not kinds <= FUSABLE:
            raise ValueError(
                f"a group holds members of one algorithm or of {sorted(FUSABLE)}, "
                f"got {sorted(kinds)}"
            )
        self.algo = self.algos[0] if len(kinds) == 1 else FUSED
        #: loss names reported for each member (its algorithm's)
        self.loss_names = [LOSS_NAMES[a] for a in self.algos]
        self.m = len(members)
        self._gamma = gamma
        hps = [m.config for m in members]
        self.units = np.array([h.units for h in hps])
        self.layers = np.array([h.layers for h in hps])
        self.relu = np.array([h.activation == "relu" for h in hps])
        self.lr = np.array([h.lr for h in hps], dtype=np.float64)
        self.bsz = np.array([h.batch_size for h in hps])
        self.bmax = int(self.bsz.max())

        # training rows of every member's fold, concatenated once per distinct fold
        self._data = data
        arrays = []
        offsets = []
        off = 0
        seen: dict[int, int] = {}
        for d in data:
            key = id(d.train)
            if key not in seen:
                tr = d.train
                st = tr.state.astype(np.int64)
                nxt = np.where(tr.terminal, ZERO_OBS, tr.next_state).astype(np.int64)
                arrays.append(
                    (
                        tr.action.astype(np.int64) * N_OBS_ROWS + st,
                        nxt,
                        tr.reward.astype(np.float32),
                        (~tr.terminal.astype(bool)).astype(np.float32),
                        st,
                    )
                )
                seen[key] = off
                off += len(tr)
            offsets.append(seen[key])
        self._cols = [np.concatenate([a[j] for a in arrays]) for j in range(5)]
        self._offsets = np.array(offsets, dtype=np.int64)
        self._n = np.array([len(d.train) for d in data])
        if (self._n < 1).any():
            raise ValueError("a member has no training transitions")

        inits = [
            initial(mem, int(n), gamma, match_d3rlpy)
            for mem, n in zip(members, self._n, strict=True)
        ]
        self._rngs = [i[2] for i in inits]
        # seed for seed: the single-tensor Adam sequence d3rlpy runs; otherwise torch's fused
        # Adam kernel (same formula in one pass, rounding may differ by an ulp)
        self.fused_adam = not match_d3rlpy
        # initial values come from CPU generators (and d3rlpy's CPU modules); every tensor of
        # training lives on the stack's device (as torch's default device only off the CPU:
        # the context is a TorchFunctionMode, which slows every op it covers)
        on_device = (
            contextlib.nullcontext() if self.device.type == "cpu" else torch.device(self.device)
        )
        with on_device:
            self.gamma32 = torch.tensor(self._gamma, dtype=torch.float32)
            ar = np.arange(self.bmax)
            self.mask = torch.as_tensor((ar[None, :] < self.bsz[:, None]).astype(np.float32))
            self.inv_b = torch.as_tensor((1.0 / self.bsz).astype(np.float32))
            self.w = self.mask * self.inv_b[:, None]
            self.impl = _IMPLS[self.algo if self.algo != FUSED else "DQN"](
                self, [i[0] for i in inits], np.array([i[1] for i in inits])
            )
        self.step_count = 0

    # -- minibatches
    def draw(self, n_steps: int) -> list[Batch]:
        """Minibatches for the next ``n_steps`` of every member, each from its own stream."""
        idx = np.zeros((n_steps, self.m, self.bmax), dtype=np.int64)
        for i, rng in enumerate(self._rngs):
            b = int(self.bsz[i])
            idx[:, i, :b] = rng.randint(int(self._n[i]), size=(n_steps, b))
        gidx = idx + self._offsets[None, :, None]
        i_sa, sn, r, nt, s = (torch.as_tensor(col[gidx]) for col in self._cols)
        w = self.w.expand(n_steps, -1, -1).contiguous()
        cnt = torch.zeros(n_steps, self.m, N_OBS_ROWS).scatter_add_(2, s, w).unsqueeze(2)
        return [Batch(i_sa[t], sn[t], r[t], nt[t], cnt[t]) for t in range(n_steps)]

    def step(self, batch: Batch) -> dict[str, torch.Tensor]:
        out = self.impl.step(batch, self.step_count)
        self.step_count += 1
        return out

    def values(self) -> np.ndarray:
        """Q(s, greedy(s)) on the 19 observations, float32 (M, 19)."""
        return self.impl.values().cpu().numpy()

    def v_hat(self) -> list[float]:
        vals = self.values()
        out = []
        for i, d in enumerate(self._data):
            s0 = np.asarray(d.initial_states, dtype=np.int64)
            # float32 mean, as np.mean over d3rlpy's float32 predict_value output
            out.append(float(np.mean(vals[i, s0])) if len(s0) else float("nan"))
        return out

    def export(self, i: int) -> dict[str, Any]:
        """Unpadded parameters of member ``i`` (Group order)."""
        return self.impl.export(i)


class _QFamily:
    """NFQ, DQN, DoubleDQN, DiscreteCQL and DiscreteBCQ (one Q network, one Adam)."""

    def __init__(
        self, g: Group, nets: Sequence[dict[str, dict[str, np.ndarray]]], log_temp: np.ndarray
    ) -> None:
        self.g = g
        self.algo = g.algo
        self.bcq = g.algo == "DiscreteBCQ"
        self.net = WidthStack(g.units, g.layers, g.relu, NA, NA if self.bcq else 0, g.widths)
        self.theta = self.net.pack([n["q"] for n in nets])
        self.grad = torch.zeros_like(self.theta)
        self.opt = StackedAdam(
            self.theta, g.lr, self.net.segments(), self.net.real_mask(), g.fused_adam
        )
        self.targ = self.theta.clone()
        if self.algo == FUSED:
            algos = np.array(g.algos)

            def rows(*names: str) -> torch.Tensor:
                return torch.as_tensor(np.isin(algos, names).reshape(-1, 1, 1))

            # greedy action read from the target table (DQN) or the online one (the others);
            # its value from the online table (NFQ: target = current network) or the target
            self.argmax_from_target = rows("DQN")
            self.value_from_online = rows("NFQ")
            self.cql_rows = rows("DiscreteCQL")
            self.cql_f = self.cql_rows.to(torch.float32)
        self._refresh_target()

    def _refresh_target(self) -> None:
        if self.algo == "NFQ":
            return
        t = self.net.forward(self.targ, keep=False).out
        self.t_table = t
        self.t_max = t.amax(1)

    @staticmethod
    def _bcq_action(q: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
        return _QFamily._bcq_greedy(q, logits - torch.logsumexp(logits, 1, keepdim=True))

    @staticmethod
    def _bcq_greedy(q: torch.Tensor, lp: torch.Tensor) -> torch.Tensor:
        """BCQ's greedy action from Q and the imitator's normalised log-probabilities."""
        allowed = (lp - lp.amax(1, keepdim=True)) > math.log(BCQ_ACTION_FLEXIBILITY)
        norm = q - q.amin(1, keepdim=True) + 1e-5
        return _argmax_a(norm * allowed)

    def _step_fused(self, b: Batch, k: int) -> dict[str, torch.Tensor]:
        """NFQ, DQN, DoubleDQN and CQL rows in one stack: the same values, row by row.

        max_a T(s', a) is taken as T(s', argmax_a T) (the same number), so every row's target
        is ``T.gather(argmax A)`` with (A, T) = (online, online) for NFQ, (target, target) for
        DQN, (online, target) for DoubleDQN and CQL; CQL's term is added where its mask is 1
        (x - w·0 and x + 0 leave the other rows' numbers unchanged).
        """
        g, m = self.g, self.g.m
        c = self.net.forward(self.theta)
        q_tab = c.out
        a_star = _argmax_a(torch.where(self.argmax_from_target, self.t_table, q_tab))
        tv_s = torch.where(self.value_from_online, q_tab, self.t_table).gather(1, a_star)
        y = b.r + g.gamma32 * tv_s.squeeze(1).gather(1, b.sn) * b.nt
        q = q_tab.reshape(m, -1).gather(1, b.i_sa)
        td, gq = _huber(y, q, g.mask, g.inv_b, g.w)
        lse = torch.logsumexp(q_tab, 1, keepdim=True)
        cons = (b.cnt * lse).sum((1, 2)) - (q * g.w).sum(1)
        cnt_cql = b.cnt * self.cql_f
        d_q = _scatter(m, b.i_sa, gq - g.w * self.cql_f[:, 0]).add_(
            cnt_cql * torch.exp(q_tab - lse)
        )
        self.opt.step(self.net.backward(self.theta, c, d_q, self.grad))
        if k % TARGET_UPDATE_INTERVAL == 0:
            self.targ.copy_(self.theta)
            self._refresh_target()
        loss = torch.where(self.cql_rows[:, 0, 0], td + CQL_ALPHA * cons, td)
        return {"loss": loss, "td_loss": td, "conservative_loss": cons}

    def step(self, b: Batch, k: int) -> dict[str, torch.Tensor]:
        if self.algo == FUSED:
            return self._step_fused(b, k)
        g, m = self.g, self.g.m
        c = self.net.forward(self.theta)
        q_tab = c.out  # (M, 9, 19)
        if self.algo == "NFQ":  # target network = the current one (synced every step)
            tv_s = q_tab.amax(1)
        elif self.algo == "DQN":
            tv_s = self.t_max
        else:
            if self.bcq:  # the imitator's log-probabilities serve its loss below too
                lp = c.extra - torch.logsumexp(c.extra, 1, keepdim=True)
                a_star = self._bcq_greedy(q_tab, lp)
            else:
                a_star = _argmax_a(q_tab)
            tv_s = self.t_table.gather(1, a_star).squeeze(1)
        y = b.r + g.gamma32 * tv_s.gather(1, b.sn) * b.nt
        q = q_tab.reshape(m, -1).gather(1, b.i_sa)
        td, gq = _huber(y, q, g.mask, g.inv_b, g.w)
        d_extra = None
        if self.algo == "DiscreteCQL":
            lse = torch.logsumexp(q_tab, 1, keepdim=True)
            cons = (b.cnt * lse).sum((1, 2)) - (q * g.w).sum(1)
            d_q = _scatter(m, b.i_sa, gq - g.w).add_(b.cnt * torch.exp(q_tab - lse))
            out = {"loss": td + CQL_ALPHA * cons, "td_loss": td, "conservative_loss": cons}
        else:
            d_q = _scatter(m, b.i_sa, gq)
            if self.bcq:
                p = torch.exp(lp)
                nll = -(lp.reshape(m, -1).gather(1, b.i_sa) * g.w).sum(1)
                pen = (BCQ_BETA / NA) * (b.cnt * (lp * lp)).sum((1, 2))
                imi = nll + pen
                gl = (
                    ((2 * BCQ_BETA / NA) * b.cnt * lp)
                    .view(m, -1)
                    .scatter_add_(1, b.i_sa, -g.w)
                    .view_as(lp)
                )
                d_extra = gl - p * gl.sum(1, keepdim=True)
                out = {"loss": td + imi, "td_loss": td, "imitator_loss": imi}
            else:
                out = {"loss": td}
        self.opt.step(self.net.backward(self.theta, c, d_q, self.grad, d_extra))
        if self.algo != "NFQ" and k % TARGET_UPDATE_INTERVAL == 0:
            self.targ.copy_(self.theta)
            self._refresh_target()
        return out

    def values(self) -> torch.Tensor:
        c = self.net.forward(self.theta, keep=False)
        if self.bcq:
            return c.out.gather(1, self._bcq_action(c.out, c.extra)).squeeze(1)
        return c.out.amax(1)

    def export(self, i: int) -> dict[str, Any]:
        return {"q": self.net.unpack(self.theta, i)}


class _DiscreteSAC:
    """Two critics (one stack of 2M rows), a categorical actor and a temperature per member.

    Restructured for fewer ops per step, with d3rlpy's arithmetic: the critics' forward pass
    after their update (which the actor's loss needs) is kept and serves the next step's critic
    update (the same parameters), so each step runs one critic forward instead of two; and
    the temperatures sit at the end of the critics' parameter buffer, so one Adam call updates
    both (each element has its own learning rate; the step counts are equal).
    """

    def __init__(
        self, g: Group, nets: Sequence[dict[str, dict[str, np.ndarray]]], log_temp: np.ndarray
    ) -> None:
        self.g = g
        m = g.m
        # critic rows: (member, critic k) sorted by (part, layers, activation, lr, k, member),
        # so each WidthStack part is one run (members are in Group order, sorted by part),
        # 1-layer rows come first in it, each activation is one run per depth (as in a member
        # stack) and each learning rate one run within those (fewer views for the fused Adam)
        part = part_widths(g.units, g.widths)
        pairs = sorted(
            ((i, k) for i in range(m) for k in (0, 1)),
            key=lambda ik: (
                part[ik[0]], g.layers[ik[0]], not g.relu[ik[0]], g.lr[ik[0]], ik[1], ik[0]
            ),
        )  # fmt: skip
        rm = np.array([i for i, _ in pairs])
        which = np.array([k for _, k in pairs])
        self.row_of = [
            torch.as_tensor(np.flatnonzero(which == k)[np.argsort(rm[which == k])]) for k in (0, 1)
        ]
        self.row_member = torch.as_tensor(rm)
        self.critic = WidthStack(g.units[rm], g.layers[rm], g.relu[rm], widths=g.widths)
        self.policy = WidthStack(g.units, g.layers, g.relu, widths=g.widths)
        size = self.critic.size
        packed = self.critic.pack([nets[i][f"critic{k}"] for i, k in zip(rm, which, strict=True)])
        # [critic parameters | log temperature per member]: one buffer, one Adam
        self._buf_c = torch.cat(
            [packed, torch.as_tensor(np.asarray(log_temp, dtype=np.float32).reshape(m))]
        )
        self.theta_c = self._buf_c[:size]
        self.log_temp = self._buf_c[size:].view(m, 1)
        self._gbuf_c = torch.zeros_like(self._buf_c)
        self.grad_c = self._gbuf_c[:size]
        self.grad_t = self._gbuf_c[size:].view(m, 1)
        self.theta_p = self.policy.pack([n["policy"] for n in nets])
        self.grad_p = torch.zeros_like(self.theta_p)
        rows = self.critic.rows
        self.opt_c = StackedAdam(
            self._buf_c,
            np.concatenate([g.lr[rm], np.full(m, SAC_TEMP_LR)]),
            [*self.critic.segments(), (size, size + m, rows, rows + m)],
            torch.cat([self.critic.real_mask(), torch.ones(m, dtype=torch.bool)]),
            g.fused_adam,
        )
        self.opt_p = StackedAdam(
            self.theta_p, g.lr, self.policy.segments(), self.policy.real_mask(), g.fused_adam
        )
        self.targ_c = self.theta_c.clone()
        self.mask_r = g.mask[self.row_member]
        self.inv_b_r = g.inv_b[self.row_member]
        self.w_r = g.w[self.row_member]
        self._refresh_target()
        #: the critics' forward pass at their current parameters (kept for the backward pass)
        self._cc = self.critic.forward(self.theta_c)

    def _pair(self, table: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return table.index_select(0, self.row_of[0]), table.index_select(0, self.row_of[1])

    def _refresh_target(self) -> None:
        t0, t1 = self._pair(self.critic.forward(self.targ_c, keep=False).out)
        self.t_min = torch.minimum(t0, t1)

    def step(self, b: Batch, k: int) -> dict[str, torch.Tensor]:
        g = self.g
        cp = self.policy.forward(self.theta_p)
        logits = cp.out
        lp = logits - torch.logsumexp(logits, 1, keepdim=True)  # Categorical's normalised logits
        p = torch.exp(lp)
        temp0 = self.log_temp.exp()
        tv_s = (p * (self.t_min - temp0.unsqueeze(2) * lp)).sum(1)
        y = b.r + g.gamma32 * tv_s.gather(1, b.sn) * b.nt
        # critics (their forward pass: the one kept from the previous step's actor update)
        cc = self._cc
        i_sa = b.i_sa.index_select(0, self.row_member)
        rows = self.critic.rows
        q = cc.out.reshape(rows, -1).gather(1, i_sa)
        td, gq = _huber(y.index_select(0, self.row_member), q, self.mask_r, self.inv_b_r, self.w_r)
        critic_loss = td.index_select(0, self.row_of[0]) + td.index_select(0, self.row_of[1])
        self.critic.backward(self.theta_c, cc, _scatter(rows, i_sa, gq), self.grad_c)
        # temperature, with the actor's distribution before its update; d/dx of -exp(x)*c is
        # itself. Critics and temperature are independent: one Adam step updates both.
        targ_temp = (b.cnt * (p * lp).sum(1, keepdim=True)).sum((1, 2)).unsqueeze(
            1
        ) + SAC_TARGET_ENTROPY
        torch.mul(temp0, targ_temp, out=self.grad_t).neg_()
        self.opt_c.step(self._gbuf_c)
        temp1 = self.log_temp.exp().unsqueeze(2)
        # actor, against the updated critics and temperature
        self._cc = cc = self.critic.forward(self.theta_c)
        q0, q1 = self._pair(cc.out)
        f = temp1 * lp - torch.minimum(q0, q1)
        per_state = (p * f).sum(1, keepdim=True)
        actor_loss = (b.cnt * per_state).sum((1, 2))
        d_logits = b.cnt * p * (f - per_state)
        self.opt_p.step(self.policy.backward(self.theta_p, cp, d_logits, self.grad_p))
        if k % TARGET_UPDATE_INTERVAL == 0:
            self.targ_c.copy_(self.theta_c)
            self._refresh_target()
        return {"critic_loss": critic_loss, "actor_loss": actor_loss}

    def values(self) -> torch.Tensor:
        q0, q1 = self._pair(self._cc.out)
        q_mean = (q0 + q1) / 2
        probs = torch.softmax(self.policy.forward(self.theta_p, keep=False).out, 1)
        return q_mean.gather(1, _argmax_a(probs)).squeeze(1)

    def export(self, i: int) -> dict[str, Any]:
        return {
            "critic0": self.critic.unpack(self.theta_c, int(self.row_of[0][i])),
            "critic1": self.critic.unpack(self.theta_c, int(self.row_of[1][i])),
            "policy": self.policy.unpack(self.theta_p, i),
            "log_temp": float(self.log_temp[i, 0]),
        }


_IMPLS: dict[str, type[_QFamily] | type[_DiscreteSAC]] = {
    "NFQ": _QFamily,
    "DQN": _QFamily,
    "DoubleDQN": _QFamily,
    "DiscreteCQL": _QFamily,
    "DiscreteBCQ": _QFamily,
    "DiscreteSAC": _DiscreteSAC,
}


@dataclass
class GroupResult:
    steps: list[int]
    v_hat: list[list[float]]  # per member, Group order
    losses: list[dict[str, list[float]]]
    wall_s: float


@contextlib.contextmanager
def cpu_settings() -> Iterator[None]:
    """One torch thread and denormals flushed while training, restored afterwards.

    Tensors of a few hundred kB gain nothing from intra-op threads and lose a lot when the
    cores are shared (the study runs one single-threaded process per core instead); tiny Adam
    moments turn denormal and are ~100x slower. Flushing goes back to torch's default (off),
    as torch cannot report the previous mode.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    supported = torch.set_flush_denormal(True)
    try:
        yield
    finally:
        if supported:
            torch.set_flush_denormal(False)
        torch.set_num_threads(threads)


#: Steps between two progress reports of a stack (a report costs one Python call).
PROGRESS_EVERY = 25


#: Steps of a stack's first minibatch draw: drawing a whole evaluation interval for a large
#: stack takes a noticeable fraction of a second, and the first step should come at once.
FIRST_DRAW = 4


def _batches(g: Group, n_steps: int) -> Iterator[Batch]:
    """The next ``n_steps`` minibatches; the stack's very first few drawn on their own.

    Every member's indices come from its own RandomState in order, and ``randint`` draws in
    pieces continue the stream exactly as one draw would, so the split changes no number.
    """
    if g.step_count == 0 and n_steps > FIRST_DRAW:
        yield from g.draw(FIRST_DRAW)
        n_steps -= FIRST_DRAW
    yield from g.draw(n_steps)


def run_group(
    g: Group, n_steps: int, eval_every: int, progress: Callable[[int], None] | None = None
) -> GroupResult:
    """Train ``g`` for ``n_steps``, evaluating after every ``eval_every`` steps.

    ``progress`` (if given) is called with member-steps (``g.m`` per step) as training goes.
    """
    t0 = time.perf_counter()
    names = sorted({k for ns in g.loss_names for k in ns})
    steps: list[int] = []
    v_hat: list[list[float]] = [[] for _ in g.members]
    losses: list[dict[str, list[float]]] = [{k: [] for k in ns} for ns in g.loss_names]
    # the device as torch's default only off the CPU: torch.device(...) as a context is a
    # TorchFunctionMode, which puts Python into every op's dispatch
    on_device = contextlib.nullcontext() if g.device.type == "cpu" else torch.device(g.device)
    with torch.no_grad(), cpu_settings(), on_device:
        for start in range(0, n_steps, eval_every):
            logs: dict[str, list[torch.Tensor]] = {k: [] for k in names}
            pending = 0
            for b in _batches(g, eval_every):
                out = g.step(b)
                for k in names:
                    logs[k].append(out[k])
                pending += 1
                # the first step is reported at once: the bar moves as soon as training does
                if progress is not None and (pending == PROGRESS_EVERY or g.step_count == 1):
                    progress(pending * g.m)
                    pending = 0
            if progress is not None and pending:
                progress(pending * g.m)
            steps.append(start + eval_every)
            # d3rlpy logs float(loss) each step and reports np.mean of them per epoch
            means = {k: torch.stack(v).to(torch.float64).mean(0).tolist() for k, v in logs.items()}
            for i, v in enumerate(g.v_hat()):
                v_hat[i].append(v)
                for k in g.loss_names[i]:
                    losses[i][k].append(means[k][i])
    return GroupResult(steps, v_hat, losses, time.perf_counter() - t0)


def data_by_fold(folds: Mapping[int, Any]) -> dict[int, MemberData]:
    """:class:`MemberData` per fold index from the study's ``FoldData``."""
    return {
        k: MemberData(f.train, np.asarray(f.test_initial_states, dtype=np.int64))
        for k, f in folds.items()
    }
