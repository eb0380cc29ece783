"""Benchmark of the face pipeline: fps on 640×480 frames with a face; classifier ms per crop.

Run as a script (prints JSON) or call :func:`run`. Everything is pinned to one thread
(OpenCV and onnxruntime), the budget the issue gives the face interpreter: keep up with a
30 fps head camera on one core. The frames are scikit-image's astronaut photo (a real face)
on a 640×480 canvas, moving a few pixels per frame so tracking has something to follow.

Measured:
* ``full_frame_fps`` — Haar detection on the whole frame every frame + crop + classifier
  (what ``fer`` does; the issue's baseline is about 11–12 fps);
* ``full_frame_downscaled_fps`` — a full search every frame, on the frame resized by
  24 / min_face_px (0.5: the same smallest face, the cascade's 24-px window);
* ``tracking_fps`` — the same with :class:`~emobot.perception.face.FaceTracker` (local search
  near the last box, full search every ``redetect_interval`` frames);
* ``classifier_ms_per_crop`` — onnxruntime on one 64×64 crop (median), and per crop in a
  batch of 8.
"""

from __future__ import annotations

import json
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np


def _frames(n: int) -> list[np.ndarray]:
    import cv2
    from skimage import data

    photo = data.astronaut()  # type: ignore[no-untyped-call]
    face = cv2.resize(cv2.cvtColor(photo, cv2.COLOR_RGB2BGR), (400, 400),
                      interpolation=cv2.INTER_AREA)
    out = []
    for i in range(n):
        dx = int(40 * np.sin(i / 8))  # sway left and right by up to 40 px
        frame = np.full((480, 640, 3), 90, np.uint8)
        frame[40:440, 120 + dx:520 + dx] = face
        out.append(frame)
    return out


def _fps(fn: Any, frames: list[np.ndarray], repeats: int) -> tuple[float, list[Any]]:
    """Best-of-``repeats`` frames per second (the machine is shared) and the last results."""
    best = float("inf")
    results: list[Any] = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        results = [fn(f) for f in frames]
        best = min(best, time.perf_counter() - t0)
    return len(frames) / best, results


def _centre_err(a: Any, b: Any) -> float:
    return float(np.hypot(a.box[0] + a.box[2] / 2 - b.box[0] - b.box[2] / 2,
                          a.box[1] + a.box[3] / 2 - b.box[1] - b.box[3] / 2))


def run(*, n_frames: int = 60, repeats: int = 2, model_path: Path | None = None,
        redetect_interval: int = 15) -> dict[str, Any]:
    """Measure and return the numbers (see the module docstring)."""
    import cv2
    import onnxruntime as ort

    from emobot.perception import facemodel
    from emobot.perception.face import (
        CASCADE_WINDOW_PX,
        EmotionClassifier,
        FaceDetector,
        FacePipeline,
        crop_face,
    )

    cv2.setNumThreads(1)
    path = model_path or facemodel.ensure_model()
    classifier = EmotionClassifier(path, threads=1)
    frames = _frames(n_frames)

    full = FacePipeline(classifier, FaceDetector(), redetect_interval=1)
    full.tracker.redetect_interval = 0  # never local: a full search every frame
    full.tracker.full_scale = 1.0  # at full resolution, as fer does
    # The slow baseline on half the frames: it is only there for the ratio.
    full_fps, full_res = _fps(full.process, frames[: max(10, n_frames // 2)], repeats)
    full.tracker.full_scale = min(1.0, CASCADE_WINDOW_PX / full.detector.min_face_px)
    half_fps, _ = _fps(full.process, frames[: max(10, n_frames // 2)], repeats)

    tracked = FacePipeline(classifier, FaceDetector(), redetect_interval=redetect_interval)

    def track(frame: np.ndarray) -> Any:
        return tracked.process(frame)

    tracked.tracker.reset()
    track_fps, track_res = _fps(track, frames, repeats)
    pairs = [(a, b) for a, b in zip(full_res, track_res, strict=False) if a and b]

    grey = cv2.cvtColor(frames[0], cv2.COLOR_BGR2GRAY)
    box = FaceDetector().detect(grey)[0]
    crop = crop_face(grey, box)[None]
    classifier.predict(crop)  # warm-up
    single = []
    for _ in range(200):
        t0 = time.perf_counter()
        classifier.predict(crop)
        single.append(time.perf_counter() - t0)
    batch = np.repeat(crop, 8, axis=0)
    batched = []
    for _ in range(30):
        t0 = time.perf_counter()
        classifier.predict(batch)
        batched.append((time.perf_counter() - t0) / 8)

    return {
        "bench": "perception_face",
        "frame": "640x480 bgr8, astronaut face ~75 px, swaying ±40 px",
        "threads": {"opencv": 1, "onnxruntime_intra_op": 1},
        "frames": n_frames,
        "full_frame_fps": round(full_fps, 1),
        "full_frame_faces_found": f"{sum(r is not None for r in full_res)}/{len(full_res)}",
        "full_frame_downscaled_fps": round(half_fps, 1),
        "tracking_fps": round(track_fps, 1),
        "tracking_faces_found": f"{sum(r is not None for r in track_res)}/{len(track_res)}",
        # Against the full-resolution search on the same frames: same face, same reading?
        "tracking_vs_full_label_agreement": round(
            sum(a.label == b.label for a, b in pairs) / max(1, len(pairs)), 3),
        "tracking_vs_full_centre_err_px_max": round(
            max((_centre_err(a, b) for a, b in pairs), default=float("nan")), 1),
        "tracking_redetect_interval": redetect_interval,
        "tracking_speedup": round(track_fps / full_fps, 2),
        "classifier_ms_per_crop": round(statistics.median(single) * 1e3, 3),
        "classifier_ms_per_crop_batch8": round(statistics.median(batched) * 1e3, 3),
        "targets": {"tracking_fps": ">= 60", "baseline_full_frame_fps": "~11-12 (fer)"},
        "versions": {"python": platform.python_version(), "opencv": cv2.__version__,
                     "onnxruntime": ort.__version__},
    }


if __name__ == "__main__":
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 60
    print(json.dumps(run(n_frames=n), indent=2))
