"""The Baxter actuator: faces on the head display, checkers moves with one arm, over rosbridge.

Consumes ``ShowFace``, ``ArmMove`` and ``Abort``; emits ``ShownFace``, ``ArmStatus``,
``Fault`` and ``DriverStatus``.

**Nothing is assumed, everything is confirmed.** A ROS 1 rosbridge server never reports a
failed publish, so every step is checked on a state topic against a timeout:

* enable — ``/robot/set_super_enable`` (re-sent until) ``/robot/state`` says ``enabled``; a
  robot left ``stopped`` (e-stop released) is reset first with ``/robot/set_super_reset``;
* a motion waypoint — ``JointCommand`` (position mode) streamed on
  ``/robot/limb/<limb>/joint_command`` at ``command_rate_hz`` until every joint of the IK
  solution, matched by name in ``/robot/joint_states``, is within ``joint_tolerance_rad``;
* the gripper — ``EndEffectorCommand`` carrying the hardware id read from
  ``/robot/end_effector/<limb>_gripper/state``: ``calibrate`` once (until ``calibrated``), then
  ``go`` with ``{"position": p}`` until the state shows ``gripping`` (pick) or the open position
  (place); ``missed`` is a failed pick.

**Safety.** A plan whose targets leave the configured workspace box is refused before any
motion, as is every plan whose IK is not valid for *all* its poses. ``/robot/state`` is watched
continuously: an e-stop (or any stop) interrupts the running waypoint, raises a critical
``Fault``, and while the robot is stopped every ``ArmMove`` is refused with a ``Fault``; faces
still show. After an e-stop the driver does not re-enable the robot by itself unless
``reenable_after_estop`` is set — the operator restarts the driver (or enables the robot) after
checking the table. The speed ratio from the config is published (latched) on
``/robot/limb/<limb>/set_speed_ratio``.

**Progress.** Every phase of every step is reported as ``ArmStatus`` (``ik``, ``approach``,
``descend``, ``grip``/``release``, ``lift``, ``bin``), and every plan ends with exactly one
``ArmStatus(step_index=-1, phase="done", ok=...)`` — also when it fails, is refused or aborted.
Failures are also ``Fault`` events with a code: ``outside_workspace``, ``robot_stopped``,
``robot_disabled``, ``robot_state_unknown``, ``ik_invalid``, ``ik_timeout``, ``ik_failed``,
``motion_timeout``, ``gripper_unavailable``, ``gripper_timeout``, ``grip_missed``,
``rosbridge_disconnected``, ``aborted``.

**Faces never starve arm motion.** A face is a 1024×600 bgr8 image, ≈ 2.5 MB of JSON; the real
ROS 1 server spends ≈ 0.25 s per MB validating a text frame's UTF-8 and handles no other frame
of any client meanwhile, while Baxter drops a trajectory after 0.2 s without commands. So faces
and moves run in one worker, faces first: a ``ShowFace`` that arrives while a move runs waits
until the move is done, and a move waits until the face before it has been taken in by the
server (``ShownFace`` is emitted when it is sent; no motion starts before the server has it): a
service call sent behind the face is answered only once the server has handled it (see
``_face_taken``; without an answer the driver waits the expected busy time,
``server_text_s_per_mb``/``server_binary_s_per_mb`` times its size). Faces travel as client
``fragment`` frames of ``face_fragment_chars`` (so no single frame holds the server for more
than ≈ 20 ms) and, with ``face_binary``, as binary websocket frames, which skip autobahn's UTF-8
validation (≈ 10× less server time; confirm it on the lab's server first — see
:mod:`drivers.ros.client`). The protocol's ``png`` op would be cheaper still but a ROS 1 server
does not accept it from clients.

**Retries.** An IK call that times out, fails or loses the link is retried ``ik_retries`` times.
A waypoint interrupted by a dropped link is retried once after the client reconnects (targets
are absolute, so repeating one is safe); a second loss fails the plan.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Sequence
from typing import Any, ClassVar, Literal

from pydantic import Field

from drivers.baxter import protocol
from drivers.baxter.planning import (
    BoardCalibration,
    OutsideWorkspace,
    Waypoint,
    WorkspaceBox,
    plan_move,
)
from drivers.ros.client import (
    ConnectionLost,
    NotConnected,
    RosbridgeClient,
    RosbridgeError,
    ServiceFailed,
    ServiceTimeout,
)
from drivers.ros.doctor import rosbridge_checks
from emobot.checks import Check, DoctorContext
from emobot.display import render_face
from emobot.events import (
    Abort,
    ArmMove,
    ArmStatus,
    DriverStatus,
    Event,
    Fault,
    ShowFace,
    ShownFace,
)
from emobot.plugin import Component, Context, PluginConfig

XDISPLAY = "/robot/xdisplay"
ROBOT_STATE = "/robot/state"
JOINT_STATES = "/robot/joint_states"
SUPER_ENABLE = "/robot/set_super_enable"
SUPER_RESET = "/robot/set_super_reset"


class BaxterConfig(PluginConfig):
    """``[drivers.baxter]``: the rosbridge link, the arm, the board calibration, the timeouts."""

    url: str = Field(default="ws://localhost:9090", pattern=r"^wss?://")
    limb: Literal["left", "right"] = "left"
    speed_ratio: float = Field(default=0.3, gt=0, le=1, description="fraction of max joint speed")
    board: BoardCalibration = BoardCalibration()
    workspace: WorkspaceBox = WorkspaceBox()
    # Real-time deadlines (the real robot's defaults). Each bounds how long the driver waits for
    # the robot or rosbridge before it reports a Fault; none of them scales with machine load.
    connect_timeout_s: float = Field(
        default=10.0, gt=0, le=600, description="wait for the rosbridge link at start"
    )
    enable_timeout_s: float = Field(
        default=5.0, gt=0, le=600,
        description="wait for the first /robot/state, and for reset/enable to show on it",
    )
    ik_timeout_s: float = Field(
        default=2.0, gt=0, le=60, description="wait for one IK service answer"
    )
    ik_retries: int = Field(default=1, ge=0, le=5)
    motion_timeout_s: float = Field(
        default=10.0, gt=0, le=600, description="wait for the arm to reach one waypoint"
    )
    joint_tolerance_rad: float = Field(default=0.02, gt=0, le=0.5)
    command_rate_hz: float = Field(default=50.0, ge=10, le=500)
    state_stale_s: float = Field(
        default=1.0, gt=0, le=60,
        description="a /robot/state older than this (the robot publishes at 100 Hz) is unknown: "
        "a move then fails robot_state_unknown",
    )
    gripper_timeout_s: float = Field(
        default=3.0, gt=0, le=60, description="wait for the gripper's state / calibration / grip"
    )
    gripper_open_pct: float = Field(default=100.0, ge=0, le=100)
    gripper_closed_pct: float = Field(default=0.0, ge=0, le=100)
    gripper_tolerance_pct: float = Field(default=5.0, gt=0, le=50)
    resend_s: float = Field(default=0.5, gt=0, le=60, description="re-send an unconfirmed command")
    reconnect_wait_s: float = Field(
        default=5.0, ge=0, le=3600,
        description="a move waits this long for a dropped rosbridge link to come back",
    )
    face_barrier_s: float = Field(
        default=2.0, gt=0, le=600,
        description="wait for the server to confirm it has taken a face in (at least; a large "
        "face waits 4x its expected busy time)",
    )
    safe_stop_connect_s: float = Field(
        default=2.0, gt=0, le=600,
        description="safe stop after the link is gone: wait this long (at most "
        "connect_timeout_s) for a short-lived link",
    )
    safe_stop_face_s: float = Field(
        default=1.0, gt=0, le=600,
        description="safe stop: keep the link open this long for the server to take the "
        "neutral face in",
    )
    reenable_after_estop: bool = False
    backoff_initial_s: float = Field(default=0.5, gt=0, le=600)
    backoff_max_s: float = Field(default=10.0, gt=0, le=3600)
    #: send a face as client fragment frames of this many characters (None: one frame)
    face_fragment_chars: int | None = Field(default=65536, ge=1024, le=1 << 26)
    #: send faces as binary websocket frames (skips the server's UTF-8 validation)
    face_binary: bool = False
    #: how long the server is busy per MB of a text / binary frame (measured: 0.265 / 0.015)
    server_text_s_per_mb: float = Field(default=0.3, ge=0, le=10)
    server_binary_s_per_mb: float = Field(default=0.03, ge=0, le=10)


class _StepFailed(Exception):
    """A step could not be confirmed; ``code`` becomes the Fault code."""

    def __init__(self, code: str, message: str, *, severity: str = "error") -> None:
        super().__init__(message)
        self.code = code
        self.severity = severity
        #: (step index, phase) it failed at; (-1, "robot") for plan-level refusals
        self.where: tuple[int, str] = (-1, "robot")


class _LinkDown(Exception):
    """The rosbridge link went down mid-waypoint (the waypoint may be retried once)."""


class BaxterDriver(Component[BaxterConfig]):
    """Baxter's head display and one arm as an emobot actuator (see the module docstring)."""

    Config: ClassVar[type[PluginConfig]] = BaxterConfig
    consumes = (ShowFace, ArmMove, Abort)
    emits = (ShownFace, ArmStatus, Fault, DriverStatus)
    overflow = "never"
    role = "actuator"

    @classmethod
    def doctor_checks(cls, doctor: DoctorContext) -> Sequence[Check]:
        """``rosbridge <where>``: rosbridge answers and publishes ``/robot/state``."""
        return rosbridge_checks(doctor, BaxterConfig)

    def __init__(self, config: BaxterConfig, ctx: Context) -> None:
        super().__init__(config, ctx)
        assert isinstance(config, BaxterConfig)
        self.cfg = config
        limb = config.limb
        self.joint_command_topic = f"/robot/limb/{limb}/joint_command"
        self.speed_topic = f"/robot/limb/{limb}/set_speed_ratio"
        self.gripper_command_topic = f"/robot/end_effector/{limb}_gripper/command"
        self.gripper_state_topic = f"/robot/end_effector/{limb}_gripper/state"
        self.ik_service = f"/ExternalTools/{limb}/PositionKinematicsNode/IKService"
        self.client = RosbridgeClient(
            config.url,
            clock=ctx.clock,
            name=ctx.name,
            backoff=ctx.backoff(config.backoff_initial_s, config.backoff_max_s),
            on_link=self._on_link,
        )
        self.state: protocol.AssemblyState | None = None
        self._state_t = -1.0
        self.joints: dict[str, float] = {}
        self._joints_seq = 0
        self.gripper: protocol.GripperState | None = None
        self._gripper_seq = 0
        self._ee_sequence = 0
        self._want_enable = True
        self._topics_ready = False
        self._shown: tuple[str, str] | None = None
        self._moves: asyncio.Queue[ArmMove] = asyncio.Queue()
        self._faces: asyncio.Queue[ShowFace] = asyncio.Queue()
        self._wake = asyncio.Event()
        self._current: asyncio.Task[None] | None = None
        self._current_move: ArmMove | None = None

    # ------------------------------------------------------------------ setup

    async def _ensure_topics(self) -> None:
        if self._topics_ready:
            return
        self._topics_ready = True
        c = self.client
        await c.advertise(XDISPLAY, protocol.IMAGE, latch=True)
        await c.advertise(SUPER_ENABLE, protocol.BOOL)
        await c.advertise(SUPER_RESET, protocol.EMPTY)
        await c.advertise(self.speed_topic, protocol.FLOAT64, latch=True)
        await c.advertise(self.joint_command_topic, protocol.JOINT_COMMAND)
        await c.advertise(self.gripper_command_topic, protocol.END_EFFECTOR_COMMAND)
        await c.subscribe(ROBOT_STATE, protocol.ASSEMBLY_STATE, self._on_state, queue_length=1)
        await c.subscribe(JOINT_STATES, protocol.JOINT_STATE, self._on_joints, queue_length=1)
        await c.subscribe(
            self.gripper_state_topic, protocol.END_EFFECTOR_STATE, self._on_gripper, queue_length=1
        )

    async def run(self) -> None:
        self._status("starting", f"connecting to {self.cfg.url}")
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self.client.run(), name=f"{self.ctx.name}:rosbridge")
            await self._ensure_topics()
            if await self.client.wait_connected(self.cfg.connect_timeout_s):
                with contextlib.suppress(NotConnected):  # latched: restored on reconnect anyway
                    await self.client.publish(
                        self.speed_topic, protocol.float64_msg(self.cfg.speed_ratio)
                    )
                try:
                    await self._enable()
                    self._status(
                        "running",
                        f"enabled, {self.cfg.limb} arm, speed ratio {self.cfg.speed_ratio}",
                    )
                except _StepFailed as err:
                    self._fault(err.code, f"robot not enabled: {err}", severity=err.severity)
                    self._status("degraded", str(err))
            else:
                self._status(
                    "degraded", f"rosbridge {self.cfg.url} unreachable: {self.client.last_error}"
                )
            tg.create_task(self._worker(), name=f"{self.ctx.name}:moves")

    # ------------------------------------------------------------------ topic callbacks

    def _on_link(
        self, what: Literal["connected", "disconnected"], detail: str, attempt: int
    ) -> None:
        if what == "disconnected":
            self._status(
                "degraded", f"rosbridge link lost ({detail}); reconnecting", attempt=attempt
            )
        elif self.state is not None and self.state.can_move:
            self._status("running", detail)
        else:
            robot = self.state.describe() if self.state is not None else "state not yet known"
            self._status(
                "starting" if self.client.connections == 1 else "degraded",
                f"{detail}; robot {robot}",
            )

    def _on_state(self, msg: dict[str, Any]) -> None:
        try:
            new = protocol.AssemblyState.from_msg(msg)
        except protocol.ProtocolError as err:
            self.ctx.log.warning("baxter.bad_state", topic=ROBOT_STATE, error=str(err))
            return
        old, self.state = self.state, new
        self._state_t = self.ctx.clock.now_s()
        if old is None or old == new:
            return
        if (new.stopped or new.estop_pressed) and not (old.stopped or old.estop_pressed):
            if not self.cfg.reenable_after_estop:
                self._want_enable = False
            self._fault(
                "robot_stopped",
                f"robot {new.describe()}: motion refused until it is enabled again",
                severity="critical",
            )
            self._status("degraded", f"robot {new.describe()}")
        elif old.enabled and not new.enabled and not new.stopped:
            self._fault("robot_disabled", "robot was disabled outside emobot", severity="warning")
            self._status("degraded", "robot disabled")
        elif new.can_move and not old.can_move:
            self._status("running", "robot enabled")

    def _on_joints(self, msg: dict[str, Any]) -> None:
        try:
            self.joints.update(protocol.joint_state(msg))
        except protocol.ProtocolError:
            return
        self._joints_seq += 1

    def _on_gripper(self, msg: dict[str, Any]) -> None:
        try:
            self.gripper = protocol.GripperState.from_msg(msg)
        except protocol.ProtocolError:
            return
        self._gripper_seq += 1

    # ------------------------------------------------------------------ events

    def _status(self, status: str, detail: str, *, attempt: int = 0) -> None:
        self.ctx.emit(
            DriverStatus, driver=self.ctx.name, status=status, detail=detail, attempt=attempt
        )

    def _fault(
        self, code: str, message: str, *, severity: str = "error", cause: Event | None = None
    ) -> None:
        self.ctx.emit(
            Fault,
            code=code,
            message=message,
            severity=severity,
            component=self.ctx.source,
            cause_id=cause.event_id if cause else None,
        )

    def _arm_status(
        self, move: ArmMove, index: int, phase: str, ok: bool, detail: str = ""
    ) -> None:
        self.ctx.emit(
            ArmStatus,
            move=move.move,
            step_index=index,
            phase=phase,
            ok=ok,
            detail=detail,
            cause_id=move.event_id,
        )

    async def handle(self, event: Event) -> None:
        if isinstance(event, ShowFace):
            # Queued for the worker: never sent while a move streams joint commands.
            self._faces.put_nowait(event)
            self._wake.set()
        elif isinstance(event, ArmMove):
            # Queued, not executed here: an Abort must reach us while a move is running.
            self._moves.put_nowait(event)
            self._wake.set()
        elif isinstance(event, Abort):
            await self._abort(f"abort ({event.scope}): {event.reason}".rstrip(": "), cause=event)

    # ------------------------------------------------------------------ face

    async def _face_taken(self, chars: int, limit_s: float | None = None) -> None:
        """Wait until the server has handled the face just sent (see the module docstring).

        A service call is answered only after every frame sent before it has been handled (the
        real server processes a connection's frames in order; so does the fake), so an IK call
        without poses is the barrier: Baxter's IK service answers it at once with empty lists.
        Any answer counts, a failure too. Without an answer in time, the driver waits the
        expected busy time instead. Also needed before a link closes: the real server throws
        away the frames it has not handled yet when a client disconnects.
        """
        cfg = self.cfg
        rate = cfg.server_binary_s_per_mb if cfg.face_binary else cfg.server_text_s_per_mb
        expected = chars / 1e6 * rate
        started = self.ctx.clock.now_s()
        timeout = max(cfg.face_barrier_s, 4 * expected) if limit_s is None else limit_s
        try:
            await self.client.call_service(
                self.ik_service, protocol.ik_request([]), timeout_s=timeout
            )
        except ServiceFailed:
            pass  # answered: the face is in
        except RosbridgeError as err:
            self.ctx.log.info("baxter.face_barrier", error=str(err))
            if limit_s is None:
                waited = self.ctx.clock.now_s() - started
                await self.ctx.clock.sleep(max(0.0, expected - waited))

    async def _show_face(
        self,
        cmd: ShowFace | None,
        face: str = "neutral",
        message: str = "",
        *,
        barrier_s: float | None = None,
    ) -> None:
        """Publish the face (only on change), emit ``ShownFace``, then wait until the server
        has taken it in (at most ``barrier_s`` when given) before anything else is sent."""
        if cmd is not None:
            face, message = cmd.face, cmd.message
        key = (face, message)
        if key != self._shown:
            await self._ensure_topics()
            image = await self.ctx.clock.run_blocking(render_face, face, message)
            msg = await self.ctx.clock.run_blocking(protocol.image_msg, image)
            self._shown = key
            try:
                chars = await self.client.publish(
                    XDISPLAY,
                    msg,
                    fragment_chars=self.cfg.face_fragment_chars,
                    binary=self.cfg.face_binary,
                )
            except NotConnected as err:
                # Latched: the client re-publishes it as soon as the link is back.
                self._fault(
                    "display_deferred",
                    f"face {face!r} shown once rosbridge reconnects ({err})",
                    severity="warning",
                    cause=cmd,
                )
                return
            self.ctx.emit(
                ShownFace, face=face, message=message, cause_id=cmd.event_id if cmd else None
            )
            await self._face_taken(chars, barrier_s)
            return
        self.ctx.emit(ShownFace, face=face, message=message, cause_id=cmd.event_id if cmd else None)

    # ------------------------------------------------------------------ moves

    async def _worker(self) -> None:
        """Faces and moves, one at a time: faces first, each before the moves queued after it."""
        while True:
            await self._wake.wait()
            self._wake.clear()
            while True:
                if not self._faces.empty():
                    await self._show_face(self._faces.get_nowait())
                elif not self._moves.empty():
                    await self._run_move(self._moves.get_nowait())
                else:
                    break

    async def _run_move(self, move: ArmMove) -> None:
        """Execute one move as its own task, so that an Abort can cancel just the move."""
        task = self.ctx.spawn(self._execute(move), "move")
        self._current, self._current_move = task, move
        try:
            await task
        except asyncio.CancelledError:
            me = asyncio.current_task()
            if not task.cancelled() or (me is not None and me.cancelling()):
                task.cancel()
                raise
            # only the move was cancelled (Abort / safe_stop): keep serving
        finally:
            self._current = self._current_move = None

    async def _abort(self, reason: str, *, cause: Event | None = None) -> None:
        pending: list[ArmMove] = []
        while not self._moves.empty():
            pending.append(self._moves.get_nowait())
        task, move = self._current, self._current_move
        if task is not None and not task.done():
            task.cancel()
            await asyncio.wait({task})  # a cancel of this task itself still propagates
        for m in pending:  # commands are never dropped silently
            self._fault(
                "aborted", f"move {m.move} not started: {reason}", severity="warning", cause=m
            )
            self._arm_status(m, -1, "done", False, f"aborted before start: {reason}")
        if move is not None or pending:
            await self._hold()

    async def _hold(self) -> None:
        """Command the current joint positions once: the arm holds where it is."""
        names = protocol.limb_joint_names(self.cfg.limb)
        if all(n in self.joints for n in names):
            with contextlib.suppress(RosbridgeError):
                await self.client.publish(
                    self.joint_command_topic,
                    protocol.joint_command(names, [self.joints[n] for n in names]),
                )

    async def _execute(self, move: ArmMove) -> None:
        try:
            await self._run_plan(move)
        except _StepFailed as err:
            index, phase = err.where
            self._fault(err.code, f"move {move.move}: {err}", severity=err.severity, cause=move)
            if index >= 0:
                self._arm_status(move, index, phase, False, str(err))
            self._arm_status(move, -1, "done", False, f"{err.code}: {err}")
        except asyncio.CancelledError:
            self._fault("aborted", f"move {move.move} aborted", severity="warning", cause=move)
            self._arm_status(move, -1, "done", False, "aborted")
            raise
        else:
            self._arm_status(move, -1, "done", True)

    @staticmethod
    def _at(err: _StepFailed, index: int, phase: str) -> _StepFailed:
        err.where = (index, phase)
        return err

    async def _run_plan(self, move: ArmMove) -> None:
        try:
            plan = plan_move(self.cfg.board, self.cfg.workspace, move.steps)
        except OutsideWorkspace as err:
            raise _StepFailed("outside_workspace", str(err)) from None
        except ValueError as err:
            raise _StepFailed("bad_plan", str(err)) from None
        await self._ensure_can_move()
        solutions = await self._solve_ik(move, plan)
        for i, waypoints in enumerate(plan):
            for wp in waypoints:
                try:
                    await self._do_waypoint(wp, solutions.get((i, wp.phase)))
                except _StepFailed as err:
                    raise self._at(err, i, wp.phase) from None
                self._arm_status(move, i, wp.phase, True)

    # -- robot readiness

    async def _wait_link(self) -> None:
        if not await self.client.wait_connected(self.cfg.reconnect_wait_s):
            raise _StepFailed(
                "rosbridge_disconnected",
                f"rosbridge {self.cfg.url} not reachable for {self.cfg.reconnect_wait_s:g} s "
                f"({self.client.last_error})",
            )

    def _fresh_state(self) -> protocol.AssemblyState:
        st = self.state
        if st is None or self.ctx.clock.now_s() - self._state_t > self.cfg.state_stale_s:
            raise _StepFailed(
                "robot_state_unknown", f"no {ROBOT_STATE} for {self.cfg.state_stale_s:g} s"
            )
        return st

    async def _ensure_can_move(self) -> None:
        await self._wait_link()
        if self.state is None:
            await self._wait_for(lambda: self.state is not None, self.cfg.enable_timeout_s)
        st = self._fresh_state()
        if st.can_move:
            return
        if st.estop_pressed or not self._want_enable:
            code = "robot_stopped" if st.stopped or st.estop_pressed else "robot_disabled"
            raise _StepFailed(
                code,
                f"robot {st.describe()}; enable it (or restart the driver) after checking "
                "the table",
            )
        await self._enable()

    async def _wait_for(self, cond: Any, timeout_s: float) -> bool:
        deadline = self.ctx.clock.now_s() + timeout_s
        while not cond():
            if self.ctx.clock.now_s() >= deadline:
                return False
            await self.ctx.clock.sleep(0.01)
        return True

    async def _publish_until(
        self, topic: str, msg: dict[str, Any], cond: Any, timeout_s: float
    ) -> bool:
        """Publish ``msg`` and re-send it every ``resend_s`` until ``cond()`` or the timeout.

        Re-sending covers the ROS 1 race where a message published right after ``advertise``
        reaches no subscriber (the publisher's connections are not up yet).
        """
        deadline = self.ctx.clock.now_s() + timeout_s
        while True:
            try:
                await self.client.publish(topic, msg)
            except NotConnected:
                await self._wait_link()
                continue
            if await self._wait_for(
                cond, min(self.cfg.resend_s, max(0.0, deadline - self.ctx.clock.now_s()))
            ):
                return True
            if self.ctx.clock.now_s() >= deadline:
                return False

    async def _enable(self) -> None:
        timeout = self.cfg.enable_timeout_s
        if not await self._wait_for(lambda: self.state is not None, timeout):
            raise _StepFailed("robot_state_unknown", f"no {ROBOT_STATE} within {timeout:g} s")
        st = self._fresh_state()
        if st.estop_pressed:
            raise _StepFailed(
                "robot_stopped", f"robot {st.describe()}: release the e-stop", severity="critical"
            )
        if st.stopped or st.error:
            ok = await self._publish_until(
                SUPER_RESET, {}, lambda: self.state is not None and not self.state.stopped, timeout
            )
            if not ok:
                raise _StepFailed(
                    "robot_stopped", f"robot still {self._fresh_state().describe()} after reset"
                )
        ok = await self._publish_until(
            SUPER_ENABLE,
            protocol.bool_msg(True),
            lambda: self.state is not None and self.state.enabled,
            timeout,
        )
        if not ok:
            raise _StepFailed(
                "robot_disabled", f"{ROBOT_STATE} not enabled {timeout:g} s after {SUPER_ENABLE}"
            )
        self._want_enable = True

    # -- IK

    async def _solve_ik(
        self, move: ArmMove, plan: list[list[Waypoint]]
    ) -> dict[tuple[int, str], dict[str, float]]:
        keys = [(i, wp) for i, wps in enumerate(plan) for wp in wps if wp.position is not None]
        poses = [
            protocol.pose_stamped(pos, self.cfg.board.orientation_xyzw)
            for _, wp in keys if (pos := wp.position) is not None
        ]
        last: Exception | None = None
        for attempt in range(self.cfg.ik_retries + 1):
            try:
                values = await self.client.call_service(
                    self.ik_service, protocol.ik_request(poses), timeout_s=self.cfg.ik_timeout_s
                )
                solutions = protocol.ik_solutions(values)
                break
            except (
                ServiceTimeout,
                ServiceFailed,
                ConnectionLost,
                NotConnected,
                protocol.ProtocolError,
            ) as err:
                last = err
                self.ctx.log.warning("baxter.ik_retry", attempt=attempt + 1, error=str(err))
                if isinstance(err, ConnectionLost | NotConnected):
                    await self._wait_link()
        else:
            code = "ik_timeout" if isinstance(last, ServiceTimeout) else "ik_failed"
            raise _StepFailed(
                code,
                f"IK service {self.ik_service}: {last} (after {self.cfg.ik_retries + 1} tries)",
            )
        if len(solutions) != len(keys):
            raise _StepFailed(
                "ik_failed", f"IK answered {len(solutions)} poses for {len(keys)} asked"
            )
        out: dict[tuple[int, str], dict[str, float]] = {}
        for (i, wp), sol in zip(keys, solutions, strict=True):
            if sol is None:
                assert wp.position is not None  # keys hold only waypoints with a position
                x, y, z = wp.position
                raise self._at(
                    _StepFailed(
                        "ik_invalid",
                        f"no IK solution for the {wp.phase} pose ({x:.3f}, {y:.3f}, {z:.3f}) m",
                    ),
                    i,
                    "ik",
                )
            out[(i, wp.phase)] = sol
        for i in range(len(plan)):
            self._arm_status(move, i, "ik", True)
        return out

    # -- waypoints

    async def _do_waypoint(self, wp: Waypoint, solution: dict[str, float] | None) -> None:
        for attempt in (1, 2):
            try:
                if solution is not None:
                    await self._move_joints(solution)
                elif wp.phase == "grip":
                    await self._gripper_go(self.cfg.gripper_closed_pct, grip=True)
                else:
                    await self._gripper_go(self.cfg.gripper_open_pct, grip=False)
                return
            except _LinkDown as err:
                if attempt == 2:
                    raise _StepFailed(
                        "rosbridge_disconnected", f"{wp.phase}: link lost twice ({err})"
                    ) from None
                self.ctx.log.warning("baxter.waypoint_retry", phase=wp.phase, reason=str(err))
                await self._wait_link()

    def _check_robot(self) -> None:
        st = self._fresh_state()
        if not st.can_move:
            raise _StepFailed(
                "robot_stopped" if st.stopped or st.estop_pressed else "robot_disabled",
                f"robot {st.describe()} during motion",
                severity="critical" if st.stopped else "error",
            )

    async def _move_joints(self, target: dict[str, float]) -> None:
        names = list(target)
        cmd = protocol.joint_command(names, [target[n] for n in names])
        tol = self.cfg.joint_tolerance_rad
        period = 1.0 / self.cfg.command_rate_hz
        start_seq = self._joints_seq
        deadline = self.ctx.clock.now_s() + self.cfg.motion_timeout_s
        while True:
            self._check_robot()
            # Only joint states received after we started count: older ones may predate a reconnect.
            if self._joints_seq > start_seq and all(
                n in self.joints and abs(self.joints[n] - target[n]) <= tol for n in names
            ):
                return
            if self.ctx.clock.now_s() >= deadline:
                worst = max(names, key=lambda n: abs(self.joints.get(n, float("inf")) - target[n]))
                err = abs(self.joints.get(worst, float("inf")) - target[worst])
                raise _StepFailed(
                    "motion_timeout",
                    f"{worst} still {err:.3f} rad from target after "
                    f"{self.cfg.motion_timeout_s:g} s (tolerance {tol:g})",
                )
            try:
                await self.client.publish(self.joint_command_topic, cmd)
            except NotConnected as err:
                raise _LinkDown(str(err)) from None
            await self.ctx.clock.sleep(period)

    async def _ensure_gripper(self) -> protocol.GripperState:
        timeout = self.cfg.gripper_timeout_s
        if not await self._wait_for(lambda: self.gripper is not None, timeout):
            raise _StepFailed(
                "gripper_unavailable", f"no {self.gripper_state_topic} within {timeout:g} s"
            )
        g = self.gripper
        assert g is not None
        if g.calibrated != protocol.TRISTATE_TRUE:
            ok = await self._send_gripper(
                "calibrate",
                None,
                lambda: (
                    self.gripper is not None and self.gripper.calibrated == protocol.TRISTATE_TRUE
                ),
                resend_if=lambda: (
                    self.gripper is not None and self.gripper.moving != protocol.TRISTATE_TRUE
                ),
            )
            if not ok:
                raise _StepFailed("gripper_timeout", f"gripper not calibrated within {timeout:g} s")
        assert self.gripper is not None
        return self.gripper

    async def _send_gripper(
        self, command: str, args: dict[str, Any] | None, done: Any, *, resend_if: Any = None
    ) -> bool:
        assert self.gripper is not None
        deadline = self.ctx.clock.now_s() + self.cfg.gripper_timeout_s
        first = True
        while True:
            if first or resend_if is None or resend_if():
                self._ee_sequence += 1
                msg = protocol.end_effector_command(
                    self.gripper.id, command, args, sequence=self._ee_sequence
                )
                try:
                    await self.client.publish(self.gripper_command_topic, msg)
                except NotConnected as err:
                    raise _LinkDown(str(err)) from None
                first = False
            wait = min(self.cfg.resend_s, max(0.0, deadline - self.ctx.clock.now_s()))
            # give the state topic a moment to show that the command started
            if await self._wait_for(done, wait):
                return True
            if self.ctx.clock.now_s() >= deadline:
                return False

    async def _gripper_go(self, position: float, *, grip: bool) -> None:
        self._check_robot()
        await self._ensure_gripper()
        tol = self.cfg.gripper_tolerance_pct
        seq0 = self._gripper_seq

        def done() -> bool:
            g = self.gripper
            if g is None or self._gripper_seq <= seq0 + 1 or g.moving == protocol.TRISTATE_TRUE:
                return False
            if grip:
                return g.gripping == protocol.TRISTATE_TRUE or g.missed == protocol.TRISTATE_TRUE
            return abs(g.position - position) <= tol

        ok = await self._send_gripper("go", {"position": position}, done)
        g = self.gripper
        if grip and g is not None and g.missed == protocol.TRISTATE_TRUE:
            raise _StepFailed("grip_missed", f"gripper closed to {g.position:.0f}% without a piece")
        if not ok:
            where = f"at {g.position:.0f}%" if g is not None else "no state"
            raise _StepFailed(
                "gripper_timeout",
                f"gripper {'grip' if grip else 'open'} not confirmed within "
                f"{self.cfg.gripper_timeout_s:g} s ({where})",
            )

    # ------------------------------------------------------------------ shutdown

    async def safe_stop(self) -> None:
        """Abort any motion, hold position, show the neutral face."""
        link: asyncio.Task[None] | None = None
        if not self.client.connected:
            # run() may already be gone: open a short-lived link just to make the robot safe.
            link = self.ctx.spawn(self.client.run(), "safe-stop")
            await self._ensure_topics()
            await self.client.wait_connected(
                min(self.cfg.safe_stop_connect_s, self.cfg.connect_timeout_s)
            )
        try:
            await self._abort("safe stop")
            await self._hold()
            # bounded: a stopping daemon has a deadline, but the link must stay open until the
            # server has the face (it drops unhandled frames of a closed connection)
            await self._show_face(None, "neutral", "", barrier_s=self.cfg.safe_stop_face_s)
        finally:
            if link is not None:
                link.cancel()
                await asyncio.wait({link})  # a cancel of this task itself still propagates
