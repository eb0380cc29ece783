"""The ``batched`` study engine: every member of an algorithm trained at once.

See the package docstring (:mod:`emobot.learning.batched`) for what it does and how it is
checked against d3rlpy.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from typing import Any, Literal

import numpy as np

from emobot.errors import UserInputError
from emobot.learning.batched.trainer import Group, MemberData, data_by_fold, run_group
from emobot.learning.dataset import TransitionsDataset
from emobot.learning.engines import ALGOS, FoldData, Member, MemberResult, Schedule, TrainedModel
from emobot.learning.qnet import Mlp, QNet

NAME = "batched"
Grouping = Literal["all", "shape", "units"]

#: Relative cost per step, used to hand the heaviest algorithm out first (2 workers, 6 units).
_COST = {
    "DiscreteSAC": 3.0,
    "DiscreteBCQ": 1.6,
    "DiscreteCQL": 1.4,
    "DoubleDQN": 1.1,
    "DQN": 1.0,
    "NFQ": 1.0,
}


def _group_key(member: Member, grouping: Grouping) -> tuple[Any, ...]:
    hp = member.config
    if grouping == "shape":
        return (hp.units, hp.layers)
    if grouping == "units":
        return (hp.units,)
    return ()


class BatchedEngine:
    """Stacked-weights engine (the :class:`~emobot.learning.engines.Engine` protocol).

    Args:
        match_d3rlpy: initialise and sample every member exactly as ``d3rlpy.seed(seed)`` +
            ``fit()`` (imports d3rlpy to build the initial modules); otherwise the member's
            own seeded streams, same distributions, no d3rlpy.
        grouping: how members of one algorithm are split into stacks: ``all`` (one stack,
            padded to the widest/deepest member), ``units`` (one stack per width) or
            ``shape`` (per width and depth). Results do not depend on it (padding is exact).
    """

    name = NAME

    def __init__(self, match_d3rlpy: bool = False, grouping: Grouping = "all") -> None:
        if grouping not in ("all", "shape", "units"):
            raise UserInputError(
                f"batched engine: grouping must be all, shape or units, got {grouping!r}"
            )
        self.match_d3rlpy = match_d3rlpy
        self.grouping: Grouping = grouping

    def plan(self, members: Sequence[Member]) -> list[list[Member]]:
        """One work unit per algorithm, the most expensive first."""
        by_algo: dict[str, list[Member]] = {}
        for m in members:
            by_algo.setdefault(m.algo, []).append(m)
        return sorted(by_algo.values(), key=lambda u: -_COST.get(u[0].algo, 1.0) * len(u))

    def groups(
        self,
        members: Sequence[Member],
        data: Mapping[int, MemberData] | Sequence[MemberData],
        gamma: float,
    ) -> list[Group]:
        """Build the stacks of ``members`` (``data`` per fold index, or one per member)."""
        per_member = list(data) if isinstance(data, Sequence) else [data[m.fold] for m in members]
        keyed: dict[tuple[Any, ...], list[int]] = {}
        for i, m in enumerate(members):
            if m.algo not in ALGOS:
                raise UserInputError(f"unknown algorithm {m.algo!r} (one of {', '.join(ALGOS)})")
            keyed.setdefault((m.algo, *_group_key(m, self.grouping)), []).append(i)
        return [
            Group([members[i] for i in idx], [per_member[i] for i in idx], gamma, self.match_d3rlpy)
            for idx in keyed.values()
        ]

    def train(
        self, members: Sequence[Member], folds: Mapping[int, FoldData], schedule: Schedule
    ) -> list[MemberResult]:
        data = data_by_fold(folds)
        results: dict[str, MemberResult] = {}
        for g in self.groups(members, data, schedule.gamma):
            t0 = time.perf_counter()
            res = run_group(g, schedule.n_steps, schedule.eval_every)
            wall = time.perf_counter() - t0
            for i, m in enumerate(g.members):
                results[m.run_id] = MemberResult(
                    member=m,
                    steps=res.steps,
                    v_hat=res.v_hat[i],
                    losses=res.losses[i],
                    wall_s=wall / len(g.members),
                    engine=NAME,
                    extra={
                        "stack_size": len(g.members),
                        "stack_wall_s": round(wall, 3),
                        "match_d3rlpy": self.match_d3rlpy,
                    },
                )
        return [results[m.run_id] for m in members]

    def train_model(
        self, member: Member, train: TransitionsDataset, n_steps: int, gamma: float
    ) -> TrainedModel:
        (g,) = self.groups([member], [MemberData(train, np.zeros(0, dtype=np.int64))], gamma)
        run_group(g, n_steps, n_steps)
        return TrainedModel(qnet=to_qnet(member, g.impl.export(0)), native=None)


def _mlp(p: Mapping[str, np.ndarray], activation: str, head: str = "o") -> Mlp:
    hidden = sorted(k for k in p if k.startswith("W") and k[1:].isdigit())
    ws = [p[k] for k in hidden] + [p[f"W{head}"]]
    bs = [p[f"b{k[1:]}"] for k in hidden] + [p[f"b{head}"]]
    return Mlp(
        weights=[np.asarray(w, np.float32) for w in ws],
        biases=[np.asarray(b, np.float32) for b in bs],
        activation=activation,
    )  # type: ignore[arg-type]


def to_qnet(member: Member, params: Mapping[str, Any]) -> QNet:
    """The engine-neutral network of a trained member (same greedy rules as d3rlpy)."""
    act = member.config.activation
    if member.algo == "DiscreteSAC":
        return QNet(
            [_mlp(params["critic0"], act), _mlp(params["critic1"], act)],
            greedy="policy",
            actor=_mlp(params["policy"], act),
        )
    if member.algo == "DiscreteBCQ":
        from emobot.learning.batched.trainer import BCQ_ACTION_FLEXIBILITY

        return QNet(
            [_mlp(params["q"], act)],
            greedy="bcq",
            actor=_mlp(params["q"], act, head="i"),
            action_flexibility=BCQ_ACTION_FLEXIBILITY,
        )
    return QNet([_mlp(params["q"], act)], greedy="argmax_q")


def engine() -> BatchedEngine:
    """The engine the study registry loads for ``--engine batched``."""
    return BatchedEngine()
