"""``emobot recording export --xdf OUT.xdf RECORDING…``: recordings to LabRecorder's XDF."""

from __future__ import annotations

import argparse
from pathlib import Path

from emobot.errors import UserInputError


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("recording", help="convert recordings to other formats")
    rsub = p.add_subparsers(dest="recording_command", metavar="ACTION", required=True)
    e = rsub.add_parser(
        "export",
        help="write the streams (EDA, BVP, ACC, TEMP, SCR, face, board) and the step machine's "
        "markers of recordings to one XDF file, as LabRecorder would have recorded them",
    )
    e.add_argument("inputs", nargs="+", metavar="RECORDING", help="recordings (*.jsonl)")
    e.add_argument("--xdf", required=True, metavar="OUT.xdf", help="the XDF file to write")
    e.add_argument("--force", action="store_true", help="replace OUT.xdf if it exists")
    e.set_defaults(func=_export)


def _export(args: argparse.Namespace) -> int:
    from emobot.recording.xdf import export_recordings

    out = Path(args.xdf)
    if out.suffix.lower() != ".xdf":
        raise UserInputError(f"{out}: the output must end in .xdf")
    if out.is_dir():
        raise UserInputError(f"{out}: is a directory")
    if out.exists() and not args.force:
        raise UserInputError(f"{out}: exists (pass --force to replace it)")
    if not out.parent.is_dir():
        raise UserInputError(f"{out.parent}: no such directory")
    for path in map(Path, args.inputs):
        if path.is_dir():
            raise UserInputError(
                f"{path}: is a directory (name the recordings, e.g. {path}/*.jsonl)"
            )
    written, counts = export_recordings(args.inputs, out)
    summary = ", ".join(f"{name} {n}" for name, n in counts.items())
    print(f"{written}: {len(counts)} streams ({summary})")
    return 0
