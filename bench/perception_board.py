"""Benchmark of the board reader: ms per 640x480 arm-camera frame on the ArUco path and on the
marker-free chessboard fallback, plus the renderer's cost (the simulator renders every frame).

Run as a script (prints JSON) or call :func:`run`. OpenCV is pinned to one thread: the
interpreter reads frames in one worker thread, and the machine is shared. Frames are rendered
with perspective, blur, noise and an illumination gradient (seeded). Each frame is timed
``repeats`` times and its best time kept (other processes only ever add time); the JSON gives
the median and 90th percentile over frames, of wall-clock time and of this process's CPU time
(``cpu_*``: on a loaded machine the steadier of the two).

Measured:
* ``aruco_ms`` — the whole :meth:`BoardReader.read` with markers in view (target <= 10 ms;
  the issue's baseline for ArUco + warp + classify is about 7 ms), and its parts
  ``aruco_detect_ms`` (marker detection alone) and ``warp_classify_ms`` (top view + colours);
* ``fallback_ms`` — ``read`` with the markers hidden (ArUco finds nothing, then
  ``findChessboardCornersSB`` at half resolution, sub-pixel refinement, warp + classify);
* ``render_ms`` / ``render_hand_ms`` — :func:`render_board` without and with a hand;
* ``squares_right`` — the fraction of squares read right on the benchmark frames.
"""

from __future__ import annotations

import json
import platform
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np


class _Times(list[float]):
    """Wall-clock ms per frame, with the process CPU ms of the same calls alongside."""

    def __init__(self) -> None:
        super().__init__()
        self.cpu: list[float] = []


def _timed(fn: Callable[[], Any], repeats: int, into: _Times) -> Any:
    """Run ``fn`` ``repeats`` times; record its best wall and best CPU time into ``into``."""
    best, best_cpu, out = float("inf"), float("inf"), None
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        best = min(best, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.process_time() - c0)
    into.append(best * 1e3)
    into.cpu.append(best_cpu * 1e3)
    return out


def _pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return round(ordered[min(len(ordered) - 1, int(q * len(ordered)))], 3)


def _stats(ms: _Times) -> dict[str, float]:
    return {"median": round(statistics.median(ms), 3), "p90": _pct(ms, 0.9),
            "cpu_median": round(statistics.median(ms.cpu), 3), "cpu_p90": _pct(ms.cpu, 0.9)}


def run(frames: int = 30, fallback_frames: int = 10, repeats: int = 3, seed: int = 2026,
        threads: int = 1) -> dict[str, Any]:
    """Time the reader and the renderer; returns the JSON-ready results."""
    import cv2

    from emobot.perception import board as board_mod
    from emobot.perception.board import BoardReader
    from emobot.perception.board_render import random_position, render_board
    from emobot.threads import one_blas_thread

    cv2.setNumThreads(threads)
    one_blas_thread()  # BLAS on one thread, as the daemon runs it (emobot.runtime.App.run)
    rng = np.random.default_rng(seed)
    reader = BoardReader()

    def effects() -> dict[str, float]:
        return {"perspective": rng.uniform(0.3, 1.0), "blur": rng.uniform(0.5, 1.4),
                "noise": rng.uniform(2.0, 6.0), "illumination_gradient": rng.uniform(0.1, 0.4)}

    positions = [random_position(rng) for _ in range(frames)]
    render_ms, render_hand_ms, images = _Times(), _Times(), []
    for p in positions:
        kw = effects()
        frame_seed = int(rng.integers(1 << 32))
        # A fresh generator per repeat: the same frame each time.
        images.append(_timed(lambda p=p, kw=kw, s=frame_seed: render_board(
            p, rng=np.random.default_rng(s), **kw), repeats, render_ms))
        _timed(lambda p=p, s=frame_seed: render_board(
            p, rng=np.random.default_rng(s), occluder="hand"), repeats, render_hand_ms)

    aruco_ms, detect_ms, classify_ms = _Times(), _Times(), _Times()
    right = total = 0
    refs = reader._refs[False]  # timing the classifier on its own
    for p, img in zip(positions, images, strict=True):
        reading = _timed(lambda img=img: reader.read(img), repeats, aruco_ms)
        grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        h, _, _ = _timed(lambda g=grey: reader.locate_markers(g), repeats, detect_ms)
        _timed(lambda img=img, h=h: board_mod._classify(
            board_mod._features(reader.top_view(img, h)), refs), repeats, classify_ms)
        right += sum(a == b for a, b in zip(reading.pieces or "", p, strict=False))
        total += 32

    fb_positions = [random_position(rng) for _ in range(fallback_frames)]
    fb_ms, fb_found = _Times(), 0
    for p in fb_positions:
        img = render_board(p, rng=rng, markers=False, **effects())
        reading = _timed(lambda img=img: reader.read(img), repeats, fb_ms)
        fb_found += reading.method == "chessboard"
        right += sum(a == b for a, b in zip(reading.pieces or "", p, strict=False))
        total += 32

    return {
        "benchmark": "perception_board",
        "frame": "640x480 bgr8",
        "opencv": cv2.__version__,
        "opencv_threads": threads,
        "python": platform.python_version(),
        "frames": frames,
        "fallback_frames": fallback_frames,
        "aruco_ms": _stats(aruco_ms),
        "aruco_detect_ms": _stats(detect_ms),
        "warp_classify_ms": _stats(classify_ms),
        "fallback_ms": _stats(fb_ms),
        "fallback_found": f"{fb_found}/{fallback_frames}",
        "render_ms": _stats(render_ms),
        "render_hand_ms": _stats(render_hand_ms),
        "squares_right": round(right / max(total, 1), 4),
        "target_aruco_ms": 10.0,
    }


if __name__ == "__main__":
    print(json.dumps(run(), indent=2))
