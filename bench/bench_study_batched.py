"""The paper's whole study with the batched engine, next to the d3rlpy engine; prints one JSON line.

1. ``study_batched``: ``emobot study DATA -o DIR --workers 2`` (864 runs: 6 algorithms x 48
   grid points x 3 folds, 10,000 steps) as a subprocess, its wall time and the CPU time of it
   and its workers (``resource.getrusage(RUSAGE_CHILDREN)`` plus the workers' own, which the
   study logs as ``workers_cpu_s``: they are forks of its fork server), and its start-up: from the
   command's start to the first training step (``startup_from_exec_s``, the progress bar
   moving) and from ``run_study``'s call (``startup_s``), from the ``study.done`` log line.
   ``startup``, every figure in seconds from starting the command: ``first_output_s`` (the
   first byte on stderr: the bar, which is on, written to a pipe), ``bar_phases_s`` (each
   start-up phase the bar showed), ``folds_s`` (the fold split back), ``workers_up_s`` (every
   worker forked and initialised), ``first_step_s``, and per worker ``forked_s`` (the fork
   server done with its imports), ``init_s``, ``ready_s``, ``unit_s`` (its first work unit
   received) and ``first_step_s`` (after building its first stack).
   ``--steps N`` runs shortened studies instead (N and 200 steps) and extrapolates linearly
   to 10,000 (the intercept is the fixed cost).
2. ``d3rlpy``: the reference engine in this process on a slice (``--d3rlpy-configs`` grid
   points x 3 folds x 6 algorithms, ``--d3rlpy-steps`` steps, fixed cost per run from a
   200-step run per algorithm), scaled to the 864 runs on the same number of workers; wall and
   CPU time.
3. ``ratio_*``: d3rlpy / batched, wall and CPU.
4. ``per_algorithm_batched`` (``--stacks``): ms per step of each 144-member stack, one thread.
5. ``stack_costs`` (``--calibrate N``): fixed and per-member CPU ms per step of each stack kind,
   the figures the engine balances its workers by (``engine._STACK_COST``).
6. ``worker_cpu_ms_per_step`` (with ``--steps``): each worker's CPU per training step.
7. ``imports``: wall and CPU seconds of the start-up's imports, each chain in a fresh
   interpreter in the same run: the fork server's (torch, the batched trainer, the study), the
   fold split helper's (scikit-learn) and the parent's (the CLI, tqdm, the study's modules).
   ``import torch`` bounds the start-up from below: the first step needs it.
8. ``--startup-only N``: only ``imports`` and N short (200-step) studies' ``startup``, with
   the medians of the first output and the first step.
9. ``profile`` (``--profile N``): torch.profiler over N steps of each paper stack: top-level
   torch ops per step, the stack's WidthStack parts, profiled CPU ms per step and the share
   of the matmuls and of Adam, and the five most expensive ops.

The machine may be shared: ``machine.loadavg_1m`` before and after says how busy it was; CPU
seconds are the less load-dependent figures.

    .venv/bin/python bench/bench_study_batched.py [--data transitions.csv] [--steps 1000]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

PAPER_STEPS = 10_000
EVAL_EVERY = 200


def _children_cpu() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def _read_stderr(proc: subprocess.Popen[bytes], t0: float) -> tuple[float | None, list[str]]:
    """Read the study's stderr as it comes: (seconds to its first byte, its lines).

    tqdm's frames end in ``\\r``, log lines in ``\\n``: both split lines; a JSON log line
    written right after a frame is cut off at its ``{``.
    """
    assert proc.stderr is not None
    first: float | None = None
    chunks: list[bytes] = []
    while True:
        chunk = os.read(proc.stderr.fileno(), 1 << 16)
        if not chunk:
            break
        if first is None:
            first = time.perf_counter() - t0
        chunks.append(chunk)
    text = b"".join(chunks).decode(errors="replace").replace("\r", "\n")
    return first, [line for line in text.split("\n") if line.strip()]


def _study(data: Path, steps: int, workers: int, progress: bool = True) -> dict[str, Any]:
    """One ``emobot study`` subprocess: wall, CPU of it and its workers, start-up.

    With ``progress`` the bar is on (to a pipe), and ``startup.first_output_s`` is the time
    from starting the command to the first byte it writes (the bar, unless a log line comes
    first).
    """
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [
            sys.executable, "-m", "emobot.cli", "--log-format", "json", "--log-level", "info",
            "study", str(data), "-o", str(Path(tmp) / "study"), "--workers", str(workers),
            "--steps", str(steps), "--eval-every", str(EVAL_EVERY),
            *([] if progress else ["--no-progress"]),
        ]  # fmt: skip
        c0 = _children_cpu()
        t0 = time.perf_counter()
        t_exec = time.time()
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        first_output, lines = _read_stderr(proc, t0)
        proc.wait()
        wall = time.perf_counter() - t0
        cpu = _children_cpu() - c0
        if proc.returncode != 0:
            tail = "\n".join(lines[-30:])
            raise SystemExit(f"emobot study failed ({proc.returncode}):\n{tail}")
        runs = len(list((Path(tmp) / "study" / "runs").glob("*/*/fold*.json")))
    done: dict[str, Any] = {}
    for line in lines:
        if '"study.done"' in line:
            done = json.loads(line[line.index("{") :])
    # the workers are forks of the study's fork server, not children it waits for: their CPU
    # time comes from the study itself (the fork server's one-off imports are not counted)
    workers_cpu = done.get("workers_cpu_s") or 0.0

    def since_exec(at: float | None) -> float | None:
        return None if at is None else round(at - t_exec, 2)

    at = done.get("startup_at") or {}
    startup = {
        "first_output_s": None if first_output is None else round(first_output, 2),
        "bar_shown_s": since_exec(at.get("bar_shown")),
        "bar_phases_s": [[text, since_exec(t)] for text, t in at.get("bar_phases", [])],
        "folds_s": since_exec(at.get("folds")),
        "workers_up_s": since_exec(at.get("workers_up")),
        "first_step_s": since_exec(done.get("first_step_at")),
        # each worker: forked (the fork server done importing), initialised, first unit
        # received, first training step
        "workers": [
            {k.removesuffix("_at") + "_s": since_exec(v) for k, v in w.items() if k != "pid"}
            for w in sorted(at.get("workers", []), key=lambda w: w.get("first_step_at", 0))
        ],
    }
    return {
        "steps": steps,
        "runs": runs,
        "wall_s": round(wall, 1),
        "cpu_s": round(cpu + workers_cpu, 1),
        "startup_s": done.get("startup_s"),
        # from starting the command to the first training step (the progress bar moving):
        # interpreter start-up, imports, dataset, folds, workers and the first stack included
        "startup_from_exec_s": startup["first_step_s"],
        "startup": startup,
        "train_s": done.get("train_s"),
        "workers_cpu_each_s": done.get("workers_cpu_each_s"),
    }


_IMPORTS = """
import json, resource, sys, time

def cpu():
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime

out = {}
for mod in sys.argv[1:]:
    t, c = time.perf_counter(), cpu()
    __import__(mod)
    out[mod] = [round(time.perf_counter() - t, 2), round(cpu() - c, 2)]
print(json.dumps(out))
"""


def _imports() -> dict[str, Any]:
    """Wall and CPU seconds of the start-up's imports, each in a fresh interpreter, in order.

    The fork server's (torch, then the batched trainer and the study on top), the fold split
    helper's (scikit-learn) and the parent's own (the CLI, then the study's modules).
    """
    chains = {
        "fork_server": ["torch", "emobot.learning.batched.trainer", "emobot.learning.study"],
        "fold_split_helper": ["numpy", "sklearn.model_selection"],
        "parent": ["emobot.cli", "tqdm", "emobot.learning.study"],
    }
    out: dict[str, Any] = {}
    for name, mods in chains.items():
        proc = subprocess.run(
            [sys.executable, "-c", _IMPORTS, *mods], capture_output=True, text=True, check=True
        )
        times = json.loads(proc.stdout)
        out[name] = {
            "wall_s": {m: w for m, (w, _) in times.items()},
            "cpu_s": {m: c for m, (_, c) in times.items()},
        }
    return out


def _startup_only(data: Path, n: int, workers: int) -> dict[str, Any]:
    """``n`` short studies (200 steps): the start-up figures of each, and their medians."""
    studies = [_study(data, EVAL_EVERY, workers) for _ in range(n)]

    def median(key: str) -> float | None:
        vals = [s["startup"][key] for s in studies if s["startup"][key] is not None]
        return None if not vals else round(float(np.median(vals)), 2)

    return {
        "studies": n,
        "median_first_output_s": median("first_output_s"),
        "median_first_step_s": median("first_step_s"),
        "each": [s["startup"] for s in studies],
        "wall_s": [s["wall_s"] for s in studies],
    }


def _stacks(data: Any, fdata: Any, grid: Any, seed: int, steps: int) -> dict[str, Any]:
    import torch

    from emobot.learning.batched import BatchedEngine
    from emobot.learning.batched.trainer import data_by_fold, run_group
    from emobot.learning.engines import ALGOS, Member, member_seed

    torch.set_num_threads(1)
    out: dict[str, Any] = {}
    for algo in ALGOS:
        members = [
            Member(algo, hp, k, member_seed(seed, algo, hp.id, k)) for hp in grid for k in range(3)
        ]
        (g,) = BatchedEngine().groups(members, data_by_fold(fdata), 0.99)
        run_group(g, EVAL_EVERY, EVAL_EVERY)  # warm-up
        c0 = time.process_time()
        res = run_group(g, steps, EVAL_EVERY)
        out[algo] = {
            "members": len(members),
            "ms_per_step": round(1000 * res.wall_s / steps, 3),
            "cpu_ms_per_step": round(1000 * (time.process_time() - c0) / steps, 3),
        }
    return out


def _calibrate(fdata: Any, grid: Any, seed: int, steps: int) -> dict[str, Any]:
    """Fixed and per-member CPU ms per step of each stack kind (``engine._STACK_COST``).

    A full paper-grid stack and a quarter of it (every fourth member), each timed twice in
    turn over ``steps`` steps; the faster of each pair, a line through the two sizes.
    """
    import torch

    from emobot.learning.batched import BatchedEngine
    from emobot.learning.batched.engine import _STACK_COST
    from emobot.learning.batched.trainer import FUSABLE, data_by_fold, run_group
    from emobot.learning.engines import Member, member_seed

    torch.set_num_threads(1)
    kinds = {"DiscreteSAC": ["DiscreteSAC"], "DiscreteBCQ": ["DiscreteBCQ"],
             "QFamily": sorted(FUSABLE)}  # fmt: skip
    times: dict[tuple[str, int], list[float]] = {}
    for _ in range(2):
        for kind, algos in kinds.items():
            members = [
                Member(a, hp, k, member_seed(seed, a, hp.id, k))
                for a in algos
                for hp in grid
                for k in range(3)
            ]
            for part in (members, members[::4]):
                (g,) = BatchedEngine().groups(part, data_by_fold(fdata), 0.99)
                run_group(g, 50, 50)  # warm-up
                c0 = time.process_time()
                run_group(g, steps, EVAL_EVERY)
                ms = 1000 * (time.process_time() - c0) / steps
                times.setdefault((kind, len(part)), []).append(ms)
    out: dict[str, Any] = {}
    for kind in kinds:
        (n_full, t_full), (n_part, t_part) = sorted(
            ((n, min(t)) for (k, n), t in times.items() if k == kind), reverse=True
        )
        per = (t_full - t_part) / (n_full - n_part)
        out[kind] = {
            "fixed_ms": round(t_full - per * n_full, 3),
            "per_member_ms": round(per, 4),
            "full_stack_ms": round(t_full, 2),
            "in_engine": list(_STACK_COST[kind]),
        }
    return out


def _profile(fdata: Any, grid: Any, seed: int, steps: int) -> dict[str, Any]:
    """torch.profiler over ``steps`` steps of each paper stack (after a warm-up)."""
    import torch
    from torch.profiler import ProfilerActivity, profile

    from emobot.learning.batched import BatchedEngine
    from emobot.learning.batched.trainer import FUSABLE, cpu_settings, data_by_fold, run_group
    from emobot.learning.engines import Member, member_seed

    torch.set_num_threads(1)
    kinds = {"DiscreteSAC": ["DiscreteSAC"], "DiscreteBCQ": ["DiscreteBCQ"],
             "QFamily": sorted(FUSABLE)}  # fmt: skip
    out: dict[str, Any] = {}
    for kind, algos in kinds.items():
        members = [
            Member(a, hp, k, member_seed(seed, a, hp.id, k)) for a in algos for hp in grid
            for k in range(3)
        ]  # fmt: skip
        (g,) = BatchedEngine().groups(members, data_by_fold(fdata), 0.99)
        run_group(g, 25, 25)  # warm-up
        batches = g.draw(steps)
        with torch.no_grad(), cpu_settings(), profile(activities=[ProfilerActivity.CPU]) as prof:
            for b in batches:
                g.step(b)
        events = [e for e in prof.events() if e.name.startswith("aten::")]
        top = sum(
            1 for e in events if e.cpu_parent is None or not e.cpu_parent.name.startswith("aten::")
        )
        avg = prof.key_averages()
        total = sum(e.self_cpu_time_total for e in avg)

        def share(names: tuple[str, ...], avg: Any = avg, total: float = total) -> float:
            part = sum(e.self_cpu_time_total for e in avg if e.key in names)
            return round(part / total, 3)

        nets = [g.impl.critic, g.impl.policy] if kind == "DiscreteSAC" else [g.impl.net]
        out[kind] = {
            "members": g.m,
            "parts": [len(n.parts) for n in nets],
            "top_level_ops_per_step": round(top / steps, 1),
            "profiled_cpu_ms_per_step": round(total / steps / 1000, 2),
            "matmul_share": share(("aten::bmm", "aten::mm", "aten::baddbmm_")),
            "adam_share": share(("aten::_fused_adam_",)),
            "top_ops": [
                [e.key, round(e.self_cpu_time_total / steps / 1000, 3)]
                for e in sorted(avg, key=lambda e: -e.self_cpu_time_total)[:5]
            ],
        }
    return out


def _d3rlpy(fdata: Any, grid: Any, seed: int, n_configs: int, steps: int, workers: int) -> dict:
    from emobot.learning.engines import ALGOS, Member, Schedule, get_engine, member_seed

    ref = get_engine("d3rlpy")
    rng = np.random.default_rng(seed)
    picks = [grid[i] for i in rng.choice(len(grid), size=n_configs, replace=False)]
    ref.train([Member("DQN", picks[0], 0, 1)], fdata, Schedule(EVAL_EVERY, EVAL_EVERY))  # warm-up
    per_algo: dict[str, Any] = {}
    cpu_run = 0.0
    wall_run = 0.0
    for algo in ALGOS:
        m0 = Member(algo, picks[0], 0, member_seed(seed, algo, picks[0].id, 0))
        t0, c0 = time.perf_counter(), time.process_time()
        ref.train([m0], fdata, Schedule(EVAL_EVERY, EVAL_EVERY))
        t200, c200 = time.perf_counter() - t0, time.process_time() - c0
        walls, cpus = [], []
        for hp in picks:
            for k in range(3):
                m = Member(algo, hp, k, member_seed(seed, algo, hp.id, k))
                t0, c0 = time.perf_counter(), time.process_time()
                ref.train([m], fdata, Schedule(steps, EVAL_EVERY))
                walls.append(time.perf_counter() - t0)
                cpus.append(time.process_time() - c0)

        def scaled(long: float, short: float) -> float:
            per_step = (long - short) / (steps - EVAL_EVERY)
            return max(0.0, short - EVAL_EVERY * per_step) + per_step * PAPER_STEPS

        s_run = scaled(float(np.mean(walls)), t200)
        c_run = scaled(float(np.mean(cpus)), c200)
        per_algo[algo] = {
            "sampled_runs": len(walls),
            "s_per_run_paper": round(s_run, 1),
            "cpu_s_per_run_paper": round(c_run, 1),
        }
        wall_run += s_run
        cpu_run += c_run
    n_cfg_folds = len(grid) * 3
    return {
        "configs": [hp.id for hp in picks],
        "steps": steps,
        "per_algorithm": per_algo,
        "s_per_config_fold_all_algos": round(wall_run, 1),
        "projected_full_study_s": round(wall_run * n_cfg_folds / workers, 1),
        "projected_full_study_cpu_s": round(cpu_run * n_cfg_folds, 1),
        "how": f"{n_configs} grid point(s) x 3 folds x 6 algorithms at {steps} steps (+ one "
        f"{EVAL_EVERY}-step run per algorithm for the fixed cost), scaled to 10,000 steps, "
        f"x {n_cfg_folds} (config, fold) pairs / {workers} workers",
    }


def _machine(load0: float) -> dict[str, Any]:
    import torch

    return {
        "cpus": os.cpu_count(),
        "loadavg_1m_before": round(load0, 2),
        "loadavg_1m_after": round(os.getloadavg()[0], 2),
        "python": platform.python_version(),
        "torch": torch.__version__,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--data", type=Path, help="transitions.csv (default: a synthetic paper-sized one)"
    )
    ap.add_argument(
        "--steps",
        type=int,
        default=PAPER_STEPS,
        help="steps per run of the timed study (< 10000: extrapolated)",
    )
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument(
        "--d3rlpy-configs",
        type=int,
        default=1,
        help="grid points of the d3rlpy slice (0: no d3rlpy slice, no ratios)",
    )
    ap.add_argument("--d3rlpy-steps", type=int, default=400, help="steps per d3rlpy slice run")
    ap.add_argument("--stacks", type=int, default=0, help="also time each stack over N steps")
    ap.add_argument(
        "--calibrate",
        type=int,
        default=0,
        help="also measure each stack kind's fixed and per-member cost over N steps",
    )
    ap.add_argument(
        "--profile",
        type=int,
        default=0,
        help="also profile N steps of each stack (ops per step, where the time goes)",
    )
    ap.add_argument(
        "--startup-only",
        type=int,
        default=0,
        metavar="N",
        help="only the start-up: N short (200-step) studies, their start-up figures",
    )
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    from emobot import log
    from emobot.learning import dataset, study
    from emobot.learning.synthetic import synthetic_dataset

    log.configure(fmt="json", level="warning")
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        path = args.data
        if path is None:
            path = Path(tmp) / "transitions.csv"
            synth = synthetic_dataset(n_subjects=5, games_per_subject=4, seed=args.seed)
            dataset.write_csv(synth, path)
        data = dataset.load(path)
        folds = study.make_folds(data, 3, args.seed)
        fdata = {f.index: study.fold_data(data, f) for f in folds}
        grid = study.paper_grid()

        if args.startup_only:
            out = {
                "bench": "study_batched_startup",
                "imports": _imports(),
                "startup": _startup_only(path, args.startup_only, args.workers),
                "workers": args.workers,
                "target_startup_s": 2,
                "machine": _machine(load0),
            }
            print(json.dumps(out))
            return
        if args.steps >= PAPER_STEPS:
            full = _study(path, PAPER_STEPS, args.workers)
            batched = {**full, "how": "measured: the full 864-run study, 10,000 steps"}
        else:
            short = _study(path, EVAL_EVERY, args.workers)
            long = _study(path, args.steps, args.workers)

            def extra(key: str) -> float:
                slope = (long[key] - short[key]) / (args.steps - EVAL_EVERY)
                return round(short[key] - slope * EVAL_EVERY + slope * PAPER_STEPS, 1)

            # CPU ms per training step of each worker: the slope between the two studies
            per_worker = None
            if long.get("workers_cpu_each_s") and short.get("workers_cpu_each_s"):
                per_worker = [
                    round(1000 * (lc - sc) / (args.steps - EVAL_EVERY), 2)
                    for lc, sc in zip(
                        long["workers_cpu_each_s"], short["workers_cpu_each_s"], strict=False
                    )
                ]
            batched = {
                "wall_s": extra("wall_s"),
                "worker_cpu_ms_per_step": per_worker,
                "cpu_s": extra("cpu_s"),
                "startup_s": long["startup_s"],
                "startup_from_exec_s": long["startup_from_exec_s"],
                "runs": long["runs"],
                "measured": [short, long],
                "how": f"scaled: 864-run studies of {EVAL_EVERY} and {args.steps} steps timed, "
                f"extrapolated linearly to {PAPER_STEPS}",
            }
        batched["workers"] = args.workers
        imports = _imports()
        stacks = _stacks(data, fdata, grid, args.seed, args.stacks) if args.stacks else None
        calib = _calibrate(fdata, grid, args.seed, args.calibrate) if args.calibrate else None
        prof = _profile(fdata, grid, args.seed, args.profile) if args.profile else None
        d3 = (
            _d3rlpy(fdata, grid, args.seed, args.d3rlpy_configs, args.d3rlpy_steps, args.workers)
            if args.d3rlpy_configs > 0
            else None
        )

    out = {
        "bench": "study_batched",
        "study_batched": batched,
        "d3rlpy": d3,
        "ratio_wall_d3rlpy_to_batched": None
        if d3 is None
        else round(d3["projected_full_study_s"] / batched["wall_s"], 1),
        "ratio_cpu_d3rlpy_to_batched": None
        if d3 is None
        else round(d3["projected_full_study_cpu_s"] / batched["cpu_s"], 1),
        "target_wall_s": 60,
        "imports": imports,
        "machine": _machine(load0),
    }
    if stacks is not None:
        out["per_algorithm_batched"] = stacks
    if calib is not None:
        out["stack_costs"] = calib
    if prof is not None:
        out["profile"] = prof
    print(json.dumps(out))


if __name__ == "__main__":
    main()
