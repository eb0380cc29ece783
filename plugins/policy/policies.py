"""Built-in policies over the 18 states × 9 actions of ``emobot.spaces``.

* ``random`` — uniform and seeded: the data-collection mode; behaviour probability 1/9.
* ``table`` — greedy over an 18×9 Q table from JSON (``{"q": [[...9 floats...] × 18]}``).
* ``onnx`` — greedy over a model taking the one-hot 8 observation (``[N, 8]`` float32) and
  returning 9 Q values (output ``q``, or the first output); when the model also has an
  ``action`` output (``emobot policy export`` writes one) that is the greedy action — BCQ and
  DiscreteSAC do not act by argmax Q. Runs on onnxruntime, no torch.

With ``state.encoding = "belief"`` the handler gives ``onnx`` the belief observation
(:func:`emobot.belief.observation`) through :meth:`OnnxPolicy.act_observation` and runs the
network at every decision; the model's sidecar (``MODEL.onnx.json``, written by ``emobot policy
export``) names the encoding it was trained on, and a mismatch with the config is refused.
The other policies act on the state index whatever the encoding (``random`` ignores it,
``table`` is defined over the 18 states).

Greedy policies may explore with ``epsilon`` (uniform with that probability); the logged
behaviour probability is then the true probability of the chosen action. Ties go to the
lowest action index.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import ClassVar

import numpy as np
from pydantic import Field

from emobot import spaces
from emobot.errors import UserInputError
from emobot.plugin import PluginConfig


class RandomConfig(PluginConfig):
    pass


class RandomPolicy:
    """Uniform over the 9 actions (seeded)."""

    Config: ClassVar[type[PluginConfig]] = RandomConfig

    def __init__(self, config: PluginConfig, *, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def act(self, state: int) -> tuple[int, float]:
        return int(self.rng.integers(spaces.N_ACTIONS)), 1.0 / spaces.N_ACTIONS


class GreedyConfig(PluginConfig):
    model: str
    epsilon: float = Field(default=0.0, ge=0.0, le=1.0)


class _Greedy:
    Config: ClassVar[type[PluginConfig]] = GreedyConfig

    def __init__(self, config: GreedyConfig, *, seed: int) -> None:
        self.cfg = config
        self.rng = np.random.default_rng(seed)
        self.q = self._load(Path(self.cfg.model))
        if self.q.shape != (spaces.N_STATES, spaces.N_ACTIONS):
            raise UserInputError(f"{self.cfg.model}: Q values must be 18×9, got {self.q.shape}")
        if not np.all(np.isfinite(self.q)):
            raise UserInputError(f"{self.cfg.model}: Q values contain NaN or infinity")

    def _load(self, path: Path) -> np.ndarray:
        raise NotImplementedError

    #: the model's own greedy action per state, when it provides one (BCQ and SAC do not act
    #: by argmax Q: BCQ masks unlikely actions, SAC acts by its actor)
    actions: np.ndarray | None = None

    def greedy(self, state: int) -> int:
        if self.actions is not None:
            return int(self.actions[state])
        return int(np.argmax(self.q[state]))

    def act(self, state: int) -> tuple[int, float]:
        return self._explore(self.greedy(state))

    def _explore(self, best: int) -> tuple[int, float]:
        eps = self.cfg.epsilon
        if eps > 0 and self.rng.random() < eps:
            a = int(self.rng.integers(spaces.N_ACTIONS))
        else:
            a = best
        prob = eps / spaces.N_ACTIONS + (1 - eps if a == best else 0.0)
        return a, prob


class TablePolicy(_Greedy):
    """Greedy over a Q table stored as JSON."""

    def _load(self, path: Path) -> np.ndarray:
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise UserInputError(f"{path}: Q-table file not found") from None
        except ValueError as err:
            raise UserInputError(f"{path}: not JSON: {err}") from None
        q = data.get("q") if isinstance(data, dict) else data
        try:
            return np.asarray(q, dtype=np.float64)
        except (TypeError, ValueError):
            raise UserInputError(f"{path}: 'q' must be an 18×9 array of numbers") from None


class OnnxPolicy(_Greedy):
    """Greedy over an ONNX Q network (one-hot 8 in, 9 Q values out)."""

    def _load(self, path: Path) -> np.ndarray:
        import onnxruntime as ort

        if not path.is_file():
            raise UserInputError(f"{path}: policy model not found (export one with "
                                 "'emobot policy export')")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        opts.inter_op_num_threads = 1
        try:
            sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        except Exception as err:  # onnxruntime raises its own untyped errors
            raise UserInputError(f"{path}: not a loadable ONNX model: {err}") from None
        inp = sess.get_inputs()[0]
        if inp.shape[-1] not in (spaces.OBS_SIZE, "8"):
            raise UserInputError(
                f"{path}: input must have {spaces.OBS_SIZE} features, got {inp.shape}"
            )
        names = [o.name for o in sess.get_outputs()]
        self._sess, self._input, self._names = sess, inp.name, names
        self.encoding = _sidecar_encoding(path)
        # The network is a pure function of 18 possible inputs: evaluate it once.
        outputs = dict(
            zip(names, sess.run(None, {inp.name: spaces.all_observations()}), strict=True)
        )
        q = outputs.get("q", outputs[names[0]])
        if "action" in outputs:
            actions = np.asarray(outputs["action"]).reshape(-1).astype(np.int64)
            if (
                actions.shape != (spaces.N_STATES,)
                or actions.min() < 0
                or actions.max() >= spaces.N_ACTIONS
            ):
                raise UserInputError(f"{path}: output 'action' must hold one action 0..8 per state")
            self.actions = actions
        return np.asarray(q, dtype=np.float64).reshape(spaces.N_STATES, -1)

    #: the encoding the model was trained on (its sidecar's ``encoding``; None: no sidecar)
    encoding: str | None = None

    def act_observation(self, obs: np.ndarray) -> tuple[int, float]:
        """Act on one 8-float observation (the belief encoding): the network at this input."""
        x = np.asarray(obs, dtype=np.float32).reshape(1, spaces.OBS_SIZE)
        out = dict(zip(self._names, self._sess.run(None, {self._input: x}), strict=True))
        if "action" in out:
            best = int(np.asarray(out["action"]).reshape(-1)[0])
        else:
            best = int(np.argmax(np.asarray(out.get("q", out[self._names[0]])).reshape(-1)))
        return self._explore(best)


def _sidecar_encoding(path: Path) -> str | None:
    """The ``encoding`` of ``MODEL.onnx.json`` (``onehot`` for sidecars older than it)."""
    side = path.with_name(path.name + ".json")
    if not side.is_file():
        return None
    try:
        data = json.loads(side.read_text())
    except ValueError as err:
        raise UserInputError(f"{side}: not JSON: {err}") from None
    enc = data.get("encoding", "onehot") if isinstance(data, dict) else "onehot"
    if enc not in ("onehot", "belief"):
        raise UserInputError(f"{side}: unknown encoding {enc!r}")
    return str(enc)
