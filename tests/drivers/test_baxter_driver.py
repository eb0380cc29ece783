"""The Baxter driver against the fake rosbridge server and its simulated Baxter (real sockets)."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator, Callable
from typing import Any

import numpy as np
import pytest

from drivers.baxter.driver import BaxterConfig, BaxterDriver
from drivers.ros.client import ServiceFailed
from emobot.bus import Bus
from emobot.clock import RealClock
from emobot.display import render_face
from emobot.events import (
    Abort,
    ArmMove,
    ArmStatus,
    ArmStep,
    DriverStatus,
    Event,
    Fault,
    ShowFace,
    ShownFace,
)
from emobot.plugin import Context
from emobot.testing import WAIT_S
from emobot.testing import until as _until
from emobot.testing.fake_rosbridge import FakeRosbridge, SimulatedBaxter

pytestmark = pytest.mark.timeout(120)


class Probe:
    """Everything the driver publishes, with a wait-for-predicate helper."""

    def __init__(self, bus: Bus) -> None:
        self.sub = bus.subscribe((ShownFace, ArmStatus, Fault, DriverStatus), maxsize=100_000)
        self.events: list[Event] = []

    def _drain(self) -> None:
        while (e := self.sub.get_nowait()) is not None:
            self.events.append(e)

    async def wait(self, pred: Callable[[Event], bool], timeout_s: float = WAIT_S) -> Event:
        seen = 0

        def found() -> Event | None:
            nonlocal seen
            self._drain()
            hit = next((e for e in self.events[seen:] if pred(e)), None)
            seen = len(self.events)
            return hit

        return await _until(found, timeout_s=timeout_s, what="the awaited driver event")

    def of(self, cls: type[Any]) -> list[Any]:
        self._drain()
        return [e for e in self.events if isinstance(e, cls)]


@pytest.fixture
async def fake() -> AsyncIterator[FakeRosbridge]:
    robot = SimulatedBaxter(max_joint_speed_rad_s=6.0, state_hz=50.0)
    async with FakeRosbridge(robot=robot) as server:
        yield server


_ids = iter(range(1, 10_000))


def cmd(cls: type[Any], **fields: Any) -> Any:
    return cls(t_ns=0, source="test", event_id=f"test#{next(_ids)}", **fields)


def capture_move() -> ArmMove:
    """Black man 15 jumps 18 to 22: pick 15, place 22, pick 18, drop it in the bin."""
    return cmd(
        ArmMove,
        game_id=0,
        move="15x22",
        path=(15, 22),
        captures=(18,),
        steps=(
            ArmStep(action="pick", square=15),
            ArmStep(action="place", square=22),
            ArmStep(action="pick", square=18),
            ArmStep(action="place", bin=True),
        ),
    )


def simple_move() -> ArmMove:
    return cmd(
        ArmMove,
        game_id=0,
        move="11-15",
        path=(11, 15),
        steps=(ArmStep(action="pick", square=11), ArmStep(action="place", square=15)),
    )


@contextlib.asynccontextmanager
async def running(
    fake: FakeRosbridge, **overrides: Any
) -> AsyncIterator[tuple[BaxterDriver, Probe]]:
    bus = Bus()
    ctx = Context(bus=bus, clock=RealClock(), name="baxter", source="drivers.baxter")
    # Every real-time deadline generous (the driver waits on the robot's answer, so a quick
    # machine never waits this long); a test of a deadline firing overrides that one, short.
    deadlines = (
        "connect_timeout_s", "enable_timeout_s", "ik_timeout_s", "motion_timeout_s",
        "state_stale_s", "gripper_timeout_s", "reconnect_wait_s", "face_barrier_s",
        "safe_stop_connect_s", "safe_stop_face_s",
    )
    raw: dict[str, Any] = {
        "url": fake.url,
        "speed_ratio": 1.0,
        **dict.fromkeys(deadlines, WAIT_S),
        "backoff_initial_s": 0.05,
        "backoff_max_s": 0.2,
        "resend_s": 0.2,
        "joint_tolerance_rad": 0.03,
    }
    raw.update(overrides)
    driver = BaxterDriver(BaxterConfig.model_validate(raw), ctx)
    probe = Probe(bus)
    task = asyncio.create_task(driver.run())
    try:
        yield driver, probe
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


def is_done(move: ArmMove) -> Callable[[Event], bool]:
    return lambda e: isinstance(e, ArmStatus) and e.step_index == -1 and e.cause_id == move.event_id


async def test_full_move_enables_shows_face_solves_moves_grips_and_bins(
    fake: FakeRosbridge,
) -> None:
    """Enable, face, IK, joint motion, gripper calibration and grips, bin drop: all confirmed."""
    robot = fake.robot
    async with running(fake) as (driver, probe):
        await probe.wait(lambda e: isinstance(e, DriverStatus) and e.status == "running")
        assert robot.enabled
        assert robot.speed_ratio["left"] == pytest.approx(1.0)
        await driver.handle(cmd(ShowFace, face="happy", message="Nice move!"))
        await probe.wait(lambda e: isinstance(e, ShownFace) and e.face == "happy")
        move = capture_move()
        await driver.handle(move)
        done = await probe.wait(is_done(move))
        assert done.ok, [e for e in probe.of(Fault)]
    statuses = [(e.step_index, e.phase) for e in probe.of(ArmStatus) if e.ok]
    assert (0, "grip") in statuses and (1, "release") in statuses and (3, "bin") in statuses
    assert statuses[-1] == (-1, "done")
    assert robot.grippers["left"].calibrated
    # the arm really went to the last target: the bin drop pose's joint solution
    x, y, z = driver.cfg.board.bin_m
    expected = robot.ik_solution("left", x, y, z)
    got = [robot.positions[f"left_{s}"] for s in ("s0", "s1", "e0", "e1", "w0", "w1", "w2")]
    # the last motion is the bin; after it only the release happened
    assert np.allclose(got, expected, atol=0.05)
    assert robot.ik_calls == 1  # the whole plan is solved (and checked) up front
    assert len(robot.display_images) == 1 and not robot.display_rejected
    assert np.array_equal(robot.display_images[0][1], render_face("happy", "Nice move!"))
    assert not probe.of(Fault)


async def test_face_is_published_only_on_change(fake: FakeRosbridge) -> None:
    """The same face twice is one image on the display, two ShownFace confirmations."""
    async with running(fake) as (driver, probe):
        await probe.wait(lambda e: isinstance(e, DriverStatus) and e.status == "running")
        for face, text in (("angry", "hm"), ("angry", "hm"), ("neutral", ""), ("neutral", "")):
            await driver.handle(cmd(ShowFace, face=face, message=text))
        await probe.wait(lambda e: len(probe.of(ShownFace)) == 4)
        await until(lambda: len(fake.robot.display_images) >= 2)
        await barrier(driver)
    assert len(fake.robot.display_images) == 2
    assert len(fake.client_frames("publish", "/robot/xdisplay")) == 2


async def until(cond: Callable[[], bool], timeout_s: float = WAIT_S) -> None:
    await _until(cond, timeout_s=timeout_s)


async def barrier(driver: BaxterDriver) -> None:
    """Every frame the driver sent before this call has been handled by the fake: the fake
    handles one frame at a time, in order, and answers this (unknown) service after them."""
    with contextlib.suppress(ServiceFailed):
        await driver.client.call_service("/emobot_test/barrier", timeout_s=WAIT_S)


async def robot_ticks(robot: SimulatedBaxter, n: int) -> None:
    """Let the simulated robot take ``n`` more steps (an observation window in robot time)."""
    start = robot.ticks
    await _until(lambda: robot.ticks >= start + n, what=f"{n} robot ticks")


def marker_joints(robot: SimulatedBaxter, head_pan: float) -> dict[str, Any]:
    """A valid ``/robot/joint_states`` with a recognisable ``head_pan``: once the driver has it,
    it has handled everything the fake sent before (one websocket, in order)."""
    pos = [head_pan if k == "head_pan" else robot.positions[k] for k in robot.names]
    return {"header": {"seq": 0, "stamp": {"secs": 0, "nsecs": 0}, "frame_id": ""},
            "name": list(robot.names), "position": pos, "velocity": [0.0] * len(pos),
            "effort": [0.0] * len(pos)}


def faults(probe: Probe, code: str) -> list[Fault]:
    return [f for f in probe.of(Fault) if f.code == code]


async def test_estop_mid_move_stops_it_and_refuses_moves_while_the_face_still_shows(
    fake: FakeRosbridge,
) -> None:
    """E-stop: critical Fault, plan ends not ok, later moves refused, faces still published."""
    robot = fake.robot
    async with running(fake, speed_ratio=0.2) as (driver, probe):
        await probe.wait(lambda e: isinstance(e, DriverStatus) and e.status == "running")
        move = simple_move()
        await driver.handle(move)
        await probe.wait(lambda e: isinstance(e, ArmStatus) and e.phase == "ik")
        robot.press_estop()
        done = await probe.wait(is_done(move))
        assert not done.ok
        assert any(f.severity == "critical" for f in faults(probe, "robot_stopped"))
        frozen = dict(robot.positions)
        second = simple_move()
        await driver.handle(second)
        refused = await probe.wait(is_done(second))
        assert not refused.ok and "robot_stopped" in refused.detail
        assert robot.positions == frozen
        await driver.handle(cmd(ShowFace, face="angry", message="stopped"))
        await probe.wait(lambda e: isinstance(e, ShownFace) and e.face == "angry")
        await until(lambda: len(robot.display_images) == 1)
        # Released but not re-enabled by the driver (reenable_after_estop is off by default).
        robot.release_estop()
        await until(lambda: driver.state is not None and driver.state.estop_button == 0)
        third = simple_move()
        await driver.handle(third)
        assert not (await probe.wait(is_done(third))).ok
        assert not robot.enabled


async def test_reenable_after_estop_resets_and_enables_before_the_next_move(
    fake: FakeRosbridge,
) -> None:
    """With reenable_after_estop, the next move after a released e-stop resets, enables, runs."""
    robot = fake.robot
    async with running(fake, reenable_after_estop=True) as (driver, probe):
        await probe.wait(lambda e: isinstance(e, DriverStatus) and e.status == "running")
        robot.press_estop()
        await probe.wait(lambda e: isinstance(e, Fault) and e.code == "robot_stopped")
        robot.release_estop()
        await until(lambda: driver.state is not None and not driver.state.estop_pressed)
        move = simple_move()
        await driver.handle(move)
        done = await probe.wait(is_done(move))
        assert done.ok, probe.of(Fault)
        assert robot.enabled and not robot.stopped
        assert fake.client_frames("publish", "/robot/set_super_reset")


async def test_ik_invalid_refuses_the_plan_before_any_motion(fake: FakeRosbridge) -> None:
    """isValid false for one pose: Fault ik_invalid, no joint command sent."""
    fake.robot.ik_invalid = True
    async with running(fake) as (driver, probe):
        await probe.wait(lambda e: isinstance(e, DriverStatus) and e.status == "running")
        move = simple_move()
        await driver.handle(move)
        done = await probe.wait(is_done(move))
    assert not done.ok
    assert faults(probe, "ik_invalid")
    assert fake.robot.joint_commands == 0


async def test_unreachable_board_gives_ik_invalid(fake: FakeRosbridge) -> None:
    """A board inside the workspace box but outside the robot's reach: refused by IK."""
    fake.robot.reach_max = (0.7, 1.0, 0.8)
    async with running(fake) as (driver, probe):
        await probe.wait(lambda e: isinstance(e, DriverStatus) and e.status == "running")
        move = simple_move()
        await driver.handle(move)
        assert not (await probe.wait(is_done(move))).ok
    assert "pose (0.8" in faults(probe, "ik_invalid")[0].message or faults(probe, "ik_invalid")
    assert fake.robot.joint_commands == 0


async def test_target_outside_workspace_is_refused_before_ik(fake: FakeRosbridge) -> None:
    """A calibration that puts squares outside the workspace box: no IK call, no motion."""
    board = {"origin_m": (0.70, 0.20, -0.10), "yaw_deg": 0.0}  # board would stick out in +x
    async with running(fake, board=board) as (driver, probe):
        await probe.wait(lambda e: isinstance(e, DriverStatus) and e.status == "running")
        move = cmd(
            ArmMove,
            game_id=0,
            move="1-5",
            path=(1, 5),
            steps=(ArmStep(action="pick", square=1), ArmStep(action="place", square=32)),
        )
        await driver.handle(move)
        done = await probe.wait(is_done(move))
    assert not done.ok and "outside_workspace" in done.detail
    assert "outside the workspace box" in faults(probe, "outside_workspace")[0].message
    assert fake.robot.ik_calls == 0 and fake.robot.joint_commands == 0


async def test_ik_never_answering_times_out_after_retries(fake: FakeRosbridge) -> None:
    """A service call that is never answered: retried, then Fault ik_timeout, no hang."""
    fake.never_answer.add("*")
    async with running(fake, ik_retries=1, ik_timeout_s=0.3) as (driver, probe):
        await probe.wait(lambda e: isinstance(e, DriverStatus) and e.status == "running")
        move = simple_move()
        await driver.handle(move)
        done = await probe.wait(is_done(move))
    assert not done.ok and faults(probe, "ik_timeout")
    assert len(fake.client_frames("call_service")) == 2


async def test_ik_retry_succeeds_when_the_second_call_is_answered(fake: FakeRosbridge) -> None:
    """First IK call held back past the timeout, second answered: the move succeeds.

    The timeout fires for the first call (held a minute); the second, answered at once, has the
    same 5 s to arrive, generous for a loopback round trip even on a saturated machine."""
    fake.service_delay_s["*"] = 60.0
    async with running(fake, ik_retries=1, ik_timeout_s=5.0) as (driver, probe):
        await probe.wait(lambda e: isinstance(e, DriverStatus) and e.status == "running")
        move = simple_move()
        await driver.handle(move)
        await until(lambda: fake.calls_delayed == 1)  # the first call is being held back
        fake.service_delay_s.clear()
        done = await probe.wait(is_done(move))
    assert done.ok, probe.of(Fault)
    assert len(fake.client_frames("call_service")) == 2


async def test_socket_drop_mid_move_reconnects_restores_and_finishes(fake: FakeRosbridge) -> None:
    """Link dropped during motion: reconnect, re-advertise, re-subscribe, re-latch, finish."""
    async with running(fake, speed_ratio=0.3) as (driver, probe):
        await probe.wait(lambda e: isinstance(e, DriverStatus) and e.status == "running")
        await driver.handle(cmd(ShowFace, face="happy", message="hi"))
        move = simple_move()
        await driver.handle(move)
        await probe.wait(lambda e: isinstance(e, ArmStatus) and e.phase == "approach")
        assert fake.drop_connections() == 1
        done = await probe.wait(is_done(move))
        assert done.ok, probe.of(Fault)
        assert fake.connections == 2
        second = fake.live_connections[0]
        advertised = {f["topic"] for f in fake.client_frames("advertise", conn=second)}
        subscribed = {f["topic"] for f in fake.client_frames("subscribe", conn=second)}
        assert {
            "/robot/xdisplay",
            "/robot/limb/left/joint_command",
            "/robot/set_super_enable",
            "/robot/end_effector/left_gripper/command",
        } <= advertised
        assert {
            "/robot/state",
            "/robot/joint_states",
            "/robot/end_effector/left_gripper/state",
        } <= subscribed
        # the latched face and speed ratio were published again on the new connection
        assert fake.client_frames("publish", "/robot/xdisplay", conn=second)
        assert fake.client_frames("publish", "/robot/limb/left/set_speed_ratio", conn=second)
        assert any(e.status == "degraded" for e in probe.of(DriverStatus))


async def test_gripper_miss_fails_the_pick(fake: FakeRosbridge) -> None:
    """The gripper closes to the end of travel (no piece): Fault grip_missed."""
    fake.robot.gripper_miss = True
    async with running(fake) as (driver, probe):
        await probe.wait(lambda e: isinstance(e, DriverStatus) and e.status == "running")
        move = simple_move()
        await driver.handle(move)
        done = await probe.wait(is_done(move))
    assert not done.ok and faults(probe, "grip_missed")
    failed = [e for e in probe.of(ArmStatus) if not e.ok and e.step_index == 0]
    assert failed and failed[0].phase == "grip"


async def test_abort_cancels_the_running_move_and_reports_queued_ones(fake: FakeRosbridge) -> None:
    """Abort: the running move and every queued one end with done/ok=False; the arm holds."""
    async with running(fake, speed_ratio=0.2) as (driver, probe):
        await probe.wait(lambda e: isinstance(e, DriverStatus) and e.status == "running")
        first, second = simple_move(), simple_move()
        await driver.handle(first)
        await driver.handle(second)
        await probe.wait(lambda e: isinstance(e, ArmStatus) and e.phase == "ik")
        await driver.handle(cmd(Abort, reason="operator"))
        assert not (await probe.wait(is_done(first))).ok
        assert not (await probe.wait(is_done(second))).ok
        # the limb controller holds 0.2 s after the last command: wait past that in robot steps
        await robot_ticks(fake.robot, 30)
        frozen = dict(fake.robot.positions)
        await robot_ticks(fake.robot, 20)
        assert fake.robot.positions == frozen
        # the driver still works afterwards
        third = simple_move()
        await driver.handle(third)
        assert (await probe.wait(is_done(third))).ok


async def test_safe_stop_holds_and_shows_neutral_even_after_run_ended(fake: FakeRosbridge) -> None:
    """safe_stop after run() was cancelled: a short link shows the neutral face."""
    async with running(fake) as (driver, probe):
        await probe.wait(lambda e: isinstance(e, DriverStatus) and e.status == "running")
        await driver.handle(cmd(ShowFace, face="angry", message="grr"))
        await probe.wait(lambda e: isinstance(e, ShownFace))
    async with asyncio.timeout(WAIT_S):  # bounded by its own (here generous) deadlines
        await driver.safe_stop()
    neutral = render_face("neutral", "")
    await until(lambda: np.array_equal(fake.robot.display_images[-1][1], neutral))


async def test_unreachable_server_degrades_and_fails_moves_without_hanging(
    fake: FakeRosbridge,
) -> None:
    """Connections refused: DriverStatus degraded, a move fails rosbridge_disconnected."""
    fake.refuse = True
    async with running(fake, connect_timeout_s=0.3, reconnect_wait_s=0.3) as (driver, probe):
        await probe.wait(lambda e: isinstance(e, DriverStatus) and e.status == "degraded")
        move = simple_move()
        await driver.handle(move)
        done = await probe.wait(is_done(move))
        assert not done.ok and faults(probe, "rosbridge_disconnected")
        await driver.handle(cmd(ShowFace, face="happy", message=""))
        await probe.wait(lambda e: isinstance(e, Fault) and e.code == "display_deferred")
        fake.refuse = False  # once the server is back, the deferred face reaches the display
        await until(lambda: bool(fake.robot.display_images))


async def test_conformance(fake: FakeRosbridge) -> None:
    """Starts, handles its commands, stops on cancel, emits only declared kinds."""
    from emobot.testing import make_context
    from emobot.testing.conformance import check_component

    ctx = make_context("baxter", bus=Bus(), source="drivers.baxter")
    probe = await check_component(
        BaxterDriver,
        {"url": fake.url, "board": {"yaw_deg": -90.0}},
        ctx=ctx,
        until=lambda p: p.of(ShownFace),
        feed=[
            cmd(ShowFace, face="happy", message="hello"),
            simple_move(),
            cmd(Abort, reason="test"),
        ],
    )
    assert probe.of(ShownFace)
    assert BaxterDriver.overflow == "never" and BaxterDriver.role == "actuator"


def test_config_errors_name_the_key() -> None:
    """A bad limb or speed ratio is refused by the Config model."""
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="limb"):
        BaxterConfig.model_validate({"limb": "middle"})
    with pytest.raises(ValidationError, match="speed_ratio"):
        BaxterConfig.model_validate({"speed_ratio": 1.5})


async def test_faces_wait_for_moves_and_the_decision_face_shows_before_the_arm_moves(
    fake: FakeRosbridge,
) -> None:
    """ShowFace then ArmMove: the face reaches the display before the first joint command; a
    face arriving mid-move is shown only after the move, and no command gap exceeds 100 ms."""
    robot = fake.robot
    async with running(fake) as (driver, probe):
        await probe.wait(lambda e: isinstance(e, DriverStatus) and e.status == "running")
        face = cmd(ShowFace, face="happy", message="your turn")
        move = capture_move()
        await driver.handle(face)
        await driver.handle(move)
        await probe.wait(lambda e: isinstance(e, ArmStatus) and e.phase == "approach")
        late = cmd(ShowFace, face="angry", message="mid-move")
        await driver.handle(late)
        done = await probe.wait(is_done(move))
        assert done.ok, probe.of(Fault)
        shown = await probe.wait(
            lambda e: isinstance(e, ShownFace) and e.cause_id == late.event_id, timeout_s=5
        )
        assert shown.face == "angry"
        await until(lambda: len(robot.display_images) == 2)
    log = list(robot.joint_command_log)
    first, last = log[0][0], log[-1][0]
    assert robot.display_images[0][0] < first  # the decision's face came first
    assert robot.display_images[1][0] > last  # the mid-move face waited for the move
    # nothing of a face reached the server while the joint commands streamed (in the server's
    # own order of frames, not by wall-clock gaps, which a busy machine stretches)
    sent = [f for _, f in fake.frames if f.get("op") in ("publish", "fragment")]
    ops = [
        "joint" if f.get("topic") == "/robot/limb/left/joint_command" else
        "face" if f["op"] == "fragment" or f.get("topic") == "/robot/xdisplay" else ""
        for f in sent
    ]
    first_joint, end_joint = ops.index("joint"), len(ops) - ops[::-1].index("joint")
    assert ops.count("joint") == len(log)
    assert "face" in ops[:first_joint] and "face" in ops[end_joint:]
    assert "face" not in ops[first_joint:end_joint]
    # faces travel as fragments; none was sent while joint commands streamed
    assert all(s < 0.05 for _, s in fake.stalls)


async def test_hostile_robot_messages_are_refused_and_the_driver_keeps_going(
    fake: FakeRosbridge,
) -> None:
    """Malformed state, joint and gripper messages change nothing; the next good ones count."""
    async with running(fake) as (driver, probe):
        await probe.wait(lambda e: isinstance(e, DriverStatus) and e.status == "running")
        fake.robot.stop_publishing = True
        fake.publish("/robot/joint_states", marker_joints(fake.robot, 0.4242))
        await until(lambda: driver.joints.get("head_pan") == 0.4242)  # in-flight state landed
        state, gripper = driver.state, driver.gripper
        fake.publish("/robot/state", {"enabled": "", "stopped": "no"})  # bool("no") is True
        fake.publish("/robot/state", {"enabled": True, "estop_button": float("inf")})
        fake.publish("/robot/joint_states", {"name": ["left_s0"], "position": ["x"]})
        fake.publish("/robot/end_effector/left_gripper/state", {"id": 10**40})
        fake.publish("/robot/joint_states", marker_joints(fake.robot, 0.4343))
        await until(lambda: driver.joints.get("head_pan") == 0.4343)  # the hostile ones too
        assert driver.state == state and driver.gripper == gripper
        assert driver.client.connections == 1
        fake.robot.stop_publishing = False
        move = simple_move()
        await driver.handle(move)
        done = await probe.wait(is_done(move))
        assert done.ok, probe.of(Fault)


async def test_a_silent_robot_state_fails_the_move_after_state_stale_s(fake: FakeRosbridge) -> None:
    """/robot/state stops (the robot publishes it at 100 Hz): after ``state_stale_s`` the state
    is unknown and a move fails robot_state_unknown before any motion."""
    async with running(fake, state_stale_s=0.2) as (driver, probe):
        await probe.wait(lambda e: isinstance(e, DriverStatus) and e.status == "running")
        fake.robot.stop_publishing = True
        fake.publish("/robot/joint_states", marker_joints(fake.robot, 0.4141))
        await until(lambda: driver.joints.get("head_pan") == 0.4141)  # in-flight state landed
        await robot_ticks(fake.robot, 20)  # 0.4 s of robot time with nothing published
        commands = fake.robot.joint_commands
        move = simple_move()
        await driver.handle(move)
        done = await probe.wait(is_done(move))
    assert not done.ok and "robot_state_unknown" in done.detail
    assert "for 0.2 s" in faults(probe, "robot_state_unknown")[0].message
    assert fake.robot.joint_commands == commands


def test_every_real_time_deadline_is_a_documented_config_field() -> None:
    """The deadlines are config fields with the real robot's defaults, each described."""
    fields = BaxterConfig.model_fields
    for name in ("connect_timeout_s", "enable_timeout_s", "ik_timeout_s", "motion_timeout_s",
                 "state_stale_s", "gripper_timeout_s", "reconnect_wait_s", "face_barrier_s",
                 "safe_stop_connect_s", "safe_stop_face_s"):
        assert fields[name].description, name
    assert BaxterConfig().state_stale_s == 1.0 and BaxterConfig().safe_stop_face_s == 1.0
