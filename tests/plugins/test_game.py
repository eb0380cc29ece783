"""Game control on a real Bus and a virtual clock: levels, plans, validation, game over."""

from __future__ import annotations

import random
from typing import Any

import pytest
from pydantic import ValidationError

from emobot.bus import Bus
from emobot.checkers import Position
from emobot.clock import Clock
from emobot.events import (
    Abort,
    ArmMove,
    ArmStatus,
    ArmStep,
    BoardObserved,
    BoardVerdict,
    Fault,
    GameStarted,
    GameStatus,
    SetDifficulty,
    UserMoved,
)
from emobot.plugin import load
from emobot.testing import EventProbe, make_context, run_virtual
from emobot.testing.conformance import check_component
from plugins.game.handler import GameControl, arm_plan


class Harness:
    """One GameControl on a fresh bus, fed events the way the runtime does."""

    def __init__(self, clock: Clock, **config: Any) -> None:
        self.ctx = make_context("game", bus=Bus(), clock=clock, seed=11)
        self.probe = EventProbe(self.ctx.bus)
        self.game = GameControl(GameControl.Config.model_validate(config), self.ctx)
        self.feeder = make_context("feeder", bus=self.ctx.bus, clock=clock)

    async def send(self, cls: type, **fields: Any) -> None:
        event = self.feeder.make(cls, **fields)
        self.ctx.bus.publish(event)
        await self.game.handle(event)

    async def start(self, user_color: str = "black", level: int = 0, game_id: int = 1) -> None:
        await self.send(
            GameStarted, game_id=game_id, subject="S01", user_color=user_color,
            robot_first=user_color == "white", level=level,
        )

    async def user(self, move: str, game_id: int = 1) -> None:
        await self.send(UserMoved, game_id=game_id, move=move, fen_before="", fen_after="")

    async def board(self, pieces: str) -> None:
        await self.send(BoardObserved, pieces=pieces, confidence=(0.99,) * 32)

    async def difficulty(self, change: str = "constant") -> None:
        await self.send(SetDifficulty, change=change)

    async def arm_done(self, move: str, ok: bool = True) -> None:
        await self.send(ArmStatus, move=move, step_index=-1, phase="done" if ok else "grip",
                        ok=ok, detail="" if ok else "gripper slipped")

    def status(self) -> GameStatus:
        return self.probe.of(GameStatus)[-1]

    def faults(self, code: str) -> list[Fault]:
        return [f for f in self.probe.of(Fault) if f.code == code]


def virtual(fn: Any) -> Any:
    """Run ``await fn(clock)`` on a virtual-clock loop."""
    return run_virtual(fn)


def test_entry_point_loads_the_handler() -> None:
    """The declared entry point resolves to GameControl."""
    assert load("emobot.handlers", "game") is GameControl


def test_conformance() -> None:
    """GameControl passes the shared component conformance suite."""

    async def main(clock: Clock) -> None:
        ctx = make_context("game", bus=Bus(), clock=clock)
        feed = [
            lambda c: c.make(GameStarted, game_id=1, subject="S", user_color="white",
                             robot_first=True, level=2),
            lambda c: c.make(SetDifficulty, change="harder"),
            lambda c: c.make(UserMoved, game_id=1, move="11-15", fen_before="", fen_after=""),
            lambda c: c.make(ArmStatus, move="x", step_index=-1, phase="done", ok=True),
            lambda c: c.make(Abort, reason="test", scope="game"),
        ]
        probe = await check_component(GameControl, {"start_level": 2}, feed=feed, ctx=ctx)
        kinds = set(probe.kinds())
        assert {"game_status", "arm_move", "fault"} <= kinds

    virtual(main)


def test_initial_status_follows_game_started() -> None:
    """GameStarted resets the game and is answered by the initial GameStatus."""

    async def main(clock: Clock) -> None:
        h = Harness(clock)
        await h.start(user_color="white", level=4, game_id=7)
        st = h.status()
        assert st.game_id == 7 and st.ply == 0 and st.turn == "robot" and st.level == 4
        assert st.fen == Position.initial().fen() and st.score == 0 and st.situation == "drawing"
        assert st.user_pieces == st.robot_pieces == 12 and not st.over
        assert st.cause_id == h.probe.of(GameStarted)[0].event_id

    virtual(main)


def test_set_difficulty_is_clamped_to_the_ladder() -> None:
    """harder/easier move one level and stop at both ends; constant keeps it."""

    async def main(clock: Clock) -> None:
        h = Harness(clock)
        await h.start(level=6)
        for change, expected in [("harder", 7), ("harder", 7), ("constant", 7),
                                 ("easier", 6)]:
            await h.difficulty(change)
            assert h.game.level == expected
        await h.start(level=1)
        for change, expected in [("easier", 0), ("easier", 0), ("harder", 1)]:
            await h.difficulty(change)
            assert h.game.level == expected
        await h.start(level=99)
        assert h.game.level == 7 and h.faults("level_clamped")

    virtual(main)


def test_robot_moves_on_its_turn_and_waits_for_the_arm() -> None:
    """On the robot's turn SetDifficulty yields an ArmMove; the move applies on ArmStatus done."""

    async def main(clock: Clock) -> None:
        h = Harness(clock)
        await h.start(user_color="white")
        await h.difficulty("harder")
        (cmd,) = h.probe.of(ArmMove)
        assert cmd.game_id == 1 and cmd.path[0] in range(9, 13)
        assert cmd.steps[0] == ArmStep(action="pick", square=cmd.path[0], piece="man")
        assert cmd.steps[1] == ArmStep(action="place", square=cmd.path[-1], piece="man")
        assert cmd.fen_after == Position.initial().play(cmd.move).fen()
        assert h.status().ply == 0  # not applied before the arm confirms
        await h.user("22-18")
        assert h.faults("illegal_move"), "the user may not move while the robot's move is pending"
        await h.arm_done(cmd.move)
        st = h.status()
        assert st.ply == 1 and st.last_move == cmd.move and st.last_mover == "robot"
        assert st.turn == "user" and st.level == 1 and st.fen == cmd.fen_after

    virtual(main)


def test_arm_failure_keeps_the_move_pending_and_resends_it() -> None:
    """A failed arm run is a Fault; the same move is sent again on the next SetDifficulty."""

    async def main(clock: Clock) -> None:
        h = Harness(clock)
        await h.start(user_color="white", level=0)
        await h.difficulty()
        first = h.probe.of(ArmMove)[0]
        await h.arm_done(first.move, ok=False)
        (fault,) = h.faults("arm_failed")
        assert first.move in fault.message and h.status().ply == 0
        await h.difficulty("easier")
        again = h.probe.of(ArmMove)[1]
        assert (again.move, again.steps) == (first.move, first.steps)
        await h.arm_done("12-16" if first.move != "12-16" else "9-13")  # another move: ignored
        assert h.status().ply == 0
        await h.arm_done(first.move)
        assert h.status().ply == 1

    virtual(main)


def test_capture_plan_removes_every_captured_piece_to_the_bin() -> None:
    """A robot double jump is pick, place, then pick+bin for each captured square in order."""

    async def main(clock: Clock) -> None:
        h = Harness(clock, start_fen="W:W27:B23,14,1", confirm_arm_moves=False)
        await h.start(user_color="black")
        assert h.status().turn == "robot"
        await h.difficulty()
        (cmd,) = h.probe.of(ArmMove)
        assert cmd.move == "27x18x9" and cmd.path == (27, 18, 9) and cmd.captures == (23, 14)
        assert [(s.action, s.square, s.bin) for s in cmd.steps] == [
            ("pick", 27, False), ("place", 9, False),
            ("pick", 23, False), ("place", None, True),
            ("pick", 14, False), ("place", None, True),
        ]
        st = h.status()
        assert st.captured == 2 and st.user_pieces == 1 and st.robot_pieces == 1
        assert st.last_mover == "robot" and st.score == 0

    virtual(main)


def test_captured_kings_are_marked_in_the_plan() -> None:
    """The plan says which captured piece is a king."""
    pos = Position.from_fen("W:W18:BK14,1")
    (move,) = pos.legal_moves()
    plan = arm_plan(pos, move)
    assert plan[2] == ArmStep(action="pick", square=14, piece="king")
    assert plan[3] == ArmStep(action="place", bin=True, piece="king")


@pytest.mark.parametrize("mode", ["robot", "operator"])
def test_crowning_is_flagged_and_planned_per_crown_mode(mode: str) -> None:
    """A crowning move has crown=True; the robot stacks a spare king only in 'robot' mode."""

    async def main(clock: Clock) -> None:
        h = Harness(clock, start_fen="W:W6:B20,1", crown_mode=mode, confirm_arm_moves=False)
        await h.start(user_color="black")
        await h.difficulty()
        (cmd,) = h.probe.of(ArmMove)
        assert cmd.crown and cmd.path[-1] in (1, 2)
        extra = [(s.action, s.square, s.bin, s.piece) for s in cmd.steps[2:]]
        if mode == "robot":
            assert extra == [("pick", None, True, "man"), ("place", cmd.path[-1], False, "king")]
        else:
            assert extra == []
        assert "K" in h.status().fen.split(":")[1]  # the robot's (White's) piece is a king now

    virtual(main)


def test_crowning_by_capture_ends_the_move_in_the_plan() -> None:
    """A man crowned by a jump stops: the plan has one capture and the crown steps."""
    pos = Position.from_fen("B:W26,27:B22")
    (move,) = pos.legal_moves()
    plan = arm_plan(pos, move, "robot")
    assert str(move) == "22x31" and move.crown
    assert [(s.action, s.square, s.piece) for s in plan] == [
        ("pick", 22, "man"), ("place", 31, "man"), ("pick", 26, "man"), ("place", None, "man"),
        ("pick", None, "man"), ("place", 31, "king"),
    ]


def test_illegal_user_move_is_a_fault_and_changes_nothing() -> None:
    """Illegal, unreadable, out-of-turn or wrong-game moves give Fault(illegal_move) only."""

    async def main(clock: Clock) -> None:
        h = Harness(clock)
        await h.start(user_color="black")
        before = h.game.snapshot()
        n_status = len(h.probe.of(GameStatus))
        for move, game_id in [("11-17", 1), ("nonsense", 1), ("22-18", 1), ("11-15", 2)]:
            await h.user(move, game_id=game_id)
        assert len(h.faults("illegal_move")) == 4
        assert h.game.snapshot() == before and len(h.probe.of(GameStatus)) == n_status
        assert not h.probe.of(ArmMove)
        await h.user("11-15")
        st = h.status()
        assert st.ply == 1 and st.last_mover == "user" and st.turn == "robot"
        await h.user("15-19")  # the robot's turn now
        assert len(h.faults("illegal_move")) == 5 and h.status().ply == 1

    virtual(main)


def test_fen_mismatch_is_reported_but_the_legal_move_is_applied() -> None:
    """A UserMoved whose fen_before disagrees with the game is applied with a warning Fault."""

    async def main(clock: Clock) -> None:
        h = Harness(clock)
        await h.start(user_color="black")
        await h.send(UserMoved, game_id=1, move="11-15", fen_before="W:W21:B1", fen_after="")
        assert h.faults("fen_mismatch")[0].severity == "warning" and h.status().ply == 1

    virtual(main)


def test_user_capturing_the_last_piece_wins() -> None:
    """Game over is detected: GameStatus over with result user_win; later moves are refused."""

    async def main(clock: Clock) -> None:
        h = Harness(clock, start_fen="B:W14:B10")
        await h.start(user_color="black")
        await h.user("10x17")
        st = h.status()
        assert st.over and st.result == "user_win" and st.reason == "no_moves"
        assert st.robot_pieces == 0 and st.score == 1 and st.situation == "winning"
        await h.difficulty()
        assert not h.probe.of(ArmMove)

    virtual(main)


def test_robot_blocking_the_user_wins() -> None:
    """The user left without a legal move loses (robot_win)."""

    async def main(clock: Clock) -> None:
        h = Harness(clock, start_fen="W:W32,23:B28", confirm_arm_moves=False)
        await h.start(user_color="black")
        await h.difficulty()
        st = h.status()
        assert st.over and st.result == "robot_win" and st.last_mover == "robot"

    virtual(main)


def test_king_weight_scores_kings() -> None:
    """score = user pieces - robot pieces with kings weighted by king_weight."""

    async def main(clock: Clock) -> None:
        h = Harness(clock, start_fen="B:WK32,21:BK1,5,6", king_weight=1.5)
        await h.start(user_color="white")
        st = h.status()
        assert st.score == pytest.approx((1 + 1.5) - (2 + 1.5)) and st.situation == "losing"

    virtual(main)


def test_abort_ends_the_game() -> None:
    """Abort (scope game) ends the game as aborted; moves are refused afterwards."""

    async def main(clock: Clock) -> None:
        h = Harness(clock)
        await h.start(user_color="black")
        await h.send(Abort, reason="operator stop", scope="game")
        st = h.status()
        assert st.over and st.result == "aborted" and st.reason == "operator stop"
        await h.user("11-15")
        assert h.faults("illegal_move")

    virtual(main)


def test_inconsistent_start_is_reported() -> None:
    """robot_first contradicting the colours is a warning; the colours are followed."""

    async def main(clock: Clock) -> None:
        h = Harness(clock)
        await h.send(GameStarted, game_id=3, subject="S", user_color="black", robot_first=True,
                     level=0)
        assert h.faults("game_start_inconsistent") and h.status().turn == "user"

    virtual(main)


def test_whole_game_against_a_random_user_and_reproducibility() -> None:
    """A full game runs to a result; the same seed replays the same robot moves."""

    async def play(clock: Clock) -> list[str]:
        h = Harness(clock, confirm_arm_moves=False, max_think_s=0.5)
        await h.start(user_color="black", level=0)
        rng = random.Random(5)
        while not h.status().over:
            st = h.status()
            if st.turn == "user":
                moves = Position.from_fen(st.fen).legal_moves()
                await h.user(str(rng.choice(moves)))
            else:
                await h.difficulty(rng.choice(["harder", "easier", "constant"]))
        assert h.status().result in ("user_win", "robot_win", "draw")
        assert not h.probe.of(Fault)
        return [c.move for c in h.probe.of(ArmMove)]

    first = virtual(play)
    assert first and virtual(play) == first


def test_bad_config_is_refused() -> None:
    """A bad start FEN, level or repetition count fails validation with a clear message."""
    with pytest.raises(ValidationError, match=r"outside 1\.\.32"):
        GameControl.Config.model_validate({"start_fen": "B:W40:B1"})
    with pytest.raises(ValidationError):
        GameControl.Config.model_validate({"start_level": 8})
    with pytest.raises(ValidationError, match="repetitions"):
        GameControl.Config.model_validate({"repetitions": 1})
    with pytest.raises(ValidationError):
        GameControl.Config.model_validate({"crown_mode": "magic"})


@pytest.mark.parametrize(
    "fen,result",
    [("B:WK32:BK1,5", "user_win"), ("B:WK32,28:BK1", "robot_win"), ("B:WK32:BK1", "draw")],
)
def test_max_plies_adjudicates_by_material(fen: str, result: str) -> None:
    """With max_plies set, the game ends at that ply: more material wins, equal is a draw."""

    async def main(clock: Clock) -> None:
        h = Harness(clock, start_fen=fen, max_plies=2, confirm_arm_moves=False,
                    repetitions=0)
        await h.start(user_color="black")
        moves = Position.from_fen(h.status().fen).legal_moves()
        await h.user(str(moves[0]))
        assert not h.status().over
        await h.difficulty()
        st = h.status()
        assert st.ply == 2 and st.over and st.result == result and st.reason == "max_plies"

    virtual(main)


def test_a_stable_reading_is_judged_and_a_legal_one_played() -> None:
    """Game control owns the rules: unchanged, legal (played: UserMoved, GameStatus) and
    illegal readings get a BoardVerdict; the robot's turn gets none."""

    async def main(clock: Clock) -> None:
        h = Harness(clock)
        await h.start()
        start = Position.initial()
        await h.board(start.pieces())
        assert [v.verdict for v in h.probe.of(BoardVerdict)] == ["unchanged"]
        assert h.probe.of(UserMoved)[1:] == [] and h.status().ply == 0
        after = start.play("11-15")
        await h.board(after.pieces())
        v = h.probe.of(BoardVerdict)[-1]
        obs = h.probe.of(BoardObserved)[-1]
        assert (v.verdict, v.move, v.fen, v.cause_id) == ("legal", "11-15", start.fen(),
                                                          obs.event_id)
        moved = [m for m in h.probe.of(UserMoved) if m.source == h.ctx.source]
        assert len(moved) == 1 and moved[0].cause_id == v.event_id
        assert (moved[0].move, moved[0].fen_before, moved[0].fen_after) == (
            "11-15", start.fen(), after.fen())
        st = h.status()
        assert st.ply == 1 and st.turn == "robot" and st.fen == after.fen()
        assert st.cause_id == moved[0].event_id
        # game control's own UserMoved, fed back as the runtime would, is not played twice
        await h.game.handle(moved[0])
        assert h.status().ply == 1 and h.faults("illegal_move") == []
        # the robot's turn: readings are not judged
        n = len(h.probe.of(BoardVerdict))
        await h.board(start.pieces())
        assert len(h.probe.of(BoardVerdict)) == n

    virtual(main)


def test_a_reading_no_legal_move_explains_is_illegal_and_changes_nothing() -> None:
    async def main(clock: Clock) -> None:
        h = Harness(clock)
        await h.start()
        bad = list(Position.initial().pieces())
        bad[8], bad[16] = ".", "b"
        bad[9], bad[17] = ".", "b"
        await h.board("".join(bad))
        v = h.probe.of(BoardVerdict)[-1]
        assert (v.verdict, v.move, v.pieces) == ("illegal", None, "".join(bad))
        assert h.status().ply == 0 and h.probe.of(UserMoved) == []

    virtual(main)


def test_a_capture_reading_is_played_with_its_captures() -> None:
    """A jump seen on the board is matched (captured piece gone) and played."""

    async def main(clock: Clock) -> None:
        fen = "B:W6,30:B1"
        h = Harness(clock, start_fen=fen)
        await h.start()
        pos = Position.from_fen(fen)
        (jump,) = pos.legal_moves()
        await h.board(pos.apply(jump).pieces())
        v = h.probe.of(BoardVerdict)[-1]
        assert v.verdict == "legal" and v.move == str(jump) and "x" in v.move
        assert h.status().robot_pieces == 1 and h.status().ply == 1

    virtual(main)
