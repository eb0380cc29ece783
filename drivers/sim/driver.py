"""The simulated world: subjects, an E4, two cameras and a Baxter, on the injected clock.

One driver owns the whole world because its parts share one physical state — the pieces on the
board, the user's emotional state, what the robot's display shows. Its fake devices publish the
same events the real drivers do, so everything downstream is the real code:

* **fake E4** — EDA in µS at 4 Hz (tonic level + drift + SCRs as bi-exponential responses at the
  user's simulated arousal events + noise; :class:`emobot.perception.eda_synth.EdaStream`), BVP
  64 Hz, ACC 32 Hz, TEMP 4 Hz; optional dropouts (NaN) and off-wrist spells. Samples travel in
  packets (``EdaSamples``, ``BvpSamples``, ``AccSamples``, ``TempSamples``): EDA in packets of
  ``eda_packet_samples`` (default 1: each sample as it is taken, as the E4 streaming server
  sends its lines), the fast streams one packet per ``packet_s`` of samples (see :meth:`_e4`);
* **fake arm camera** — the physical board rendered with ArUco markers, perspective, light and
  noise (:func:`emobot.perception.board_render.render_board`), the user's hand over it while
  they move and the robot's arm while it moves; ``plugins/board_state`` reads these for real.
  Frames come at ``arm_fps_active`` for ``arm_active_s`` after anything changed on the board,
  else at ``arm_fps_idle`` — a real camera streams at 30 fps, but a static board makes the same
  reading, so the simulator does not spend CPU rendering it; a still scene's frames come from
  a few seeded patterns (``arm_frame_pool``), each rendered once, so they repeat byte for byte
  and the board-state interpreter's cache answers the repeats;
* **fake head camera** — pixels of faces cannot be simulated here: frames carry the true
  simulated expression in ``sim_expression`` (no pixels), and the face interpreter's ``sim``
  mode applies its confusion matrix;
* **fake Baxter** — executes ``ArmMove`` plans on the physical board (``baxter_step_s`` per
  pick or place; with ``grasp_failure_rate`` a grasp slips: a ``Fault`` then a retry), shows
  ``ShowFace`` (rendered with :func:`emobot.display.render_face`, kept in memory; confirmed
  with ``ShownFace``);
* **the operator** — starts each subject's session (``SessionControl(set_subject)``), resets the
  board for each game, and moves on to the next subject when the session ends.

The user model is documented in :mod:`drivers.sim.user`. Everything is seeded from the run's
seed: the same seed gives the same study, event for event.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import math
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
from pydantic import Field

from drivers.sim.user import FACES, SubjectParams, UserModel, jitter
from emobot.checkers import Position, squares
from emobot.checkers.levels import choose_move
from emobot.events import (
    Abort,
    AccSamples,
    ArmMove,
    ArmStatus,
    BvpSamples,
    DriverStatus,
    EdaSamples,
    Event,
    Fault,
    Frame,
    GameStarted,
    GameStatus,
    SessionControl,
    SessionEnded,
    ShowFace,
    ShownFace,
    SimLatentAffect,
    StepStarted,
    TempSamples,
)
from emobot.perception.board_render import BoardLook, Occluder, render_board
from emobot.perception.eda_synth import EdaStream
from emobot.plugin import Component, Context, PluginConfig

START_PIECES = squares.START_PIECES
#: rendered scenes kept per subject (a static scene's frames come one after another)
_SCENE_CACHE = 4
#: the scene's parts as seed words of its frame patterns
_PIECE_CODE = {ch: i for i, ch in enumerate(".bBwW")}
_OCCLUDER_CODE: dict[Occluder | None, int] = {None: 0, "hand": 1, "arm": 2}


class SimConfig(PluginConfig):
    subjects: int = Field(default=5, ge=1, le=999)
    #: parameters every subject starts from; each subject is then drawn around them
    defaults: SubjectParams = SubjectParams()
    #: per-subject overrides, by position (first entry → S01, ...)
    subject: list[dict[str, Any]] = Field(default_factory=list)
    subject_spread: float = Field(default=0.25, ge=0, le=2)
    #: skill levels cycled over the subjects (before jitter); empty: all use defaults
    skill_levels: tuple[Annotated[int, Field(ge=0, le=7)], ...] = Field(
        default=(1, 4, 2, 5, 3), min_length=1, max_length=999)
    pseudonym_prefix: str = Field(default="S", pattern=r"^[A-Za-z][A-Za-z0-9_-]{0,8}$")
    #: ``emobot run`` (one run per subject): subject k's slot starts at
    #: ``k × (max_session_s + between_subjects_s)``; in one runtime (the console, the real
    #: clock) the next subject sits down this long after the previous session ended
    between_subjects_s: float = Field(default=300.0, ge=0, le=86400)
    #: a session still running after this long is aborted (``sim_session_timeout``)
    max_session_s: float = Field(default=3 * 3600.0, gt=0, le=86400)
    # E4
    #: false: no fake E4 at all — the EDA comes from another driver (e.g. ``lsl_inlet``
    #: reading a lab's LSL stream); the simulated user's SCRs then go nowhere
    e4: bool = True
    eda_hz: float = Field(default=4.0, gt=0, le=1000)
    bvp_hz: float = Field(default=64.0, ge=0, le=1000, description="0 disables the stream")
    acc_hz: float = Field(default=32.0, ge=0, le=1000)
    temp_hz: float = Field(default=4.0, ge=0, le=1000)
    #: EDA samples per packet: 1 delivers each sample when it is taken (the E4 streaming
    #: server's one line per sample), so the SCR counter sees the EDA exactly when it would one
    #: sample at a time; 6 is the BLE notification's packet; larger packets wake the simulator
    #: less often (the samples are the same, only later)
    eda_packet_samples: int = Field(default=1, ge=1, le=64)
    #: BVP, ACC and TEMP: one packet per this many seconds of samples (nothing downstream
    #: decides on them, so their latency costs nothing and their event count is what matters)
    packet_s: float = Field(default=1.0, gt=0, le=60)
    eda_noise_us: float = Field(default=0.003, ge=0, le=10)
    eda_drift_us_per_min: float = Field(default=0.01, ge=-10, le=10)
    #: mean EDA dropouts (NaN spells of ``dropout_s``) per hour
    eda_dropouts_per_hour: float = Field(default=0.0, ge=0, le=3600)
    dropout_s: float = Field(default=20.0, gt=0, le=3600)
    # cameras
    arm_fps_active: float = Field(default=2.0, gt=0, le=240)
    arm_fps_idle: float = Field(default=0.05, gt=0, le=240)
    arm_fps_occluded: float = Field(default=0.34, gt=0, le=240)
    #: long enough for the reader's stable_frames (3) at arm_fps_active, plus one frame
    arm_active_s: float = Field(default=1.6, ge=0, le=3600)
    arm_width: int = Field(default=512, ge=64, le=4096)
    arm_height: int = Field(default=384, ge=64, le=4096)
    arm_perspective: float = Field(default=0.4, ge=0, le=1)
    arm_noise: float = Field(default=3.0, ge=0, le=255)
    arm_blur: float = Field(default=0.8, ge=0, le=20)
    #: the arm camera stays put over the board: one camera pose per subject (False: a new pose
    #: every frame, which exercises the reader but no lab camera does)
    arm_fixed_pose: bool = True
    #: with a fixed pose, a scene (the pieces and what is over them) is rendered once and that
    #: frame is sent again while it settles or stays occluded (its sensor noise frozen, the
    #: hand or arm held still): a fixed camera over a static scene sees the same image, and
    #: rendering it again was most of the simulator's own cost. Idle frames move on through
    #: ``arm_frame_pool``'s patterns, so a frame the reader could not read is not frozen for
    #: good (a pool of 0: each idle frame a fresh render)
    arm_cache_scenes: bool = True
    #: with a fixed pose and the scene cache, a scene's frames come from this many seeded
    #: patterns (its piece placement, light, noise and occluder drawn from a generator seeded
    #: by the run, the subject, the scene and the pattern's index): the frames that settle a
    #: scene are pattern 0, its idle frames the next pattern every ``arm_pattern_frames``, so a
    #: static scene's frames repeat byte for byte (and the board reader's cache answers them)
    #: while an unreadable pattern is still followed by a fresh one within a minute or so.
    #: 0: every idle frame a fresh render from the camera's own generator (the old numbers)
    arm_frame_pool: int = Field(default=2, ge=0, le=64)
    #: frames of a pattern before a still scene's idle frames move on to the next one (the
    #: settling frames and the first ``arm_pattern_frames - 1`` idle frames are pattern 0)
    arm_pattern_frames: int = Field(default=3, ge=1, le=1000)
    #: while a hand or the robot's arm is over the board (with the frame pool): ``"all"``
    #: renders every frame of what is under it (``arm_fps_occluded``: the pieces it moves
    #: show up in the next frame, a new render), ``"first"`` renders the scene as the hand or
    #: arm comes in and sends that frame again until it leaves — the reader refuses an
    #: occluded frame whatever the pieces under it, so one render per occlusion carries what
    #: the others did (the stable count restarts) at a fraction of the cost; ``"none"`` sends
    #: no frame while it is there (the camera's next frame is the first tick after it left):
    #: in the simulator the pieces it moved change the reading anyway, so the stable count
    #: restarts all the same — the board-state interpreter's refusal of occluded frames is
    #: then left to its own tests (``tests/plugins/test_board_state.py``)
    arm_occluded_frames: Literal["all", "first", "none"] = "all"
    head_fps: float = Field(default=2.0, gt=0, le=240)
    # robot and operator
    baxter_step_s: float = Field(default=2.5, gt=0, le=600)
    grasp_failure_rate: float = Field(default=0.02, ge=0, le=0.9)
    display_latency_s: float = Field(default=0.2, ge=0, le=60)
    board_reset_s: float = Field(default=10.0, ge=0, le=3600)
    keep_face_images: int = Field(default=4, ge=0, le=1000, description="last ShowFace images kept")


class SimWorld(Component[SimConfig]):
    """The simulated lab (see the module docstring)."""

    Config: ClassVar[type[PluginConfig]] = SimConfig
    consumes: ClassVar[tuple[type[Event], ...]] = (
        ShowFace, ArmMove, Abort, GameStarted, GameStatus, SessionEnded, StepStarted,
    )
    emits: ClassVar[tuple[type[Event], ...]] = (
        SessionControl,
        EdaSamples,
        BvpSamples,
        AccSamples,
        TempSamples,
        Frame,
        ArmStatus,
        ShownFace,
        DriverStatus,
        Fault,
        Abort,
        SimLatentAffect,
    )
    role = "sensor"
    hardware = False
    #: the cameras whose frames it emits (checked against the interpreters' ``camera``)
    cameras: ClassVar[tuple[str, ...]] = ("arm", "head")

    def __init__(self, config: SimConfig, ctx: Context) -> None:
        super().__init__(config, ctx)
        self.cfg = config
        self.rng = np.random.default_rng(ctx.seed)
        self.look = BoardLook()
        self._scene_changed = asyncio.Event()  # set when the pieces or the occluder change
        self._board = START_PIECES
        self.occluder: Occluder | None = None
        self.active_until_s = 0.0
        self.user: UserModel | None = None
        self.subject: str | None = None
        self.status: GameStatus | None = None
        self.user_color = "black"
        self.robot_level = 0
        self.face_images: list[tuple[str, np.ndarray]] = []
        self.shown_face = "neutral"
        self._session_over = asyncio.Event()
        self._board_ready = asyncio.Event()
        self._board_ready.set()
        self._work: asyncio.Queue[tuple[str, Any]] = asyncio.Queue()
        self._eda: EdaStream | None = None
        self._e4_state: _E4 | None = None
        self._arm_seq = 0
        self._head_seq = 0
        self._user_ply = -1
        self.subjects_done = 0
        self._owned: set[asyncio.Task[Any]] = set()

    # ------------------------------------------------------------------ subjects

    def subject_params(self, index: int) -> SubjectParams:
        base = self.cfg.defaults
        if self.cfg.skill_levels:
            base = base.model_copy(
                update={"skill_level": self.cfg.skill_levels[index % len(self.cfg.skill_levels)]}
            )
        params = jitter(
            base, np.random.default_rng([self.ctx.seed, index, 1]), self.cfg.subject_spread
        )
        if index < len(self.cfg.subject):
            params = SubjectParams.model_validate(
                {**params.model_dump(), **self.cfg.subject[index]}
            )
        return params

    def pseudonym(self, index: int) -> str:
        return f"{self.cfg.pseudonym_prefix}{index + 1:02d}"

    def indices(self) -> list[int]:
        """The subjects this process simulates: all of them, or its share of a split run.

        ``emobot run`` simulates each subject in its own run (``run_info["subject_indices"]``:
        that one index, its clock starting at the subject's slot, see
        :func:`emobot.cli.run_subjects.schedule`), so that a subject's session does not depend
        on the subjects before it and several run at once.
        """
        share = self.ctx.run_info.get("subject_indices")
        if share is None:
            return list(range(self.cfg.subjects))
        bad = [i for i in share if not 0 <= i < self.cfg.subjects]
        if bad:
            raise ValueError(f"subject indices {bad} outside the study's {self.cfg.subjects}")
        return list(share)

    async def run(self) -> None:
        share = self.indices()
        whole = len(share) == self.cfg.subjects
        who = ", ".join(self.pseudonym(i) for i in share)
        self.ctx.emit(DriverStatus, driver=self.ctx.name, status="running",
                      detail=f"simulating {self.cfg.subjects} subjects" if whole
                      else f"simulating {who} of {self.cfg.subjects} subjects")
        for n, index in enumerate(share):
            if n:
                await self.ctx.clock.sleep(self.cfg.between_subjects_s)
            await self._run_subject(index)
            self.subjects_done += 1
        self.ctx.emit(DriverStatus, driver=self.ctx.name, status="stopped",
                      detail="study complete" if whole else f"{who} done")

    async def _run_subject(self, index: int) -> None:
        params = self.subject_params(index)
        self.user = UserModel(params, np.random.default_rng([self.ctx.seed, index, 2]))
        self.user.t_s = self.ctx.clock.now_s()
        self.subject = self.pseudonym(index)
        c = self.cfg
        self._eda = EdaStream(sampling_rate_hz=c.eda_hz, tonic_us=params.tonic_us,
                              drift_us_per_s=c.eda_drift_us_per_min / 60, noise_us=c.eda_noise_us,
                              seed=int(self.rng.integers(2**31)), t0_s=self.ctx.clock.now_s())
        self._session_over.clear()
        self.board = START_PIECES
        self.status = None
        async with asyncio.TaskGroup() as tg:
            tasks = [
                *([tg.create_task(self._e4(), name="sim:e4")] if c.e4 else []),
                tg.create_task(self._arm_camera(), name="sim:arm_camera"),
                tg.create_task(self._head_camera(), name="sim:head_camera"),
                tg.create_task(self._worker(), name="sim:world"),
            ]
            self.ctx.emit(SessionControl, action="set_subject", subject=self.subject)
            try:
                async with asyncio.timeout(c.max_session_s):
                    await self._session_over.wait()
            except TimeoutError:
                self.ctx.emit(
                    Fault,
                    code="sim_session_timeout",
                    severity="warning",
                    component="sim",
                    message=f"{self.subject}: session exceeded {c.max_session_s}s",
                )
                self.ctx.emit(Abort, reason="simulated session too long", scope="session")
                await self._session_over.wait()
            for t in [*tasks, *self._owned]:
                t.cancel()
        while not self._work.empty():
            self._work.get_nowait()
        self.user = None
        self.subject = None

    # ------------------------------------------------------------------ bus events

    async def handle(self, event: Event) -> None:
        match event:
            case SessionEnded(subject=s) if s == self.subject:
                self._session_over.set()
            case _ if self.subject is None:
                return
            case StepStarted() if self.user is not None and event.subject == self.subject:
                self._latent_affect(event)
            case _:
                # Everything that takes time runs in the world's worker, in arrival order.
                self._work.put_nowait(("event", event))

    def _latent_affect(self, step: StepStarted) -> None:
        """Simulator ground truth at a decision point (``SimLatentAffect``), at once: the
        state at the very instant the session observed the evidence."""
        assert self.user is not None
        v, a, probs = self.user.latent_at(self.ctx.clock.now_s())
        p = tuple(float(x) for x in probs)
        self.ctx.emit(SimLatentAffect, subject=step.subject, game_id=step.game_id, step=step.step,
                      valence=float(np.clip(v, -1.0, 1.0)), arousal=float(np.clip(a, 0.0, 1.0)),
                      p_emotion=p, emotion=FACES[int(np.argmax(probs))], aroused=a >= 0.5)

    async def _worker(self) -> None:
        while True:
            _, event = await self._work.get()
            match event:
                case GameStarted():
                    await self._on_game_started(event)
                case GameStatus():
                    await self._on_status(event)
                case ShowFace():
                    self._spawn(self._show_face(event))
                case ArmMove():
                    await self._execute(event)
                case _:
                    pass

    def _spawn(self, coro: Any) -> None:
        # The world owns these short tasks (a user's turn, a display update) and cancels them
        # when the subject leaves; the set keeps them referenced until they finish.
        task = self.ctx.spawn(coro, "owned")
        self._owned.add(task)
        task.add_done_callback(self._owned.discard)

    # ------------------------------------------------------------------ game side

    async def _on_game_started(self, event: GameStarted) -> None:
        self.user_color = event.user_color
        self.robot_level = event.level
        self._user_ply = -1

    async def _set_up(self, pieces: str) -> None:
        """The operator sets the pieces up for a new game, hands over the board."""
        if self.board == pieces:
            return
        self._board_ready.clear()
        self._set_occluder("hand")
        await self.ctx.clock.sleep(self.cfg.board_reset_s)
        self.board = pieces
        self._set_occluder(None)
        self._board_ready.set()

    async def _on_status(self, status: GameStatus) -> None:
        prev, self.status = self.status, status
        if prev is None or prev.game_id != status.game_id:
            await self._set_up(Position.from_fen(status.fen).pieces())
        assert self.user is not None
        now = self.ctx.clock.now_s()
        self.robot_level = status.level
        if prev is not None and prev.game_id == status.game_id and status.ply > prev.ply:
            if status.last_mover == "user":
                self._e4_catch_up()
                self.user.on_material(now, captured_by_user=status.captured, lost_by_user=0,
                                      score=status.score)
            elif status.last_mover == "robot":
                self._e4_catch_up()
                self.user.on_material(now, captured_by_user=0, lost_by_user=status.captured,
                                      score=status.score)
                self.user.on_robot_move(now, status.level)
        if status.over:
            self._e4_catch_up()
            self.user.on_game_over(now, status.result)
            return
        if status.turn == "user" and status.ply != self._user_ply:
            self._user_ply = status.ply
            self._spawn(self._user_turn(status))

    async def _user_turn(self, status: GameStatus) -> None:
        assert self.user is not None
        await self._board_ready.wait()
        pos = Position.from_fen(status.fen)
        moves = pos.legal_moves()
        if not moves:
            return
        await self.ctx.clock.sleep(self.user.think_time_s(len(moves)))
        if self.status is None or self.status.event_id != status.event_id:
            return  # the game moved on (abort, new game) while the user was thinking
        user = self.user
        assert user is not None
        move = await self.ctx.clock.run_blocking(
            lambda: choose_move(pos, user.p.skill_level, user.move_rng()))
        self._set_occluder("hand")
        await self.ctx.clock.sleep(self.user.p.move_s)
        self.board = pos.apply(move).pieces()
        self._set_occluder(None)

    async def _show_face(self, cmd: ShowFace) -> None:
        from emobot.display import render_face

        image = render_face(cmd.face, cmd.message)
        if self.cfg.keep_face_images:
            self.face_images = [
                *self.face_images[-(self.cfg.keep_face_images - 1) :],
                (cmd.face, image),
            ]
        await self.ctx.clock.sleep(self.cfg.display_latency_s)
        self.shown_face = cmd.face
        self.ctx.emit(ShownFace, face=cmd.face, message=cmd.message, cause_id=cmd.event_id)
        if self.user is not None:
            self._e4_catch_up()
            self.user.on_robot_face(self.ctx.clock.now_s(), cmd.face)

    async def _execute(self, plan: ArmMove) -> None:
        """The fake Baxter: pick and place, with the arm over the board, slipping sometimes."""
        held: str | None = None
        self._set_occluder("arm")
        for i, step in enumerate(plan.steps):
            while True:
                await self.ctx.clock.sleep(self.cfg.baxter_step_s)
                if step.action == "pick" and self.rng.random() < self.cfg.grasp_failure_rate:
                    self.ctx.emit(ArmStatus, move=plan.move, step_index=i, phase="grip", ok=False,
                                  detail="grasp slipped; retrying", cause_id=plan.event_id)
                    self.ctx.emit(Fault, code="arm_grasp_failed", severity="warning",
                                  component="sim.baxter", message=f"{plan.move}: grasp at square "
                                  f"{step.square} slipped, retrying", cause_id=plan.event_id)
                    continue
                break
            if step.action == "pick":
                # from the bin: a spare man to stack on a crowned one
                held = "x" if step.square is None else self.board[step.square - 1]
                if step.square is not None:
                    self.board = _put(self.board, step.square, ".")
            elif not step.bin:
                assert step.square is not None and held is not None
                here = self.board[step.square - 1]
                if held == "x" and here in "bw":
                    self.board = _put(self.board, step.square, here.upper())  # stacked: a king
                elif held != "x":
                    self.board = _put(self.board, step.square, held)
                held = None
            else:
                held = None
            self.ctx.emit(ArmStatus, move=plan.move, step_index=i, phase=step.action, ok=True,
                          cause_id=plan.event_id)
        if plan.crown and not any(st.action == "pick" and st.square is None for st in plan.steps):
            # crowning left to the operator (game crown_mode = "operator"): they stack it now
            dest = plan.path[-1]
            self.board = _put(self.board, dest, self.board[dest - 1].upper())
        self._set_occluder(None)
        self.ctx.emit(ArmStatus, move=plan.move, step_index=-1, phase="done", ok=True,
                      cause_id=plan.event_id)

    @property
    def board(self) -> str:
        """The pieces on the physical board (``.bBwW`` per square)."""
        return self._board

    @board.setter
    def board(self, pieces: str) -> None:
        self._board = pieces
        self._scene_changed.set()

    def _set_occluder(self, kind: Occluder | None) -> None:
        self.occluder = kind
        self.active_until_s = self.ctx.clock.now_s() + self.cfg.arm_active_s
        self._scene_changed.set()

    # ------------------------------------------------------------------ devices

    async def _e4(self) -> None:
        """The fake E4: samples taken at every EDA tick, published in packets.

        The E4 wakes only when a packet is due (every ``eda_packet_samples`` EDA ticks, and
        every ``packet_s`` for BVP/ACC/TEMP) and takes the samples of the ticks since then in
        one go (:class:`_E4`); before anything changes the simulated user's state (a capture,
        the robot's face or move, the game's end) the world has it take the ticks up to that
        instant first, so each tick sees the arousal of its own instant. Every tick draws its
        SCR trigger (and amplitude) and its EDA sample from the E4's own generators in tick
        order, so the EDA is the same sample for sample whatever the packet sizes. At the
        session's end a partial packet is dropped: the subject has gone.
        """
        c = self.cfg
        assert self._eda is not None and self.user is not None
        clock = self.ctx.clock
        e4 = _E4(c, self._eda, self.user, self.ctx.emit, clock.now_s(), clock.now_ns(),
                 np.random.default_rng([self.ctx.seed, self.subjects_done, 3]),
                 np.random.default_rng([self.ctx.seed, self.subjects_done, 6]))
        self._e4_state = e4
        try:
            while True:
                await clock.sleep(e4.next_due_s() - clock.now_s())
                e4.catch_up(clock.now_s())
        finally:
            self._e4_state = None

    def _e4_catch_up(self) -> None:
        """Let the fake E4 take its samples up to now (before the user's state changes)."""
        if self._e4_state is not None:
            self._e4_state.catch_up(self.ctx.clock.now_s())

    async def _arm_camera(self) -> None:
        """Render the board when the scene changes, then at ``arm_fps_active`` while it settles
        (``arm_active_s``), at ``arm_fps_occluded`` while a hand or the arm is over it, and at
        ``arm_fps_idle`` otherwise. A real camera streams at 30 fps; a static board gives the
        same reading, so the simulator spends no CPU rendering it again and again: with
        ``arm_cache_scenes`` a scene seen before is not rendered again while it settles or is
        occluded, its frame is sent once more (the pixels are the same object, read-only).
        With ``arm_frame_pool`` the frames are drawn from per-scene seeded patterns (see
        :attr:`SimConfig.arm_frame_pool`) and kept by (scene, pattern)."""
        c = self.cfg
        clock = self.ctx.clock
        rng = np.random.default_rng([self.ctx.seed, self.subjects_done, 4])
        pose_seed = int(rng.integers(2**31)) if c.arm_fixed_pose else None
        caching = c.arm_cache_scenes and c.arm_fixed_pose
        pool = c.arm_frame_pool if caching else 0
        # (scene, pattern) -> its frame; pattern -1: a fresh render (pool 0)
        cache: dict[tuple[str, Occluder | None, int], np.ndarray] = {}
        keep = max(_SCENE_CACHE, 4 * pool)
        last_scene: tuple[str, Occluder | None] | None = None
        pattern = idle = 0
        freeze = pool and c.arm_occluded_frames == "first"
        skip_occluded = c.arm_occluded_frames == "none"
        t_last = -math.inf
        while True:
            scene = (self.board, self.occluder)
            if skip_occluded and scene[1] is not None:
                since = t_last if math.isfinite(t_last) else clock.now_s()
                await self._until_next_frame(since, math.inf, scene, wait_occluded=True)
                continue
            if freeze and last_scene is not None and scene[1] is not None \
                    and last_scene[1] == scene[1]:
                scene = last_scene  # the same occlusion: its first frame again
            settling = self.occluder is not None or clock.now_s() < self.active_until_s
            if pool:
                if scene != last_scene:
                    pattern = idle = 0
                elif not settling:
                    idle += 1
                    pattern = (idle // c.arm_pattern_frames) % pool
                last_scene = scene
                key = (*scene, pattern)
                image = cache.get(key)
            else:
                key = (*scene, -1)
                image = cache.get(key) if caching and settling else None
            if image is None:
                draw = rng if not pool else np.random.default_rng(
                    [self.ctx.seed, self.subjects_done, 5, pattern,
                     _OCCLUDER_CODE[scene[1]], *(_PIECE_CODE[p] for p in scene[0])])
                rendered: np.ndarray = await clock.run_blocking(functools.partial(
                    render_board, scene[0], rng=draw, width=c.arm_width, height=c.arm_height,
                    perspective=c.arm_perspective, blur=c.arm_blur, noise=c.arm_noise,
                    occluder=scene[1], config=self.look, pose_seed=pose_seed))
                image = rendered
                if caching:
                    rendered.setflags(write=False)  # shared by every frame of this scene
                    if len(cache) >= keep:
                        del cache[next(iter(cache))]
                    cache[key] = rendered
            self._arm_seq += 1
            self.ctx.emit(Frame, camera="arm", seq=self._arm_seq, width=c.arm_width,
                          height=c.arm_height, image=image)
            now = t_last = clock.now_s()
            if self.occluder is not None:
                period = 1 / c.arm_fps_occluded
            elif now < self.active_until_s:
                period = 1 / c.arm_fps_active
            else:
                period = 1 / c.arm_fps_idle
            await self._until_next_frame(now, now + period, scene, wait_occluded=bool(pool))

    async def _until_next_frame(self, t_frame: float, deadline: float,
                                scene: tuple[str, Occluder | None], *,
                                wait_occluded: bool) -> None:
        """Wait for the camera's next frame: the deadline, or the first camera tick (at
        ``arm_fps_active`` from the last frame) after the scene changed. The world announces
        each change (``_scene_changed``), so the camera does not wake at every tick to look.
        With ``wait_occluded``, pieces moved under the hand or arm wait for the deadline."""
        clock = self.ctx.clock
        tick = 1 / self.cfg.arm_fps_active

        def changed() -> bool:
            now = (self.board, self.occluder)
            return now != scene and not (wait_occluded and now[1] is not None
                                         and scene[1] is not None)

        while True:
            self._scene_changed.clear()
            if changed():
                # filmed at the next tick after the change (the tick the camera is on counts)
                k = math.ceil((clock.now_s() - t_frame) / tick - 1e-9)
                at = min(deadline, t_frame + max(k, 1) * tick)
                await clock.sleep(max(0.0, at - clock.now_s()))
                return
            left = deadline - clock.now_s()
            if left <= 1e-9:
                return
            if math.isinf(left):  # no deadline: until the scene changes
                await self._scene_changed.wait()
                continue
            try:
                async with asyncio.timeout(left):
                    await self._scene_changed.wait()
            except TimeoutError:
                return

    async def _head_camera(self) -> None:
        c = self.cfg
        clock = self.ctx.clock
        while True:
            assert self.user is not None
            label = self.user.expression_at(clock.now_s())
            self._head_seq += 1
            self.ctx.emit(Frame, camera="head", seq=self._head_seq, width=0, height=0,
                          sim_expression=label)
            await clock.sleep(1 / c.head_fps)

    async def safe_stop(self) -> None:
        for task in list(self._owned):
            task.cancel()
        with contextlib.suppress(Exception):
            await asyncio.gather(*self._owned, return_exceptions=True)


class _E4:
    """The fake E4's samples, tick by tick, taken in batches (see :meth:`SimWorld._e4`)."""

    def __init__(self, c: SimConfig, eda: EdaStream, user: UserModel, emit: Any, t0_s: float,
                 t0_ns: int, rng: np.random.Generator, noise_rng: np.random.Generator) -> None:
        self.c, self.eda, self.user, self.emit = c, eda, user, emit
        self.t0_s, self.t0_ns, self.rng, self.noise_rng = t0_s, t0_ns, rng, noise_rng
        self.period_s = 1.0 / c.eda_hz
        self.tick = 0  # the next tick to take
        self.dropout_until = -1.0
        self.values: list[float] = []  # EDA samples of the packet being filled
        self.first = 0  # its first tick
        self.fast_every = max(1, round(c.packet_s * c.eda_hz))  # EDA ticks per fast packet
        self.streams = [_FastStream(name, hz, t0_ns) for name, hz in
                        (("bvp", c.bvp_hz), ("acc", c.acc_hz), ("temp", c.temp_hz)) if hz > 0]

    def next_due_s(self) -> float:
        """When the next packet is complete: the time of its last tick."""
        n, f, i = self.c.eda_packet_samples, self.fast_every, self.tick
        last = min(i + (-(i + 1)) % n, i + (-(i + 1)) % f if self.streams else i + n)
        return self.t0_s + last * self.period_s

    def catch_up(self, now_s: float) -> None:
        """Take every tick up to ``now_s``; publish each packet its last tick completes.

        Two passes: the ticks' SCR triggers, amplitudes and dropout draws first, one tick after
        the other from the E4's generator (as a tick-by-tick loop draws them), then the EDA of
        all those ticks in one call (:meth:`EdaStream.next_samples`, the same values whatever
        the batch) and the packets in tick order. Nothing else happens in between: the world
        catches up before it changes the user's state, so the ticks' arousal is fixed here."""
        c, eda, user, rng = self.c, self.eda, self.user, self.rng
        period, t0 = self.period_s, self.t0_s
        dropouts = c.eda_dropouts_per_hour * period / 3600
        first = i = self.tick
        arousals: list[float] = []
        drop: list[bool] = []
        while True:
            dev_t = i * period
            t = t0 + dev_t
            if t > now_s + 1e-9:
                break
            arousal = user.arousal_at(t)
            arousals.append(arousal)
            if rng.random() < user.scr_rate_per_s(arousal) * period:
                eda.trigger(t, user.scr_amplitude(rng))
            if dropouts and rng.random() < dropouts:
                self.dropout_until = t + c.dropout_s
            drop.append(t < self.dropout_until)
            i += 1
        if i == first:
            return
        values = eda.next_samples(i - first, drop)
        n = c.eda_packet_samples
        for k, arousal in enumerate(arousals):
            tick = first + k
            self.values.append(values[k])
            for stream in self.streams:
                stream.take(tick * period, arousal)
            self.tick = tick + 1
            if len(self.values) >= n:
                first_s = self.first * period
                self.emit(EdaSamples, t0_ns=self.t0_ns + round(first_s * 1e9), rate_hz=c.eda_hz,
                          device_t0_s=round(first_s, 6), values_us=tuple(self.values))
                self.values, self.first = [], self.tick
            if self.tick % self.fast_every == 0:
                for stream in self.streams:
                    stream.publish(self.emit, self.noise_rng)


class _FastStream:
    """BVP, ACC or TEMP of the fake E4: samples taken at each EDA tick, published in packets.

    At every tick :meth:`take` notes the samples whose device time has come (and, for BVP, the
    arousal of the tick that took them); :meth:`publish` computes the packet's values in one
    go, its sensor noise drawn for the whole packet from the streams' own generator (apart
    from the SCR triggers' stream of random numbers, so the packet size does not move an SCR):
    BVP a two-harmonic pulse whose rate follows the arousal, ACC gravity plus noise, TEMP a
    slow drift around 33 °C.
    """

    __slots__ = ("arousal", "count", "first", "hz", "kind", "name", "t0_ns")

    def __init__(self, name: str, hz: float, t0_ns: int) -> None:
        self.name, self.hz, self.t0_ns = name, hz, t0_ns
        self.kind = {"bvp": BvpSamples, "acc": AccSamples, "temp": TempSamples}[name]
        self.count = 0  # samples taken so far
        self.first = 0  # index of the first sample not yet published
        self.arousal: list[tuple[int, float]] = []  # (samples, arousal) per tick

    def take(self, dev_t: float, arousal: float) -> None:
        due = int(dev_t * self.hz + 1e-9) + 1  # samples with device time <= now
        n = due - self.count
        if n <= 0:
            return
        if self.name == "bvp":
            self.arousal.append((n, arousal))
        self.count = due

    def publish(self, emit: Any, rng: np.random.Generator) -> None:
        n = self.count - self.first
        if n == 0:
            return
        dev_t = np.arange(self.first, self.count) / self.hz
        fields: dict[str, tuple[float, ...]]
        if self.name == "bvp":
            counts, levels = zip(*self.arousal, strict=True)
            rate = 1.1 + 0.3 * np.repeat(levels, counts)  # heart rate in beats per second
            phase = 2 * np.pi * rate * dev_t
            values = np.round(40 * np.sin(phase) + 15 * np.sin(2 * phase + 0.8)
                              + rng.normal(0, 2, n), 3)
            fields = {"values": tuple(values.tolist())}
        elif self.name == "acc":
            noise = rng.normal(0, 0.02, (3, n))
            noise[2] += 1.0
            xyz = np.round(noise, 4).tolist()
            fields = {"x_g": tuple(xyz[0]), "y_g": tuple(xyz[1]), "z_g": tuple(xyz[2])}
        else:
            fields = {"values_c": tuple(np.round(33.0 + 0.3 * np.sin(dev_t / 600), 3).tolist())}
        first_s = self.first / self.hz
        emit(self.kind, t0_ns=self.t0_ns + round(first_s * 1e9), rate_hz=self.hz,
             device_t0_s=round(first_s, 6), **fields)
        self.first = self.count
        self.arousal.clear()


def _put(pieces: str, square: int, ch: str) -> str:
    return pieces[: square - 1] + ch + pieces[square:]
