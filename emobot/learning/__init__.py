"""Offline RL for emobot: datasets, the paper's study, reports and policy export (DESIGN §9, §10).

torch and d3rlpy are imported only inside this package, and lazily (see
:func:`emobot.learning._d3rlpy.import_d3rlpy`), so ``emobot dataset stats`` stays fast and the
runtime never pays for them. Only :mod:`emobot.cli` imports this package.

Modules:
    dataset   the transitions dataset: load (CSV or recordings), validate, stats, d3rlpy export.
    study     the protocol (folds, ground truth, scoring), the grid, the results store, the runner.
    engines   the training-engine interface and the d3rlpy reference engine.
    qnet      an engine-neutral greedy Q network (numpy) and its ONNX graph.
    report    Tables II/III and the figures.
    export    ``emobot policy export``: the chosen run as ONNX + JSON sidecar.
    synthetic a seeded synthetic dataset shaped like the paper's (tests, benchmarks).
"""
