"""Robustness benchmark of the board reader on boards, sets, rooms and markers it was not drawn for.

Every scene is one lab's setup, drawn at random (its own seed, :data:`SEED`, used by no test):

* a board and piece set (:data:`SCHEMES`: beige/green with black/red, cream/brown with
  red/white, tournament buff/green, maple/walnut with black/white, a vinyl roll-up board),
* a king style (the gold mark, a crown emblem in gold or embossed in the piece's own colour,
  or two stacked men), with or without piece shadows,
* markers stuck by hand: each off its sheet position by up to +-0.3 square per axis and
  turned by up to +-5 degrees, one of the four missing in a fifth of the scenes,
* a fixed camera pose (tilt and rotation up to the renderer's ``perspective`` 1.0).

The lab calibrates as documented: ``calibrate`` on a start-position photo, and for crown and
stacked kings ``calibrate_kings`` on a photo of :data:`~emobot.perception.board.KINGS_LAYOUT`,
both taken under the room's ordinary light. Then the scene's frames (random positions, a fifth
of the pieces kings) are read under one condition: ``plain``, a strong light ``gradient``, a
``spot_shadow`` over a third of the board, ``glare`` on the pieces, ``white_balance`` off by
300-500 K, heavy ``blur``, heavy ``noise``, or a ``hand`` over part of the board (not a clear
frame: it may only be read confidently if it is read right).

Printed, as one JSON line, overall and per condition, scheme and king style:
``calibration`` (share of scenes whose photos calibrated), ``squares_right`` (of the frames of
calibrated scenes; a frame with no board found counts every square wrong),
``squares_right_in_view`` (the same, of the squares the hand or its shadow leaves in view:
the renderer's ``occluded_squares``), ``confident_clear`` (share of clear frames read confidently),
``confident_but_wrong`` (count, all frames), and ``cpu_ms`` per ``read`` (process CPU time,
OpenCV and BLAS on one thread each, as the daemon runs them: median and p90). CPU rather than
wall time because the machine is shared; figures from a loaded machine are still noisy.
``cpu_ms_first_frame`` is the first frame a scene's new reader sees (the full marker search
and the grid refinement: what a frame costs after the camera moved), ``cpu_ms_later_frames``
the frames after it with the camera where it was (another position, the same condition: what
the daemon reads between two moves of the arm); ``--frames 6`` weighs them as a session would.

Targets (issue 14): calibration >= 99 %, squares right >= 99.5 %, confident >= 95 % of clear
frames, confident-but-wrong 0, <= 10 ms per frame on one core.

Each scene draws from its own generator, seeded by (seed, scene number): what one scene draws
does not depend on the scenes before it (a refused calibration no longer skips draws and shifts
every later scene), so two versions of the reader are compared on the same scenes, and a
scene found here can be drawn again alone (``--first N --scenes 1``). ``--kings`` and
``--conditions`` restrict the draw to some king styles or conditions (the weak ones, while
working on them); the targets are for the full mix.

``calibration_failures`` lists the first 10 refused calibrations (scene, scheme, king style
and the refusal's text, which names the squares); ``--all-refusals`` lists every one, to find
the scenes to draw again alone.

Usage: ``python bench/bench_board_robustness.py [--scenes 500] [--frames 2] [--seed N]
[--first N] [--kings stacked,crown-embossed] [--conditions spot_shadow,glare]
[--all-refusals]``.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import time
from collections import defaultdict
from typing import Any

import numpy as np

#: this benchmark's seed (the tests use others; do not tune the reader to it)
SEED = 0xB0A4D14

#: board and piece colours (BGR): light square, dark square, Black's pieces, White's pieces
SCHEMES: dict[str, dict[str, tuple[float, float, float]]] = {
    "beige-green/black-red": {"light_square": (150.0, 200.0, 225.0),
                              "dark_square": (50.0, 105.0, 40.0),
                              "black_piece": (38.0, 38.0, 42.0),
                              "white_piece": (45.0, 50.0, 185.0)},
    "cream-brown/red-white": {"light_square": (165.0, 210.0, 235.0),
                              "dark_square": (45.0, 75.0, 125.0),
                              "black_piece": (45.0, 50.0, 180.0),
                              "white_piece": (220.0, 228.0, 232.0)},
    "buff-green/black-red": {"light_square": (140.0, 190.0, 220.0),
                             "dark_square": (45.0, 100.0, 35.0),
                             "black_piece": (35.0, 35.0, 40.0),
                             "white_piece": (50.0, 45.0, 190.0)},
    "maple-walnut/black-white": {"light_square": (150.0, 200.0, 225.0),
                                 "dark_square": (40.0, 65.0, 100.0),
                                 "black_piece": (30.0, 30.0, 35.0),
                                 "white_piece": (225.0, 230.0, 235.0)},
    "vinyl-green/red-white": {"light_square": (200.0, 225.0, 235.0),
                              "dark_square": (60.0, 120.0, 60.0),
                              "black_piece": (40.0, 40.0, 170.0),
                              "white_piece": (230.0, 235.0, 240.0)},
}
KING_STYLES = ("mark", "crown-gold", "crown-embossed", "stacked")
CONDITIONS = ("plain", "gradient", "spot_shadow", "glare", "white_balance", "blur", "noise",
              "hand")


def calibrate_scene(cfg: Any, render: dict[str, Any], style: str,
                    rng: np.random.Generator) -> Any:
    """The calibration a lab makes for a new scene (reader config ``cfg``, render arguments
    ``render``, king style ``style``): ``board calibrate`` on a start photo, then ``--kings``
    on a photo of ``KINGS_LAYOUT`` unless the kings are a plain mark, both photos in their own
    room light drawn from ``rng``. Raises ``CalibrationError`` as the CLI would refuse them
    (the robustness tests draw their scenes through this too)."""
    from emobot.perception.board import KINGS_LAYOUT, START_PIECES, BoardReader
    from emobot.perception.board_render import render_board_scene

    start = render_board_scene(START_PIECES, rng=rng, **render, **_room(rng)).image
    cal = BoardReader(cfg).calibrate(start)
    if style != "mark":
        kings = render_board_scene(KINGS_LAYOUT, rng=rng, **render, **_room(rng)).image
        cal = BoardReader(cfg.model_copy(update={"calibration": cal})).calibrate_kings(
            kings, KINGS_LAYOUT)
    return cal


def _setup(rng: np.random.Generator, styles: tuple[str, ...] = KING_STYLES,
           ) -> tuple[Any, str, str, int, float]:
    """(BoardLook, scheme name, king style, pose seed, perspective) of one lab's setup, its
    king style one of ``styles``."""
    from emobot.perception.board_render import BoardLook

    scheme = str(rng.choice(list(SCHEMES)))
    style = str(rng.choice(styles))
    colours = SCHEMES[scheme]
    king_mark = (40.0, 175.0, 225.0)
    if style == "crown-embossed":
        # A crown inlaid in a colour between the two sides (visible on both; the renderer draws
        # one mark colour for both sides).
        mid = 0.5 * (np.array(colours["black_piece"]) + np.array(colours["white_piece"]))
        king_mark = tuple(float(v) for v in np.clip(mid, 0, 255))
    shift = tuple(tuple(float(v) for v in rng.uniform(-0.3, 0.3, size=2)) for _ in range(4))
    rotation = tuple(float(v) for v in rng.uniform(-5.0, 5.0, size=4))
    missing = (int(rng.integers(4)),) if rng.random() < 0.2 else ()
    look = BoardLook(**colours, king_mark=king_mark,
                     king_style="stacked" if style == "stacked" else
                     "crown" if style.startswith("crown") else "mark",
                     piece_shadow=bool(rng.random() < 0.6) or style == "stacked",
                     marker_shift_sq=shift, marker_rotation_deg=rotation,  # type: ignore[arg-type]
                     missing_markers=missing)
    return look, scheme, style, int(rng.integers(1 << 31)), float(rng.uniform(0.2, 1.0))


def _room(rng: np.random.Generator) -> dict[str, float]:
    """The room's ordinary light and camera (calibration photos and plain frames)."""
    return {"blur": float(rng.uniform(0.5, 1.2)), "noise": float(rng.uniform(2.0, 5.0)),
            "illumination_gradient": float(rng.uniform(0.05, 0.3))}


def _condition(name: str, rng: np.random.Generator) -> dict[str, Any]:
    kw: dict[str, Any] = _room(rng)
    if name == "gradient":
        kw["illumination_gradient"] = float(rng.uniform(0.4, 0.6))
    elif name == "spot_shadow":
        kw["spot_shadow"] = float(rng.uniform(0.3, 0.5))
    elif name == "glare":
        kw["glare"] = float(rng.uniform(0.5, 0.9))
    elif name == "white_balance":
        kw["white_balance_k"] = float(rng.choice([-1, 1]) * rng.uniform(300, 500))
    elif name == "blur":
        kw["blur"] = float(rng.uniform(1.5, 2.2))
    elif name == "noise":
        kw["noise"] = float(rng.uniform(6.0, 10.0))
    elif name == "hand":
        kw["occluder"] = "hand"
    return kw


class _Tally:
    def __init__(self) -> None:
        self.scenes = self.calibrated = 0
        self.frames = self.squares = self.right = 0
        self.in_view = self.right_in_view = 0
        self.clear = self.clear_confident = self.confident_wrong = 0
        self.cpu_ms: list[float] = []
        self.cpu_ms_first: list[float] = []
        self.cpu_ms_later: list[float] = []

    def result(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "scenes": self.scenes,
            "calibration": round(self.calibrated / max(self.scenes, 1), 4),
            "frames": self.frames,
            "squares_right": round(self.right / max(self.squares, 1), 5),
            "squares_right_in_view": round(self.right_in_view / max(self.in_view, 1), 5),
            "confident_clear": round(self.clear_confident / max(self.clear, 1), 4),
            "confident_but_wrong": self.confident_wrong,
        }
        for key, values in (("cpu_ms", self.cpu_ms), ("cpu_ms_first_frame", self.cpu_ms_first),
                            ("cpu_ms_later_frames", self.cpu_ms_later)):
            if values:
                ordered = sorted(values)
                out[key] = {"median": round(statistics.median(ordered), 2),
                            "p90": round(ordered[math.ceil(0.9 * len(ordered)) - 1], 2)}
        return out


def run(scenes: int = 500, frames: int = 2, seed: int = SEED, *, first: int = 0,
        styles: tuple[str, ...] = KING_STYLES,
        conditions: tuple[str, ...] = CONDITIONS,
        max_failures: int | None = 10) -> dict[str, Any]:
    """The benchmark's result (see the module's docstring); ``max_failures``: how many refused
    calibrations ``calibration_failures`` lists (None: all)."""
    import cv2

    from emobot.perception.board import (
        BoardReader,
        CalibrationError,
    )
    from emobot.perception.board_render import random_position, render_board_scene
    from emobot.threads import one_blas_thread

    cv2.setNumThreads(1)
    blas_one = one_blas_thread()  # one core, as the daemon reads (OpenBLAS threads spin otherwise)
    bad = [k for k in styles if k not in KING_STYLES] + [c for c in conditions
                                                          if c not in CONDITIONS]
    if bad or not styles or not conditions:
        raise ValueError(f"unknown king style or condition {bad} (king styles: "
                         f"{', '.join(KING_STYLES)}; conditions: {', '.join(CONDITIONS)})")
    tallies: dict[str, _Tally] = defaultdict(_Tally)
    failures: list[str] = []
    wrong_examples: list[dict[str, Any]] = []
    t_start = time.perf_counter()
    for n in range(first, first + scenes):
        rng = np.random.default_rng((seed, n))
        look, scheme, style, pose, perspective = _setup(rng, styles)
        condition = conditions[n % len(conditions)]
        keys = ("overall", f"condition:{condition}", f"scheme:{scheme}", f"kings:{style}",
                "markers:one_missing" if look.missing_markers else "markers:all_four")
        for k in keys:
            tallies[k].scenes += 1
        cfg = look.reader_config()
        render = {"config": look, "pose_seed": pose, "perspective": perspective}
        try:
            cal = calibrate_scene(cfg, render, style, rng)
        except CalibrationError as err:
            if max_failures is None or len(failures) < max_failures:
                failures.append(f"scene {n} ({scheme}, {style}): {err}")
            continue
        for k in keys:
            tallies[k].calibrated += 1
        reader = BoardReader(cfg.model_copy(update={"calibration": cal}))
        for frame in range(frames):
            pieces = random_position(rng)
            scene = render_board_scene(pieces, rng=rng, **render, **_condition(condition, rng))
            c0 = time.process_time()
            reading = reader.read(scene.image)
            cpu = (time.process_time() - c0) * 1e3
            right = sum(a == b for a, b in zip(reading.pieces or "", pieces, strict=False))
            hidden = set(scene.occluded_squares())
            right_in_view = sum(a == b for i, (a, b) in enumerate(
                zip(reading.pieces or "", pieces, strict=False)) if i + 1 not in hidden)
            clear = condition != "hand"
            wrong = reading.confident and reading.pieces != pieces
            if wrong and len(wrong_examples) < 5:
                wrong_examples.append({"scene": n, "condition": condition, "scheme": scheme,
                                       "kings": style, "truth": pieces, "read": reading.pieces})
            for k in keys:
                t = tallies[k]
                t.frames += 1
                t.squares += 32
                t.right += right
                t.in_view += 32 - len(hidden)
                t.right_in_view += right_in_view
                t.clear += clear
                t.clear_confident += clear and reading.confident
                t.confident_wrong += wrong
                t.cpu_ms.append(cpu)
                (t.cpu_ms_later if frame else t.cpu_ms_first).append(cpu)
    elapsed = time.perf_counter() - t_start

    def group(prefix: str) -> dict[str, Any]:
        return {k.split(":", 1)[1]: v.result() for k, v in sorted(tallies.items())
                if k.startswith(prefix + ":")}

    return {
        "benchmark": "board_robustness",
        "seed": seed,
        "scenes": scenes,
        "first": first,
        "king_styles": list(styles),
        "conditions": list(conditions),
        "frames_per_scene": frames,
        "opencv": cv2.__version__,
        "blas_threads": 1 if blas_one else "as the environment sets",
        "python": platform.python_version(),
        "overall": tallies["overall"].result(),
        "per_condition": group("condition"),
        "per_scheme": group("scheme"),
        "per_king_style": group("kings"),
        "per_markers": group("markers"),
        "calibration_failures": failures,
        "confident_but_wrong_examples": wrong_examples,
        "targets": {"calibration": 0.99, "squares_right": 0.995, "confident_clear": 0.95,
                    "confident_but_wrong": 0, "cpu_ms_median": 10.0},
        "wall_s": round(elapsed, 1),
    }


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", type=int, default=500)
    ap.add_argument("--frames", type=int, default=2, help="frames read per scene")
    ap.add_argument("--seed", type=int, default=SEED)
    ap.add_argument("--first", type=int, default=0, help="number of the first scene")
    ap.add_argument("--kings", default=",".join(KING_STYLES),
                    help="king styles to draw from, comma-separated")
    ap.add_argument("--conditions", default=",".join(CONDITIONS),
                    help="conditions to cycle through, comma-separated")
    ap.add_argument("--all-refusals", action="store_true",
                    help="list every refused calibration (default: the first 10)")
    args = ap.parse_args()
    if args.scenes < 1 or args.frames < 1 or args.first < 0:
        ap.error("--scenes and --frames must be at least 1, --first at least 0")
    try:
        result = run(args.scenes, args.frames, args.seed, first=args.first,
                     styles=tuple(x for x in args.kings.split(",") if x),
                     conditions=tuple(x for x in args.conditions.split(",") if x),
                     max_failures=None if args.all_refusals else 10)
    except ValueError as err:
        ap.error(str(err))
    print(json.dumps(result))
