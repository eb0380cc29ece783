"""Board squares to poses, and the workspace box."""

from __future__ import annotations

import math

import pytest
from pydantic import ValidationError

from drivers.baxter.planning import (
    BoardCalibration,
    OutsideWorkspace,
    WorkspaceBox,
    plan_move,
    plan_step,
    square_position,
    square_rc,
)
from emobot.events import ArmStep


def test_square_numbering_follows_standard_notation() -> None:
    """Squares 1-4 share row 0 on odd columns; 29 sits in the corner column of row 7."""
    assert [square_rc(s) for s in (1, 4, 5, 8, 29, 32)] == [
        (0, 1),
        (0, 7),
        (1, 0),
        (1, 6),
        (7, 0),
        (7, 6),
    ]
    cols = {square_rc(s) for s in range(1, 33)}
    assert len(cols) == 32 and all((r + c) % 2 == 1 for r, c in cols)  # only dark squares
    with pytest.raises(ValueError):
        square_rc(33)


def test_positions_follow_origin_yaw_and_square_size() -> None:
    """With yaw 0 the board axes are base x/y; 90° rotates them; heights add to origin z."""
    calib = BoardCalibration(origin_m=(0.5, 0.0, -0.1), yaw_deg=0.0, square_size_m=0.05)
    assert square_position(calib, 1, 0.0) == pytest.approx((0.5 + 1.5 * 0.05, 0.025, -0.1))
    turned = BoardCalibration(origin_m=(0.5, 0.0, -0.1), yaw_deg=90.0, square_size_m=0.05)
    x, y, z = square_position(turned, 1, 0.02)
    assert (x, y, z) == pytest.approx((0.5 - 0.025, 1.5 * 0.05, -0.08))
    # neighbouring squares on a diagonal are one diagonal apart
    a, b = square_position(calib, 1, 0), square_position(calib, 6, 0)
    assert math.dist(a, b) == pytest.approx(0.05 * math.sqrt(2))


def test_pick_place_and_bin_waypoints() -> None:
    """A pick descends, grips and lifts; a bin drop goes to the bin and releases."""
    calib = BoardCalibration()
    pick = plan_step(calib, ArmStep(action="pick", square=11))
    assert [w.phase for w in pick] == ["approach", "descend", "grip", "lift"]
    assert pick[0].position is not None and pick[1].position is not None
    assert pick[0].position[2] - pick[1].position[2] == pytest.approx(
        calib.approach_height_m - calib.grasp_height_m
    )
    drop = plan_step(calib, ArmStep(action="place", bin=True))
    assert [(w.phase, w.position) for w in drop] == [("bin", calib.bin_m), ("release", None)]
    with pytest.raises(ValueError, match="bin"):
        plan_step(calib, ArmStep(action="pick", bin=True))


def test_default_calibration_fits_the_default_workspace() -> None:
    """Every square and the bin of the default calibration are inside the default box."""
    steps = [ArmStep(action="pick", square=s) for s in range(1, 33)] + [
        ArmStep(action="place", bin=True)
    ]
    assert len(plan_move(BoardCalibration(), WorkspaceBox(), steps)) == 33


def test_targets_outside_the_box_are_refused_with_the_step_named() -> None:
    """The error names the step, the phase and the offending point."""
    box = WorkspaceBox(min_m=(0.3, -0.3, -0.2), max_m=(0.8, 0.7, 0.4))
    steps = [ArmStep(action="pick", square=1), ArmStep(action="place", square=32)]
    with pytest.raises(OutsideWorkspace, match=r"step 1 \(place 32\) approach target"):
        plan_move(BoardCalibration(), box, steps)


def test_calibration_is_validated() -> None:
    """Grasp above approach, or a non-unit quaternion, is a config error."""
    with pytest.raises(ValidationError, match="grasp_height_m"):
        BoardCalibration(grasp_height_m=0.2, approach_height_m=0.1)
    with pytest.raises(ValidationError, match="unit quaternion"):
        BoardCalibration(orientation_xyzw=(0, 0, 0, 2))
    with pytest.raises(ValidationError, match="below max_m"):
        WorkspaceBox(min_m=(1, 0, 0), max_m=(0, 1, 1))
