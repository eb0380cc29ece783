"""The main job (``emobot run``'s simulated study) against the per-sample build; one JSON line.

Runs the default configuration (``--subjects``, default 5: the whole default study) three
times, each in a fresh interpreter, one after another:

* ``current``: this checkout as ``emobot run`` runs it — one run per subject, ``--jobs`` at once
  (default: one per core; :mod:`emobot.cli.run_subjects`); ``run_wall_s`` / ``run_cpu_s`` are
  the subjects' runs and the merge (CPU of the workers included), ``per_subject_wall_s`` each
  subject's run, ``parallel_efficiency`` their sum over jobs × wall;
* ``current_one_process``: this checkout with every subject in one ``App``, one after another
  (the layout of the reference, instrumented for the CPU split below); against a reference of
  the same defaults (``--reference e3941f0``) its ``transitions.csv`` is byte-identical
  (``transitions_identical_to_reference``; the per-sample build's defaults sent EDA one sample
  per packet, so its draws differ);
* ``reference``: the reference build (``--reference``, default ``7844af2``: the last commit
  whose fake E4 published one event per sample), extracted with ``git archive`` into a
  temporary directory and put first on ``PYTHONPATH``, run the same one-process way.

All go through the real board renderer and reader, the real SCR counter and the real engine,
and record to JSONL. Printed, per build and as ratios (reference / this build;
``speedup_run_wall`` against ``current``, the ``*_one_process`` ratios against the other):

* ``run_wall_s`` / ``run_cpu_s``: the run itself (``App.run``: building the components, the
  simulated study, closing the recordings), wall and CPU (``time.process_time``) seconds;
  ``process_wall_s`` / ``process_cpu_s``: the whole process (imports, config, summary);
* ``sim_x_realtime``: simulated seconds per wall second of the run (target 1,000: the 5-subject
  study in <= 12 s), and per CPU second; for ``current`` the simulated seconds are the sum of the
  subjects' runs (the gaps between subjects are not simulated there), for the one-process runs
  the clock at the end (the gaps between subjects included, which cost nothing);
* ``split_cpu_s``: where the run's CPU time goes, from the event loop's callbacks charged to the
  task that ran them (the fake E4 task: ``sensors``; ``render``: board rendering;
  ``board_reading``, ``scr_counting``, ``face``: the interpreters; the robot's and the simulated
  user's searches: ``engine``; the recorder task: ``recording``; the simulated cameras' and
  world's own work: ``sim_world``; ``build``: constructing the components (imports); everything
  else — session, policy, game bookkeeping, the loop — ``other``), and ``split_groups_cpu_s``
  the issue's four parts (sensors, perception incl. rendering, engine, recording) and
  ``other`` (the simulated world, building, the session and the loop);
* ``arm_frames`` / ``arm_renders`` / ``board_reads`` / ``board_reads_cached``: arm-camera
  frames sent, actually rendered, actually read by the board reader, and answered by the
  board-state interpreter's cache of byte-identical frames (a still scene's repeated frame is
  neither rendered nor read again); ``render_cpu_ms_per_render``: the render's CPU per frame;
* ``events``: published on the bus; ``recording_mb_per_sim_hour``: size of the JSONL
  recordings per simulated hour (``recording_mb_per_sim_hour_compressed`` is left for
  compressed recordings: null until they exist);
* decision latency from a stable board reading to the robot's ``ArmMove`` (p50/p95 ms of wall
  time, with and without the engine's think time), as issue 5 asked;
* ``transitions_identical_to_reference``: the two builds' ``transitions.csv`` byte for byte.

The machine is shared: wall figures move with the load, CPU figures less so (but SMT
neighbours slow them too); compare the two builds of the same run only.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
REFERENCE = "7844af2"
TARGET_X = 1000.0

#: task name -> category of the CPU split
_TASKS = {
    "sim:e4": "sensors",
    "sim:arm_camera": "sim_world",
    "sim:head_camera": "sim_world",
    "sim:world": "sim_world",
    "dispatch:board_state": "board_reading",
    "dispatch:eda_arousal": "scr_counting",
    "dispatch:facial_emotion": "face",
    "recorder": "recording",
}


#: the issue's four parts and the other costs, from the finer categories
_GROUPS = {
    "sensors": ("sensors",),
    "perception": ("render", "board_reading", "scr_counting", "face"),
    "engine": ("engine",),
    "recording": ("recording",),
    "other": ("sim_world", "build", "other"),
}


class _Split:
    """Exclusive CPU time per category: a stack of categories, charged on every switch."""

    def __init__(self) -> None:
        self.cpu: dict[str, float] = defaultdict(float)
        self.stack: list[str] = []
        self.t = time.process_time()
        self.renders = 0
        self.reads = 0
        self.cached_reads = 0

    def enter(self, cat: str) -> None:
        now = time.process_time()
        self.cpu[self.stack[-1] if self.stack else "other"] += now - self.t
        self.t = now
        self.stack.append(cat)

    def leave(self) -> None:
        now = time.process_time()
        self.cpu[self.stack.pop()] += now - self.t
        self.t = now

    def wrap(self, fn: Any, cat: str) -> Any:
        def timed(*args: Any, **kwargs: Any) -> Any:
            self.enter(cat)
            try:
                return fn(*args, **kwargs)
            finally:
                self.leave()

        return timed

    def install(self) -> None:
        """Charge every loop callback to its task's category; wrap rendering and the engine."""
        import asyncio.events

        import drivers.sim.driver as sim
        import plugins.game.handler as game

        orig = asyncio.events.Handle._run
        split = self

        def _run(handle: Any) -> None:
            task = getattr(handle._callback, "__self__", None)
            name = task.get_name() if hasattr(task, "get_name") else ""
            split.enter(_TASKS.get(name, "other"))
            try:
                orig(handle)
            finally:
                split.leave()

        asyncio.events.Handle._run = _run  # type: ignore[method-assign]
        import emobot.runtime as runtime

        runtime.App._build = self.wrap(runtime.App._build, "build")  # type: ignore[method-assign]
        render = self.wrap(sim.render_board, "render")

        def counted(*args: Any, **kwargs: Any) -> Any:
            self.renders += 1
            return render(*args, **kwargs)

        sim.render_board = counted  # type: ignore[attr-defined]
        import emobot.perception.board as board

        read = board.BoardReader.read

        def counted_read(reader: Any, image: Any) -> Any:
            self.reads += 1
            return read(reader, image)

        board.BoardReader.read = counted_read  # type: ignore[method-assign]
        sim.choose_move = self.wrap(sim.choose_move, "engine")  # type: ignore[attr-defined]
        game.think = self.wrap(game.think, "engine")  # type: ignore[attr-defined]
        try:  # the interpreter's reading cache (absent from the per-sample build)
            import plugins.board_state.handler as board_state

            cached = board_state.BoardState._cached
        except (ImportError, AttributeError):
            return

        def counted_cached(state: Any, *args: Any) -> Any:
            hit = cached(state, *args)
            self.cached_reads += hit is not None
            return hit

        board_state.BoardState._cached = counted_cached  # type: ignore[method-assign]


def child(args: argparse.Namespace) -> None:
    """One build's run, in this process (the build is whatever ``emobot`` imports)."""
    from emobot import log
    from emobot.bus import Bus
    from emobot.clock import Clock, run
    from emobot.config import load
    from emobot.events import ArmMove, BoardObserved, Event, Frame, SetDifficulty, UserMoved
    from emobot.runtime import App

    log.configure("console", "warning")  # to stderr, and only what matters
    loaded = load(args.config, overrides={"drivers.sim.subjects": args.subjects, "seed": args.seed,
                                          "recording.dir": str(args.out)}, environ={})
    marks: list[tuple[str, float]] = []
    buses: list[Bus] = []
    counts = {"arm_frames": 0}

    def hook(bus: Bus) -> None:
        buses.append(bus)
        orig = bus.publish

        def publish(event: Event) -> None:
            if isinstance(event, Frame) and event.camera == "arm":
                counts["arm_frames"] += 1
            elif isinstance(event, (BoardObserved, UserMoved, SetDifficulty, ArmMove)):
                marks.append((event.kind, time.perf_counter()))
            orig(event)

        bus.publish = publish  # type: ignore[method-assign]

    split = _Split()
    split.install()
    sim_s: dict[str, float] = {}
    times: dict[str, float] = {}

    async def main(clock: Clock) -> int:
        app = App(loaded, clock, on_bus=hook)
        times["cpu0"], times["wall0"] = time.process_time(), time.perf_counter()
        split.cpu.clear()
        split.t = times["cpu0"]
        code = await app.run()
        times["cpu1"], times["wall1"] = time.process_time(), time.perf_counter()
        sim_s["t"] = clock.now_s()
        return code

    code = run(main, "virtual")
    split.cpu["other"] += max(0.0, times["cpu1"] - split.t)  # the tail after the last callback
    run_wall = times["wall1"] - times["wall0"]
    run_cpu = times["cpu1"] - times["cpu0"]
    total, excl = _latencies(marks)
    # plain JSONL, or gzip-compressed (recording.compress, config.toml's default since issue 17)
    size = sum(p.stat().st_size for p in Path(args.out).iterdir()
               if p.name.endswith((".jsonl", ".jsonl.gz")))
    compress = getattr(loaded.settings.recording, "compress", "none")
    sim_h = sim_s["t"] / 3600
    print(
        json.dumps(
            {
                "exit_code": code,
                "simulated_s": round(sim_s["t"], 1),
                "run_wall_s": round(run_wall, 2),
                "run_cpu_s": round(run_cpu, 2),
                "process_cpu_s": round(time.process_time(), 2),
                "sim_x_realtime": round(sim_s["t"] / run_wall, 1),
                "sim_x_cpu": round(sim_s["t"] / run_cpu, 1),
                "split_cpu_s": {
                    k: round(v, 2) for k, v in sorted(split.cpu.items(), key=lambda kv: -kv[1])
                },
                "split_groups_cpu_s": {
                    group: round(sum(split.cpu.get(k, 0.0) for k in keys), 2)
                    for group, keys in _GROUPS.items()
                },
                "events": buses[0].published if buses else None,
                "arm_frames": counts["arm_frames"],
                "arm_renders": split.renders,
                "render_cpu_ms_per_render": (
                    round(1e3 * split.cpu.get("render", 0.0) / split.renders, 2)
                    if split.renders else None),
                "board_reads": split.reads,
                "board_reads_cached": split.cached_reads,
                "recording_mb": round(size / 1e6, 2),
                "recording_compress": compress,
                "recording_mb_per_sim_hour": round(size / 1e6 / sim_h, 2) if sim_h else None,
                "recording_mb_per_sim_hour_compressed": (
                    round(size / 1e6 / sim_h, 2) if sim_h and compress != "none" else None
                ),
                "decisions_measured": len(total),
                "decision_latency_ms": {"p50": _pct(total, 0.5), "p95": _pct(total, 0.95)},
                "decision_latency_excl_engine_ms": {
                    "p50": _pct(excl, 0.5),
                    "p95": _pct(excl, 0.95),
                    "mean": round(statistics.fmean(excl), 2) if excl else None,
                },
                "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
            }
        )
    )


def child_split(args: argparse.Namespace) -> None:
    """The main job as ``emobot run`` runs it: one run per subject, ``--jobs`` at once."""
    import contextlib
    import io

    from emobot.cli import main as cli_main
    from emobot.cli import run as _run_cmd  # noqa: F401 - imported before the clock starts
    from emobot.cli import run_subjects

    got: dict[str, Any] = {}
    orig = run_subjects.run_split

    def timed(*a: Any, **kw: Any) -> Any:
        t0, c0 = time.perf_counter(), _cpu_with_children()
        got["outcomes"] = res = orig(*a, **kw)
        got["wall"], got["cpu"] = time.perf_counter() - t0, _cpu_with_children() - c0
        got["jobs"] = kw.get("jobs")
        return res

    run_subjects.run_split = timed  # type: ignore[assignment]
    argv = ["run", "--config", str(args.config), "--out", str(args.out), "--subjects",
            str(args.subjects), "--seed", str(args.seed), "-q"]
    if args.jobs:
        argv += ["--jobs", str(args.jobs)]
    with contextlib.redirect_stdout(io.StringIO()):
        code = cli_main(argv)
    outs = got["outcomes"]
    sim = sum(o.simulated_s for o in outs)
    print(json.dumps({
        "exit_code": code,
        "jobs": got["jobs"],
        "simulated_s": round(sim, 1),
        "run_wall_s": round(got["wall"], 2),
        "run_cpu_s": round(got["cpu"], 2),
        "sim_x_realtime": round(sim / got["wall"], 1),
        "per_subject_wall_s": [round(o.wall_s, 2) for o in outs],
        "per_subject_simulated_s": [round(o.simulated_s, 1) for o in outs],
        "serial_sum_wall_s": round(sum(o.wall_s for o in outs), 2),
        "parallel_efficiency": round(sum(o.wall_s for o in outs)
                                     / (got["wall"] * max(1, got["jobs"] or 1)), 2),
    }))


def _cpu_with_children() -> float:
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def _latencies(marks: list[tuple[str, float]]) -> tuple[list[float], list[float]]:
    total, excl = [], []
    pending_board: float | None = None
    moved = False
    set_diff: float | None = None
    for kind, t in marks:
        if kind == "board_observed":
            pending_board, moved = t, False
        elif kind == "user_moved" and pending_board is not None:
            moved = True
        elif kind == "set_difficulty" and moved:
            set_diff = t
        elif kind == "arm_move" and moved and pending_board is not None and set_diff is not None:
            total.append((t - pending_board) * 1e3)
            excl.append((set_diff - pending_board) * 1e3)
            pending_board, moved, set_diff = None, False, None
    return total, excl


def _pct(xs: list[float], q: float) -> float | None:
    xs = sorted(xs)
    return round(xs[min(len(xs) - 1, int(q * len(xs)))], 2) if xs else None


def _build(root: Path, out: Path, args: argparse.Namespace, *,
           split: bool = False) -> dict[str, Any]:
    """Run the child for the tree at ``root``; its JSON plus the process's wall and CPU."""
    env = {**os.environ, "PYTHONPATH": str(root)}
    env.pop("EMOBOT_CONFIG", None)
    cmd = [sys.executable, str(Path(__file__).resolve()),
           "--child-split" if split else "--child", "--out", str(out),
           "--subjects", str(args.subjects), "--seed", str(args.seed),
           "--config", str(root / "config.toml")]
    if split and args.jobs:
        cmd += ["--jobs", str(args.jobs)]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise SystemExit(f"bench_sim: the run in {root} failed (exit {proc.returncode}):\n"
                         f"{proc.stderr[-3000:]}")
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    print(f"bench_sim: {root}: {proc.stdout.strip().splitlines()[-1]}", file=sys.stderr, flush=True)
    result["process_wall_s"] = round(wall, 2)
    result["process_cpu_s"] = round(after.ru_utime + after.ru_stime
                                    - before.ru_utime - before.ru_stime, 2)
    return result


def _reference_tree(rev: str, into: Path) -> Path:
    archive = subprocess.run(["git", "-C", str(REPO), "archive", rev], capture_output=True)
    if archive.returncode != 0:
        raise SystemExit(f"bench_sim: cannot extract --reference {rev}: "
                         f"{archive.stderr.decode(errors='replace').strip()}")
    into.mkdir(parents=True)
    tar = subprocess.run(["tar", "-x", "-C", str(into)], input=archive.stdout, capture_output=True)
    if tar.returncode != 0:
        raise SystemExit(f"bench_sim: cannot unpack --reference {rev}: "
                         f"{tar.stderr.decode(errors='replace').strip()}")
    return into


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", type=int, default=5)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--reference", default=REFERENCE,
                    help="git revision of the per-sample build (default %(default)s)")
    ap.add_argument("--no-reference", action="store_true", help="measure this checkout only")
    ap.add_argument("--jobs", type=int, default=None,
                    help="emobot run --jobs for the main job (default: its own, one per core)")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--child-split", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--config", type=Path, default=REPO / "config.toml", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.subjects < 1:
        ap.error("--subjects must be >= 1")
    if args.child:
        child(args)
        return
    if args.child_split:
        child_split(args)
        return
    with tempfile.TemporaryDirectory(prefix="emobot-bench-sim-") as tmp:
        base = Path(tmp)
        result: dict[str, Any] = {"bench": "sim", "subjects": args.subjects, "seed": args.seed}
        cur = _build(REPO, base / "current", args, split=True)
        one = _build(REPO, base / "one-process", args)
        result["current"] = cur
        result["current_one_process"] = one
        result["simulated_s"] = cur["simulated_s"]
        result["target_sim_x_realtime"] = TARGET_X
        result["target_run_wall_s"] = round(cur["simulated_s"] / TARGET_X, 1)
        result["meets_target"] = cur["sim_x_realtime"] >= TARGET_X
        result["split_vs_one_process_run_wall"] = round(one["run_wall_s"] / cur["run_wall_s"], 2)
        if not args.no_reference:
            ref_root = _reference_tree(args.reference, base / "reference-tree")
            ref = _build(ref_root, base / "reference", args)
            result["reference_rev"] = args.reference
            result["reference"] = ref
            result["speedup_run_wall"] = round(ref["run_wall_s"] / cur["run_wall_s"], 2)
            result["speedup_run_wall_one_process"] = round(ref["run_wall_s"] / one["run_wall_s"], 2)
            result["speedup_run_cpu_one_process"] = round(ref["run_cpu_s"] / one["run_cpu_s"], 2)
            result["speedup_process_cpu"] = round(ref["process_cpu_s"] / cur["process_cpu_s"], 2)
            result["events_ratio"] = round(ref["events"] / one["events"], 1)
            result["recording_size_ratio"] = round(ref["recording_mb"] / one["recording_mb"], 1)
            result["transitions_identical_to_reference"] = (
                (base / "one-process" / "transitions.csv").read_bytes()
                == (base / "reference" / "transitions.csv").read_bytes())
        result["load_avg_1min"] = round(os.getloadavg()[0], 2)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
