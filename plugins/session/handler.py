"""The interaction step machine (DESIGN §4).

Sessions and games
    ``SessionControl(set_subject)`` starts a session (``SessionStarted``) and its first game
    (``GameStarted``); after each game over the next one starts ``between_games_s`` later, until
    ``games_per_session`` games were played, then ``SessionEnded``. Who moves first follows
    ``first_move`` (the user plays Black when moving first: Black always moves first).

User moves
    Game control owns the rules: it judges every stable arm-camera reading on the user's turn
    (``BoardVerdict``) and plays a legal one (``UserMoved``, ``GameStatus``). The session only
    reacts to the verdict: ``illegal`` is a ``Fault(code="board_mismatch")`` (once per reading):
    the robot shows neutral, asks for the board to be checked, and never acts on it.

Decision points
    At the start of each robot turn (and at game start if the robot moves first): GS from the
    game score, FE the most frequent face label since the previous decision (none: the last
    known, else neutral), n the SCR peaks since then, PA present if n >= ``arousal_min_peaks``
    (a stale or absent EDA stream gives absent and flags the step). The previous step's
    transition completes with r = (GameScore + 2*EmoScore)/3 and is logged (``Transition``),
    then ``StepStarted`` asks the policy for the next action. At game over the final state is
    observed and the last transition is logged with ``terminal = True``.
"""

from __future__ import annotations

import asyncio
import random
from collections import Counter
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from emobot import belief, spaces
from emobot.events import (
    Abort,
    ArousalState,
    BoardVerdict,
    Event,
    FaceEmotion,
    FaceLabel,
    Fault,
    GameStarted,
    GameStatus,
    RobotAction,
    ScrPeak,
    SessionControl,
    SessionEnded,
    SessionStarted,
    ShowFace,
    StepStarted,
    Transition,
)
from emobot.plugin import Component, Context, PluginConfig


class BeliefConfig(BaseModel):
    """``[session.belief]``: the numbers of :class:`emobot.belief.AffectModel`."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    confusion: belief.Confusion = belief.DEFAULT_CONFUSION
    emotion_stay: float = Field(default=0.7, ge=0, le=1)
    arousal_stay: float = Field(default=0.8, ge=0, le=1)
    scr_rate_calm_per_min: float = Field(default=0.3, ge=0, le=60, allow_inf_nan=False)
    scr_rate_aroused_per_min: float = Field(default=3.5, ge=0, le=60, allow_inf_nan=False)
    hit_rate: float = Field(default=0.85, ge=0, le=1)
    false_per_min: float = Field(default=0.05, ge=0, le=60, allow_inf_nan=False)

    @model_validator(mode="after")
    def _valid(self) -> BeliefConfig:
        self.model()  # AffectModel checks that the rows are distributions
        return self

    def model(self) -> belief.AffectModel:
        return belief.AffectModel(**self.model_dump())


class SessionConfig(PluginConfig):
    games_per_session: int = Field(default=1, ge=1, le=1000)
    #: no new game starts once the session has lasted this long (None: play all the games)
    session_budget_s: float | None = Field(default=None, gt=0, le=86400)
    between_games_s: float = Field(default=20.0, ge=0, le=86400)
    #: who moves first in each game: always the user, always the robot, or alternating
    #: "random": as if the user chose, seeded (the paper: participants chose the first player)
    first_move: Literal["user", "robot", "alternate", "random"] = "random"
    start_level: int = Field(default=3, ge=0, le=7)  # emobot.checkers.levels.LEVELS
    #: keep the difficulty reached in a game for the next game of the same session
    carry_level: bool = True
    arousal_min_peaks: int = Field(default=1, ge=1, le=1000)
    mismatch_message: str = "Please check the board: I cannot read that move."
    #: the affect belief filter's model (emobot.belief; the POMDP option, state.encoding)
    belief: BeliefConfig = Field(default_factory=lambda: BeliefConfig())




@dataclass
class _Step:
    index: int
    state: int
    started: StepStarted
    action: RobotAction | None = None


@dataclass
class _GameState:
    game_id: int
    user_color: Literal["black", "white"]
    status: GameStatus | None = None
    step: _Step | None = None
    steps: int = 0
    finished: bool = False
    decided_ply: int = -1


@dataclass
class _Window:
    faces: Counter[str] = field(default_factory=Counter)
    peaks: int = 0


class SessionMachine(Component[SessionConfig]):
    """Sessions, games, board-mismatch reports and decision points."""

    Config: ClassVar[type[PluginConfig]] = SessionConfig
    consumes: ClassVar[tuple[type[Event], ...]] = (
        SessionControl, Abort, GameStatus, BoardVerdict, FaceEmotion, ScrPeak, ArousalState,
        RobotAction,
    )
    emits: ClassVar[tuple[type[Event], ...]] = (
        SessionStarted, SessionEnded, GameStarted, StepStarted, Transition, Fault,
        ShowFace,
    )
    queue_size = 4096

    def __init__(self, config: SessionConfig, ctx: Context) -> None:
        super().__init__(config, ctx)
        self.cfg = config
        self.subject: str | None = None
        self.session_id = ""
        self.games_played = 0
        self.session_started_s = 0.0
        # A replay of one session resumes the recorded counters (see SessionStarted.ids).
        self.next_game_id = int(ctx.run_info.get("resume_ids", {}).get("first_game_id", 0))
        self.level = self.cfg.start_level
        self.game: _GameState | None = None
        self.window = _Window()
        self.last_face: FaceLabel | None = None
        self.eda_flag: str | None = None
        self.paused = False
        self._deferred: GameStatus | None = None
        self._next_game: asyncio.Task[None] | None = None
        self._mismatched: str | None = None
        self._rng = random.Random(self.ctx.seed)
        self.affect = belief.BeliefFilter(self.cfg.belief.model())
        self.current_belief: tuple[float, ...] | None = None
        self._evidence_since_ns = ctx.clock.now_ns()

    # ------------------------------------------------------------------ events

    async def handle(self, event: Event) -> None:
        match event:
            case FaceEmotion(label=label) if label is not None:
                self.window.faces[label] += 1
                self.last_face = label
            case ScrPeak():
                self.window.peaks += 1
            case ArousalState(signal=signal):
                self.eda_flag = None if signal == "ok" else f"eda_{signal}"
            case SessionControl(action="set_subject", subject=subject) if subject:
                self._start_session(subject, event)
            case SessionControl(action="ack_board"):
                # The operator put the board right: judge the next stable reading afresh.
                self._mismatched = None
                self.ctx.log.info("session.board_acknowledged")
            case SessionControl(action="pause"):
                self.paused = True
            case SessionControl(action="resume"):
                self.paused = False
                if self._deferred is not None:
                    status, self._deferred = self._deferred, None
                    self._on_status(status)
            case Abort(scope="session"):
                self._end_session("aborted")
            case GameStatus():
                self._on_status(event)
            case BoardVerdict():
                self._on_verdict(event)
            case RobotAction():
                if self.game and self.game.step and event.step == self.game.step.index:
                    self.game.step.action = event

    # ------------------------------------------------------------------ sessions

    def _start_session(self, subject: str, cause: Event) -> None:
        if self.subject is not None:
            self._end_session("replaced")
        self.subject = subject
        stamp = datetime.fromtimestamp(self.ctx.clock.wall_ns() / 1e9, tz=UTC).strftime(
            "%Y%m%dT%H%M%S"
        )
        self.session_id = f"{stamp}"
        self.games_played = 0
        self.session_started_s = self.ctx.clock.now_s()
        self.level = self.cfg.start_level
        self.window = _Window()
        self.last_face = None
        self.eda_flag = None
        self.affect.reset()
        self._evidence_since_ns = self.ctx.clock.now_ns()
        # Each session draws from its own stream, so its recording replays on its own.
        self._rng = random.Random(f"{self.ctx.seed}:{subject}:{self.session_id}")
        self.ctx.emit(SessionStarted, subject=subject, session_id=self.session_id,
                      seeds={"master": int(self.ctx.run_info.get("master_seed", 0))},
                      ids={"first_game_id": self.next_game_id}, cause_id=cause.event_id)
        self._start_game()

    def _end_session(self, reason: str) -> None:
        if self.subject is None:
            return
        if self._next_game is not None:
            self._next_game.cancel()
            self._next_game = None
        self.ctx.emit(SessionEnded, subject=self.subject, session_id=self.session_id, reason=reason)
        self.subject = None
        self.game = None

    def _start_game(self) -> None:
        assert self.subject is not None
        n = self.games_played
        if self.cfg.first_move == "random":
            user_first = bool(self._rng.random() < 0.5)
        else:
            user_first = {"user": True, "robot": False, "alternate": n % 2 == 0}[
                self.cfg.first_move
            ]
        user_color: Literal["black", "white"] = "black" if user_first else "white"
        self.game = _GameState(self.next_game_id, user_color)
        self.next_game_id += 1
        self._mismatched = None
        self.ctx.emit(GameStarted, game_id=self.game.game_id, subject=self.subject,
                      user_color=user_color, robot_first=not user_first, level=self.level)

    async def _start_game_later(self) -> None:
        await self.ctx.clock.sleep(self.cfg.between_games_s)
        self._next_game = None
        if self.subject is not None:
            self._start_game()

    # ------------------------------------------------------------------ game flow

    def _on_status(self, status: GameStatus) -> None:
        g = self.game
        if g is None or status.game_id != g.game_id or g.finished:
            return
        g.status = status
        self.level = status.level
        if status.over:
            self._finish_game(status)
            return
        if status.turn == "robot" and status.ply != g.decided_ply:
            if self.paused:
                self._deferred = status
                return
            self._decide(status)

    def _update_belief(self, eda_ok: bool) -> tuple[float, ...]:
        """Fold this interval's faces and SCRs into the affect belief (emobot.belief)."""
        now = self.ctx.clock.now_ns()
        interval_s = (now - self._evidence_since_ns) / 1e9
        self._evidence_since_ns = now
        b = self.affect.step(dict(self.window.faces), self.window.peaks, interval_s, eda_ok=eda_ok)
        return tuple(round(float(x), 6) for x in b)

    def _observe(self, status: GameStatus) -> tuple[int, str, FaceLabel, str, int, list[str]]:
        flags: list[str] = []
        gs = spaces.situation(status.score)
        if self.window.faces:
            # most frequent; ties broken by the documented FE order, deterministically
            best = max(self.window.faces.values())
            fe: FaceLabel = next(f for f in spaces.FE if self.window.faces.get(f) == best)
        else:
            fe = self.last_face or "neutral"
            flags.append("no_face" if self.last_face is None else "face_carried")
        n = self.window.peaks
        present = n >= self.cfg.arousal_min_peaks
        if self.eda_flag is not None:
            flags.append(self.eda_flag)
            if self.eda_flag in ("eda_stale", "eda_no_signal"):
                present = False
                n = 0
        pa = "present" if present else "absent"
        self.current_belief = self._update_belief(
            self.eda_flag not in ("eda_stale", "eda_no_signal")
        )
        self.window = _Window()
        return spaces.state_index(gs, fe, pa), gs, fe, pa, n, flags

    def _complete_previous(self, g: _GameState, state: int, gs: str, fe: str, n: int,
                           flags: list[str], terminal: bool) -> None:
        prev = g.step
        if prev is None or prev.action is None:
            return
        assert self.subject is not None
        self.ctx.emit(
            Transition,
            subject=self.subject,
            game_id=g.game_id,
            step=prev.index,
            state=prev.state,
            action=prev.action.action,
            reward=spaces.reward(gs, fe, n),
            next_state=state,
            terminal=terminal,
            behaviour_prob=prev.action.behaviour_prob,
            level=prev.started.level,
            game_score=spaces.game_score(gs),
            fe_score=spaces.fe_score(fe),
            n_scr=n,
            flags=tuple(sorted(set(prev.started.flags) | set(flags) | _chooser(prev.action))),
            belief=prev.started.belief,
            next_belief=self.current_belief,
            cause_id=prev.action.event_id,
        )

    def _decide(self, status: GameStatus) -> None:
        g = self.game
        assert g is not None and self.subject is not None
        state, gs, fe, pa, n, flags = self._observe(status)
        self._complete_previous(g, state, gs, fe, n, flags, terminal=False)
        started = self.ctx.emit(
            StepStarted, subject=self.subject, game_id=g.game_id, step=g.steps, state=state,
            gs=gs, fe=fe, pa=pa, n_scr=n, level=status.level, flags=tuple(flags),
            belief=self.current_belief, cause_id=status.event_id,
        )
        g.step = _Step(g.steps, state, started)
        g.steps += 1
        g.decided_ply = status.ply

    def _finish_game(self, status: GameStatus) -> None:
        g = self.game
        assert g is not None and self.subject is not None
        g.finished = True
        state, gs, fe, pa, n, flags = self._observe(status)
        if status.result == "aborted":
            flags.append("aborted")
        self._complete_previous(g, state, gs, fe, n, flags, terminal=True)
        self.ctx.emit(StepStarted, subject=self.subject, game_id=g.game_id, step=g.steps,
                      state=state, gs=gs, fe=fe, pa=pa, n_scr=n, level=status.level, terminal=True,
                      flags=tuple(flags), belief=self.current_belief, cause_id=status.event_id)
        g.step = None
        self.games_played += 1
        if not self.cfg.carry_level:
            self.level = self.cfg.start_level
        budget = self.cfg.session_budget_s
        out_of_time = (
            budget is not None and self.ctx.clock.now_s() - self.session_started_s >= budget
        )
        if self.games_played >= self.cfg.games_per_session or out_of_time:
            self._end_session("completed")
        else:
            self._next_game = self.ctx.spawn(self._start_game_later(), "next_game")

    # ------------------------------------------------------------------ board readings

    def _on_verdict(self, verdict: BoardVerdict) -> None:
        """Game control's judgement of a reading: a mismatch is reported once per reading."""
        g = self.game
        if g is None or verdict.game_id != g.game_id:
            return
        if verdict.verdict != "illegal":
            self._mismatched = None
            return
        if self._mismatched == verdict.pieces:
            return  # already reported this reading
        self._mismatched = verdict.pieces
        self.ctx.emit(Fault, code="board_mismatch", severity="warning", component="session",
                      message=f"board reading matches no legal move from {verdict.fen}",
                      cause_id=verdict.event_id)
        self.ctx.emit(ShowFace, face="neutral", message=self.cfg.mismatch_message,
                      cause_id=verdict.event_id)

    async def safe_stop(self) -> None:
        if self._next_game is not None:
            self._next_game.cancel()


def _chooser(action: RobotAction) -> set[str]:
    """The transition flag of an operator's choice (Wizard-of-Oz); none for the policy's own."""
    return set() if action.chooser == "policy" else {action.chooser}
