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
from torch.optim.adam import adam

BETA1, BETA2, EPS = 0.9, 0.999, 1e-8
#: Fused path: one call per learning rate when the parameters are at least this many elements
#: per view (the break-even of ~9 us per view against ~1 ns per element, measured on the
#: study's stacks), else one lr = 1 call and a per-element rate (see ``_init_fused``).
PER_RATE_MIN_ELEMENTS_PER_VIEW = 8192


#: Smallest normal float32. ``sqrt`` of v is taken of max(v, FLT_MIN): sqrt(0) is ~20x slower
#: than sqrt of a normal number on this CPU build, and the change cannot reach the result:
#: sqrt(FLT_MIN)/sqrt(1 - b2) < 4e-18 vanishes when eps (1e-8, half an ulp 4e-16) is added.
FLT_MIN = float(np.finfo(np.float32).tiny)


class StackedAdam:
    """Adam for a flat parameter buffer whose elements belong to rows with their own ``lr``.

    Args:
        params: the flat float32 buffer (updated in place), or a (rows, ...) tensor.
        lr: learning rate per row.
        segments: ``(start, end, first_row, end_row)`` per contiguous block of ``params``,
            row-major (every row of the block owns ``(end - start) / (end_row - first_row)``
            consecutive elements); None when ``params`` is (rows, ...) shaped.
        real: bool mask of the real parameters (False = padding, see the module docstring).
        fused: use torch's fused Adam kernel (``torch.optim.adam.adam(fused=True)``, the
            functional form of ``Adam(fused=True)``: the same formula in one pass, per
            distinct learning rate or with lr = 1 and a per-element rate, whichever costs less
            for this buffer; rounding may differ by an ulp from the single-tensor sequence).
    """

    def __init__(
        self,
        params: torch.Tensor,
        lr: np.ndarray,
        segments: list[tuple[int, int, int, int]] | None = None,
        real: torch.Tensor | None = None,
        fused: bool = False,
    ) -> None:
        self.params = params
        self.lr = np.asarray(lr, dtype=np.float64)
        self.m = torch.zeros_like(params)
        self.v = torch.zeros_like(params) if real is None else (~real).to(params.dtype)
        self.t = 0
        self._tmp = torch.empty_like(params)
        if segments is None:
            segments = [(0, params.numel(), 0, len(self.lr))]
            flat_m, flat_tmp = self.m.view(-1), self._tmp.view(-1)
        else:
            flat_m, flat_tmp = self.m, self._tmp
        # (m block, tmp block, first row, end row), each viewed (rows, elements per row)
        self.fused = fused
        if fused:
            self._init_fused(segments, flat_m is self.m)
        self._blocks = [
            (flat_m[a:b].view(r1 - r0, -1), flat_tmp[a:b].view(r1 - r0, -1), r0, r1)
            for a, b, r0, r1 in segments
        ]

    def _init_fused(self, segments: list[tuple[int, int, int, int]], flat: bool) -> None:
        # torch's fused Adam (public functional form ``torch.optim.adam.adam(fused=True)``)
        # takes one scalar lr per call and a list of tensors, each with its own step counter.
        # Two ways to give every row its own rate, chosen by what they cost (measured on the
        # study's stacks, one thread): one call per distinct rate over that rate's runs of
        # rows, as views of the flat buffers (~9 us per view, mostly its step counter); or
        # one call over the whole buffer with lr = 1 on a zeroed scratch "parameter", which
        # then holds the direction -(m / bc1) / denom, and one addcmul with a per-element rate
        # (~1 ns per element for the two extra passes). Padding has m = 0: direction 0.
        def flat_of(t: torch.Tensor) -> torch.Tensor:
            return t if flat else t.view(-1)

        self._flat_of = flat_of
        lr = self.lr
        spans: dict[float, list[tuple[int, int]]] = {}
        for a, b, r0, r1 in segments:
            per_row = (b - a) // (r1 - r0)
            start = r0
            for r in range(r0 + 1, r1 + 1):
                if r == r1 or lr[r] != lr[start]:  # a run of rows [start, r) of one rate
                    span = (a + (start - r0) * per_row, a + (r - r0) * per_row)
                    spans.setdefault(float(lr[start]), []).append(span)
                    start = r
        n_views = sum(len(sp) for sp in spans.values())
        self.per_rate = self.params.numel() >= PER_RATE_MIN_ELEMENTS_PER_VIEW * n_views
        device = self.params.device
        if not self.per_rate:
            lr_elem = torch.empty_like(self.params)
            blocks = flat_of(lr_elem)
            lr32 = torch.as_tensor(self.lr.astype(np.float32), device=device)
            for a, b, r0, r1 in segments:
                blocks[a:b].view(r1 - r0, -1).copy_(lr32[r0:r1].unsqueeze(1))
            self._lr_elem = lr_elem
            self._dir = torch.zeros_like(self.params)
            spans = {1.0: [(0, flat_of(self.params).numel())]}
        self._spans = spans
        target = self.params if self.per_rate else self._dir
        p, m, v = flat_of(target), flat_of(self.m), flat_of(self.v)
        self._groups = [
            (
                rate,
                [p[lo:hi] for lo, hi in sp],
                [m[lo:hi] for lo, hi in sp],
                [v[lo:hi] for lo, hi in sp],
                [torch.zeros((), dtype=torch.float32, device=device) for _ in sp],
            )
            for rate, sp in spans.items()
        ]
        self._grad_views: tuple[torch.Tensor, list[list[torch.Tensor]]] | None = None

    def _step_fused(self, grad: torch.Tensor) -> None:
        cached = self._grad_views
        if cached is None or cached[0] is not grad:
            g = self._flat_of(grad)
            cached = (grad, [[g[lo:hi] for lo, hi in sp] for sp in self._spans.values()])
            self._grad_views = cached
        if not self.per_rate:
            self._dir.zero_()
        for (rate, ps, ms, vs, steps), gs in zip(self._groups, cached[1], strict=True):
            adam(
                ps,
                gs,
                ms,
                vs,
                [],
                steps,
                fused=True,
                lr=rate,
                beta1=BETA1,
                beta2=BETA2,
                weight_decay=0.0,
                eps=EPS,
                amsgrad=False,
                maximize=False,
            )
        if not self.per_rate:
            self.params.addcmul_(self._dir, self._lr_elem)

    def step(self, grad: torch.Tensor) -> None:
        if self.fused:
            self.t += 1
            self._step_fused(grad)
            return
        self.t += 1
        self.m.lerp_(grad, 1 - BETA1)
        self.v.mul_(BETA2).addcmul_(grad, grad, value=1 - BETA2)
        bc1 = 1 - BETA1**self.t
        bc2_sqrt = (1 - BETA2**self.t) ** 0.5
        denom = torch.clamp_min(self.v, FLT_MIN).sqrt_().div_(bc2_sqrt).add_(EPS)
        # torch rounds the python scalar -lr/bc1 to float32 once; so do we, per row
        value = torch.as_tensor(
            (-(self.lr / bc1)).astype(np.float32), device=self.params.device
        ).unsqueeze(1)
        for m_blk, tmp_blk, r0, r1 in self._blocks:
            torch.mul(m_blk, value[r0:r1], out=tmp_blk)
        self.params.addcdiv_(self._tmp, denom)  # p + (1 * tmp) / denom: the same rounding
