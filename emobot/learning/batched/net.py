"""Stacked MLPs with a hand-written backward pass, evaluated on the 19-row observation table.

Every network of the study maps a one-hot observation (8 floats) to 9 outputs through
``layers`` hidden layers of ``units`` each (d3rlpy's ``VectorEncoder`` + a linear head, the
activation after every hidden layer). Its inputs are only ever the 18 one-hot states or the
all-zero observation d3rlpy puts after a terminal step, so an :class:`MlpStack` evaluates every
network on that fixed 19-row table once per step and the algorithms gather their minibatch rows
from the result; gradients of a minibatch are scattered back onto the table. The arithmetic per
member is d3rlpy's, summed in another order.

Tables are stored "transposed": activations (R, units, 19) and outputs (R, 9, 19), so reductions
over the 9 actions run over a strided dimension with a contiguous inner loop (much faster on
CPU than a last dimension of 9) and the first layer is one GEMM for all rows.

``R`` networks ("rows") are stacked along a batch dimension. Rows of one stack may differ in

* width: every row is padded to the widest; padded units have zero weights in and out, so they
  output exactly 0, get exactly 0 gradient and never move (their Adam state: see
  :mod:`~emobot.learning.batched.adam`); a :class:`WidthStack` instead trains each width (or
  group of widths) as a stack of its own over one flat buffer, which large stacks prefer;
* depth (1 or 2): rows are ordered 1-layer first and layer 2 exists only for the 2-layer rows;
* activation: relu/tanh run on contiguous runs of rows.

All parameters of a stack live in one flat, block-per-layer buffer (each block contiguous), so
one optimiser call updates everything and every matmul reads contiguous weights. A layer's
block is its weight matrix with the bias as one more input column, ``[W | b]`` (rows of the
block: (n_out, n_in + 1)), and its input table carries a constant row of ones, so each layer
is one matmul forward and one for its weight *and* bias gradient (the bias gradient is then
the sum over the 19 columns done inside the GEMM: fewer, larger ops than a separate
broadcast add and a reduction over a last dimension of 19, which is slow on CPU).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from emobot import spaces

N_OBS_ROWS = spaces.N_STATES + 1  # 18 states + the zero observation after a terminal step
ZERO_OBS = spaces.N_STATES  # index of the zero observation
NA = spaces.N_ACTIONS


def obs_table() -> torch.Tensor:
    """The 19 observations, float32 [19, 8]: the one-hot states, then all zeros."""
    obs = np.zeros((N_OBS_ROWS, spaces.OBS_SIZE), dtype=np.float32)
    obs[: spaces.N_STATES] = spaces.all_observations()
    return torch.from_numpy(obs)


class Cache:
    """Intermediate values of a forward pass, kept for the backward pass."""

    __slots__ = ("extra", "h1", "hd", "out", "parts", "z1", "z2")

    # Set by ``MlpStack.forward``: ``out`` always, ``extra`` with an extra head, ``h1``/``z2``
    # with two-layer rows, ``z1``/``hd`` when kept for the backward pass (``h1`` and ``hd`` are
    # activations with their row of ones, (R, units + 1, 19)). Reading one that was not set
    # raises AttributeError (a slot left empty), never a silent None.
    out: torch.Tensor
    extra: torch.Tensor
    h1: torch.Tensor
    z2: torch.Tensor
    z1: torch.Tensor
    hd: torch.Tensor
    parts: list[Cache]  # a WidthStack's: one per part


def _runs(flags: np.ndarray) -> list[tuple[int, int, bool]]:
    """Contiguous runs of equal flags: (start, end, flag)."""
    out = []
    start = 0
    for i in range(1, len(flags) + 1):
        if i == len(flags) or flags[i] != flags[start]:
            out.append((start, i, bool(flags[start])))
            start = i
    return out


class MlpStack:
    """``R`` MLPs: 8 → units (→ units) → ``n_out`` [and a second head ``n_extra`` on the encoder].

    Args:
        units, layers, relu: per row; rows must be ordered with every 1-layer row first.
        n_out: outputs of the head (9).
        n_extra: outputs of a second head on the same encoder (BCQ's imitator), 0 for none.
    """

    def __init__(
        self,
        units: Sequence[int] | np.ndarray,
        layers: Sequence[int] | np.ndarray,
        relu: Sequence[bool] | np.ndarray,
        n_out: int = NA,
        n_extra: int = 0,
    ) -> None:
        units_a = np.asarray(units, dtype=np.int64)
        layers_a = np.asarray(layers, dtype=np.int64)
        relu_a = np.asarray(relu, dtype=bool)
        if np.any(np.diff(layers_a) < 0) or not set(layers_a.tolist()) <= {1, 2}:
            raise ValueError("rows must have 1 or 2 layers, the 1-layer rows first")
        self.rows = r = len(units_a)
        self.units, self.layers, self.relu_rows = units_a, layers_a, relu_a
        self.h = h = int(units_a.max())
        self.n1 = n1 = int((layers_a == 1).sum())
        self.r2 = r - n1
        self.n_out, self.n_extra = n_out, n_extra
        # built on the default device (the stack's: see Group)
        # the observation table with a column of ones (the first layer's bias input)
        x_aug = torch.cat([obs_table(), torch.ones(N_OBS_ROWS, 1)], 1)
        self.xt = x_aug.t().contiguous().to(torch.get_default_device())  # (9, 19)
        self.x = x_aug.to(torch.get_default_device())  # (19, 9)
        # addcmul takes a tensor: a 0-d one on the stack's device
        self._one = torch.ones(())
        self.runs_all = _runs(relu_a)
        self.runs_1 = _runs(relu_a[:n1]) if n1 else []
        self.runs_2 = [(a + n1, b + n1, f) for a, b, f in _runs(relu_a[n1:])] if self.r2 else []
        n_in = spaces.OBS_SIZE
        # one block per layer, [W | b]: (name of the layer's "W"/"b" suffix, rows, shape)
        blocks: list[tuple[str, int, int, tuple[int, ...]]] = [("1", 0, r, (h, n_in + 1))]
        if self.r2:
            blocks.append(("2", n1, r, (h, h + 1)))
        blocks.append(("o", 0, r, (n_out, h + 1)))
        if n_extra:
            blocks.append(("i", 0, r, (n_extra, h + 1)))
        self.blocks = blocks
        self._views: dict[tuple[int, int], tuple[torch.Tensor, dict[str, torch.Tensor]]] = {}
        self._bufs: dict[str, torch.Tensor] = {}
        self.size = sum((b - a) * int(np.prod(s)) for _, a, b, s in blocks)

    # -- the flat buffer
    def views(self, flat: torch.Tensor) -> dict[str, torch.Tensor]:
        """Views of ``flat``: ``L<k>`` per layer block (rows of the block, n_out, n_in + 1),
        contiguous; ``W<k>`` and ``b<k>`` its weight and bias parts (strided views).

        Cached per buffer: parameters are updated in place, so their views never go stale.
        """
        key = (flat.data_ptr(), flat.numel())
        hit = self._views.get(key)
        if hit is not None and hit[0] is flat:
            return hit[1]
        out = self._make_views(flat)
        self._views[key] = (flat, out)
        return out

    def _make_views(self, flat: torch.Tensor) -> dict[str, torch.Tensor]:
        out = {}
        off = 0
        for k, a, b, shape in self.blocks:
            n = (b - a) * int(np.prod(shape))
            blk = flat[off : off + n].view(b - a, *shape)
            out[f"L{k}"] = blk
            out[f"W{k}"] = blk[:, :, :-1]
            out[f"b{k}"] = blk[:, :, -1]
            off += n
        return out

    def segments(self) -> list[tuple[int, int, int, int]]:
        """(start, end, first row, end row) of each block of the flat buffer (for Adam)."""
        out = []
        off = 0
        for _, a, b, shape in self.blocks:
            n = (b - a) * int(np.prod(shape))
            out.append((off, off + n, a, b))
            off += n
        return out

    def real_mask(self) -> torch.Tensor:
        """bool (size,): True where the element is a real parameter (not width padding)."""
        flat = torch.zeros(self.size, dtype=torch.bool)
        v = self.views(flat)
        for k, a, b, _ in self.blocks:
            w, bias = v[f"W{k}"], v[f"b{k}"]
            for j, row in enumerate(range(a, b)):
                u = int(self.units[row])
                if k == "1":
                    w[j, :u, :] = True
                    bias[j, :u] = True
                elif k == "2":
                    w[j, :u, :u] = True
                    bias[j, :u] = True
                else:  # a head: every output, the first u inputs
                    w[j, :, :u] = True
                    bias[j] = True
        return flat

    def pack(self, params: Sequence[dict[str, np.ndarray]]) -> torch.Tensor:
        """The flat buffer from one dict of unpadded arrays per row (d3rlpy's shapes).

        Filled through numpy views (thousands of small copies: a numpy slice assignment costs
        a fraction of a torch one, which matters at a study's start), then handed to torch.
        """
        flat = np.zeros(self.size, dtype=np.float32)
        off = 0
        for k, a, b, shape in self.blocks:
            n = (b - a) * int(np.prod(shape))
            blk = flat[off : off + n].reshape(b - a, *shape)
            off += n
            for j, row in enumerate(range(a, b)):
                w = np.asarray(params[row][f"W{k}"], dtype=np.float32)
                bias = np.asarray(params[row][f"b{k}"], dtype=np.float32)
                blk[j, : w.shape[0], : w.shape[1]] = w
                blk[j, : bias.shape[0], -1] = bias
        return torch.from_numpy(flat).to(torch.get_default_device())

    def unpack(self, flat: torch.Tensor, row: int) -> dict[str, np.ndarray]:
        """The unpadded parameters of one row (inverse of :meth:`pack`)."""
        v = self.views(flat)
        u = int(self.units[row])
        out = {}
        for k, a, b, _ in self.blocks:
            if not a <= row < b:
                continue
            w, bias = v[f"W{k}"][row - a], v[f"b{k}"][row - a]
            if k == "1":
                w, bias = w[:u, :], bias[:u]
            elif k == "2":
                w, bias = w[:u, :u], bias[:u]
            else:
                w = w[:, :u]
            out[f"W{k}"] = w.detach().cpu().numpy().copy()
            out[f"b{k}"] = bias.detach().cpu().numpy().copy()
        return out

    # -- activation
    @staticmethod
    def _act(
        z: torch.Tensor, out: torch.Tensor, runs: list[tuple[int, int, bool]], base: int
    ) -> None:
        for a, b, relu in runs:
            s = slice(a - base, b - base)
            if relu:
                torch.clamp_min(z[s], 0.0, out=out[s])  # relu (which has no out=)
            else:
                torch.tanh(z[s], out=out[s])

    def _act_bwd(
        self,
        dh: torch.Tensor,
        h: torch.Tensor,
        out: torch.Tensor,
        runs: list[tuple[int, int, bool]],
        base: int,
    ) -> None:
        # autograd's formulas in public ops: relu passes the gradient where its output is
        # positive (threshold_backward: 0 where h <= 0), tanh multiplies it by 1 - h²
        # (tanh_backward: dh * (1 - h*h)). A relu output is >= 0, so sign(h) is exactly 1
        # where it is positive and 0 elsewhere, and sign(h)·dh is that gradient (a zero
        # may come out as -0, which compares and sums as 0); two float passes instead of
        # ``where(h > 0, ...)``, whose bool mask is ~8x slower per element on this CPU build.
        for a, b, relu in runs:
            s = slice(a - base, b - base)
            if relu:
                torch.sign(h[s], out=out[s]).mul_(dh[s])
            else:
                torch.addcmul(self._one, h[s], h[s], value=-1.0, out=out[s]).mul_(dh[s])

    # -- passes
    def forward(
        self,
        flat: torch.Tensor,
        keep: bool = True,
        out: torch.Tensor | None = None,
        extra: torch.Tensor | None = None,
    ) -> Cache:
        """Outputs on the 19 observations: ``out`` (R, n_out, 19) [and ``extra``].

        ``out``/``extra``: contiguous tensors to write them into (a :class:`WidthStack`'s
        rows of its whole table), else new ones.
        """
        p = self.views(flat)
        r, h, n1 = self.rows, self.h, self.n1
        c = Cache()
        # keep=True (the training pass, one live per stack: see _ws) writes into buffers kept
        # from the last call, else new tensors
        ws = self._ws if keep else self._fresh
        z1 = ws("z1", (r, h, N_OBS_ROWS), None)
        torch.mm(p["L1"].view(r * h, -1), self.xt, out=z1.view(r * h, N_OBS_ROWS))
        # activations carry a last row of ones: the next layer's bias input
        hd_aug = ws("hd", (r, h + 1, N_OBS_ROWS), h)
        hd = hd_aug[:, :h]
        if self.r2:
            # hd holds the encoder output: layer 1's for 1-layer rows, layer 2's for the others
            h1_aug = ws("h1", (self.r2, h + 1, N_OBS_ROWS), h)
            h1 = h1_aug[:, :h]
            self._act(z1[:n1], hd[:n1], self.runs_1, 0)
            self._act(z1[n1:], h1, self.runs_2, n1)
            z2 = torch.bmm(p["L2"], h1_aug, out=ws("z2", (self.r2, h, N_OBS_ROWS), None))
            self._act(z2, hd[n1:], self.runs_2, n1)
            c.h1, c.z2 = h1_aug, z2
        else:
            self._act(z1, hd, self.runs_all, 0)
        if out is None:
            out = ws("out", (r, self.n_out, N_OBS_ROWS), None)
        c.out = torch.bmm(p["Lo"], hd_aug, out=out)
        if self.n_extra:
            if extra is None:
                extra = ws("extra", (r, self.n_extra, N_OBS_ROWS), None)
            c.extra = torch.bmm(p["Li"], hd_aug, out=extra)
        if keep:
            c.z1, c.hd = z1, hd_aug
        return c

    def _ws(self, name: str, shape: tuple[int, ...], ones_row: int | None) -> torch.Tensor:
        """A buffer kept between calls (allocated once; its row of ones filled once).

        Allocating the tables anew on every step cost page faults (tables of 0.7-1.4 MB are
        mmap'ed and returned by the allocator each time; the first touch, the strided fill of
        the ones row, then took ~1-2.5 ms per step in profiles of the 576-row stack). Only the
        training pass uses them, and each stack has one training pass alive at a time: its
        cache is consumed by ``backward`` before the next ``forward(keep=True)`` (DiscreteSAC
        keeps its critics' across a step boundary, then overwrites it).
        """
        buf = self._bufs.get(name)
        if buf is None:
            buf = self._fresh(name, shape, ones_row)
            self._bufs[name] = buf
        return buf

    @staticmethod
    def _fresh(name: str, shape: tuple[int, ...], ones_row: int | None) -> torch.Tensor:
        buf = torch.empty(shape)
        if ones_row is not None:
            buf[:, ones_row].fill_(1.0)
        return buf

    def backward(
        self,
        flat: torch.Tensor,
        c: Cache,
        d_out: torch.Tensor,
        grad: torch.Tensor,
        d_extra: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Write into ``grad`` (flat) the gradient of sum(d_out*out) [+ sum(d_extra*extra)]."""
        p = self.views(flat)
        gv = self.views(grad)
        r, h, n1 = self.rows, self.h, self.n1
        hd_aug = c.hd  # (r, h + 1, 19), last row ones: one GEMM gives [dW | db]
        hd = hd_aug[:, :h]
        torch.bmm(d_out, hd_aug.transpose(1, 2), out=gv["Lo"])
        dhd = torch.bmm(
            p["Wo"].transpose(1, 2), d_out, out=self._ws("dhd", (r, h, N_OBS_ROWS), None)
        )
        if self.n_extra:
            assert d_extra is not None
            torch.bmm(d_extra, hd_aug.transpose(1, 2), out=gv["Li"])
            dhd.baddbmm_(p["Wi"].transpose(1, 2), d_extra)
        dz1 = self._ws("dz1", (r, h, N_OBS_ROWS), None)
        if self.r2:
            h1_aug = c.h1
            dz2 = self._ws("dz2", (self.r2, h, N_OBS_ROWS), None)
            self._act_bwd(dhd[n1:], hd[n1:], dz2, self.runs_2, n1)
            torch.bmm(dz2, h1_aug.transpose(1, 2), out=gv["L2"])
            dh1_2 = torch.bmm(
                p["W2"].transpose(1, 2), dz2, out=self._ws("dh1", (self.r2, h, N_OBS_ROWS), None)
            )
            if n1:
                self._act_bwd(dhd[:n1], hd[:n1], dz1[:n1], self.runs_1, 0)
            self._act_bwd(dh1_2, h1_aug[:, :h], dz1[n1:], self.runs_2, n1)
        else:
            self._act_bwd(dhd, hd, dz1, self.runs_all, 0)
        torch.mm(dz1.view(r * h, N_OBS_ROWS), self.x, out=gv["L1"].view(r * h, -1))
        return grad


def part_widths(units: np.ndarray, widths: Sequence[int] | None) -> np.ndarray:
    """The part each row trains in: the smallest of ``widths`` that holds its units (its own
    width where none does; ``None``: every row its own width)."""
    units = np.asarray(units, dtype=np.int64)
    if widths is None:
        return units
    ws = np.sort(np.asarray(widths, dtype=np.int64))
    pos = np.searchsorted(ws, units)
    return np.where(pos < len(ws), ws[np.minimum(pos, len(ws) - 1)], units)


class WidthStack:
    """``R`` MLPs of mixed widths as one :class:`MlpStack` per part, with one flat buffer.

    ``widths`` chooses the parts: a row trains in the part of the smallest of them that holds
    its units, padded to it (:class:`MlpStack`'s exact padding); ``None`` gives every width a
    part of its own, ``(max width,)`` one padded stack.

    The same interface as :class:`MlpStack` (flat buffer, ``pack``/``unpack``, ``segments``,
    ``real_mask``, ``forward``/``backward`` on whole (R, ·, 19) tables), but rows of each
    width are a part of their own, trained at that width: no padding. Padding every row to
    the widest (one set of ops for all) trades ~1.7x the elements of every table and 2.3x the
    multiply-adds of layer 2 for a third of the ops: measured, the 576-row Q-family stack
    trains ~12 % faster in three parts, the 144-member SAC and BCQ stacks ~7-14 % slower
    (there the op count wins), see docs/batched_engine.md.

    Rows must be ordered so that every part is one contiguous run, and within it every
    1-layer row first. Each part's parameters are a contiguous slice of the flat buffer, its
    outputs a contiguous run of rows of the whole table (written in place by its last matmul).
    """

    def __init__(
        self,
        units: Sequence[int] | np.ndarray,
        layers: Sequence[int] | np.ndarray,
        relu: Sequence[bool] | np.ndarray,
        n_out: int = NA,
        n_extra: int = 0,
        widths: Sequence[int] | None = None,
    ) -> None:
        units_a = np.asarray(units, dtype=np.int64)
        layers_a = np.asarray(layers, dtype=np.int64)
        relu_a = np.asarray(relu, dtype=bool)
        part_of = part_widths(units_a, widths)
        self.rows = len(units_a)
        self.units, self.layers, self.relu_rows = units_a, layers_a, relu_a
        self.n_out, self.n_extra = n_out, n_extra
        #: (first row, end row, flat offset, part)
        self.parts: list[tuple[int, int, int, MlpStack]] = []
        seen: set[int] = set()
        off = 0
        for a, b, _ in _runs(part_of):
            u = int(part_of[a])
            if u in seen:
                raise ValueError("rows of one part width must be one contiguous run")
            seen.add(u)
            part = MlpStack(units_a[a:b], layers_a[a:b], relu_a[a:b], n_out, n_extra)
            self.parts.append((a, b, off, part))
            off += part.size
        self.size = off
        self._flats: dict[tuple[int, int], tuple[torch.Tensor, list[torch.Tensor]]] = {}

    def _split(self, flat: torch.Tensor) -> list[torch.Tensor]:
        """Each part's slice of ``flat`` (cached per buffer, as :meth:`MlpStack.views`)."""
        key = (flat.data_ptr(), flat.numel())
        hit = self._flats.get(key)
        if hit is not None and hit[0] is flat:
            return hit[1]
        out = [flat[off : off + part.size] for _, _, off, part in self.parts]
        self._flats[key] = (flat, out)
        return out

    def segments(self) -> list[tuple[int, int, int, int]]:
        """(start, end, first row, end row) of each block of the flat buffer (for Adam)."""
        return [
            (off + s, off + e, a + r0, a + r1)
            for a, _, off, part in self.parts
            for s, e, r0, r1 in part.segments()
        ]

    def real_mask(self) -> torch.Tensor:
        """bool (size,): every element is a real parameter (no padding across parts)."""
        return torch.cat([part.real_mask() for *_, part in self.parts])

    def pack(self, params: Sequence[dict[str, np.ndarray]]) -> torch.Tensor:
        return torch.cat([part.pack(params[a:b]) for a, b, _, part in self.parts])

    def unpack(self, flat: torch.Tensor, row: int) -> dict[str, np.ndarray]:
        for (a, b, _, part), pf in zip(self.parts, self._split(flat), strict=True):
            if a <= row < b:
                return part.unpack(pf, row - a)
        raise IndexError(row)

    def forward(self, flat: torch.Tensor, keep: bool = True) -> Cache:
        """Outputs on the 19 observations: ``out`` (R, n_out, 19) [and ``extra``]."""
        c = Cache()
        ws = self.parts[0][3]._ws if keep else MlpStack._fresh  # (see MlpStack._ws)
        c.out = ws("whole_out", (self.rows, self.n_out, N_OBS_ROWS), None)
        if self.n_extra:
            c.extra = ws("whole_extra", (self.rows, self.n_extra, N_OBS_ROWS), None)
        caches = []
        for (a, b, _, part), pf in zip(self.parts, self._split(flat), strict=True):
            caches.append(
                part.forward(pf, keep, c.out[a:b], c.extra[a:b] if self.n_extra else None)
            )
        c.parts = caches
        return c

    def backward(
        self,
        flat: torch.Tensor,
        c: Cache,
        d_out: torch.Tensor,
        grad: torch.Tensor,
        d_extra: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Write into ``grad`` (flat) the gradient of sum(d_out*out) [+ sum(d_extra*extra)]."""
        for (a, b, _, part), pf, pg, pc in zip(
            self.parts, self._split(flat), self._split(grad), c.parts, strict=True
        ):
            part.backward(pf, pc, d_out[a:b], pg, None if d_extra is None else d_extra[a:b])
        return grad
