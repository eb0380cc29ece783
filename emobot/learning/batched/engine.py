"""The ``batched`` study engine: every member of an algorithm trained at once.

See the package docstring (:mod:`emobot.learning.batched`) for what it does and how it is
checked against d3rlpy.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from emobot.errors import UserInputError
from emobot.learning.dataset import TransitionsDataset
from emobot.learning.engines import (
    ALGOS,
    Activation,
    FoldData,
    Member,
    MemberResult,
    ProgressFn,
    ResultsFn,
    Schedule,
    TrainedModel,
)
from emobot.learning.qnet import Mlp, QNet

if TYPE_CHECKING:
    from emobot.learning.batched.trainer import Group, MemberData

# torch (through .trainer) is imported only where stacks are built: the study's parent
# process resolves the engine, plans and pickles it without loading torch

NAME = "batched"
Grouping = Literal["all", "shape", "units"]

#: Cost of one training step of a stack, ms of one core: (fixed, per member). The fixed part is
#: the ops a step dispatches whatever the stack's size, the per-member part its arithmetic
#: (a stack pads its members to the widest, so this is for paper-grid stacks of mixed widths).
#: Measured by ``bench/bench_study_batched.py --calibrate 300`` (full and quarter paper-grid
#: stacks of each kind, the faster of two runs) on the 2-core machine, quiet (load 1.1),
#: 2026-12-17 evening; only the ratios matter. They move with the load: the figures measured
#: at load 5 the same morning (SAC 3.5 + 0.070, BCQ 2.7 + 0.037, Q family 1.94 + 0.0255 per
#: member) put relatively less on SAC and left the paper study's SAC worker 18 % longer than
#: the other on a quiet machine (84.3 against 71.7 s of CPU, 86.7 s wall); these balance it
#: (75.7 against 74.9 s, 77.9 s wall). A study normally has the machine to itself.
_STACK_COST: dict[str, tuple[float, float]] = {
    "DiscreteSAC": (0.964, 0.0393),
    "DiscreteBCQ": (0.778, 0.018),
    "QFamily": (1.089, 0.0106),  # NFQ, DQN, DoubleDQN and DiscreteCQL members in one stack
}
#: An unfused Q-family stack (``fuse=False``): the fused stack's costs, CQL's extra term on top.
_Q_ALONE = {"NFQ": 1.0, "DQN": 1.0, "DoubleDQN": 1.0, "DiscreteCQL": 1.25}
#: Algorithms sharing one stack in a unit, and that stack's name (see ``trainer.FUSABLE``;
#: repeated here so that planning does not import torch).
_FUSABLE = frozenset({"NFQ", "DQN", "DoubleDQN", "DiscreteCQL"})
_FUSED = "QFamily"
#: Largest number of assignments of stacks to workers searched exhaustively (else greedy LPT).
_EXACT_LIMIT = 50_000
#: A stack is split across workers only where that shortens the longest worker's time by at
#: least this fraction (each piece pays the fixed cost again, so the total CPU grows).
_MIN_SPLIT_GAIN = 0.02


def _kind_cost(kind: str) -> tuple[float, float]:
    """(fixed, per member) ms per step of a stack of ``kind`` (an algorithm or the fused family)."""
    if kind in _STACK_COST:
        return _STACK_COST[kind]
    if kind in _Q_ALONE:
        fixed, per = _STACK_COST[_FUSED]
        return fixed, per * _Q_ALONE[kind]
    return _STACK_COST["DiscreteBCQ"]


def _kind(stack: Sequence[Member]) -> str:
    algos = {m.algo for m in stack}
    return _FUSED if len(algos) > 1 and algos <= _FUSABLE else stack[0].algo


def _cost(stack: Sequence[Member]) -> float:
    """Modelled ms of one core per training step of ``stack`` (one stack: see ``_STACK_COST``)."""
    if not stack:
        return 0.0
    fixed, per = _kind_cost(_kind(stack))
    return fixed + per * len(stack)


def unit_cost(unit: Sequence[Member], fuse: bool = True) -> float:
    """Modelled ms per training step of a work unit: the sum over the stacks it trains as."""
    by_kind: dict[str, list[Member]] = {}
    for m in unit:
        by_kind.setdefault(_FUSED if fuse and m.algo in _FUSABLE else m.algo, []).append(m)
    return sum(_cost(st) for st in by_kind.values())


def balance(stacks: Sequence[list[Member]], workers: int) -> list[list[list[Member]]]:
    """Split ``stacks`` into ``workers`` bins of nearly equal cost (the makespan minimised).

    Whole stacks first: exhaustive for small cases (the paper's 3-6 stacks on 2-4 workers),
    longest-processing-time first otherwise. Then, while it shortens the longest bin by at
    least ``_MIN_SPLIT_GAIN``, part of one of its stacks moves to the shortest bin (there it
    joins the stack of its kind, or starts one and pays that stack's fixed cost): the paper's
    3 fused stacks on 2 workers leave one worker ~15 % longer than the other otherwise. The
    members that move are spread evenly over the stack's order, so both pieces keep its mix of
    shapes. Bins are returned heaviest first, each with its stacks heaviest first; empty bins
    are dropped.
    """
    order = sorted(stacks, key=_cost, reverse=True)
    costs = [_cost(st) for st in order]
    k = max(1, min(workers, len(order)))
    if k**len(order) <= _EXACT_LIMIT:
        best: tuple[float, tuple[int, ...]] | None = None
        for assign in itertools.product(range(k), repeat=len(order)):
            if assign and assign[0] != 0:  # bins are interchangeable: first stack in bin 0
                continue
            loads = [0.0] * k
            for c, b in zip(costs, assign, strict=True):
                loads[b] += c
            span = max(loads)
            if best is None or span < best[0] - 1e-12:
                best = (span, assign)
        assert best is not None
        assignment = list(best[1])
    else:
        loads = [0.0] * k
        assignment = []
        for c in costs:
            b = loads.index(min(loads))
            loads[b] += c
            assignment.append(b)
    # bins as {kind: members}; the split pass may use workers left empty above
    bins: list[dict[str, list[Member]]] = [{} for _ in range(max(1, workers))]
    for st, b in zip(order, assignment, strict=True):
        bins[b].setdefault(_kind(st), []).extend(st)
    _split_pass(bins)
    out = [sorted(b.values(), key=_cost, reverse=True) for b in bins if b]
    return sorted(out, key=lambda b: -sum(_cost(st) for st in b))


def _split_pass(bins: list[dict[str, list[Member]]]) -> None:
    """Move parts of stacks from the longest bin to the shortest while that pays (in place)."""

    def load(b: dict[str, list[Member]]) -> float:
        return sum(_cost(st) for st in b.values())

    for _ in range(4 * len(bins) + 8):
        loads = [load(b) for b in bins]
        hi, lo = loads.index(max(loads)), loads.index(min(loads))
        if hi == lo:
            return
        best: tuple[float, str, int] | None = None
        for kind, st in bins[hi].items():
            n = len(st)
            if n < 2:
                continue
            fixed, per = _kind_cost(kind)
            extra = 0.0 if kind in bins[lo] else fixed
            x = round((loads[hi] - loads[lo] - extra) / (2 * per)) if per > 0 else 0
            x = min(max(x, 1), n - 1)
            span = max(loads[hi] - per * x, loads[lo] + extra + per * x)
            if best is None or span < best[0]:
                best = (span, kind, x)
        if best is None or best[0] > loads[hi] * (1 - _MIN_SPLIT_GAIN):
            return
        _, kind, x = best
        st = bins[hi][kind]
        picks = {i * len(st) // x for i in range(x)}  # evenly spread over the stack's order
        bins[lo].setdefault(kind, []).extend(st[i] for i in sorted(picks))
        bins[hi][kind] = [m for i, m in enumerate(st) if i not in picks]


def check_device(device: str) -> str:
    """``device`` if it names a device the engine supports (``cpu``, ``cuda``, ``cuda:N``).

    Checked without importing torch (the study's parent process stays light); whether the
    device exists is checked where the stacks are built.

    Raises:
        UserInputError: any other string.
    """
    kind, _, index = device.partition(":")
    if kind == "cpu" and not index:
        return device
    if kind == "cuda" and (not index or index.isdigit()):
        return device
    raise UserInputError(f"--device: {device!r} is not cpu, cuda or cuda:N")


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
        device: torch device of the stacks (``cpu``, ``cuda``, ``cuda:1``): the same stacks
            and the same operations; initial weights and minibatch indices are still drawn on
            the CPU, so a member's streams do not depend on the device.
        fuse: members of NFQ, DQN, DoubleDQN and DiscreteCQL in one work unit share one stack
            (fewer, larger ops per step; the same numbers row by row). False: one stack per
            algorithm.
    """

    name = NAME

    def __init__(
        self,
        match_d3rlpy: bool = False,
        grouping: Grouping = "all",
        device: str = "cpu",
        fuse: bool = True,
    ) -> None:
        if grouping not in ("all", "shape", "units"):
            raise UserInputError(
                f"batched engine: grouping must be all, shape or units, got {grouping!r}"
            )
        self.match_d3rlpy = match_d3rlpy
        self.grouping: Grouping = grouping
        self.device = check_device(device)
        self.fuse = fuse

    def plan(self, members: Sequence[Member], workers: int = 1) -> list[list[Member]]:
        """Work units of stacks.

        One process (``workers=1``): one unit per stack, the most expensive first. A pool:
        one unit per worker, each holding several stacks, balanced by the modelled cost per
        step (:func:`balance`): whole stacks where that balances, else part of a stack moves
        to a shorter worker (so also when there are fewer stacks than workers). A stack is
        one algorithm's members, or with ``fuse`` all members of the fusable Q family (NFQ,
        DQN, DoubleDQN, DiscreteCQL) together.
        """
        by_algo: dict[str, list[Member]] = {}
        for m in members:
            key = _FUSED if self.fuse and m.algo in _FUSABLE else m.algo
            by_algo.setdefault(key, []).append(m)
        stacks = sorted(by_algo.values(), key=_cost, reverse=True)
        if workers <= 1:
            return stacks
        return [[m for st in unit for m in st] for unit in balance(stacks, workers)]

    def stacks(self, members: Sequence[Member]) -> list[list[int]]:
        """Indices into ``members`` of each stack, the most expensive first (nothing built).

        Raises:
            UserInputError: an unknown algorithm.
        """
        keyed: dict[tuple[Any, ...], list[int]] = {}
        for i, m in enumerate(members):
            if m.algo not in ALGOS:
                raise UserInputError(f"unknown algorithm {m.algo!r} (one of {', '.join(ALGOS)})")
            kind = _FUSED if self.fuse and m.algo in _FUSABLE else m.algo
            keyed.setdefault((kind, *_group_key(m, self.grouping)), []).append(i)
        return sorted(keyed.values(), key=lambda idx: -_cost([members[i] for i in idx]))

    def build(
        self,
        members: Sequence[Member],
        data: Mapping[int, MemberData] | Sequence[MemberData],
        gamma: float,
    ) -> Group:
        """One stack of ``members`` (one of :meth:`stacks`; ``data`` as for :meth:`groups`)."""
        from emobot.learning.batched.trainer import Group

        per_member = list(data) if isinstance(data, Sequence) else [data[m.fold] for m in members]
        self._require_device()
        return Group(members, per_member, gamma, self.match_d3rlpy, self.device)

    def groups(
        self,
        members: Sequence[Member],
        data: Mapping[int, MemberData] | Sequence[MemberData],
        gamma: float,
    ) -> list[Group]:
        """Build the stacks of ``members`` (``data`` per fold index, or one per member)."""
        per_member = list(data) if isinstance(data, Sequence) else [data[m.fold] for m in members]
        return [
            self.build([members[i] for i in idx], [per_member[i] for i in idx], gamma)
            for idx in self.stacks(members)
        ]

    def _require_device(self) -> None:
        if self.device == "cpu":
            return
        import torch

        if self.device.startswith("cuda"):
            if not torch.cuda.is_available():
                raise UserInputError(
                    f"--device {self.device}: no CUDA device here (torch {torch.__version__}, "
                    f"CUDA build {torch.version.cuda or 'none'})"
                )
            index = int(self.device.partition(":")[2] or 0)
            if index >= torch.cuda.device_count():
                raise UserInputError(
                    f"--device {self.device}: only {torch.cuda.device_count()} CUDA device(s)"
                )

    def train(
        self,
        members: Sequence[Member],
        folds: Mapping[int, FoldData],
        schedule: Schedule,
        progress: ProgressFn | None = None,
        on_results: ResultsFn | None = None,
    ) -> list[MemberResult]:
        """Train the unit stack by stack (heaviest first), reporting each stack's results."""
        from emobot.learning.batched.trainer import data_by_fold, run_group
        data = data_by_fold(folds)
        results: dict[str, MemberResult] = {}
        # each stack built just before it trains: the first one starts as soon as it can
        for idx in self.stacks(members):
            g = self.build([members[i] for i in idx], data, schedule.gamma)
            t0 = time.perf_counter()
            res = run_group(g, schedule.n_steps, schedule.eval_every, progress)
            wall = time.perf_counter() - t0
            mine = []
            for i, m in enumerate(g.members):
                results[m.run_id] = r = MemberResult(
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
                mine.append(r)
            if on_results is not None:
                on_results(mine)
        return [results[m.run_id] for m in members]

    def train_model(
        self, member: Member, train: TransitionsDataset, n_steps: int, gamma: float
    ) -> TrainedModel:
        from emobot.learning.batched.trainer import MemberData, run_group

        (g,) = self.groups([member], [MemberData(train, np.zeros(0, dtype=np.int64))], gamma)
        run_group(g, n_steps, n_steps)
        return TrainedModel(qnet=to_qnet(member, g.impl.export(0)), native=None)


def _mlp(p: Mapping[str, np.ndarray], activation: Activation, head: str = "o") -> Mlp:
    hidden = sorted(k for k in p if k.startswith("W") and k[1:].isdigit())
    ws = [p[k] for k in hidden] + [p[f"W{head}"]]
    bs = [p[f"b{k[1:]}"] for k in hidden] + [p[f"b{head}"]]
    return Mlp(
        weights=[np.asarray(w, np.float32) for w in ws],
        biases=[np.asarray(b, np.float32) for b in bs],
        activation=activation,
    )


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
