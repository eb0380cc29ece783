"""``emobot dataset build|stats|export``: the transitions dataset (DESIGN §9)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from emobot.cli._common import input_files, output_file
from emobot.errors import UserInputError


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("dataset", help="build, describe and export the transitions dataset")
    dsub = p.add_subparsers(dest="dataset_command", metavar="ACTION", required=True)

    b = dsub.add_parser("build", help="collect the transitions of recordings into one CSV")
    b.add_argument(
        "inputs",
        nargs="*",
        metavar="RECORDING",
        help="recordings (*.jsonl), transitions CSV files and/or XDF files (*.xdf)",
    )
    b.add_argument(
        "--from-xdf",
        action="append",
        default=[],
        metavar="FILE.xdf",
        help="an XDF recording (LabRecorder) holding emobot's marker stream; repeatable",
    )
    b.add_argument("-o", "--output", required=True, metavar="FILE", help="the dataset CSV to write")
    b.add_argument(
        "--exclude-operator",
        action="store_true",
        help="drop the steps an operator chose (Wizard-of-Oz accept/override/veto flags); "
        "their games are split into segments there",
    )
    b.set_defaults(func=_build)

    s = dsub.add_parser(
        "stats",
        help="the paper's §IV-B numbers and its two figures (state-action visitation, "
        "reward distribution per subject)",
    )
    s.add_argument("inputs", nargs="+", metavar="FILE", help="dataset CSV(s) or recordings")
    s.add_argument("--json", action="store_true", help="print JSON instead of text")
    s.add_argument(
        "-o", "--figures", metavar="DIR",
        help="where to write visitation.{png,pdf,svg} and reward_by_subject.{png,pdf,svg} "
        "(default: a figures/ folder beside the first FILE)",
    )
    s.add_argument("--no-figures", action="store_true", help="numbers only, no figure files")
    s.set_defaults(func=_stats)

    e = dsub.add_parser("export", help="export to d3rlpy's HDF5 layout (one episode per game)")
    e.add_argument("inputs", nargs="+", metavar="FILE", help="dataset CSV(s) or recordings")
    e.add_argument("--d3rlpy", required=True, metavar="OUT.h5", help="the HDF5 file to write")
    e.set_defaults(func=_export)


def _build(args: argparse.Namespace) -> int:
    from emobot.errors import UserInputError
    from emobot.learning import dataset

    inputs = [*args.inputs, *args.from_xdf]
    if not inputs:
        raise UserInputError("name at least one recording, CSV or --from-xdf FILE")
    ds = dataset.load(input_files(inputs))
    if args.exclude_operator:
        before = len(ds)
        ds = dataset.drop_flagged(ds)
        print(f"dropped {before - len(ds)} operator-chosen steps")
    path = dataset.write_csv(ds, output_file(args.output, option="-o"))
    print(f"{path}: {len(ds)} transitions, {len(ds.subjects)} subjects, {len(ds.episodes())} games")
    return 0


def _stats(args: argparse.Namespace) -> int:
    from emobot.learning import dataset

    ds = dataset.load(input_files(args.inputs))
    st = dataset.stats(ds)
    files: list[str] = []
    if not args.no_figures:
        out = Path(args.figures) if args.figures else Path(args.inputs[0]).parent / "figures"
        try:
            from emobot.learning import report

            files = [str(p) for p in report.dataset_figures(out, ds)]
        except ModuleNotFoundError as err:  # matplotlib (the learn extra) missing
            raise UserInputError(
                f"the figures need {err.name} (pip install -e '.[learn]'), or pass --no-figures"
            ) from None
        except OSError as err:
            raise UserInputError(f"--figures {out}: cannot write: {err.strerror}") from None
    if args.json:
        print(json.dumps({**st.to_json(), "figures": files}, indent=2))
    else:
        print(dataset.format_stats(st))
        if files:
            print(f"figures (§IV-B): {', '.join(f for f in files if f.endswith('.png'))} "
                  "(+ .pdf, .svg)")
    return 0


def _export(args: argparse.Namespace) -> int:
    from emobot.learning import dataset

    ds = dataset.load(input_files(args.inputs))
    path = dataset.export_d3rlpy(ds, output_file(args.d3rlpy, option="--d3rlpy"))
    print(
        f"{path}: {len(ds.episodes())} episodes, {len(ds)} transitions "
        "(load with emobot.learning.dataset.load_d3rlpy, or pass action_size=9 to d3rlpy)"
    )
    return 0
