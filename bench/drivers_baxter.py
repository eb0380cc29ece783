"""Faces never starve arm motion (issue 13's acceptance bench); prints one JSON line.

A game's worth of decisions runs through :class:`drivers.baxter.driver.BaxterDriver` against
the *stalling* fake rosbridge server (``FakeRosbridge``: ≈ 0.25 s per MB of text frame plus
0.015 s per MB of parsing, during which no frame of any client is handled, as measured on the
real rosbridge_server 0.11). At every decision the step machine's commands arrive the way the
session and game control send them: ``ShowFace`` (a new face, 1024×600, ≈ 2.5 MB of JSON) and
right after it the robot's ``ArmMove``; the driver streams joint commands at 50 Hz. A second
``ShowFace`` lands in the middle of every other move (a face change while the arm streams) to
show that it waits for the motion to end.

Printed (one JSON line):

* ``max_command_gap_ms``: the longest gap between two joint commands *reaching the robot*
  while one trajectory point streams (acceptance: ≤ 100 ms; Baxter drops a trajectory after
  200 ms). Gripper phases, where the driver deliberately sends no joint command, are not gaps;
* ``face_before_move``: for every decision, its face reached the display before the first
  joint command of its move (acceptance: true);
* ``faces_during_motion``: faces that reached the display while a move was streaming (0);
* the per-face server stall, the face's JSON size, publish → display latency, moves ok;
* ``binary_faces``: the same game with binary face frames (no UTF-8 validation stall);
* ``baseline_face_mid_move_unsequenced``: the mid-move faces published at once as one text
  frame, as the driver did before this bench existed — the gap the bench must catch.

The scripted decisions stand in for plugins/session + plugins/game (the commands and their
order are theirs; wiring the whole simulated world to a fake robot is out of scope here).
The machine is shared: wall-clock figures are noisy.

Usage: ``python bench/drivers_baxter.py [--decisions 12]``
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import statistics
from typing import Any

from drivers.baxter.driver import BaxterConfig, BaxterDriver
from drivers.ros import protocol
from emobot.bus import Bus
from emobot.clock import RealClock
from emobot.display import render_face
from emobot.events import ArmMove, ArmStatus, ArmStep, ShowFace, ShownFace
from emobot.log import configure
from emobot.plugin import Context
from emobot.testing.fake_rosbridge import FakeRosbridge, SimulatedBaxter

FACES = ("happy", "angry", "neutral")
#: plausible robot moves (squares of the robot's side), simple ones and a capture
MOVES = (
    ((11, 15), ()),
    ((10, 14), ()),
    ((15, 22), (18,)),
    ((9, 13), ()),
    ((12, 16), ()),
    ((14, 18), ()),
)


def _move(i: int) -> ArmMove:
    path, captures = MOVES[i % len(MOVES)]
    steps = [ArmStep(action="pick", square=path[0]), ArmStep(action="place", square=path[-1])]
    for sq in captures:
        steps += [ArmStep(action="pick", square=sq), ArmStep(action="place", bin=True)]
    sep = "x" if captures else "-"
    return ArmMove(
        t_ns=0,
        source="bench",
        event_id=f"bench#m{i}",
        game_id=0,
        move=f"{path[0]}{sep}{path[-1]}",
        path=path,
        captures=captures,
        steps=tuple(steps),
    )


async def _game(decisions: int, *, binary: bool, naive: bool = False) -> dict[str, Any]:
    loop = asyncio.get_running_loop()
    robot = SimulatedBaxter(max_joint_speed_rad_s=3.0)
    log = robot.joint_command_log  # (arrival time at the robot, targets) per joint command
    async with FakeRosbridge(robot=robot) as fake:
        bus = Bus()
        ctx = Context(bus=bus, clock=RealClock(), name="baxter", source="drivers.baxter")
        cfg = BaxterConfig.model_validate(
            {"url": fake.url, "speed_ratio": 1.0, "face_binary": binary}
        )
        driver = BaxterDriver(cfg, ctx)
        sub = bus.subscribe((ArmStatus, ShownFace), maxsize=100_000)
        run = loop.create_task(driver.run())
        while not driver.state or not driver.state.enabled:
            await asyncio.sleep(0.01)
        windows: list[tuple[float, float]] = []  # (first, last) joint command of each move
        face_first: list[bool] = []
        latencies: list[float] = []
        ok = 0
        for i in range(decisions):
            shown_before = len(robot.display_images)
            face = FACES[i % len(FACES)]
            sent = loop.time()
            await driver.handle(
                ShowFace(t_ns=0, source="bench", event_id=f"bench#f{i}", face=face,
                         message=f"decision {i}")
            )
            n0 = len(log)
            await driver.handle(_move(i))
            extra = i % 2 == 1
            async for ev in sub:
                if (
                    extra
                    and isinstance(ev, ArmStatus)
                    and ev.phase == "approach"
                    and ev.cause_id == f"bench#m{i}"
                ):
                    extra = False  # a face change in the middle of the move
                    if naive:  # what the driver did before: publish at once, one text frame
                        image = render_face(FACES[(i + 1) % len(FACES)], "mid-move")
                        await driver.client.publish("/robot/xdisplay", protocol.image_msg(image))
                        continue
                    await driver.handle(
                        ShowFace(t_ns=0, source="bench", event_id=f"bench#x{i}",
                                 face=FACES[(i + 1) % len(FACES)], message="mid-move")
                    )
                if isinstance(ev, ArmStatus) and ev.step_index == -1:
                    ok += ev.ok
                    break
            first = log[n0][0] if len(log) > n0 else float("inf")
            latencies.append(robot.display_images[shown_before][0] - sent)
            windows.append((first, log[-1][0] if len(log) > n0 else first))
            face_first.append(robot.display_images[shown_before][0] < first)
            # let a deferred mid-move face go out before the next decision
            while len(robot.display_images) < shown_before + (2 if i % 2 == 1 else 1):
                await asyncio.sleep(0.01)
        run.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await run
        # gaps while one trajectory point streams (consecutive commands with the same target);
        # between points the gripper works and the arm holds still on purpose
        received = [t for t, _ in log]
        targets = [c for _, c in log]
        gaps = [
            received[k + 1] - received[k]
            for k in range(len(received) - 1)
            if targets[k] == targets[k + 1]
        ]
        during = sum(
            1 for t, _ in robot.display_images if any(lo < t < hi for lo, hi in windows)
        )
        stalls = [s for _, s in fake.stalls]
    return {
        "decisions": decisions,
        "moves_ok": ok,
        "joint_commands": len(received),
        "max_command_gap_ms": round(max(gaps) * 1e3, 1) if gaps else None,
        "p99_command_gap_ms": round(sorted(gaps)[int(0.99 * (len(gaps) - 1))] * 1e3, 1)
        if gaps
        else None,
        "face_before_move": all(face_first),
        "faces_shown": len(robot.display_images),
        "faces_during_motion": during,
        "max_server_stall_ms": round(max(stalls) * 1e3, 1) if stalls else 0.0,
        "face_json_mb": round(
            len(protocol.encode(protocol.publish("/robot/xdisplay", protocol.image_msg(
                render_face("happy", "decision 0"))))) / 1e6, 2
        ),
        "face_publish_to_display_ms_p50": round(statistics.median(latencies) * 1e3, 1),
    }


def run(decisions: int = 12) -> dict[str, Any]:
    """Run the bench; returns the JSON-able result."""
    text = asyncio.run(_game(decisions, binary=False))
    binary = asyncio.run(_game(max(4, decisions // 3), binary=True))
    naive = asyncio.run(_game(4, binary=False, naive=True))
    return {
        "bench": "drivers_baxter",
        **text,
        "accept_gap_le_100ms": text["max_command_gap_ms"] is not None
        and text["max_command_gap_ms"] <= 100.0,
        "binary_faces": {
            k: binary[k]
            for k in (
                "decisions",
                "moves_ok",
                "max_command_gap_ms",
                "face_before_move",
                "max_server_stall_ms",
                "face_publish_to_display_ms_p50",
            )
        },
        "baseline_face_mid_move_unsequenced": {
            k: naive[k] for k in ("decisions", "moves_ok", "max_command_gap_ms")
        },
        "note": "stalling fake rosbridge on loopback, shared 2-core machine: wall-clock noisy",
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--decisions", type=int, default=12)
    args = parser.parse_args()
    configure("console", level="warning")  # logs to stderr: stdout is the JSON
    print(json.dumps(run(args.decisions)))


if __name__ == "__main__":
    main()
