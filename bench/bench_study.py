"""Benchmark of the study's d3rlpy engine; prints JSON.

Trains a few runs per algorithm under the paper's protocol (grid points sampled from the
48, evaluation every 200 steps) for ``--steps`` steps, and scales to 10,000 steps: training and
evaluation both grow linearly with the step count, the per-run fixed cost (replay buffer,
model build) is measured apart and added once. Projections for the full study (6 × 48 × 3 =
864 runs) assume one torch thread per worker and that 2 workers get 2 free cores.

Baseline measured when the issue was filed: ≈ 102 s per (config, fold) for all six
algorithms, ≈ 2.1 h for the full study on 2 processes.

Evaluation (issue 18, ``emobot report --ope --truth-subjects N``): per chosen policy, the cost
of FQE + PDWIS + WDR with the report's 200-resample bootstrap (``ope``, measured by
``bench/bench_ope.py``'s code) and of its ground truth in the simulator per subject (``truth``,
``emobot run --policy onnx``; ``--truth-subjects 0`` skips it), projected for the report's six
policies with ``--project-truth-subjects`` subjects each.

    .venv/bin/python bench/bench_study.py [--steps 1000] [--configs 2] [--seed 0]
        [--truth-subjects 1] [--project-truth-subjects 20]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--steps", type=int, default=1000, help="steps per sampled run (multiple of 200)"
    )
    ap.add_argument("--configs", type=int, default=2, help="grid points sampled per algorithm")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--truth-subjects", type=int, default=1,
                    help="subjects simulated to measure the ground-truth cost (0: skip)")
    ap.add_argument("--project-truth-subjects", type=int, default=20,
                    help="subjects per policy the projection of the report's cost assumes")
    args = ap.parse_args()

    import torch

    from emobot.learning import study
    from emobot.learning.engines import ALGOS, Member, Schedule, get_engine, member_seed
    from emobot.learning.synthetic import synthetic_dataset

    torch.set_num_threads(1)
    data = synthetic_dataset(n_subjects=5, games_per_subject=4, seed=args.seed)  # ≈ paper-sized
    folds = study.make_folds(data, 3, args.seed)
    fdata = {f.index: study.fold_data(data, f) for f in folds}
    grid = study.paper_grid()
    rng = np.random.default_rng(args.seed)
    picks = [grid[i] for i in rng.choice(len(grid), size=args.configs, replace=False)]
    engine = get_engine("d3rlpy")
    paper = Schedule(n_steps=10_000, eval_every=200)
    sched = Schedule(n_steps=args.steps, eval_every=200)
    # warm-up: imports and first-call allocations are not part of a run's cost
    engine.train([Member("DQN", picks[0], 0, 1)], fdata, Schedule(200, 200))

    per_algo = {}
    for algo in ALGOS:
        walls, fixed = [], []
        for k, hp in enumerate(picks):
            m = Member(algo, hp, k % 3, member_seed(args.seed, algo, hp.id, k % 3))
            t0 = time.perf_counter()
            engine.train([m], fdata, Schedule(200, 200))
            t200 = time.perf_counter() - t0
            t0 = time.perf_counter()
            engine.train([m], fdata, sched)
            walls.append(time.perf_counter() - t0)
            # two lengths separate the per-step cost from the fixed per-run cost
            per_step = (walls[-1] - t200) / (args.steps - 200) if args.steps > 200 else t200 / 200
            fixed.append(max(0.0, t200 - 200 * per_step))
        per_step_s = float(
            np.mean([(w - f) / args.steps for w, f in zip(walls, fixed, strict=True)])
        )
        per_algo[algo] = {
            "measured_runs": len(picks),
            "measured_steps": args.steps,
            "ms_per_step": round(1000 * per_step_s, 3),
            "fixed_s_per_run": round(float(np.mean(fixed)), 3),
            "s_per_run_paper": round(per_step_s * paper.n_steps + float(np.mean(fixed)), 2),
        }
    evaluation = _evaluation_cost(args.truth_subjects, args.project_truth_subjects, len(ALGOS))
    per_config_fold = sum(v["s_per_run_paper"] for v in per_algo.values())
    n_config_folds = len(grid) * 3
    one = per_config_fold * n_config_folds
    print(
        json.dumps(
            {
                "engine": "d3rlpy",
                "protocol": {
                    "steps": paper.n_steps,
                    "eval_every": paper.eval_every,
                    "grid": len(grid),
                    "folds": 3,
                    "runs": len(grid) * 3 * len(ALGOS),
                },
                "sampled_configs": [hp.id for hp in picks],
                "per_algorithm": per_algo,
                "s_per_config_fold_all_algos": round(per_config_fold, 1),
                "projected_full_study_h": {
                    "workers_1": round(one / 3600, 2),
                    "workers_2": round(one / 2 / 3600, 2),
                },
                "baseline": {"s_per_config_fold_all_algos": 102, "full_study_h_workers_2": 2.1},
                "evaluation_per_policy": evaluation,
                "machine": {
                    "cpus": os.cpu_count(),
                    "loadavg_1m": round(os.getloadavg()[0], 2),
                    "python": platform.python_version(),
                    "torch": torch.__version__,
                    "torch_threads": torch.get_num_threads(),
                },
            },
        )
    )


def _evaluation_cost(truth_subjects: int, project_subjects: int, n_policies: int) -> dict:
    """OPE and ground-truth cost per policy (bench_ope's measurement), and the report's total."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "bench_ope", Path(__file__).with_name("bench_ope.py")
    )
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    m = mod.main(truth_subjects)
    out = {"ope_s": m["ope_s"], "ope_cpu_s": m["ope_cpu_s"], "ope_episodes": m["episodes"]}
    if truth_subjects:
        out.update(truth_s_per_subject=m["truth_s_per_subject"],
                   truth_cpu_s_per_subject=m["truth_cpu_s_per_subject"])
        per_policy = m["ope_s"] + project_subjects * m["truth_s_per_subject"]
        out["projected_report_min"] = {
            "policies": n_policies, "truth_subjects": project_subjects,
            "total": round(n_policies * per_policy / 60, 1),
        }
    return out


if __name__ == "__main__":
    main()
