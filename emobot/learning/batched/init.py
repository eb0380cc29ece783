"""Initial weights and minibatch index streams of one member.

Two modes:

* ``match_d3rlpy=True`` (seed for seed): exactly what ``d3rlpy.seed(seed)`` followed by
  ``fit()`` does. ``fit()`` first draws one transition from numpy's global RNG (to read the
  observation shape), then builds the modules (torch's global RNG, in d3rlpy's order: online
  critics, target critics, then the actor/imitator head; ``compute_output_size`` draws a
  ``torch.rand`` between them), then samples ``batch_size`` indices per step with
  ``np.random.randint(n_transitions)``. We replay that literally: d3rlpy builds the member's
  modules at init time (with every global RNG saved and restored around it) and we copy the
  initial parameters and the numpy RNG state it leaves; training is then all ours.
* ``match_d3rlpy=False``: the same distributions (torch ``nn.Linear``'s default init,
  U(±1/sqrt(fan_in)) for weights and biases; uniform indices with replacement) from the
  member's own streams, ``torch.Generator(seed)`` and ``numpy.random.RandomState(seed)``,
  without importing d3rlpy.

Either way every member's streams depend on its seed alone, so one member trained alone gets
the same numbers as within a stack.
"""

from __future__ import annotations

import contextlib
import math
import random
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch

from emobot import spaces
from emobot.learning.engines import Member

Params = dict[str, np.ndarray]


def networks(algo: str) -> list[str]:
    """The trainable networks of ``algo`` (SAC also has a scalar ``log_temp``)."""
    return ["critic0", "critic1", "policy"] if algo == "DiscreteSAC" else ["q"]


@contextlib.contextmanager
def _saved_global_rngs() -> Iterator[None]:
    py, np_state, torch_state = random.getstate(), np.random.get_state(), torch.get_rng_state()
    try:
        yield
    finally:
        random.setstate(py)
        np.random.set_state(np_state)
        torch.set_rng_state(torch_state)


def _mlp_params(encoder_layers: Any, head: Any) -> Params:
    linears = [m for m in encoder_layers if isinstance(m, torch.nn.Linear)]
    out: Params = {}
    for i, lin in enumerate(linears, start=1):
        out[f"W{i}"] = lin.weight.detach().numpy().copy()
        out[f"b{i}"] = lin.bias.detach().numpy().copy()
    out["Wo"] = head.weight.detach().numpy().copy()
    out["bo"] = head.bias.detach().numpy().copy()
    return out


def d3rlpy_initial(
    member: Member, n_transitions: int, gamma: float
) -> tuple[dict[str, Params], float, Any]:
    """Initial parameters, initial log-temperature and numpy RNG state, as d3rlpy's ``fit()``.

    Returns ``({network: params}, log_temp, RandomState)`` where the RandomState continues the
    stream ``fit()`` samples minibatches from.
    """
    from emobot.learning._d3rlpy import import_d3rlpy
    from emobot.learning.engines.d3rlpy_engine import make_config

    d3rlpy = import_d3rlpy()
    with _saved_global_rngs():
        d3rlpy.seed(member.seed)
        algo = make_config(member.algo, member.config, gamma).create(device="cpu:0")
        # fit(): dataset.sample_transition() reads the observation shape before create_impl
        np.random.randint(n_transitions)
        algo.create_impl((spaces.OBS_SIZE,), spaces.N_ACTIONS)
        rs = np.random.RandomState()
        rs.set_state(np.random.get_state())
    mods = algo.impl.modules
    nets: dict[str, Params] = {}
    log_temp = 0.0
    if member.algo == "DiscreteSAC":
        for k, q in enumerate(mods.q_funcs):
            nets[f"critic{k}"] = _mlp_params(q.encoder._layers, q._fc)
        nets["policy"] = _mlp_params(mods.policy._encoder._layers, mods.policy._fc)
        log_temp = float(mods.log_temp._parameter.detach().reshape(-1)[0])
    else:
        q = mods.q_funcs[0]
        nets["q"] = _mlp_params(q.encoder._layers, q._fc)
        if member.algo == "DiscreteBCQ":
            nets["q"]["Wi"] = mods.imitator._fc.weight.detach().numpy().copy()
            nets["q"]["bi"] = mods.imitator._fc.bias.detach().numpy().copy()
    return nets, log_temp, rs


def _linear(gen: torch.Generator, n_out: int, n_in: int) -> tuple[np.ndarray, np.ndarray]:
    w = torch.empty(n_out, n_in)
    torch.nn.init.kaiming_uniform_(w, a=math.sqrt(5), generator=gen)
    bound = 1 / math.sqrt(n_in)
    b = torch.empty(n_out).uniform_(-bound, bound, generator=gen)
    return w.numpy(), b.numpy()


def own_initial(member: Member) -> tuple[dict[str, Params], float, Any]:
    """Initial parameters from the member's own torch Generator (see the module docstring)."""
    gen = torch.Generator().manual_seed(member.seed)
    hp = member.config
    nets: dict[str, Params] = {}
    for name in networks(member.algo):
        p: Params = {}
        n_in = spaces.OBS_SIZE
        for i in range(1, hp.layers + 1):
            p[f"W{i}"], p[f"b{i}"] = _linear(gen, hp.units, n_in)
            n_in = hp.units
        p["Wo"], p["bo"] = _linear(gen, spaces.N_ACTIONS, hp.units)
        if member.algo == "DiscreteBCQ":
            p["Wi"], p["bi"] = _linear(gen, spaces.N_ACTIONS, hp.units)
        nets[name] = p
    return nets, 0.0, np.random.RandomState(member.seed)


def initial(
    member: Member, n_transitions: int, gamma: float, match_d3rlpy: bool
) -> tuple[dict[str, Params], float, Any]:
    """Dispatch to :func:`d3rlpy_initial` or :func:`own_initial`."""
    if match_d3rlpy:
        return d3rlpy_initial(member, n_transitions, gamma)
    return own_initial(member)
