"""An engine-neutral greedy Q network (numpy) and its ONNX graph.

Every engine can describe what it trained as a :class:`QNet`: one or more critic MLPs whose
mean is Q(s, ·) (d3rlpy's ``reduction="mean"``), plus how the greedy action is chosen:

* ``argmax_q`` — NFQ, DQN, DoubleDQN, DiscreteCQL;
* ``policy`` — DiscreteSAC acts by the argmax of its categorical actor's logits;
* ``bcq`` — DiscreteBCQ: argmax of (Q - min Q + 1e-5) over the actions whose imitator
  log-probability is within log(action_flexibility) of the most likely one.

The ONNX model (opset 17, no torch needed to run it) has input ``obs`` float32 [N, 8] and
outputs ``q`` float32 [N, 9] and ``action`` int64 [N] (the greedy action above; for
``argmax_q`` it equals argmax of ``q``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from emobot import spaces

Greedy = Literal["argmax_q", "policy", "bcq"]
OPSET = 17


@dataclass
class Mlp:
    """Linear layers; ``activation`` after every layer but the last."""

    weights: list[np.ndarray]  # (out, in), as torch.nn.Linear stores them
    biases: list[np.ndarray]
    activation: Literal["relu", "tanh"]

    def __call__(self, x: np.ndarray) -> np.ndarray:
        h = np.asarray(x, dtype=np.float32)
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = h @ w.T + b
            if i < len(self.weights) - 1:
                h = np.maximum(h, 0) if self.activation == "relu" else np.tanh(h)
        return h.astype(np.float32)

    def to_json(self) -> dict[str, Any]:
        return {
            "activation": self.activation,
            "weights": [w.tolist() for w in self.weights],
            "biases": [b.tolist() for b in self.biases],
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Mlp:
        return cls(
            [np.asarray(w, dtype=np.float32) for w in d["weights"]],
            [np.asarray(b, dtype=np.float32) for b in d["biases"]],
            d["activation"],
        )


@dataclass
class QNet:
    """Q(s, ·) as the mean of ``critics``, and the greedy rule."""

    critics: list[Mlp]
    greedy: Greedy = "argmax_q"
    actor: Mlp | None = None  # policy (SAC) or imitator (BCQ) logits
    action_flexibility: float = 0.3
    meta: dict[str, Any] = field(default_factory=dict)

    def q(self, obs: np.ndarray) -> np.ndarray:
        """[N, 8] -> [N, 9] float32."""
        q: np.ndarray = np.mean([c(obs) for c in self.critics], axis=0).astype(np.float32)
        return q

    def action(self, obs: np.ndarray) -> np.ndarray:
        """[N, 8] -> [N] int64, the greedy action."""
        q = self.q(obs)
        greedy: np.ndarray
        if self.greedy == "argmax_q":
            greedy = np.argmax(q, axis=1).astype(np.int64)
            return greedy
        assert self.actor is not None
        logits = self.actor(obs)
        if self.greedy == "policy":
            greedy = np.argmax(logits, axis=1).astype(np.int64)
            return greedy
        logp = logits - logits.max(axis=1, keepdims=True)
        logp = logp - np.log(np.exp(logp).sum(axis=1, keepdims=True))
        mask = (logp - logp.max(axis=1, keepdims=True)) > math.log(self.action_flexibility)
        norm = q - q.min(axis=1, keepdims=True) + 1e-5
        greedy = np.argmax(norm * mask, axis=1).astype(np.int64)
        return greedy

    def q_table(self) -> np.ndarray:
        """Q on all 18 states, [18, 9]."""
        return self.q(spaces.all_observations())

    def to_onnx(self) -> Any:
        """The network as an ``onnx.ModelProto`` (see the module docstring)."""
        import onnx
        from onnx import TensorProto, helper, numpy_helper

        nodes: list[Any] = []
        inits: list[Any] = []

        def const(name: str, value: np.ndarray) -> str:
            inits.append(numpy_helper.from_array(np.asarray(value), name))
            return name

        def mlp(prefix: str, net: Mlp) -> str:
            h = "obs"
            for i, (w, b) in enumerate(zip(net.weights, net.biases, strict=True)):
                out = f"{prefix}_fc{i}"
                nodes.append(
                    helper.make_node(
                        "Gemm",
                        [
                            h,
                            const(f"{prefix}_w{i}", w.astype(np.float32)),
                            const(f"{prefix}_b{i}", b.astype(np.float32)),
                        ],
                        [out],
                        transB=1,
                    )
                )
                h = out
                if i < len(net.weights) - 1:
                    act = f"{prefix}_act{i}"
                    nodes.append(
                        helper.make_node("Relu" if net.activation == "relu" else "Tanh", [h], [act])
                    )
                    h = act
            return h

        critic_outs = [mlp(f"critic{k}", c) for k, c in enumerate(self.critics)]
        nodes.append(helper.make_node("Mean", critic_outs, ["q"]))
        if self.greedy == "argmax_q":
            nodes.append(helper.make_node("ArgMax", ["q"], ["action"], axis=1, keepdims=0))
        else:
            assert self.actor is not None
            logits = mlp("actor", self.actor)
            if self.greedy == "policy":
                nodes.append(helper.make_node("ArgMax", [logits], ["action"], axis=1, keepdims=0))
            else:
                nodes += [
                    helper.make_node("LogSoftmax", [logits], ["logp"], axis=1),
                    helper.make_node("ReduceMax", ["logp"], ["logp_max"], axes=[1], keepdims=1),
                    helper.make_node("Sub", ["logp", "logp_max"], ["ratio"]),
                    helper.make_node(
                        "Greater",
                        [
                            "ratio",
                            const(
                                "log_flex",
                                np.array(math.log(self.action_flexibility), dtype=np.float32),
                            ),
                        ],
                        ["allowed"],
                    ),
                    helper.make_node("Cast", ["allowed"], ["mask"], to=TensorProto.FLOAT),
                    helper.make_node("ReduceMin", ["q"], ["q_min"], axes=[1], keepdims=1),
                    helper.make_node("Sub", ["q", "q_min"], ["q_shift"]),
                    helper.make_node(
                        "Add",
                        ["q_shift", const("eps", np.array(1e-5, dtype=np.float32))],
                        ["q_norm"],
                    ),
                    helper.make_node("Mul", ["q_norm", "mask"], ["q_masked"]),
                    helper.make_node("ArgMax", ["q_masked"], ["action"], axis=1, keepdims=0),
                ]
        graph = helper.make_graph(
            nodes,
            "emobot_greedy_q",
            [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["N", spaces.OBS_SIZE])],
            [
                helper.make_tensor_value_info("q", TensorProto.FLOAT, ["N", spaces.N_ACTIONS]),
                helper.make_tensor_value_info("action", TensorProto.INT64, ["N"]),
            ],
            inits,
        )
        model = helper.make_model(
            graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="emobot"
        )
        model.ir_version = 8  # readable by every onnxruntime >= 1.11
        onnx.checker.check_model(model)
        return model
