"""StackedAdam's fused paths (a call per learning rate, or lr = 1 and a per-element rate) against
torch's own Adam.

Each row of the stacked buffer must move as ``torch.optim.Adam([row], lr=its lr, fused=True)``
moves it (the same kernel; the rounding of the lr handling may differ by an ulp), and width
padding (mask False, zero gradient) must stay exactly zero.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from emobot.learning.batched import adam
from emobot.learning.batched.adam import StackedAdam


@pytest.mark.parametrize("per_rate", [True, False])
def test_fused_rows_follow_torch_adam_and_padding_stays_zero(
    per_rate: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    # both fused forms: a call per learning rate (views), and lr = 1 with a per-element rate
    monkeypatch.setattr(adam, "PER_RATE_MIN_ELEMENTS_PER_VIEW", 0 if per_rate else 10**12)
    gen = torch.Generator().manual_seed(0)
    rows, per = 7, 6
    lr = np.array([1e-2, 1e-2, 1e-3, 1e-3, 1e-2, 3e-4, 1e-3])
    real = torch.ones(rows * per, dtype=torch.bool)
    real.view(rows, per)[:, -2:] = False  # the last two elements of every row: padding
    p = torch.randn(rows * per, generator=gen) * real
    # two blocks, as a stack's W and b blocks: every row has 4 elements in [0, 28), 2 in [28, 42)
    def blocks(t: torch.Tensor) -> torch.Tensor:
        t2 = t.view(rows, per)
        return torch.cat([t2[:, :4].reshape(-1), t2[:, 4:].reshape(-1)])

    flat, mask = blocks(p), blocks(real)
    segments = [(0, rows * 4, 0, rows), (rows * 4, rows * per, 0, rows)]
    opt = StackedAdam(flat, lr, segments, mask, fused=True)
    assert opt.per_rate is per_rate
    assert len(opt._groups) == (3 if per_rate else 1)  # one call per distinct rate, or one
    refs = [torch.nn.Parameter(p.view(rows, per)[i].clone()) for i in range(rows)]
    ref_opts = [torch.optim.Adam([refs[i]], lr=float(lr[i]), fused=True) for i in range(rows)]
    for _ in range(40):
        g = torch.randn(rows, per, generator=gen) * real.view(rows, per)
        opt.step(blocks(g))
        for i in range(rows):
            refs[i].grad = g[i].clone()
            ref_opts[i].step()
    ours = torch.cat([flat[: rows * 4].view(rows, 4), flat[rows * 4 :].view(rows, 2)], 1)
    ref = torch.stack([r.detach() for r in refs])
    assert not torch.equal(ours, p.view(rows, per))  # it moved
    torch.testing.assert_close(ours, ref, rtol=1e-6, atol=1e-7)
    assert torch.all(ours[:, -2:] == 0)  # padding never moves
