"""``emobot report DIR``: Tables II/III (Markdown, CSV, LaTeX) and the figures of a study."""

from __future__ import annotations

import argparse

from emobot.cli._common import output_dir, study_dir


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("report", help="tables and figures of a study (emobot study -o DIR)")
    p.add_argument("study", metavar="DIR", help="the study's results store")
    p.add_argument("-o", "--output", metavar="OUT", help="where to write (default DIR/report)")
    p.add_argument(
        "--ope",
        action="store_true",
        help="Table IV: off-policy estimates (FQE, PDWIS, WDR with CIs) of each algorithm's "
        "chosen greedy policy on its held-out games (retrains each chosen run, as export does)",
    )
    p.add_argument(
        "--truth-subjects",
        type=int,
        default=0,
        metavar="N",
        help="with --ope, simulated data: also measure each policy's true value by running it "
        "in the simulator with N seeded subjects (emobot run --policy onnx)",
    )
    p.add_argument("--truth-seed", type=int, default=1000, help="seed of the ground-truth runs")
    p.add_argument(
        "--sim-config",
        metavar="FILE",
        help="simulator config of the ground truth (default: config.toml)",
    )
    p.add_argument("--algos", help="with --ope: comma-separated algorithms (default all)")
    p.add_argument(
        "--conclusions",
        action="store_true",
        help="also write conclusions.md: in how many seed repetitions (--seeds K) the paper's "
        "conclusions hold (across datasets: emobot conclusions)",
    )
    p.add_argument(
        "--compare",
        metavar="DIR2",
        help="with --ope --truth-subjects N: a second study of the other state encoding (one "
        "one-hot, one belief, same dataset): writes encodings.md, whether the belief encoding "
        "helps each algorithm's chosen policy (true values with CIs) and how well the affect "
        "filter tracks the simulator's latent affect",
    )
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from emobot.learning import report

    study_dir(args.study)
    if args.output:
        output_dir(args.output, option="-o")

    summary = report.write_report(args.study, args.output)
    print((args.output or f"{args.study}/report") + ":")
    print("Table II — V̂(s0) per algorithm across the grid (folds averaged)\n")
    print(report.to_markdown(summary["table2"], report._T2))
    print(
        "Table III — best configuration per algorithm (ground truth "
        f"{summary['ground_truth_mean']:.2f})\n"
    )
    print(report.to_markdown(summary["table3"], report._T3))
    if summary["diverged_runs"]:
        print(f"{len(summary['diverged_runs'])} runs never had a finite V̂ and were left out")
    if args.compare and not args.truth_subjects:
        from emobot.errors import UserInputError

        raise UserInputError("--compare needs --ope --truth-subjects N (the true values)")
    if args.conclusions:
        from pathlib import Path

        from emobot.learning import conclusions

        out = Path(args.output or f"{args.study}/report")
        conclusions.write_conclusions(conclusions.conclusions([args.study]), out)
        print((out / "conclusions.md").read_text())
    if args.ope or args.truth_subjects:
        _ope(args)
    return 0


def _ope(args: argparse.Namespace) -> None:
    from pathlib import Path

    from emobot.errors import UserInputError
    from emobot.learning import evaluation
    from emobot.learning.study import resolve_algo

    if args.truth_subjects < 0:
        raise UserInputError("--truth-subjects must be >= 0")
    algos = [resolve_algo(a.strip()) for a in args.algos.split(",")] if args.algos else None
    sim_config = Path(args.sim_config) if args.sim_config else None
    if sim_config is not None and not sim_config.is_file():
        raise UserInputError(f"--sim-config {sim_config}: no such file")
    out = Path(args.output or f"{args.study}/report")
    summary = evaluation.evaluate_study(
        args.study, truth_subjects=args.truth_subjects, truth_seed=args.truth_seed,
        sim_config=sim_config, algos=algos, workdir=out / "ope-policies",
    )
    evaluation.write_table4(summary, out)
    print()
    print((out / "table4.md").read_text())
    if args.compare:
        study_dir(args.compare)
        other = evaluation.evaluate_study(
            args.compare, truth_subjects=args.truth_subjects, truth_seed=args.truth_seed,
            sim_config=sim_config, algos=algos, workdir=out / "compare-policies",
        )
        evaluation.write_table4(other, out / "compare")
        cmp = evaluation.compare_encodings(summary, other, seed=args.truth_seed)
        evaluation.write_encoding_comparison(cmp, out)
        print((out / "encodings.md").read_text())
