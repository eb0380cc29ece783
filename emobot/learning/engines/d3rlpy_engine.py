"""The reference engine: each member trained by d3rlpy 2.8.x ``fit()``, one at a time.

Per member: ``d3rlpy.seed(member.seed)``, the algorithm's config built from the grid point
(:func:`make_config`), ``fit(n_steps, n_steps_per_epoch=eval_every, evaluators=...)`` on a
``ReplayBuffer`` of the fold's training games (``action_size=9``), the CPU device, no files
written (``NoopAdapterFactory``). After every epoch (= every ``eval_every`` steps) d3rlpy reports
the epoch's mean losses and our evaluator's V̂(s0).

V̂(s0) is d3rlpy's ``InitialStateValueEstimationEvaluator`` computed in one batch: the mean over
the test games of ``predict_value(s0, predict(s0))``, the greedy action of each algorithm (for
BCQ the imitator-masked argmax, for SAC the actor's argmax). The d3rlpy evaluator loops one
``predict`` per episode; the batch gives the same numbers (a test checks it) at a fraction of
the cost.

Grid → d3rlpy: ``learning_rate``, ``batch_size``, ``encoder_factory=VectorEncoderFactory(
hidden_units=[units]*layers, activation)``; everything else at d3rlpy's defaults (Adam, Huber
loss, gamma 0.99, target sync every 8000 steps). DiscreteSAC has no single learning rate: the
grid's lr is its ``actor_learning_rate`` and ``critic_learning_rate`` and both encoders get the
grid's shape; the temperature keeps its default learning rate (3e-4) and initial value (1.0).
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import numpy as np
import structlog

from emobot import spaces
from emobot.errors import UserInputError
from emobot.learning._d3rlpy import import_d3rlpy
from emobot.learning.dataset import TransitionsDataset, d3rlpy_episodes, replay_buffer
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

NAME = "d3rlpy"


def make_config(algo: str, hp: Any, gamma: float = 0.99) -> Any:
    """The d3rlpy config of ``algo`` for grid point ``hp`` (see the module docstring)."""
    d3rlpy = import_d3rlpy()
    enc = d3rlpy.models.VectorEncoderFactory(hidden_units=hp.hidden_units, activation=hp.activation)
    common = {"batch_size": hp.batch_size, "gamma": gamma}
    if algo == "DiscreteSAC":
        return d3rlpy.algos.DiscreteSACConfig(
            actor_learning_rate=hp.lr,
            critic_learning_rate=hp.lr,
            actor_encoder_factory=enc,
            critic_encoder_factory=enc,
            **common,
        )
    classes = {
        "NFQ": d3rlpy.algos.NFQConfig,
        "DQN": d3rlpy.algos.DQNConfig,
        "DoubleDQN": d3rlpy.algos.DoubleDQNConfig,
        "DiscreteBCQ": d3rlpy.algos.DiscreteBCQConfig,
        "DiscreteCQL": d3rlpy.algos.DiscreteCQLConfig,
    }
    if algo not in classes:
        raise UserInputError(f"unknown algorithm {algo!r} (one of {', '.join(ALGOS)})")
    return classes[algo](learning_rate=hp.lr, encoder_factory=enc, **common)


class InitialValueEvaluator:
    """V̂(s0) on fixed initial states (d3rlpy ``EvaluatorProtocol``)."""

    def __init__(self, initial_states: np.ndarray) -> None:
        starts = np.asarray(initial_states)
        # (games, 8) observations (the belief encoding) or state indices (one-hot)
        self._obs = (
            starts.astype(np.float32)
            if starts.ndim == 2
            else spaces.all_observations()[starts.astype(np.int64)]
        )

    def __call__(self, algo: Any, dataset: Any) -> float:
        actions = algo.predict(self._obs)
        return float(np.mean(algo.predict_value(self._obs, actions)))


def _mlp(encoder: Any, head: Any, activation: Activation) -> Mlp:
    """Flatten a d3rlpy VectorEncoder + Linear head into an :class:`Mlp`."""
    import torch

    # iterate the Sequential itself: d3rlpy reuses one activation module for every layer and
    # Module.modules() would list it once
    seq = list(encoder._layers)
    linears = [m for m in seq if isinstance(m, torch.nn.Linear)]
    acts = [m for m in seq if not isinstance(m, torch.nn.Linear)]
    expected = torch.nn.ReLU if activation == "relu" else torch.nn.Tanh
    if len(acts) != len(linears) or not all(isinstance(a, expected) for a in acts):
        raise RuntimeError(f"unexpected encoder layout: {encoder}")
    layers = [*linears, head]
    return Mlp(
        weights=[m.weight.detach().cpu().numpy().astype(np.float32).copy() for m in layers],
        biases=[m.bias.detach().cpu().numpy().astype(np.float32).copy() for m in layers],
        activation=activation,
    )


def to_qnet(algo_name: str, algo: Any, activation: Activation) -> QNet:
    """The engine-neutral network of a trained d3rlpy algorithm."""
    modules = algo.impl.modules
    critics = [_mlp(q.encoder, q._fc, activation) for q in modules.q_funcs]
    if algo_name == "DiscreteSAC":
        pol = modules.policy
        return QNet(critics, greedy="policy", actor=_mlp(pol._encoder, pol._fc, activation))
    if algo_name == "DiscreteBCQ":
        imi = modules.imitator
        return QNet(
            critics,
            greedy="bcq",
            actor=_mlp(imi._encoder, imi._fc, activation),
            action_flexibility=float(algo.config.action_flexibility),
        )
    return QNet(critics, greedy="argmax_q")


@contextlib.contextmanager
def quiet_d3rlpy() -> Iterator[None]:
    """Hold structlog at WARNING while d3rlpy runs: ``fit()`` logs every epoch at INFO.

    structlog has no per-logger levels, so the whole configuration is swapped and restored.
    """
    saved = structlog.get_config()
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
    try:
        yield
    finally:
        structlog.configure(**saved)


class D3rlpyEngine:
    """One member per work unit, trained by d3rlpy ``fit()``."""

    name = NAME

    def plan(self, members: Sequence[Member], workers: int = 1) -> list[list[Member]]:
        return [[m] for m in members]

    def train(
        self,
        members: Sequence[Member],
        folds: Mapping[int, FoldData],
        schedule: Schedule,
        progress: ProgressFn | None = None,
        on_results: ResultsFn | None = None,
    ) -> list[MemberResult]:
        out = []
        for m in members:
            r = self._train_one(m, folds[m.fold], schedule, progress)
            if on_results is not None:
                on_results([r])
            out.append(r)
        return out

    def _fit(
        self,
        member: Member,
        train: TransitionsDataset,
        n_steps: int,
        n_per_epoch: int,
        gamma: float,
        evaluators: dict[str, Any] | None,
        progress: ProgressFn | None = None,
    ) -> tuple[Any, list[tuple[int, dict[str, float]]]]:
        import torch

        d3rlpy = import_d3rlpy()
        buffer = replay_buffer(d3rlpy_episodes(train))
        d3rlpy.seed(member.seed)
        algo = make_config(member.algo, member.config, gamma).create(device="cpu:0")
        threads = torch.get_num_threads()
        # networks of 8-32 units: extra intra-op threads only add contention (the study runs
        # one process per core instead)
        torch.set_num_threads(1)
        try:
            with quiet_d3rlpy():
                history = algo.fit(
                    buffer,
                    n_steps=n_steps,
                    n_steps_per_epoch=n_per_epoch,
                    experiment_name=member.run_id.replace("/", "_"),
                    with_timestamp=False,
                    logger_adapter=d3rlpy.logging.NoopAdapterFactory(),
                    show_progress=False,
                    save_interval=n_steps + 1,
                    evaluators=evaluators,
                    epoch_callback=(
                        None if progress is None else lambda _a, _e, _s: progress(n_per_epoch)
                    ),
                )
        finally:
            torch.set_num_threads(threads)
        return algo, history

    def _train_one(
        self,
        member: Member,
        fold: FoldData,
        schedule: Schedule,
        progress: ProgressFn | None = None,
    ) -> MemberResult:
        t0 = time.perf_counter()
        _, history = self._fit(
            member,
            fold.train,
            schedule.n_steps,
            schedule.eval_every,
            schedule.gamma,
            {"v_hat": InitialValueEvaluator(fold.test_initial_states)},
            progress,
        )
        steps: list[int] = []
        v_hat: list[float] = []
        losses: dict[str, list[float]] = {}
        for epoch, metrics in history:
            steps.append(epoch * schedule.eval_every)
            v_hat.append(float(metrics["v_hat"]))
            for k, v in metrics.items():
                if k != "v_hat" and not k.startswith("time_"):
                    losses.setdefault(k, []).append(float(v))
        return MemberResult(
            member=member,
            steps=steps,
            v_hat=v_hat,
            losses=losses,
            wall_s=time.perf_counter() - t0,
            engine=NAME,
        )

    def train_model(
        self, member: Member, train: TransitionsDataset, n_steps: int, gamma: float
    ) -> TrainedModel:
        algo, _ = self._fit(member, train, n_steps, n_steps, gamma, None)
        return TrainedModel(qnet=to_qnet(member.algo, algo, member.config.activation), native=algo)


def engine() -> D3rlpyEngine:
    return D3rlpyEngine()
