"""The training-engine interface of the study (DESIGN §10), and the engine registry.

An engine trains a set of *members* — (algorithm, hyper-parameters, fold, seed) — under one
:class:`Schedule` and returns, per member, V̂(s0) and the training losses at every evaluation
step (:class:`MemberResult`). The study owns everything else (folds, ground truth, scoring, the
results store, the worker pool), so two engines give results :mod:`emobot.learning.report`
cannot tell apart.

Engines:
    ``batched``  :mod:`emobot.learning.batched` (the default): every member of an algorithm at
                 once with stacked weights, equal to d3rlpy run for run (``--match-d3rlpy``
                 for seed-for-seed curves). It plugs in by exposing ``engine() -> Engine``.
    ``d3rlpy``   :mod:`emobot.learning.engines.d3rlpy_engine`, the reference: one member at a time.

An engine chooses how members are grouped onto workers (:meth:`Engine.plan`): the d3rlpy engine
hands out single members, a batched engine hands out whole algorithms.
"""

from __future__ import annotations

import hashlib
import importlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Literal, Protocol

import numpy as np

from emobot.errors import UserInputError
from emobot.learning.dataset import TransitionsDataset
from emobot.learning.qnet import QNet

#: The six algorithms of the paper, by their d3rlpy names (Table II uses :data:`SHORT_NAMES`).
ALGOS: tuple[str, ...] = ("NFQ", "DQN", "DoubleDQN", "DiscreteSAC", "DiscreteBCQ", "DiscreteCQL")
SHORT_NAMES: dict[str, str] = {
    "NFQ": "NFQ",
    "DQN": "DQN",
    "DoubleDQN": "DDQN",
    "DiscreteSAC": "SAC",
    "DiscreteBCQ": "BCQ",
    "DiscreteCQL": "CQL",
}

Activation = Literal["relu", "tanh"]


@dataclass(frozen=True)
class HyperParams:
    """One point of the grid (paper Table I)."""

    lr: float
    batch_size: int
    layers: int
    units: int
    activation: Activation

    def __post_init__(self) -> None:
        if not (self.lr > 0 and self.batch_size >= 1 and self.layers >= 1 and self.units >= 1):
            raise UserInputError(f"invalid hyper-parameters {self}")
        if self.activation not in ("relu", "tanh"):
            raise UserInputError(f"activation must be relu or tanh, got {self.activation!r}")

    @property
    def id(self) -> str:
        """Stable, readable id, e.g. ``lr1e-02_b8_l2_u16_relu``."""
        return f"lr{self.lr:.0e}_b{self.batch_size}_l{self.layers}_u{self.units}_{self.activation}"

    @property
    def hidden_units(self) -> list[int]:
        return [self.units] * self.layers

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> HyperParams:
        return cls(
            lr=float(d["lr"]),
            batch_size=int(d["batch_size"]),
            layers=int(d["layers"]),
            units=int(d["units"]),
            activation=d["activation"],
        )


@dataclass(frozen=True)
class Member:
    """One run of the study: an algorithm, a grid point, a fold and the seed it runs under."""

    algo: str
    config: HyperParams
    fold: int
    seed: int
    #: which of the study's ``--seeds K`` repetitions (0: the member seed itself)
    seed_index: int = 0

    @property
    def run_id(self) -> str:
        base = f"{self.algo}/{self.config.id}/fold{self.fold}"
        return base if self.seed_index == 0 else f"{base}/seed{self.seed_index}"


def member_seed(study_seed: int, algo: str, config_id: str, fold: int) -> int:
    """The per-run seed: a hash of (study seed, algo, config, fold), so subsets keep their seeds."""
    digest = hashlib.sha256(f"{study_seed}:{algo}:{config_id}:{fold}".encode()).digest()
    return int.from_bytes(digest[:4], "big") & 0x7FFF_FFFF


@dataclass(frozen=True)
class Schedule:
    """Gradient steps, evaluation interval and discount."""

    n_steps: int = 10_000
    eval_every: int = 200
    gamma: float = 0.99

    def __post_init__(self) -> None:
        if self.n_steps < 1 or self.eval_every < 1 or self.n_steps % self.eval_every:
            raise UserInputError(
                f"--steps ({self.n_steps}) must be a positive multiple of --eval-every "
                f"({self.eval_every})"
            )

    @property
    def eval_steps(self) -> list[int]:
        return list(range(self.eval_every, self.n_steps + 1, self.eval_every))


@dataclass(frozen=True)
class FoldData:
    """What an engine needs for one fold: the training rows and the test episodes' first states."""

    fold: int
    train: TransitionsDataset
    #: int64 state per test episode; (episodes, 8) float observations with the belief encoding
    test_initial_states: np.ndarray
    ground_truth: float


@dataclass
class MemberResult:
    """Per-evaluation-step outputs of one member.

    ``losses`` maps each loss the algorithm reports (d3rlpy's names: ``loss``, ``td_loss``,
    ``critic_loss``, ...) to its mean over the steps since the previous evaluation.
    """

    member: Member
    steps: list[int]
    v_hat: list[float]
    losses: dict[str, list[float]]
    wall_s: float
    engine: str
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class TrainedModel:
    """A trained member for export: the engine-neutral network and the engine's own object."""

    qnet: QNet
    native: Any = None


#: Called by an engine with the number of member-steps (training steps summed over members)
#: done since its previous call.
ProgressFn = Callable[[int], None]
#: Called by an engine with results as soon as they are final (before ``train`` returns).
ResultsFn = Callable[[list["MemberResult"]], None]


class Engine(Protocol):
    """What the study needs from an engine."""

    name: str

    def plan(self, members: Sequence[Member], workers: int = 1) -> list[list[Member]]:
        """Group members into work units, each trained by one worker process.

        ``workers`` is the pool size (1: the study trains in its own process).
        """
        ...

    def train(
        self,
        members: Sequence[Member],
        folds: Mapping[int, FoldData],
        schedule: Schedule,
        progress: ProgressFn | None = None,
        on_results: ResultsFn | None = None,
    ) -> list[MemberResult]:
        """Train ``members`` (one work unit) and evaluate them on their folds.

        ``progress`` (if given) hears of the member-steps done as training goes; ``on_results``
        (if given) gets results early, e.g. per stack; ``train`` still returns them all.
        """
        ...

    def train_model(
        self, member: Member, train: TransitionsDataset, n_steps: int, gamma: float
    ) -> TrainedModel:
        """Train one member for ``n_steps`` on ``train`` and return the network (for export)."""
        ...


ENGINES: dict[str, str] = {
    "d3rlpy": "emobot.learning.engines.d3rlpy_engine",
    "batched": "emobot.learning.batched",
}


def get_engine(name: str) -> Engine:
    """The engine called ``name``.

    Raises:
        UserInputError: unknown engine, or one not installed in this version.
    """
    module_name = ENGINES.get(name)
    if module_name is None:
        raise UserInputError(f"--engine: unknown engine {name!r} (one of {', '.join(ENGINES)})")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        if err.name is not None and module_name.startswith(err.name):
            raise UserInputError(
                f"--engine {name}: not available in this version ({module_name})"
            ) from None
        raise
    factory = getattr(module, "engine", None)
    if factory is None:
        raise UserInputError(f"--engine {name}: {module_name} defines no engine()")
    engine: Engine = factory()
    return engine
