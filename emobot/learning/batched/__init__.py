"""The batched study engine (``--engine batched``, DESIGN §10, issue 8).

For each algorithm, every member of the study (grid point x fold) trains in one process with
its weights stacked along a batch dimension: one batched matmul per layer serves all 144
members, and each network is evaluated once per step on the 19 possible observations instead
of per minibatch row (:mod:`.net`). Widths 8/16/32, depths 1/2 and relu/tanh share a stack by
exact padding; per-member learning rates and batch sizes are per-row scalars and masks.
The update rules are d3rlpy 2.8.1's (:mod:`.trainer`), Adam in torch's arithmetic
(:mod:`.adam`); with ``match_d3rlpy=True`` initial weights and minibatch streams are d3rlpy's
own (:mod:`.init`), so a member's V̂(s0) curve equals its d3rlpy run up to float32 rounding
(``tests/learning/test_batched_equivalence.py``).

Public API: :func:`engine`, :class:`BatchedEngine`.
"""

from emobot.learning.batched.engine import BatchedEngine, engine, to_qnet

__all__ = ["BatchedEngine", "engine", "to_qnet"]
