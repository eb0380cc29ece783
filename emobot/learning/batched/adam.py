"""Adam over stacked parameters with a learning rate per row, in torch's arithmetic.

torch 2.x ``Adam`` on CPU (single-tensor path, d3rlpy's defaults: betas (0.9, 0.999),
eps 1e-8, no weight decay, no amsgrad) does, per step ``t``::

    m.lerp_(g, 1 - b1);  v.mul_(b2).addcmul_(g, g, value=1 - b2)
    denom = (v.sqrt() / sqrt(1 - b2**t)).add_(eps)
    p.addcdiv_(m, denom, value=-lr / (1 - b1**t))       # p + (value * m) / denom

We do the same operations; only ``value`` differs per row (the member's learning rate), so the
last line is ``p += (value_row * m) / denom`` with ``value_row`` rounded to float32 as torch
rounds the scalar.

Padding (entries that are not parameters of a row, see :meth:`Layout.real_mask`) always has
zero gradient, so its ``m`` stays 0 and its update is ``0 / denom = 0``: exact whatever ``v``
is. We start its ``v`` at 1 instead of 0 because ``sqrt`` of zeros is ~20x slower than of
normal numbers on this CPU build; 0.999**t keeps it normal for ~80k steps.
"""

from __future__ import annotations


import numpy as np
import torch

BETA1, BETA2, EPS = 0.9, 0.999, 1e-8


class StackedAdam:
    """Adam for a flat ``(R, P)`` parameter tensor; ``lr`` has one value per row."""

    def __init__(self, params: torch.Tensor, lr: np.ndarray, real: torch.Tensor | None = None) -> None:
        self.params = params
        self.lr = np.asarray(lr, dtype=np.float64).reshape(-1, 1)
        self.m = torch.zeros_like(params)
        self.v = torch.zeros_like(params) if real is None else (~real).to(params.dtype)
        self.t = 0
        self._value = torch.empty((params.shape[0], 1), dtype=params.dtype)

    def step(self, grad: torch.Tensor) -> None:
        self.t += 1
        self.m.lerp_(grad, 1 - BETA1)
        self.v.mul_(BETA2).addcmul_(grad, grad, value=1 - BETA2)
        bc1 = 1 - BETA1**self.t
        bc2_sqrt = (1 - BETA2**self.t) ** 0.5
        denom = (self.v.sqrt() / bc2_sqrt).add_(EPS)
        self._value.copy_(torch.from_numpy(-(self.lr / bc1)))
        self.params.add_(torch.mul(self.m, self._value).div_(denom))

    def state(self) -> dict[str, torch.Tensor | int]:
        return {"m": self.m, "v": self.v, "t": self.t}


