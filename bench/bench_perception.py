"""Perception figures in one JSON object: face pipeline, board reader, SCR counting.

Runs the three perception benches (``bench/perception_face.py``, ``perception_board.py``,
``perception_scr.py``) in this process, one after the other. Baselines measured here (issue 4):
fer-style full-frame Haar ≈ 11–12 fps; ArUco + warp + classify ≈ 7 ms. Targets: ≥ 60 fps with
ROI tracking; ≤ 10 ms per board frame.
"""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, HERE / f"{name}.py")
    module = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
    assert spec and spec.loader
    spec.loader.exec_module(module)
    return module


def main() -> None:
    out = {}
    for part in ("perception_face", "perception_board", "perception_scr"):
        try:
            out[part.removeprefix("perception_")] = _load(part).run()
        except Exception as err:  # one missing model must not hide the other figures
            out[part.removeprefix("perception_")] = {"error": repr(err)}
    out["baselines"] = {"full_frame_haar_fps": "11-12", "board_aruco_ms": 7}
    out["targets"] = {"tracking_fps": 60, "board_ms_per_frame": 10}
    json.dump(out, sys.stdout, indent=2)
    print()


if __name__ == "__main__":
    main()
