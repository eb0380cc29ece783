"""``emobot study DATASET -o DIR``: the paper's offline-RL study (DESIGN §10)."""

from __future__ import annotations

import argparse
import contextlib
from pathlib import Path
from typing import Any

from emobot.cli._common import input_files, output_dir, positive_float, positive_int
from emobot.errors import UserInputError


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "study",
        help="run (or resume) the offline-RL study: algorithms × grid × folds",
        description="Runs the paper's protocol; rerun with the same -o DIR to resume an "
        "interrupted study (finished runs are kept).",
    )
    p.add_argument("inputs", nargs="+", metavar="DATASET", help="dataset CSV(s) or recordings")
    p.add_argument("-o", "--output", required=True, metavar="DIR", help="results store")
    p.add_argument("--engine", default=None,
                   help="training engine: batched (default; all members of an algorithm at once, "
                   "equal to d3rlpy run for run) or d3rlpy (the reference, one run at a time; "
                   "the default with --encoding belief)")
    p.add_argument(
        "--encoding",
        choices=("onehot", "belief"),
        default="onehot",
        help="the observation (state.encoding): onehot, the paper's 8-slot one-hot of the state "
        "(default), or belief, [GS one-hot, P(emotion), P(arousal)] from the affect filter "
        "(the dataset's belief columns)",
    )
    p.add_argument(
        "--algos",
        default="all",
        help="comma-separated algorithms (NFQ,DQN,DDQN,SAC,BCQ,CQL or d3rlpy names); default all",
    )
    p.add_argument(
        "--grid",
        metavar="FILE",
        help="JSON grid: a dict of axes or a list of points (default: the paper's 48 points)",
    )
    p.add_argument(
        "--steps", type=positive_int, default=10_000, help="gradient steps per run (default 10000)"
    )
    p.add_argument(
        "--eval-every", type=positive_int, default=200, help="evaluation interval (default 200)"
    )
    p.add_argument("--gamma", type=positive_float, default=0.99, help="discount (default 0.99)")
    p.add_argument(
        "--folds", type=positive_int, default=3, help="StratifiedGroupKFold splits (default 3)"
    )
    p.add_argument(
        "--seed", type=int, default=0, help="study seed: folds and per-run seeds (default 0)"
    )
    p.add_argument(
        "--workers", type=positive_int, default=1, help="worker processes, one torch thread each"
    )
    p.add_argument(
        "--seeds",
        type=int,
        default=1,
        metavar="K",
        help="train every (algorithm, config, fold) with K seeds (default 1: the member seed)",
    )
    p.add_argument(
        "--executor",
        choices=("pool", "ray"),
        default="pool",
        help="pool: local worker processes (default); ray: the work units as Ray tasks",
    )
    p.add_argument(
        "--address",
        metavar="ADDR",
        help="with --executor ray: the Ray cluster to join "
        "(default: a local instance on 127.0.0.1)",
    )
    p.add_argument(
        "--only",
        action="append",
        metavar="RUN_ID",
        help="(re)run only this run, e.g. DQN/lr1e-02_b8_l1_u8_relu/fold0; repeatable",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--match-d3rlpy",
        action="store_true",
        help="with --engine batched: initialise and sample every run exactly as "
        "d3rlpy.seed(seed) + fit() (V-hat curves equal to the d3rlpy engine's)",
    )
    p.add_argument(
        "--device",
        default="cpu",
        help="with --engine batched: torch device of the stacks, cpu (default), cuda or cuda:N",
    )
    p.set_defaults(func=_run)


def _engine(args: argparse.Namespace) -> Any:
    """The engine name, or the configured batched engine (``--match-d3rlpy``, ``--device``)."""
    if args.engine is None:
        args.engine = "d3rlpy" if args.encoding == "belief" else "batched"
    if not args.match_d3rlpy and args.device == "cpu":
        return args.engine
    if args.engine != "batched":
        flag = "--match-d3rlpy" if args.match_d3rlpy else f"--device {args.device}"
        raise UserInputError(f"{flag} needs --engine batched (got --engine {args.engine})")
    from emobot.learning.batched.engine import BatchedEngine

    return BatchedEngine(match_d3rlpy=args.match_d3rlpy, device=args.device)


def _run(args: argparse.Namespace) -> int:
    output_dir(args.output, option="-o")
    if not 0 < args.gamma <= 1:
        raise UserInputError(f"--gamma {args.gamma}: must be in (0, 1]")
    if args.folds < 2:
        raise UserInputError(f"--folds {args.folds}: must be >= 2")
    # Start-up (issue 15): first what takes longest and needs nothing from here, each in a
    # process of its own: the workers' fork server importing torch, and the fold split
    # helper importing scikit-learn; then the bar, before this process imports its own modules.
    if args.workers > 1 and args.executor == "pool":
        from emobot.learning import study_pool

        engine = args.engine or ("d3rlpy" if args.encoding == "belief" else "batched")
        study_pool.start_early(engine)
    from emobot.learning.foldsplit import Splitter
    from emobot.learning.progress import StudyProgress

    # a resumed study takes its folds from its manifest: no split, no helper
    resuming = (Path(args.output) / "manifest.json").exists()
    with contextlib.ExitStack() as stack:
        splitter = None if resuming else stack.enter_context(Splitter())
        bar = stack.enter_context(
            contextlib.closing(StudyProgress(enabled=not args.no_progress))
        )
        bar.phase("loading")
        from emobot.learning import dataset, study
        from emobot.learning.engines import ALGOS, Schedule

        algos = (
            list(ALGOS)
            if args.algos == "all"
            else [study.resolve_algo(a.strip()) for a in args.algos.split(",")]
        )
        grid = study.load_grid(args.grid) if args.grid else study.paper_grid()
        schedule = Schedule(n_steps=args.steps, eval_every=args.eval_every, gamma=args.gamma)
        bar.phase("reading the dataset")
        data = dataset.load(input_files(args.inputs)).with_encoding(args.encoding)
        plan = study.run_study(
            data,
            args.output,
            algos=algos,
            grid=grid,
            schedule=schedule,
            n_folds=args.folds,
            seed=args.seed,
            engine=_engine(args),
            workers=args.workers,
            only=args.only,
            progress=bar,
            seeds=args.seeds,
            executor=args.executor,
            address=args.address,
            splitter=splitter,
        )
    print(
        f"{args.output}: {len(plan.members)} runs ({len(plan.done)} already done, "
        f"{len(plan.todo)} run now)"
    )
    return 0
