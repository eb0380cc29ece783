"""Perception figures in one JSON object: face pipeline, board reader, SCR counting.

Runs the three perception benches (``bench/perception_face.py``, ``perception_board.py``,
``perception_scr.py``) in this process, one after the other. Baselines measured here (issue 4):
fer-style full-frame Haar ≈ 11–12 fps; ArUco + warp + classify ≈ 7 ms. Targets: ≥ 60 fps with
ROI tracking; ≤ 10 ms per board frame.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _combine import run_parts


def main() -> None:
    out = run_parts(["perception_face", "perception_board", "perception_scr"], "perception_")
    out["baselines"] = {"full_frame_haar_fps": "11-12", "board_aruco_ms": 7}
    out["targets"] = {"tracking_fps": 60, "board_ms_per_frame": 10}
    json.dump(out, sys.stdout, indent=2)
    print()


if __name__ == "__main__":
    main()
