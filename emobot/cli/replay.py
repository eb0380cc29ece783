"""``emobot replay FILE [--speed X] [--check]``: feed a recording back through the handlers.

The replay driver republishes the recording's *sensor-level* facts (E4 sample packets, camera
frames, arm and display confirmations, session start/end, operator commands) and the handlers of the
recorded configuration run again. Handlers that need camera pixels the recording does not hold
(frames are stored without pixels unless raw-frame recording was on) are not re-run: their
recorded outputs are republished instead. ``--check`` compares every re-derived ``StepStarted``,
``RobotAction`` and ``Transition`` with the recorded one and reports the first difference
(exit 1), or confirms they are identical (exit 0).
"""

from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path
from typing import Any, Literal

from emobot.cli._common import non_negative_float
from emobot.clock import Clock, run
from emobot.config import from_mapping
from emobot.errors import ConfigError
from emobot.events import Event, Frame, RobotAction, StepStarted, Transition
from emobot.recording.header import RecordingHeader
from emobot.recording.reader import read_recording

SENSOR_KINDS = (
    "eda_samples", "bvp_samples", "acc_samples", "temp_samples", "frame", "arm_status",
    "shown_face", "driver_status", "session_control", "abort",
)  # fmt: skip
CHECKED = (StepStarted, RobotAction, Transition)
IGNORED_FIELDS = {"event_id", "cause_id"}


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("replay", help="replay a recording through the handlers")
    p.add_argument("file", type=Path)
    p.add_argument("--speed", type=non_negative_float, default=0.0,
                   help="0: as fast as possible on the virtual clock (default); N: N x real time")
    p.add_argument(
        "--check",
        action="store_true",
        help="verify that the decisions come out identical (exit 1 on the first difference)",
    )
    p.add_argument("--console", metavar="[HOST:]PORT",
                   help="show the replayed session on the operator console (use with --speed)")
    p.add_argument("--verbose", "-v", action="store_true",
                   help="info logs on stderr (default: warnings and errors only, as for `run`)")
    p.set_defaults(func=_run, log_level_default="warning")


def plan(
    header: RecordingHeader, path: Path | None = None, *,
    console: tuple[str, int] | None = None,
) -> tuple[Any, list[Any], tuple[str, ...]]:
    """The config, prepared handlers and republished kinds for replaying a recording."""
    from emobot.recording.replay import resolve_models
    from emobot.runtime import prepare

    where = f"{header.get('session_id', 'recording')} header config"
    raw = copy.deepcopy(dict(header.get("config") or {}))
    recording = raw.get("recording") or {}
    if not isinstance(recording, dict):
        raise ConfigError(f"{where}: recording: must be a table, got {type(recording).__name__}")
    for key, found in resolve_models(header, path or Path("recording")).items():
        node = raw
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"{where}: {'.'.join(parents)}: must be a table")
        node[leaf] = found
    raw.pop("console", None)
    if console is not None:
        raw["console"] = {"host": console[0], "port": console[1]}
    raw["drivers"] = {}
    raw.pop("mqtt", None)
    raw["recording"] = {**recording, "enabled": False}
    raw["clock"] = {"mode": "virtual"}
    loaded = from_mapping(raw, file=where)
    prepared = prepare(loaded)
    raw_frames = recording.get("raw_frames") is True
    kinds = list(SENSOR_KINDS)
    keep = []
    for p in prepared:
        needs_pixels = getattr(p.cls, "needs_pixels", Frame in p.cls.consumes)
        needs_pixels = needs_pixels and getattr(p.config, "mode", "model") != "sim"
        if needs_pixels and not raw_frames:
            kinds += [cls.model_fields["kind"].default for cls in p.cls.emits
                      if "kind" in getattr(cls, "model_fields", {})]
            continue
        keep.append(p)
    return loaded, keep, tuple(dict.fromkeys(kinds))


def _diff(a: Event, b: Event) -> str:
    da, db = a.model_dump(), b.model_dump()
    for key in da:
        if key in IGNORED_FIELDS:
            continue
        if da[key] != db.get(key):
            return f"{key}: recorded {da[key]!r}, replayed {db.get(key)!r}"
    return "identical"


def _run(args: argparse.Namespace) -> int:
    recording = read_recording(args.file)
    console = None
    if args.console:
        from emobot.cli.run import parse_console_address

        console = parse_console_address(args.console)
    loaded, prepared, kinds = plan(recording.header, args.file, console=console)
    header = recording.header
    raw_ids = header.get("ids")
    ids: dict[str, int] = raw_ids if isinstance(raw_ids, dict) else {}
    origin = header.get("clock_origin_ns")
    wall = header.get("wall_origin_ns")
    # The session starts where it started: same clock origin, same wall time, same counters.
    start_ns = origin if isinstance(origin, int) and origin >= 0 else 0
    anchor = wall - start_ns if isinstance(wall, int) and isinstance(origin, int) else None
    from emobot.plugin import Context
    from emobot.recording.replay import ReplayConfig, ReplayDriver
    from emobot.runtime import App

    derived: list[Event] = []

    def replay(ctx: Context) -> ReplayDriver:
        return ReplayDriver(ReplayConfig(path=str(args.file), speed=args.speed, kinds=kinds), ctx)

    async def main(clock: Clock) -> int:
        app = App(loaded, clock, prepared=prepared, extra=[("replay", replay)], record=False,
                  run_info={"resume_ids": ids},
                  on_bus=lambda bus: bus.tap(derived.append, CHECKED, name="replay.check"))
        return await app.run()

    mode: Literal["real", "virtual"] = "virtual" if args.speed == 0 else "real"
    run(main, mode, start_ns=start_ns, wall_anchor_ns=anchor)
    problems = recording.check()  # the whole file, after the replay read it
    for p in problems:
        print(f"{args.file}:{p.line}: {p.message}", file=sys.stderr)
    if args.check and problems:
        print(f"{args.file}: not identical: {len(problems)} bad line(s) in the recording",
              file=sys.stderr)
        return 1
    if not args.check:
        print(f"replayed {args.file}: {len(derived)} decisions re-derived")
        return 0
    expected = [(n, e) for n, e in recording.numbered() if isinstance(e, CHECKED)]
    for i, (lineno, want) in enumerate(expected):
        if i >= len(derived):
            print(f"{args.file}:{lineno}: recorded {want.kind} (step {getattr(want, 'step', '?')}) "
                  "was not re-derived", file=sys.stderr)
            return 1
        got = derived[i]
        if type(got) is not type(want):
            print(
                f"{args.file}:{lineno}: recorded {want.kind}, replay produced {got.kind}",
                file=sys.stderr,
            )
            return 1
        d = _diff(want, got)
        if d != "identical":
            print(
                f"{args.file}:{lineno}: {want.kind} {want.event_id} differs: {d}", file=sys.stderr
            )
            return 1
    if len(derived) > len(expected):
        extra = derived[len(expected)]
        print(f"{args.file}: replay produced an extra {extra.kind} after the last recorded one",
              file=sys.stderr)
        return 1
    print(f"{args.file}: {len(expected)} decisions re-derived identically "
          f"({sum(isinstance(e, Transition) for _, e in expected)} transitions)")
    return 0
