"""A long run of the daemon on the virtual clock: back-to-back simulated sessions; prints JSON.

Per simulated hour: the process RSS and its peak (MiB, ``VmRSS``/``VmHWM`` of
``/proc/self/status``), the deepest and the total bus queue (``Bus.stats()``), the number of
asyncio tasks, the sessions ended so far and the lines recorded. The verdict
``rss_drift_after_h2_pct`` is the largest deviation of any later hour's RSS from hour 2's
(target: within ±5 %: nothing may grow with the number of sessions a service has run).

Settings (``--settings``):

* ``cheap`` (default): the default ``config.toml`` with the costs that do not touch what can
  grow turned down, so that a virtual 24 h fits in ~15 CPU minutes on this machine: no BVP, ACC
  or temperature streams, the head camera at 0.25 fps (the face reading is ``sim`` already), the
  arm camera rendered at 320x240. Every component still runs: the EDA stream and SCR counting,
  board reading on rendered frames, the step machine, the policy, the recorder (gzip), bus stats,
  one recording per session.
* ``full``: ``config.toml`` unchanged (a simulated hour takes two to three wall minutes here).

``--set KEY=VALUE`` adds overrides (dotted keys, TOML values). ``--tracemalloc`` takes a
snapshot each hour and prints (stderr) the ten allocation sites that grew most from hour 2 to
the last hour, and ``traced_growth_kib`` in the verdict; it makes the run about twice as slow.

``--hours`` (default 24) is the simulated span; recordings go to a temporary directory.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import resource
import sys
import tempfile
import time
import tomllib
import tracemalloc
from pathlib import Path
from typing import Any, ClassVar

from emobot.clock import Clock, run
from emobot.config import load
from emobot.events import SessionEnded
from emobot.plugin import Component, Context
from emobot.runtime import App

REPO = Path(__file__).resolve().parents[1]

CHEAP: dict[str, Any] = {
    "drivers.sim.bvp_hz": 0.0,
    "drivers.sim.acc_hz": 0.0,
    "drivers.sim.temp_hz": 0.0,
    "drivers.sim.head_fps": 0.25,
    "drivers.sim.arm_width": 320,
    "drivers.sim.arm_height": 240,
}


def proc_status_mib(field: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    return float("nan")


def cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


class Monitor(Component):
    """Samples the process once per simulated hour, then stops the app after ``hours``."""

    role: ClassVar = "handler"

    def __init__(self, ctx: Context, app_box: list[App], hours: int, samples: list[dict[str, Any]],
                 snapshots: list[tracemalloc.Snapshot] | None) -> None:
        super().__init__(Component.Config(), ctx)
        self.app_box, self.hours, self.samples, self.snapshots = app_box, hours, samples, snapshots
        self.sessions = 0

    def _ended(self, _event: Any) -> None:
        self.sessions += 1

    async def run(self) -> None:
        wall0, cpu0 = time.perf_counter(), cpu_s()
        with self.ctx.bus.tap(self._ended, SessionEnded, name="soak.sessions"):
            for h in range(1, self.hours + 1):
                await self.ctx.clock.sleep(3600)
                gc.collect()
                app = self.app_box[0]
                stats = app.bus.stats()
                rec = app.recorder
                self.samples.append({
                    "hour": h,
                    "rss_mib": round(proc_status_mib("VmRSS"), 1),
                    "hwm_mib": round(proc_status_mib("VmHWM"), 1),
                    "queue_max": max((s["queued"] for s in stats.values()), default=0),
                    "queued_total": sum(s["queued"] for s in stats.values()),
                    "drops_total": sum(s["drops"] for s in stats.values()),
                    "subscriptions": len(stats),
                    "tasks": len(asyncio.all_tasks()),
                    "sessions": self.sessions,
                    "lines_recorded": rec.events_written if rec is not None else 0,
                    "wall_s": round(time.perf_counter() - wall0, 1),
                    "cpu_s": round(cpu_s() - cpu0, 1),
                })
                if self.snapshots is not None:
                    self.snapshots.append(tracemalloc.take_snapshot())
                # progress, one JSON line per simulated hour (stderr; the verdict goes to stdout)
                print(json.dumps({"bench": "soak.hour", **self.samples[-1]}), file=sys.stderr,
                      flush=True)
        self.app_box[0].request_stop("soak done")


def parse_set(items: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"bench_soak: --set {item!r}: expected KEY=VALUE")
        try:
            out[key] = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            out[key] = raw  # a bare string
    return out


def growth(snapshots: list[tracemalloc.Snapshot]) -> tuple[int, list[str]]:
    """Bytes traced more at the last hour than at hour 2, and the ten sites that grew most."""
    if len(snapshots) < 3:
        return 0, []
    diff = snapshots[-1].compare_to(snapshots[1], "lineno")
    total = sum(d.size_diff for d in diff)
    return total, [str(d) for d in diff[:10]]


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--hours", type=int, default=24)
    ap.add_argument("--config", type=Path, default=REPO / "config.toml")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--settings", choices=("cheap", "full"), default="cheap")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--tracemalloc", action="store_true")
    args = ap.parse_args()
    from emobot import log

    log.configure("console", "warning")
    samples: list[dict[str, Any]] = []
    app_box: list[App] = []
    snapshots: list[tracemalloc.Snapshot] | None = None
    if args.tracemalloc:
        tracemalloc.start(1)
        snapshots = []
    overrides = {**(CHEAP if args.settings == "cheap" else {}), **parse_set(args.set)}
    with tempfile.TemporaryDirectory() as tmp:
        loaded = load(args.config, overrides={
            **overrides, "recording.dir": tmp, "seed": args.seed, "drivers.sim.subjects": 999,
            "runtime.exit_when_drivers_done": False,
        })

        async def main_(clock: Clock) -> int:
            app = App(loaded, clock, extra=[("soak_monitor", lambda ctx: Monitor(
                ctx, app_box, args.hours, samples, snapshots))])
            app_box.append(app)
            return await app.run()

        wall, cpu = time.perf_counter(), cpu_s()
        run(main_, "virtual")
        wall_s, cpu_total = time.perf_counter() - wall, cpu_s() - cpu
    rss = [s["rss_mib"] for s in samples]
    drift = None
    if len(rss) >= 3:
        ref = rss[1]
        drift = round(max(abs(r - ref) / ref * 100 for r in rss[2:]), 2)
    result: dict[str, Any] = {
        "bench": "soak", "settings": args.settings, "overrides": overrides,
        "hours_requested": args.hours, "hours_measured": len(samples),
        "rss_mib": rss, "hwm_mib": [s["hwm_mib"] for s in samples],
        "queue_max": [s["queue_max"] for s in samples],
        "queued_total": [s["queued_total"] for s in samples],
        "subscriptions": [s["subscriptions"] for s in samples],
        "tasks": [s["tasks"] for s in samples], "sessions": [s["sessions"] for s in samples],
        "lines": [s["lines_recorded"] for s in samples],
        "rss_drift_after_h2_pct": drift, "target_pct": 5.0,
        "ok": None if drift is None else drift <= 5.0,
        "wall_s": round(wall_s, 1), "cpu_s": round(cpu_total, 1),
        "note": "2-core machine shared by other jobs: wall times are noisy",
    }
    if snapshots is not None:
        total, top = growth(snapshots)
        result["traced_growth_kib"] = round(total / 1024, 1)
        for line in top:
            print(f"soak.tracemalloc {line}", file=sys.stderr)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
