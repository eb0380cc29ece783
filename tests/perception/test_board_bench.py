"""The board robustness bench's scene draws: each scene from its own generator, filters checked.

Two versions of the reader are only comparable on the bench if they read the same scenes: a
scene must not depend on what the scenes before it drew (a refused calibration skips that
scene's frames). Runs a handful of scenes with this test's own seed, not the bench's.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

SEED = 0x7E57B14
BENCH = Path(__file__).resolve().parents[2] / "bench" / "bench_board_robustness.py"


def _counts(result: dict[str, Any]) -> tuple[int, int, int, int]:
    o = result["overall"]
    return (o["scenes"], o["frames"], round(o["squares_right"] * 32 * o["frames"]),
            o["confident_but_wrong"])


def test_each_scene_is_drawn_alike_alone_and_among_others(robustness_bench: ModuleType) -> None:
    bench = robustness_bench
    together = bench.run(3, 1, SEED)
    alone = [bench.run(1, 1, SEED, first=n) for n in range(3)]
    assert _counts(together) == tuple(sum(c) for c in zip(*map(_counts, alone), strict=True))
    # The same scene drawn again reads the same.
    assert _counts(bench.run(1, 1, SEED, first=2)) == _counts(alone[2])
    assert alone[0]["first"] == 0 and alone[2]["first"] == 2


def test_filters_restrict_the_draw(robustness_bench: ModuleType) -> None:
    bench = robustness_bench
    out = bench.run(2, 1, SEED, styles=("stacked",), conditions=("glare",))
    assert set(out["per_king_style"]) == {"stacked"}
    assert set(out["per_condition"]) == {"glare"}
    with pytest.raises(ValueError, match="'crowned'"):
        bench.run(1, 1, SEED, styles=("crowned",))


def test_every_refused_calibration_can_be_listed(robustness_bench: ModuleType) -> None:
    # Scenes 86-89 of this seed with stacked kings: 86 and 89 have their kings photos refused
    # (one king each not read back confidently), 87 and 88 calibrate (since a look beyond
    # the king keeps confidence further, _LOOK_KING_BEYOND, scene 11 calibrates, and 21 is
    # the only refusal of 0-39; with the strips anchored, look_anchored, 9 calibrated).
    bench = robustness_bench
    listed = bench.run(4, 1, SEED, first=86, styles=("stacked",),
                       max_failures=None)["calibration_failures"]
    assert [f.split(" ")[1] for f in listed] == ["86", "89"]
    assert all("not read back confidently" in f for f in listed)
    assert len(bench.run(4, 1, SEED, first=86, styles=("stacked",),
                         max_failures=1)["calibration_failures"]) == 1


@pytest.mark.parametrize("args", [["--kings", "crowned"], ["--conditions", "fog"],
                                  ["--scenes", "0"]])
def test_bad_bench_arguments_exit_2_without_a_traceback(args: list[str]) -> None:
    proc = subprocess.run([sys.executable, str(BENCH), *args], capture_output=True, text=True,
                          timeout=120, check=False)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and "error:" in proc.stderr
