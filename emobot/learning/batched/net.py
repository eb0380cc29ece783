"""Stacked MLPs with a hand-written backward pass, evaluated on the 19-row observation table.

Every network of the study maps a one-hot observation (8 floats) to 9 outputs through
``layers`` hidden layers of ``units`` each (d3rlpy's ``VectorEncoder`` + a linear head, the
activation after every hidden layer). The observations are only ever the 18 one-hot states or
the all-zero observation d3rlpy puts after a terminal step, so an :class:`MlpStack` evaluates
every network on that fixed 19-row table (:data:`OBS_TABLE`) once per step and the algorithms
gather minibatch rows from the result; gradients of a minibatch are scattered back onto the
table rows they came from. The arithmetic per member is d3rlpy's, summed in another order.

``R`` networks ("rows": members, or members × critics) are stacked along a batch dimension and
run with batched matmuls. Rows of one stack may differ in

* width: every row is padded to ``units`` (the widest row); padded units have zero weights in
  and out, so they output exactly 0, receive exactly 0 gradient and never move (see
  :class:`~emobot.learning.batched.adam.StackedAdam` for their optimiser state);
* depth (1 or 2): a 1-layer row bypasses layer 2 exactly (``where`` on the layer's output, so
  its layer-2 weights get exactly zero gradient);
* activation (relu or tanh): selected per row with ``where``.

The parameters of a stack live in one flat ``(R, P)`` tensor so one optimiser call updates
them all; :class:`Layout` names the slices.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from emobot import spaces

N_OBS_ROWS = spaces.N_STATES + 1  # 18 states + the zero observation after a terminal step
ZERO_OBS = spaces.N_STATES  # row index of the zero observation


def obs_table() -> torch.Tensor:
    """The 19 observations, float32 [19, 8]: the one-hot states, then all zeros."""
    obs = np.zeros((N_OBS_ROWS, spaces.OBS_SIZE), dtype=np.float32)
    obs[: spaces.N_STATES] = spaces.all_observations()
    return torch.from_numpy(obs)


@dataclass(frozen=True)
class Layout:
    """Names, shapes and offsets of the parameters of one stacked MLP within a flat row."""

    units: int
    layers: int
    n_out: int
    n_extra: int = 0  # a second head on the same encoder (BCQ's imitator), 0 for none
    n_in: int = spaces.OBS_SIZE

    @property
    def shapes(self) -> list[tuple[str, tuple[int, ...]]]:
        h = self.units
        out: list[tuple[str, tuple[int, ...]]] = [("W1", (h, self.n_in)), ("b1", (h,))]
        if self.layers == 2:
            out += [("W2", (h, h)), ("b2", (h,))]
        out += [("Wo", (self.n_out, h)), ("bo", (self.n_out,))]
        if self.n_extra:
            out += [("Wi", (self.n_extra, h)), ("bi", (self.n_extra,))]
        return out

    @property
    def offsets(self) -> dict[str, tuple[int, int, tuple[int, ...]]]:
        res = {}
        off = 0
        for name, shape in self.shapes:
            n = int(np.prod(shape))
            res[name] = (off, off + n, shape)
            off += n
        return res

    @property
    def size(self) -> int:
        return sum(int(np.prod(s)) for _, s in self.shapes)

    def views(self, flat: torch.Tensor) -> dict[str, torch.Tensor]:
        """Views of ``flat`` (R, P) per parameter, shaped (R, *shape)."""
        r = flat.shape[0]
        return {k: flat[:, a:b].view(r, *shape) for k, (a, b, shape) in self.offsets.items()}

    def real_mask(self, units: np.ndarray, layers: np.ndarray) -> torch.Tensor:
        """bool (R, P): which entries are real parameters of each row (False = padding)."""
        r = len(units)
        mask = np.zeros((r, self.size), dtype=bool)
        for name, (a, b, shape) in self.offsets.items():
            for i in range(r):
                u, depth = int(units[i]), int(layers[i])
                m = np.zeros(shape, dtype=bool)
                if name == "W1":
                    m[:u, :] = True
                elif name in ("b1", "b2"):
                    m[:u] = name == "b1" or depth == 2
                elif name == "W2":
                    m[:u, :u] = depth == 2
                elif name in ("Wo", "Wi"):
                    m[:, :u] = True
                else:  # bo, bi
                    m[:] = True
                mask[i, a:b] = m.reshape(-1)
        return torch.from_numpy(mask)

    def pack(self, params: dict[str, np.ndarray]) -> np.ndarray:
        """One row's flat parameters from unpadded arrays (d3rlpy's shapes), zero-padded.

        ``params`` keys: ``W1, b1[, W2, b2], Wo, bo[, Wi, bi]``; a 1-layer network packed in a
        2-layer layout leaves layer 2 at zero (it is bypassed).
        """
        row = np.zeros(self.size, dtype=np.float32)
        for name, (a, b, shape) in self.offsets.items():
            if name not in params:
                continue
            p = np.asarray(params[name], dtype=np.float32)
            block = np.zeros(shape, dtype=np.float32)
            block[tuple(slice(0, n) for n in p.shape)] = p
            row[a:b] = block.reshape(-1)
        return row

    def unpack(self, row: np.ndarray, units: int, layers: int) -> dict[str, np.ndarray]:
        """The unpadded parameters of one row (inverse of :meth:`pack`)."""
        out = {}
        for name, (a, b, shape) in self.offsets.items():
            if layers == 1 and name in ("W2", "b2"):
                continue
            block = np.asarray(row[a:b], dtype=np.float32).reshape(shape)
            if name in ("W1",):
                block = block[:units, :]
            elif name in ("b1", "b2"):
                block = block[:units]
            elif name == "W2":
                block = block[:units, :units]
            elif name in ("Wo", "Wi"):
                block = block[:, :units]
            out[name] = block.copy()
        return out


class Cache:
    """Intermediate values of a forward pass, kept for the backward pass."""

    __slots__ = ("z1", "h1", "z2", "h2", "hd", "out", "extra")

    def __init__(self) -> None:
        self.z1 = self.h1 = self.z2 = self.h2 = self.hd = self.out = self.extra = None


class MlpStack:
    """``R`` MLPs of one :class:`Layout` (see the module docstring)."""

    def __init__(self, layout: Layout, relu: np.ndarray, layers: np.ndarray) -> None:
        self.layout = layout
        self.rows = len(relu)
        self.x = obs_table().expand(self.rows, N_OBS_ROWS, layout.n_in)
        relu = np.asarray(relu, dtype=bool)
        layers = np.asarray(layers)
        self.all_relu = bool(relu.all())
        self.all_tanh = bool((~relu).all())
        self.relu = torch.from_numpy(relu).view(-1, 1, 1)
        d1 = layers == 1
        self.mixed_depth = layout.layers == 2 and bool(d1.any())
        self.d1 = torch.from_numpy(d1).view(-1, 1, 1)

    # -- activation
    def _act(self, z: torch.Tensor) -> torch.Tensor:
        if self.all_relu:
            return torch.relu(z)
        if self.all_tanh:
            return torch.tanh(z)
        return torch.where(self.relu, torch.relu(z), torch.tanh(z))

    def _act_grad(self, dh: torch.Tensor, z: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        # relu: grad where output > 0 (torch's threshold_backward); tanh: grad * (1 - y^2)
        if self.all_relu:
            return dh * (z > 0)
        if self.all_tanh:
            return dh * (1 - h * h)
        return dh * torch.where(self.relu, (z > 0).to(dh.dtype), 1 - h * h)

    def forward(self, flat: torch.Tensor, keep: bool = True) -> Cache:
        """Outputs on the 19 observations: ``cache.out`` (R, 19, n_out), ``cache.extra``."""
        p = self.layout.views(flat)
        c = Cache()
        z1 = torch.baddbmm(p["b1"].unsqueeze(1), self.x, p["W1"].transpose(1, 2))
        h1 = self._act(z1)
        hd = h1
        if self.layout.layers == 2:
            z2 = torch.baddbmm(p["b2"].unsqueeze(1), h1, p["W2"].transpose(1, 2))
            h2 = self._act(z2)
            hd = torch.where(self.d1, h1, h2) if self.mixed_depth else h2
            c.z2, c.h2 = z2, h2
        c.out = torch.baddbmm(p["bo"].unsqueeze(1), hd, p["Wo"].transpose(1, 2))
        if self.layout.n_extra:
            c.extra = torch.baddbmm(p["bi"].unsqueeze(1), hd, p["Wi"].transpose(1, 2))
        if keep:
            c.z1, c.h1, c.hd = z1, h1, hd
        return c

    def backward(self, flat: torch.Tensor, c: Cache, d_out: torch.Tensor,
                 d_extra: torch.Tensor | None = None) -> torch.Tensor:  # fmt: skip
        """Gradient (R, P) of sum(d_out * out) [+ sum(d_extra * extra)] w.r.t. ``flat``."""
        p = self.layout.views(flat)
        grads: dict[str, torch.Tensor] = {}
        grads["Wo"] = torch.bmm(d_out.transpose(1, 2), c.hd)
        grads["bo"] = d_out.sum(1)
        dhd = torch.bmm(d_out, p["Wo"])
        if self.layout.n_extra:
            assert d_extra is not None
            grads["Wi"] = torch.bmm(d_extra.transpose(1, 2), c.hd)
            grads["bi"] = d_extra.sum(1)
            dhd = dhd + torch.bmm(d_extra, p["Wi"])
        if self.layout.layers == 2:
            if self.mixed_depth:
                zero = torch.zeros((), dtype=dhd.dtype)
                dh2 = torch.where(self.d1, zero, dhd)
                dh1_skip = torch.where(self.d1, dhd, zero)
            else:
                dh2, dh1_skip = dhd, None
            dz2 = self._act_grad(dh2, c.z2, c.h2)
            grads["W2"] = torch.bmm(dz2.transpose(1, 2), c.h1)
            grads["b2"] = dz2.sum(1)
            dh1 = torch.bmm(dz2, p["W2"])
            if dh1_skip is not None:
                dh1 = dh1 + dh1_skip
        else:
            dh1 = dhd
        dz1 = self._act_grad(dh1, c.z1, c.h1)
        grads["W1"] = torch.bmm(dz1.transpose(1, 2), self.x)
        grads["b1"] = dz1.sum(1)
        r = self.rows
        return torch.cat([grads[name].reshape(r, -1) for name, _ in self.layout.shapes], dim=1)
