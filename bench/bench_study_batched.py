"""Benchmark of the batched study engine against the d3rlpy engine; prints JSON.

Three measurements on the same paper-sized synthetic dataset (5 subjects x 4 games):

1. ``per_algorithm``: ms per training step of one algorithm's whole stack (the 48 grid points x
   3 folds = 144 members), one process, one torch thread; and the fixed cost of a stack
   (initialisation), measured over ``--stack-steps`` steps.
2. ``full_study``: wall seconds of ``run_study(engine="batched", workers=2)`` on the 864-run
   paper study. By default two shortened studies (200 and ``--study-steps`` steps per run) are
   timed and extrapolated linearly to 10,000 steps (start-up of the pool and the stacks is the
   intercept); ``--full`` runs and times the real 10,000-step study instead.
3. ``d3rlpy``: the reference engine on a sample (``--d3rlpy-configs`` grid points x 3 folds per
   algorithm, ``--d3rlpy-steps`` steps; fixed cost per run from one extra 200-step run per
   algorithm), scaled to the full study on 2 workers, and the ratio of the two projections.

The machine is shared: timings are noisy, ``machine.loadavg_1m`` says how busy it was.

    .venv/bin/python bench/bench_study_batched.py [--full] [--study-steps 1000]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from typing import Any

import numpy as np

PAPER_STEPS = 10_000
EVAL_EVERY = 200


def _timed_study(data: Any, steps: int, workers: int) -> float:
    from emobot.learning import study
    from emobot.learning.engines import Schedule

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        study.run_study(
            data,
            tmp,
            schedule=Schedule(steps, EVAL_EVERY),
            engine="batched",
            workers=workers,
            progress=False,
        )
        return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stack-steps", type=int, default=600, help="steps timed per stack")
    ap.add_argument("--study-steps", type=int, default=1000, help="steps per run, shortened study")
    ap.add_argument("--full", action="store_true", help="time the real 10,000-step study")
    ap.add_argument(
        "--d3rlpy-configs", type=int, default=2, help="grid points sampled per algorithm"
    )
    ap.add_argument("--d3rlpy-steps", type=int, default=400, help="steps per sampled d3rlpy run")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    import torch

    from emobot import log
    from emobot.learning import study
    from emobot.learning.batched import BatchedEngine
    from emobot.learning.batched.trainer import data_by_fold, run_group
    from emobot.learning.engines import ALGOS, Member, Schedule, get_engine, member_seed
    from emobot.learning.synthetic import synthetic_dataset

    log.configure(fmt="json", level="warning")
    torch.set_num_threads(1)
    data = synthetic_dataset(n_subjects=5, games_per_subject=4, seed=args.seed)
    folds = study.make_folds(data, 3, args.seed)
    fdata = {f.index: study.fold_data(data, f) for f in folds}
    grid = study.paper_grid()
    n_runs = len(ALGOS) * len(grid) * 3

    # 1. one stack per algorithm
    per_algo: dict[str, dict[str, float]] = {}
    eng = BatchedEngine()
    for algo in ALGOS:
        members = [
            Member(algo, hp, k, member_seed(args.seed, algo, hp.id, k))
            for hp in grid
            for k in range(3)
        ]
        t0 = time.perf_counter()
        (g,) = eng.groups(members, data_by_fold(fdata), 0.99)
        init_s = time.perf_counter() - t0
        run_group(g, EVAL_EVERY, EVAL_EVERY)  # warm-up: first-call allocations
        c0 = time.process_time()
        res = run_group(g, args.stack_steps, EVAL_EVERY)
        cpu_ms = 1000 * (time.process_time() - c0) / args.stack_steps
        ms = 1000 * res.wall_s / args.stack_steps
        per_algo[algo] = {
            "members": len(members),
            "ms_per_step": round(ms, 3),
            "cpu_ms_per_step": round(cpu_ms, 3),
            "init_s": round(init_s, 3),
            "s_per_stack_paper": round(ms * PAPER_STEPS / 1000 + init_s, 1),
        }

    # 2. the study itself
    if args.full:
        wall = _timed_study(data, PAPER_STEPS, args.workers)
        full = {"wall_s": round(wall, 1), "how": "measured: full 864-run study, 10,000 steps"}
    else:
        t_short = _timed_study(data, EVAL_EVERY, args.workers)
        t_long = _timed_study(data, args.study_steps, args.workers)
        slope = (t_long - t_short) / (args.study_steps - EVAL_EVERY)
        intercept = t_short - slope * EVAL_EVERY
        wall = intercept + slope * PAPER_STEPS
        full = {
            "wall_s": round(wall, 1),
            "how": f"scaled: 864-run studies of {EVAL_EVERY} and {args.study_steps} steps timed, "
            f"extrapolated linearly to {PAPER_STEPS}",
            "measured_s": {
                str(EVAL_EVERY): round(t_short, 1),
                str(args.study_steps): round(t_long, 1),
            },
            "startup_s": round(intercept, 1),
        }
    full["workers"] = args.workers
    full["serial_sum_of_stacks_s"] = round(
        sum(v["s_per_stack_paper"] for v in per_algo.values()), 1
    )

    # 3. d3rlpy on a sample, scaled
    ref = get_engine("d3rlpy")
    rng = np.random.default_rng(args.seed)
    picks = [grid[i] for i in rng.choice(len(grid), size=args.d3rlpy_configs, replace=False)]
    ref.train([Member("DQN", picks[0], 0, 1)], fdata, Schedule(EVAL_EVERY, EVAL_EVERY))  # warm-up
    d3: dict[str, dict[str, float]] = {}
    for algo in ALGOS:
        m0 = Member(algo, picks[0], 0, member_seed(args.seed, algo, picks[0].id, 0))
        t0 = time.perf_counter()
        ref.train([m0], fdata, Schedule(EVAL_EVERY, EVAL_EVERY))
        t200 = time.perf_counter() - t0
        walls = []
        for hp in picks:
            for k in range(3):
                m = Member(algo, hp, k, member_seed(args.seed, algo, hp.id, k))
                t0 = time.perf_counter()
                ref.train([m], fdata, Schedule(args.d3rlpy_steps, EVAL_EVERY))
                walls.append(time.perf_counter() - t0)
        per_step = (float(np.mean(walls)) - t200) / (args.d3rlpy_steps - EVAL_EVERY)
        fixed = max(0.0, t200 - EVAL_EVERY * per_step)
        s_run = fixed + per_step * PAPER_STEPS
        d3[algo] = {
            "sampled_runs": len(walls),
            "ms_per_step": round(1000 * per_step, 3),
            "fixed_s_per_run": round(fixed, 3),
            "s_per_run_paper": round(s_run, 1),
            "speedup_per_member_step": round(
                1000 * per_step / (per_algo[algo]["ms_per_step"] / per_algo[algo]["members"]), 1
            ),
        }
    d3_cfg_fold = sum(v["s_per_run_paper"] for v in d3.values())
    d3_full = d3_cfg_fold * len(grid) * 3 / args.workers

    print(
        json.dumps(
            {
                "engine": "batched",
                "protocol": {
                    "steps": PAPER_STEPS,
                    "eval_every": EVAL_EVERY,
                    "grid": len(grid),
                    "folds": 3,
                    "runs": n_runs,
                },
                "per_algorithm_batched": per_algo,
                "full_study_batched": full,
                "d3rlpy_sample": {
                    "configs": [hp.id for hp in picks],
                    "steps": args.d3rlpy_steps,
                    "per_algorithm": d3,
                    "s_per_config_fold_all_algos": round(d3_cfg_fold, 1),
                    "projected_full_study_s": round(d3_full, 1),
                },
                "ratio_d3rlpy_to_batched_full_study": round(d3_full / full["wall_s"], 1),
                "baseline_from_issue": {
                    "s_per_config_fold_all_algos": 102,
                    "full_study_h_workers_2": 2.1,
                },
                "machine": {
                    "cpus": os.cpu_count(),
                    "loadavg_1m": round(os.getloadavg()[0], 2),
                    "python": platform.python_version(),
                    "torch": torch.__version__,
                },
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
