"""Board squares to gripper poses, and the workspace box that every target must lie in.

Board frame (what a lab calibrates): the origin is the **outer corner of the board next to
square 4** — the corner of the row holding squares 1-4 — the x axis runs along that row and the
y axis along the files, towards square 29, in the plane of the board. Squares are numbered in
standard checkers notation (1-32, four per row): row ``r = (s-1)//4`` and column
``c = 2·((s-1)%4) + (1 if r is even else 0)`` counted from the origin corner, so square 29
lies on column 0 of the last row. The board frame is placed in Baxter's ``base`` frame by
``origin_m`` (x, y, z of that corner on the board surface) and ``yaw_deg`` (rotation of the
board x axis about the base z axis); square centres are at ``((c+½)·s, (r+½)·s)``.

Heights are measured from the board surface: ``approach_height_m`` is where the gripper hovers
before descending and after lifting; ``grasp_height_m`` is where its fingertips close on a piece.
The gripper orientation (a quaternion, x y z w, base frame) is the same for every target; the
default points the gripper straight down.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from emobot.checkers.squares import square_cell
from emobot.events import ArmStep

_Metres = Annotated[float, Field(ge=-10, le=10)]  # Baxter reaches ~1.2 m; 10 m is a typo
Vec3 = tuple[_Metres, _Metres, _Metres]
Quat = tuple[float, float, float, float]


class BoardCalibration(BaseModel):
    """Where the board, the bin and the gripper's working heights are (see the module doc)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    origin_m: Vec3 = Field(default=(0.55, 0.20, -0.10), description="board corner, base frame")
    yaw_deg: float = Field(default=-90.0, ge=-360, le=360)
    square_size_m: float = Field(default=0.05, gt=0.01, le=0.1)
    approach_height_m: float = Field(default=0.10, gt=0, le=0.5)
    grasp_height_m: float = Field(default=0.01, ge=0, le=0.2)
    bin_m: Vec3 = Field(
        default=(0.60, 0.45, 0.05), description="drop point above the bin, base frame"
    )
    orientation_xyzw: Quat = Field(
        default=(0.0, 1.0, 0.0, 0.0), description="gripper pointing down"
    )

    @model_validator(mode="after")
    def _check(self) -> BoardCalibration:
        if self.grasp_height_m >= self.approach_height_m:
            raise ValueError("grasp_height_m must be below approach_height_m")
        norm = math.sqrt(sum(q * q for q in self.orientation_xyzw))
        if not 0.99 < norm < 1.01:
            raise ValueError(f"orientation_xyzw must be a unit quaternion (norm {norm:.3f})")
        return self


class WorkspaceBox(BaseModel):
    """The axis-aligned box (base frame, metres) that no gripper target may leave."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    min_m: Vec3 = (0.30, -0.30, -0.20)
    max_m: Vec3 = (0.95, 0.70, 0.40)

    @model_validator(mode="after")
    def _check(self) -> WorkspaceBox:
        if any(lo >= hi for lo, hi in zip(self.min_m, self.max_m, strict=True)):
            raise ValueError(
                f"workspace min_m {self.min_m} must be below max_m {self.max_m} on every axis"
            )
        return self

    def contains(self, p: Vec3) -> bool:
        return all(lo <= v <= hi for v, lo, hi in zip(p, self.min_m, self.max_m, strict=True))


class OutsideWorkspace(ValueError):
    """A planned target lies outside the configured workspace box."""


def square_rc(square: int) -> tuple[int, int]:
    """(row, column) of a playable square 1..32 in the board frame
    (:func:`emobot.checkers.squares.square_cell`, the one square geometry)."""
    return square_cell(square)


def board_to_base(calib: BoardCalibration, bx: float, by: float, height: float) -> Vec3:
    """A point of the board frame (``height`` above the surface) in the base frame."""
    yaw = math.radians(calib.yaw_deg)
    c, s = math.cos(yaw), math.sin(yaw)
    ox, oy, oz = calib.origin_m
    return (ox + c * bx - s * by, oy + s * bx + c * by, oz + height)


def square_position(calib: BoardCalibration, square: int, height: float) -> Vec3:
    """Centre of ``square`` at ``height`` above the board, base frame."""
    row, col = square_rc(square)
    size = calib.square_size_m
    return board_to_base(calib, (col + 0.5) * size, (row + 0.5) * size, height)


@dataclass(frozen=True)
class Waypoint:
    """One target of a step: a pose to move to, or a gripper action at the current pose."""

    phase: Literal["approach", "descend", "grip", "release", "lift", "bin"]
    position: Vec3 | None = None  # None for gripper actions

    @property
    def is_motion(self) -> bool:
        return self.position is not None


def plan_step(calib: BoardCalibration, step: ArmStep) -> list[Waypoint]:
    """The waypoints of one pick or place.

    On a square: approach above it, descend, grip (pick) or release (place), lift. Into the
    bin (``bin=True``): move to the drop point and release — pieces are dropped, never placed.
    """
    if step.bin:
        if step.action == "pick":
            raise ValueError("cannot pick from the bin")
        return [Waypoint("bin", calib.bin_m), Waypoint("release")]
    if step.square is None:
        raise ValueError(f"{step.action} step names neither a square nor the bin")
    above = square_position(calib, step.square, calib.approach_height_m)
    at = square_position(calib, step.square, calib.grasp_height_m)
    hand = Waypoint("grip") if step.action == "pick" else Waypoint("release")
    return [Waypoint("approach", above), Waypoint("descend", at), hand, Waypoint("lift", above)]


def plan_move(
    calib: BoardCalibration, workspace: WorkspaceBox, steps: tuple[ArmStep, ...] | list[ArmStep]
) -> list[list[Waypoint]]:
    """Waypoints for every step, refusing the whole plan before any motion if one is unsafe.

    Raises:
        OutsideWorkspace: a target (naming its step and phase) lies outside ``workspace``.
        ValueError: a step is malformed (pick from the bin, no square).
    """
    plan = [plan_step(calib, s) for s in steps]
    for i, waypoints in enumerate(plan):
        for wp in waypoints:
            if wp.position is not None and not workspace.contains(wp.position):
                x, y, z = wp.position
                raise OutsideWorkspace(
                    f"step {i} ({steps[i].action} {'bin' if steps[i].bin else steps[i].square}) "
                    f"{wp.phase} target ({x:.3f}, {y:.3f}, {z:.3f}) m is outside the workspace box "
                    f"{workspace.min_m}..{workspace.max_m}"
                )
    return plan
