"""A long run of the daemon on the virtual clock: back-to-back simulated sessions; prints JSON.

Per simulated hour: the process RSS (MiB, from ``/proc/self/status``), the deepest and the
total bus queue (``Bus.stats()``), the number of asyncio tasks and the lines recorded. The
verdict ``rss_drift_after_h2_pct`` is the largest deviation of any later hour's RSS from hour
2's (target: within ±5 %: nothing may grow with the number of sessions a service has run).

``--hours`` (default 24) is the simulated span; on a loaded machine run what fits (a simulated
hour of the default config takes one to a few wall minutes) and report the hours measured.
The default config's sensor streams run unchanged; recordings go to a temporary directory.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, ClassVar

from emobot.clock import Clock, run
from emobot.config import load
from emobot.plugin import Component, Context
from emobot.runtime import App

REPO = Path(__file__).resolve().parents[1]


def rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


class Monitor(Component):
    """Samples the process once per simulated hour, then stops the app after ``hours``."""

    role: ClassVar = "handler"

    def __init__(self, ctx: Context, app_box: list[App], hours: int, samples: list[dict[str, Any]]):
        super().__init__(Component.Config(), ctx)
        self.app_box, self.hours, self.samples = app_box, hours, samples

    async def run(self) -> None:
        wall0 = time.perf_counter()
        for h in range(1, self.hours + 1):
            await self.ctx.clock.sleep(3600)
            gc.collect()
            app = self.app_box[0]
            stats = app.bus.stats()
            rec = app.recorder
            self.samples.append({
                "hour": h,
                "rss_mib": round(rss_mib(), 1),
                "queue_max": max((s["queued"] for s in stats.values()), default=0),
                "queued_total": sum(s["queued"] for s in stats.values()),
                "drops_total": sum(s["drops"] for s in stats.values()),
                "tasks": len(asyncio.all_tasks()),
                "lines_recorded": rec.events_written if rec is not None else 0,
                "wall_s": round(time.perf_counter() - wall0, 1),
            })
            # progress, one JSON line per simulated hour (stderr; the verdict goes to stdout)
            print(
                json.dumps({"bench": "soak.hour", **self.samples[-1]}), file=sys.stderr, flush=True
            )
        self.app_box[0].request_stop("soak done")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=int, default=24)
    ap.add_argument("--config", type=Path, default=REPO / "config.toml")
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()
    from emobot import log

    log.configure("console", "warning")
    samples: list[dict[str, Any]] = []
    app_box: list[App] = []
    with tempfile.TemporaryDirectory() as tmp:
        loaded = load(args.config, overrides={
            "recording.dir": tmp, "seed": args.seed, "drivers.sim.subjects": 999,
            "runtime.exit_when_drivers_done": False,
        })

        async def main_(clock: Clock) -> int:
            app = App(loaded, clock, extra=[("soak_monitor", lambda ctx: Monitor(
                ctx, app_box, args.hours, samples))])
            app_box.append(app)
            return await app.run()

        wall = time.perf_counter()
        run(main_, "virtual")
        wall_s = time.perf_counter() - wall
    rss = [s["rss_mib"] for s in samples]
    drift = None
    if len(rss) >= 3:
        ref = rss[1]
        drift = round(max(abs(r - ref) / ref * 100 for r in rss[2:]), 2)
    print(json.dumps({
        "bench": "soak", "hours_requested": args.hours, "hours_measured": len(samples),
        "rss_mib": rss, "queue_max": [s["queue_max"] for s in samples],
        "queued_total": [s["queued_total"] for s in samples],
        "tasks": [s["tasks"] for s in samples], "lines": [s["lines_recorded"] for s in samples],
        "rss_drift_after_h2_pct": drift, "target_pct": 5.0,
        "ok": None if drift is None else drift <= 5.0, "wall_s": round(wall_s, 1),
        "note": "2-core machine shared by other jobs: wall times are noisy",
    }))


if __name__ == "__main__":
    main()
