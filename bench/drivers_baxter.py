"""Faces never starve arm motion (issue 13's acceptance bench); prints one JSON line.

Everything runs against the *stalling* fake rosbridge server (``FakeRosbridge``: ≈ 0.25 s per MB
of text frame plus 0.015 s per MB of parsing, during which no frame of any client is handled, as
measured on the real rosbridge_server 0.11), with :class:`drivers.baxter.driver.BaxterDriver`
streaming joint commands at 50 Hz.

``step_machine_game`` (the acceptance): one game through the **real step machine** — the
runtime (``emobot.runtime.App``, real clock) with ``plugins/session``, ``plugins/policy``
(random: a face at every decision) and ``plugins/game`` (the engine picks the robot's moves,
sends ``ArmMove``, applies them on the arm's ``ArmStatus``), the Baxter driver as configured in
``[drivers.baxter]``, and a scripted participant (:class:`_BenchUser`: starts the session, plays
a random legal move per user turn, reported as the ``BoardObserved`` the board reader would
publish). Printed: ``max_command_gap_ms``, the longest gap between two joint commands reaching
the robot while one trajectory point streams (acceptance ≤ 100 ms; Baxter drops a trajectory
after 200 ms; gripper phases, where the driver sends no joint command on purpose, are not gaps);
``face_before_move``: for every robot move, the display showed that decision's face before the
move's first joint command; ``faces_during_motion`` (0); decisions, moves, faces.

``scripted``: a game's worth of scripted decisions (``ShowFace`` then ``ArmMove``, a second
``ShowFace`` in the middle of every other move) — the stress case of a face change while the
arm streams. ``binary_faces``: the same with binary face frames (no UTF-8 validation stall).
``baseline_face_mid_move_unsequenced``: the mid-move faces published at once as one text frame,
as the driver did before — the gap the bench must catch.

The machine is shared: wall-clock figures are noisy.

Usage: ``python bench/drivers_baxter.py [--decisions 12] [--plies 24]``
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import random
import statistics
import time
from typing import Any, ClassVar

import numpy as np

from drivers.baxter.driver import BaxterConfig, BaxterDriver
from drivers.ros import protocol
from emobot.bus import Bus
from emobot.checkers import Position
from emobot.clock import RealClock
from emobot.display import render_face
from emobot.events import (
    ArmMove,
    ArmStatus,
    ArmStep,
    BoardObserved,
    Event,
    Fault,
    GameStatus,
    SessionControl,
    SessionEnded,
    ShowFace,
    ShownFace,
    StepStarted,
)
from emobot.log import configure
from emobot.plugin import Component, Context, PluginConfig, register, unregister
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


# ------------------------------------------------------------------ the real step machine


class _BenchUser(Component):
    """The participant and the board reader of one game, scripted for this bench.

    Starts the session (``SessionControl(set_subject)``, as the operator would), and on every
    user turn of a ``GameStatus`` plays a random legal move (seeded) after ``think_s`` of real
    time, reported as the stable ``BoardObserved`` that ``plugins/board_state`` would publish.
    Everything else — session, policy, game control, the Baxter driver — is the real code.
    """

    Config = PluginConfig
    consumes: ClassVar = (GameStatus,)
    emits: ClassVar = (SessionControl, BoardObserved)
    role = "sensor"
    think_s: ClassVar[float] = 0.3

    def __init__(self, config: PluginConfig, ctx: Context) -> None:
        super().__init__(config, ctx)
        self.rng = random.Random(13)
        self._played = -1

    async def run(self) -> None:
        await self.ctx.clock.sleep(0.5)
        self.ctx.emit(SessionControl, action="set_subject", subject="B01")
        await asyncio.Event().wait()

    async def handle(self, event: Event) -> None:
        if not isinstance(event, GameStatus) or event.over or event.turn != "user":
            return
        if event.ply == self._played:
            return
        self._played = event.ply
        pos = Position.from_fen(event.fen)
        moves = pos.legal_moves()
        if not moves:
            return
        await self.ctx.clock.sleep(self.think_s)
        after = pos.apply(self.rng.choice(moves))
        self.ctx.emit(BoardObserved, pieces=after.pieces(), confidence=(0.99,) * 32, method="sim")


_CONFIG = """
seed = 13
[clock]
mode = "real"
[recording]
enabled = false
[runtime]
exit_when_drivers_done = false
[drivers.baxter]
url = "{url}"
speed_ratio = 1.0
[drivers.bench_user]
plugin = "bench_user"
[session]
games_per_session = 1
first_move = "user"
between_games_s = 0
[policy]
policy = "random"
[game]
max_plies = {plies}
max_think_s = 0.2
# the Baxter driver cannot pick a spare man from the bin: the operator stacks crowned men
crown_mode = "operator"
"""


async def _step_machine(plies: int, clock: Any) -> dict[str, Any]:
    """One game through the real step machine, the Baxter driver and the stalling fake."""
    from emobot.config import parse
    from emobot.runtime import App

    robot = SimulatedBaxter(max_joint_speed_rad_s=3.0)
    log = robot.joint_command_log
    seen: list[tuple[float, Event]] = []
    register("emobot.drivers", "bench_user", _BenchUser)
    try:
        async with FakeRosbridge(robot=robot) as fake:
            loaded = parse(_CONFIG.format(url=fake.url, plies=plies), file="bench.toml", environ={})
            app = App(loaded, clock, record=False)
            app.bus.tap(lambda e: seen.append((time.monotonic(), e)),
                        (ShowFace, ArmMove, ArmStatus, ShownFace, GameStatus, SessionEnded,
                         StepStarted, Fault), name="bench")
            task = asyncio.ensure_future(app.run())
            deadline = time.monotonic() + 20 * plies
            while not any(isinstance(e, SessionEnded) for _, e in seen):
                if task.done() or time.monotonic() > deadline:
                    break
                if any(isinstance(e, Fault) and e.code == "arm_failed" for _, e in seen):
                    break
                await asyncio.sleep(0.05)
            app.request_stop("bench done")
            await task
            stalls = [st for _, st in fake.stalls]
    finally:
        unregister("emobot.drivers", "bench_user")
        # the fake's publishers outlive a disconnect by 10 s (unregister_timeout): end them here
        rest = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
        for t in rest:
            t.cancel()
        await asyncio.gather(*rest, return_exceptions=True)
    return _step_machine_figures(seen, list(log), robot, stalls)


def _step_machine_figures(seen: list[tuple[float, Event]], log: list[tuple[float, Any]],
                          robot: SimulatedBaxter, stalls: list[float]) -> dict[str, Any]:
    received = [t for t, _ in log]
    targets = [c for _, c in log]
    rendered: dict[tuple[str, str], np.ndarray] = {}
    moves = [(t, e) for t, e in seen if isinstance(e, ArmMove)]
    done = {e.cause_id: t for t, e in seen if isinstance(e, ArmStatus) and e.step_index == -1}
    decisions = sum(isinstance(e, StepStarted) for _, e in seen)
    checks: list[bool] = []
    windows: list[tuple[float, float]] = []  # (first joint command, done) of each move
    for t_move, move in moves:
        faces = [e for t, e in seen if isinstance(e, ShowFace) and t <= t_move]
        end = done.get(move.event_id, float("inf"))
        first = next((t for t in received if t_move <= t <= end), None)
        if first is not None:
            windows.append((first, end))
        if not faces or first is None:
            continue
        want = faces[-1]
        key = (want.face, want.message)
        if key not in rendered:
            rendered[key] = render_face(want.face, want.message)
        shown = [img for t, img in robot.display_images if t < first]
        checks.append(bool(shown) and np.array_equal(shown[-1], rendered[key]))
    during = sum(1 for t, _ in robot.display_images if any(lo < t < hi for lo, hi in windows))
    # gaps while one trajectory point streams (consecutive commands with the same target) inside
    # a move: between moves (the user's turn) and between points (the gripper works) the arm
    # holds still on purpose
    gaps = [received[k + 1] - received[k] for k in range(len(received) - 1)
            if targets[k] == targets[k + 1]
            and any(lo <= received[k] and received[k + 1] <= hi for lo, hi in windows)]
    return {
        "decisions": decisions,
        "moves": len(moves),
        "moves_ok": sum(1 for _, e in seen if isinstance(e, ArmStatus) and e.step_index == -1
                        and e.ok),
        "show_face_commands": sum(isinstance(e, ShowFace) for _, e in seen),
        "faces_shown": len(robot.display_images),
        "joint_commands": len(received),
        "max_command_gap_ms": round(max(gaps) * 1e3, 1) if gaps else None,
        "face_before_move": bool(checks) and all(checks),
        "moves_checked": len(checks),
        "faces_during_motion": during,
        "max_server_stall_ms": round(max(stalls) * 1e3, 1) if stalls else 0.0,
        "session_ended": any(isinstance(e, SessionEnded) for _, e in seen),
        "arm_faults": sorted({e.code for _, e in seen if isinstance(e, Fault)
                              and e.code.startswith("arm")}),
    }


def run(decisions: int = 12, plies: int = 24) -> dict[str, Any]:
    """Run the bench; returns the JSON-able result."""
    from emobot.clock import run as run_on_clock

    game = run_on_clock(lambda clock: _step_machine(plies, clock), "real")
    text = asyncio.run(_game(decisions, binary=False))
    binary = asyncio.run(_game(max(4, decisions // 3), binary=True))
    naive = asyncio.run(_game(4, binary=False, naive=True))
    return {
        "bench": "drivers_baxter",
        "step_machine_game": game,
        "accept_step_machine": game["max_command_gap_ms"] is not None
        and game["max_command_gap_ms"] <= 100.0 and game["face_before_move"],
        "scripted": text,
        "accept_gap_le_100ms_scripted": text["max_command_gap_ms"] is not None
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
    parser.add_argument("--decisions", type=int, default=12, help="scripted decisions")
    parser.add_argument("--plies", type=int, default=24,
                        help="the step-machine game is adjudicated after this many plies")
    args = parser.parse_args()
    configure("console", level="warning")  # logs to stderr: stdout is the JSON
    print(json.dumps(run(args.decisions, args.plies)))


if __name__ == "__main__":
    main()
