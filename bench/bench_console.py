"""Operator console latency: a bus event to the browser's DOM update; prints one JSON line.

The console runs as the daemon runs it (a bus subscription feeding ``Console.handle``, its
aiohttp server on 127.0.0.1) under the realistic load of ``bench_bus.py`` — EDA 4 Hz, BVP 64 Hz,
ACC 32 Hz, TEMP 4 Hz (as packets: EDA 6 and BVP 11 samples a notification, as the E4 sends
them), two 30 fps frame streams and a burst of 200 EDA packets every second — while a marker
``GameStatus`` with a new ply is published every 100 ms. Debian's chromium (driven by playwright)
shows the page; a MutationObserver on the game line records ``Date.now()`` when each ply
appears. Latency = that time minus the wall time of the publish call (same machine clock).

Target (issue 19): p95 <= 100 ms.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import shutil
import statistics
import time

import numpy as np

from emobot.bus import Bus
from emobot.checkers import START_FEN
from emobot.events import (
    AccSamples,
    BvpSamples,
    EdaSamples,
    Frame,
    GameStatus,
    TempSamples,
)
from emobot.testing import make_context
from plugins.console.handler import Console, ConsoleConfig

FLAGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]
OBSERVER = """() => {
  window.__seen = {};
  const el = document.getElementById('game-line');
  new MutationObserver(() => {
    const m = el.textContent.match(/ply (\\d+)/);
    if (m && !(m[1] in window.__seen)) window.__seen[m[1]] = Date.now();
  }).observe(el, {childList: true, characterData: true, subtree: true});
}"""


async def main(seconds: float) -> dict:
    from playwright.async_api import async_playwright

    ctx = make_context("console", bus=Bus())
    console = Console(ConsoleConfig(port=0, token="bench-token-0123456789abcdef"), ctx)
    server = asyncio.create_task(console.run())
    sub = ctx.bus.subscribe(Console.consumes, maxsize=Console.queue_size, overflow="drop_oldest")

    async def feed() -> None:
        async for ev in sub:
            await console.handle(ev)

    feeder = asyncio.create_task(feed())
    url = await console.started()
    image = np.zeros((480, 640, 3), np.uint8)
    published: dict[int, float] = {}
    counts = {"events": 0}

    def emit(cls, **kw) -> None:
        ctx.emit(cls, **kw)
        counts["events"] += 1

    async def load(stop: float) -> None:
        t0 = time.monotonic()
        tick = 0
        while time.monotonic() < stop:
            now = ctx.clock.now_ns()
            # 1 ms ticks: packets at the E4's notification rates, frames at 30 fps, a burst a second
            if tick % 1500 == 0:
                emit(EdaSamples, t0_ns=now, rate_hz=4.0, values_us=(0.5,) * 6)
            if tick % 172 == 0:
                emit(BvpSamples, t0_ns=now, rate_hz=64.0, values=(0.0,) * 11)
            if tick % 188 == 0:
                emit(
                    AccSamples,
                    t0_ns=now,
                    rate_hz=32.0,
                    x_g=(0.0,) * 6,
                    y_g=(0.0,) * 6,
                    z_g=(1.0,) * 6,
                )
            if tick % 1000 == 0:
                emit(TempSamples, t0_ns=now, rate_hz=4.0, values_c=(33.0,) * 4)
                for _ in range(200):  # bench_bus's burst: 200 EDA events at once
                    emit(EdaSamples, t0_ns=now, rate_hz=4.0, values_us=(0.5,) * 6)
            if tick % 33 == 0:
                for cam in ("head", "arm"):
                    emit(Frame, camera=cam, seq=tick, width=640, height=480, image=image)
            tick += 1
            await asyncio.sleep(max(0.0, t0 + tick / 1000 - time.monotonic()))

    async def markers(stop: float) -> None:
        ply = 0
        while time.monotonic() < stop:
            ply += 1
            published[ply] = time.time() * 1000
            emit(GameStatus, game_id=0, fen=START_FEN, turn="user", user_color="black",
                 user_pieces=12, robot_pieces=12, score=0, situation="drawing", level=3, ply=ply)
            await asyncio.sleep(0.1)

    chromium = shutil.which("chromium") or "/usr/bin/chromium"
    async with async_playwright() as pw:
        browser = await pw.chromium.launch(executable_path=chromium, args=FLAGS)
        page = await browser.new_page()
        await page.goto(url)
        await page.wait_for_function("document.getElementById('conn').textContent === 'live'")
        await page.evaluate(OBSERVER)
        stop = time.monotonic() + seconds
        await asyncio.gather(load(stop), markers(stop))
        await asyncio.sleep(0.5)
        seen = await page.evaluate("window.__seen")
        await browser.close()
    server.cancel()
    feeder.cancel()
    lat = sorted(seen[str(p)] - t for p, t in published.items() if str(p) in seen)
    q = statistics.quantiles(lat, n=100) if len(lat) >= 2 else [float("nan")] * 99
    return {
        "bench": "console_bus_to_dom",
        "seconds": seconds,
        "events_published": counts["events"],
        "markers": len(published),
        "markers_seen": len(lat),
        "latency_ms": {"p50": round(q[49], 1), "p95": round(q[94], 1), "max": round(max(lat), 1)},
        "target_p95_ms": 100,
    }


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    args = ap.parse_args()
    print(json.dumps(asyncio.run(main(args.seconds))))
