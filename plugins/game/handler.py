"""Game control: the checkers game, the difficulty level and the robot's moves.

A thin adapter over :mod:`emobot.checkers`. It keeps the game (position, history, result)
and the current level, and talks to the rest of the system only through events:

* ``GameStarted`` — a new game: its ``game_id``, the user's colour and the start level
  (clamped to the ladder). Black moves first (or the side to move of ``start_fen``);
  ``robot_first`` must agree with the colours (a warning ``Fault`` otherwise, and the colours
  win). The initial ``GameStatus`` follows.
* ``BoardObserved`` — game control alone owns the rules: on the user's turn (no robot move
  pending) a stable reading is matched against the legal moves of the confirmed position and
  judged in a ``BoardVerdict`` (``legal`` / ``illegal`` / ``unchanged``). A legal one is then
  played: ``UserMoved`` (move, FEN before and after), then ``GameStatus``. The session reacts to
  the verdict (a ``board_mismatch`` for ``illegal``) and never re-derives moves itself.
* ``UserMoved`` from another source (an operator, a test) — validated against the legal moves
  of the current position. Illegal, out of turn, for another game or while a robot move is
  pending: ``Fault(code="illegal_move")`` and nothing changes. Legal: applied, then
  ``GameStatus``; a ``fen_before`` other than the game's is a warning ``fen_mismatch`` (the move
  is applied: the game's position wins). Game control's own ``UserMoved`` is not re-read.
* ``SetDifficulty`` — harder +1, easier -1, constant 0, clamped (a level change alone emits
  no ``GameStatus``; the next one carries it). Then, if it is the robot's
  turn, the move at the current level is chosen within its budget (off the loop through
  ``ctx.clock.run_blocking``) and sent as ``ArmMove``. On a virtual clock only the node
  budget bounds the search (a wall-time limit would make simulations irreproducible). A move
  still pending from a failed arm run is sent again unchanged (the position has not changed,
  so neither has the move).
* ``ArmStatus`` for the whole plan (``step_index == -1``) of the pending move: ``ok`` with
  ``phase == "done"`` applies the move and emits ``GameStatus``; ``ok=False`` emits
  ``Fault(code="arm_failed")`` and keeps the move pending. With ``confirm_arm_moves = false``
  the move is applied as soon as ``ArmMove`` is emitted.
* ``Abort`` — the game is over with result ``aborted``.
* ``max_plies`` (optional): a game still running after that many plies ends, decided by
  material (reason ``max_plies``).

``ArmMove`` plans, in board squares: pick the mover at ``path[0]``, place it at ``path[-1]``,
then for every captured square pick it and place it in the bin. When a man is crowned,
``crown`` is True; with ``crown_mode = "robot"`` two more steps take a spare piece from the
bin and stack it on the new king (``piece="king"``); with ``"operator"`` the driver leaves
crowning to the operator.

``GameStatus.score`` is user pieces minus robot pieces, kings weighted by ``king_weight``;
``situation`` comes from :func:`emobot.spaces.situation`.
"""

from __future__ import annotations

import functools
import random
from typing import Any, ClassVar, Literal

from pydantic import Field, field_validator

from emobot.checkers import DrawRules, Game, Move, NotationError, Position
from emobot.checkers.engine import Engine
from emobot.checkers.levels import LEVELS, clamp_level, think
from emobot.events import (
    Abort,
    ArmMove,
    ArmStatus,
    ArmStep,
    BoardObserved,
    BoardVerdict,
    Event,
    Fault,
    GameStarted,
    GameStatus,
    SetDifficulty,
    UserMoved,
)
from emobot.plugin import Component, Context, PluginConfig
from emobot.spaces import situation

_DELTA = {"harder": 1, "easier": -1, "constant": 0}


class GameControlConfig(PluginConfig):
    """``[game]``: start level, scoring, crowning, arm confirmation, draw rules, think budget."""

    #: level (0..7) until the first ``GameStarted`` gives one
    start_level: int = Field(default=3, ge=0, le=len(LEVELS) - 1)
    #: weight of a king in the score (a man counts 1)
    king_weight: float = Field(default=1.0, ge=0, le=10)
    #: who crowns a man: the robot stacks a spare piece from the bin, or the operator does
    crown_mode: Literal["robot", "operator"] = "robot"
    #: apply a robot move only once the arm reports the plan done
    confirm_arm_moves: bool = True
    #: threefold repetition draws (0: off)
    repetitions: int = Field(default=3, ge=0, le=100)
    #: the 40-move rule: moves by each side without capture or man move (0: off)
    quiet_moves_each: int = Field(default=40, ge=0, le=10000)
    #: upper bound on the robot's think time per move, seconds (levels have their own)
    max_think_s: float = Field(default=2.0, gt=0, le=60)
    #: upper bound on the search nodes per move (None: the level's own budget)
    node_budget: int | None = Field(default=None, ge=10, le=1000000000)
    #: start every game from this set-up position (FEN) instead of the initial one
    start_fen: str | None = None
    #: end a game still running after this many plies, decided by material (the sign of
    #: the score: kings weighted by ``king_weight``); None plays on until the rules end it
    max_plies: int | None = Field(default=None, ge=1, le=100000)

    @field_validator("start_fen")
    @classmethod
    def _valid_fen(cls, value: str | None) -> str | None:
        if value is not None:
            try:
                Position.from_fen(value)
            except NotationError as err:
                raise ValueError(str(err)) from None
        return value

    @field_validator("repetitions")
    @classmethod
    def _no_single_repetition(cls, value: int) -> int:
        if value == 1:
            raise ValueError("repetitions must be 0 (off) or >= 2")
        return value


def arm_plan(position: Position, move: Move, crown_mode: str = "robot") -> tuple[ArmStep, ...]:
    """The pick/place steps that carry out ``move`` in ``position`` (see the module docstring)."""
    piece: Literal["man", "king"] = "king" if move.king else "man"
    steps = [
        ArmStep(action="pick", square=move.origin, piece=piece),
        ArmStep(action="place", square=move.destination, piece=piece),
    ]
    pieces = position.pieces()
    for sq in move.captures:
        captured: Literal["man", "king"] = "king" if pieces[sq - 1] in "BW" else "man"
        steps.append(ArmStep(action="pick", square=sq, piece=captured))
        steps.append(ArmStep(action="place", bin=True, piece=captured))
    if move.crown and crown_mode == "robot":
        # Crowning is stacking a second piece on the man: a spare from the bin.
        steps.append(ArmStep(action="pick", bin=True, piece="man"))
        steps.append(ArmStep(action="place", square=move.destination, piece="king"))
    return tuple(steps)


class GameControl(Component[GameControlConfig]):
    """The game-control handler (see the module docstring)."""

    Config: ClassVar[type[PluginConfig]] = GameControlConfig
    consumes: ClassVar[tuple[type[Event], ...]] = (
        GameStarted,
        BoardObserved,
        UserMoved,
        SetDifficulty,
        ArmStatus,
        Abort,
    )
    emits: ClassVar[tuple[type[Event], ...]] = (GameStatus, BoardVerdict, UserMoved, ArmMove, Fault)
    overflow = "never"

    def __init__(self, config: GameControlConfig, ctx: Context) -> None:
        super().__init__(config, ctx)
        assert isinstance(config, GameControlConfig)
        self.cfg: GameControlConfig = config
        self.level = clamp_level(config.start_level)
        self.game: Game | None = None
        self.game_id = 0
        self.user_color: Literal["black", "white"] = "black"
        self.aborted: str | None = None
        #: the robot move sent as ArmMove and not yet confirmed, with that command
        self.pending: tuple[Move, ArmMove] | None = None
        self.last_move: str | None = None
        self.last_mover: Literal["user", "robot"] | None = None
        self.last_captured = 0
        self._engine = Engine()
        self._rng = random.Random(ctx.seed)
        #: the id of the last UserMoved this handler emitted itself (already played)
        self._own_move_id: str | None = None

    # ------------------------------------------------------------------ state helpers

    @property
    def robot_color(self) -> Literal["black", "white"]:
        return "white" if self.user_color == "black" else "black"

    def _turn(self) -> Literal["user", "robot"]:
        assert self.game is not None
        return "user" if self.game.turn == self.user_color else "robot"

    def _active(self) -> bool:
        return self.game is not None and not self.game.over and self.aborted is None

    def _side_score(self, color: Literal["black", "white"]) -> tuple[int, float]:
        assert self.game is not None
        men, kings = self.game.position.count(color)
        return men + kings, men + self.cfg.king_weight * kings

    def _status(self, cause: Event) -> GameStatus:
        assert self.game is not None
        user_n, user_v = self._side_score(self.user_color)
        robot_n, robot_v = self._side_score(self.robot_color)
        score = user_v - robot_v
        result: str | None = None
        reason: str | None = None
        if self.aborted is not None:
            result, reason = "aborted", self.aborted
        elif self.game.result == "draw":
            result, reason = "draw", self.game.reason
        elif self.game.result is not None:
            result = "user_win" if self.game.result == self.user_color else "robot_win"
            reason = self.game.reason
        return self.ctx.emit(
            GameStatus,
            cause_id=cause.event_id,
            game_id=self.game_id,
            fen=self.game.position.fen(),
            turn=self._turn(),
            user_color=self.user_color,
            user_pieces=user_n,
            robot_pieces=robot_n,
            score=score,
            situation=situation(score),
            level=self.level,
            ply=self.game.ply,
            last_move=self.last_move,
            last_mover=self.last_mover,
            captured=self.last_captured,
            over=result is not None,
            result=result,
            reason=reason,
        )

    def _fault(self, cause: Event, code: str, message: str, severity: str = "error") -> None:
        self.ctx.log.warning("game.fault", code=code, message=message, event_id=cause.event_id)
        self.ctx.emit(
            Fault,
            cause_id=cause.event_id,
            code=code,
            message=message,
            severity=severity,
            component=self.ctx.name,
        )

    # ------------------------------------------------------------------ events

    async def handle(self, event: Event) -> None:
        if isinstance(event, GameStarted):
            self._start(event)
        elif isinstance(event, BoardObserved):
            self._board(event)
        elif isinstance(event, UserMoved):
            if event.event_id != self._own_move_id:  # our own is played already
                self._user_moved(event)
        elif isinstance(event, SetDifficulty):
            await self._set_difficulty(event)
        elif isinstance(event, ArmStatus):
            self._arm_status(event)
        elif isinstance(event, Abort):
            self._abort(event)

    def _start(self, event: GameStarted) -> None:
        start = Position.from_fen(self.cfg.start_fen) if self.cfg.start_fen else None
        self.game = Game(
            start,
            rules=DrawRules(self.cfg.repetitions, self.cfg.quiet_moves_each),
            tags={"Event": f"game {event.game_id}", "Black": "?", "White": "?"},
        )
        self.game_id = event.game_id
        self.user_color = event.user_color
        self.level = clamp_level(event.level)
        self.aborted = None
        self.pending = None
        self.last_move = None
        self.last_mover = None
        self.last_captured = 0
        # One stream per game: a game's robot moves depend on the run seed and the game only.
        self._rng = random.Random(self.ctx.seed * 1_000_003 + event.game_id)
        first = self.game.position.turn
        if event.robot_first != (self.robot_color == first):
            self._fault(
                event,
                "game_start_inconsistent",
                f"robot_first={event.robot_first} but the user plays {event.user_color} and "
                f"{first} moves first; following the colours",
                severity="warning",
            )
        if event.level != self.level:
            self._fault(
                event,
                "level_clamped",
                f"start level {event.level} clamped to {self.level}",
                severity="warning",
            )
        self._status(event)

    def _board(self, obs: BoardObserved) -> None:
        """Judge a stable reading (see the module docstring); play it when it is a legal move."""
        game = self.game
        if game is None or not self._active() or self._turn() != "user" or self.pending:
            return
        before = game.position
        fen = before.fen()
        if obs.pieces == before.pieces():
            self.ctx.emit(BoardVerdict, cause_id=obs.event_id, game_id=self.game_id,
                          verdict="unchanged", pieces=obs.pieces, fen=fen)
            return
        # Two moves can only match if they end identically (same captures): take the first.
        move = next((m for m in before.legal_moves() if before.apply(m).pieces() == obs.pieces),
                    None)
        if move is None:
            self.ctx.emit(BoardVerdict, cause_id=obs.event_id, game_id=self.game_id,
                          verdict="illegal", pieces=obs.pieces, fen=fen)
            return
        verdict = self.ctx.emit(BoardVerdict, cause_id=obs.event_id, game_id=self.game_id,
                                verdict="legal", pieces=obs.pieces, fen=fen, move=str(move))
        game.play(move)
        moved = self.ctx.emit(UserMoved, cause_id=verdict.event_id, game_id=self.game_id,
                              move=str(move), fen_before=fen, fen_after=game.position.fen())
        self._own_move_id = moved.event_id
        self._moved(move, "user")
        self._status(moved)

    def _user_moved(self, event: UserMoved) -> None:
        game = self.game
        if game is None:
            self._fault(event, "illegal_move", f"user move {event.move!r}: no game started")
            return
        if event.game_id != self.game_id:
            self._fault(
                event,
                "illegal_move",
                f"user move {event.move!r} is for game {event.game_id}, not {self.game_id}",
            )
            return
        if not self._active():
            self._fault(event, "illegal_move", f"user move {event.move!r}: the game is over")
            return
        if self._turn() != "user":
            self._fault(
                event, "illegal_move", f"user move {event.move!r}: it is the robot's turn"
            )
            return
        try:
            move = game.parse_move(event.move)
        except NotationError as err:
            self._fault(event, "illegal_move", f"user move rejected: {err}")
            return
        if event.fen_before and event.fen_before != (fen := game.position.fen()):
            self._fault(
                event,
                "fen_mismatch",
                f"UserMoved.fen_before {event.fen_before} differs from the game {fen}",
                severity="warning",
            )
        game.play(move)
        self._moved(move, "user")
        self._status(event)

    def _moved(self, move: Move, mover: Literal["user", "robot"]) -> None:
        self.last_move = str(move)
        self.last_mover = mover
        self.last_captured = len(move.captures)
        game = self.game
        assert game is not None
        limit = self.cfg.max_plies
        if limit is not None and not game.over and game.ply >= limit:
            # Adjudication by material: whoever is ahead on the score wins, level is a draw.
            _, user_v = self._side_score(self.user_color)
            _, robot_v = self._side_score(self.robot_color)
            if user_v == robot_v:
                game.declare("draw", "max_plies")
            else:
                winner = self.user_color if user_v > robot_v else self.robot_color
                game.declare(winner, "max_plies")

    async def _set_difficulty(self, event: SetDifficulty) -> None:
        self.level = clamp_level(self.level + _DELTA[event.change])
        if not self._active() or self._turn() != "robot":
            return
        assert self.game is not None
        if self.pending is not None:
            move, _ = self.pending
            self.ctx.log.info("game.arm_move_resent", move=str(move))
            self.pending = (move, self._send(move, event))
            return
        game = self.game
        recent = game.positions[-(game.quiet_plies + 1) :]
        fn = functools.partial(
            think,
            game.position,
            LEVELS[self.level],
            self._rng,
            engine=self._engine,
            node_budget=self.cfg.node_budget,
            max_think_s=self.cfg.max_think_s,
            # On the virtual clock a wall-time limit would make runs irreproducible (the
            # search runs inline there); the node budget alone bounds the work.
            time_limit=not self.ctx.clock.virtual,
            history=recent,
        )
        move, result = await self.ctx.clock.run_blocking(fn)
        self.ctx.log.info(
            "game.robot_move",
            move=str(move),
            level=self.level,
            nodes=result.nodes,
            depth=result.depth,
            score=result.score,
            stopped_by=result.stopped_by,
        )
        if not self._active() or self.game is not game:
            return  # aborted or restarted while thinking (real clock)
        command = self._send(move, event)
        if self.cfg.confirm_arm_moves:
            self.pending = (move, command)
        else:
            self._apply_robot(move, command)

    def _send(self, move: Move, cause: Event) -> ArmMove:
        assert self.game is not None
        pos = self.game.position
        return self.ctx.emit(
            ArmMove,
            cause_id=cause.event_id,
            game_id=self.game_id,
            move=str(move),
            path=move.path,
            captures=move.captures,
            crown=move.crown,
            steps=arm_plan(pos, move, self.cfg.crown_mode),
            fen_after=pos.apply(move).fen(),
        )

    def _apply_robot(self, move: Move, cause: Event) -> None:
        assert self.game is not None
        self.game.play(move)
        self.pending = None
        self._moved(move, "robot")
        self._status(cause)

    def _arm_status(self, event: ArmStatus) -> None:
        if event.step_index != -1 or self.pending is None:
            return
        move, _command = self.pending
        if event.move != str(move):
            self.ctx.log.warning("game.arm_status_other_move", move=event.move, pending=str(move))
            return
        if not event.ok:
            self._fault(
                event,
                "arm_failed",
                f"arm could not carry out {move} ({event.phase}: {event.detail or 'no detail'});"
                " the move stays pending",
            )
            return
        if event.phase != "done":
            return
        if self._active():
            self._apply_robot(move, event)

    def _abort(self, event: Abort) -> None:
        if self.game is None or not self._active():
            return
        self.aborted = event.reason or "aborted"
        self.pending = None
        self._status(event)

    # ------------------------------------------------------------------ introspection

    def snapshot(self) -> dict[str, Any]:
        """The state a test or operator may inspect."""
        return {
            "game_id": self.game_id,
            "fen": self.game.position.fen() if self.game else None,
            "ply": self.game.ply if self.game else 0,
            "level": self.level,
            "pending": str(self.pending[0]) if self.pending else None,
            "over": not self._active(),
        }
