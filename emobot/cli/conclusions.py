"""``emobot conclusions -o OUT``: which of the paper's conclusions hold across seeds, datasets."""

from __future__ import annotations

import argparse
from pathlib import Path

from emobot.cli._common import output_dir, positive_int, study_dir
from emobot.errors import UserInputError


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "conclusions",
        help="do the paper's conclusions (CQL closest, NFQ diverging, DDQN/BCQ robust) hold "
        "across seeds and simulator datasets?",
        description="Either give finished studies (--studies), or let it simulate a dataset per "
        "--sim-config × --sim-seeds (emobot run) and run the study on each (resumable: a rerun "
        "with the same -o reuses what is done). Writes OUT/conclusions.md and .json.",
    )
    p.add_argument("-o", "--output", required=True, metavar="OUT", help="where to write")
    p.add_argument("--studies", nargs="+", metavar="DIR", help="finished studies to judge")
    p.add_argument("--sim-seeds", metavar="S1,S2,...", help="simulator seeds of the datasets")
    p.add_argument("--sim-config", action="append", metavar="FILE",
                   help="a simulator configuration (user-model setting); repeatable "
                   "(default: config.toml)")
    p.add_argument(
        "--subjects", type=positive_int, default=5, help="subjects per dataset (default 5)"
    )
    p.add_argument("--algos", default="NFQ,DDQN,BCQ,CQL",
                   help="algorithms of each study (default NFQ,DDQN,BCQ,CQL: the conclusions' own)")
    p.add_argument("--grid", metavar="FILE", help="JSON grid (default: the paper's 48 points)")
    p.add_argument(
        "--steps", type=positive_int, default=10_000, help="gradient steps (default 10000)"
    )
    p.add_argument("--eval-every", type=positive_int, default=200, help="evaluation interval")
    p.add_argument("--seeds", type=positive_int, default=1, metavar="K",
                   help="seed repetitions of every member (each is one unit)")
    p.add_argument("--engine", default="batched", help="training engine (batched or d3rlpy)")
    p.add_argument("--workers", type=positive_int, default=1, help="worker processes")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from emobot.learning import conclusions, study
    from emobot.learning.engines import Schedule

    out = output_dir(args.output, option="-o")
    if bool(args.studies) == bool(args.sim_seeds):
        raise UserInputError("give either --studies DIR... or --sim-seeds S1,S2,...")
    if args.studies:
        dirs = [study_dir(d) for d in args.studies]
    else:
        try:
            seeds = [int(x) for x in args.sim_seeds.split(",") if x.strip()]
        except ValueError:
            raise UserInputError(f"--sim-seeds {args.sim_seeds}: not a list of integers") from None
        if not seeds:
            raise UserInputError("--sim-seeds: no seed given")
        configs: list[Path | None] = [None]
        if args.sim_config:
            paths = [Path(c) for c in args.sim_config]
            for c in paths:
                if not c.is_file():
                    raise UserInputError(f"--sim-config {c}: no such file")
            configs = [*paths]
        algos = [study.resolve_algo(a.strip()) for a in args.algos.split(",")]
        grid = study.load_grid(args.grid) if args.grid else study.paper_grid()
        out.mkdir(exist_ok=True)
        dirs = conclusions.run_grid(
            out, sim_seeds=seeds, sim_configs=configs, subjects=args.subjects,
            study_kwargs={
                "algos": algos, "grid": grid, "engine": args.engine, "workers": args.workers,
                "seeds": args.seeds, "progress": False,
                "schedule": Schedule(n_steps=args.steps, eval_every=args.eval_every),
            },
        )
    result = conclusions.conclusions(dirs)
    conclusions.write_conclusions(result, out)
    print((out / "conclusions.md").read_text())
    return 0
