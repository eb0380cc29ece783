"""The session step machine, driven with scripted game, face, SCR and board events."""

import math

import numpy as np
import pytest

from emobot import spaces
from emobot.belief import marginals
from emobot.checkers import Position
from emobot.events import (
    BoardObserved,
    BoardVerdict,
    FaceEmotion,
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
    UserMoved,
)
from emobot.testing import EventProbe, make_context
from emobot.testing.conformance import check_component
from plugins.session.handler import SessionConfig, SessionMachine

START = Position.initial()


START_FEN = START.fen()


def status(ctx, *, ply, turn, fen=START_FEN, score=0.0, over=False, result=None, game_id=0,
           level=3, last_mover=None):
    return ctx.make(GameStatus, game_id=game_id, fen=fen, turn=turn, user_color="black",
                    user_pieces=12, robot_pieces=12, score=score, situation=spaces.situation(score),
                    level=level, ply=ply, over=over, result=result, last_mover=last_mover)


def face(ctx, label, seq=0):
    return ctx.make(FaceEmotion, frame_seq=seq, label=label, probs=(0.1, 0.8, 0.1))


def peak(ctx):
    return ctx.make(ScrPeak, peak_t_ns=1, onset_t_ns=0, amplitude_us=0.2)


def action(ctx, started, a):
    fd, da = spaces.action_components(a)
    return ctx.make(
        RobotAction,
        subject=started.subject,
        game_id=started.game_id,
        step=started.step,
        state=started.state,
        action=a,
        fd=fd,
        da=da,
        behaviour_prob=1 / 9,
        policy="random",
    )


@pytest.fixture
def machine():
    ctx = make_context("session", source="plugins.session")
    probe = EventProbe(ctx.bus)
    return (
        SessionMachine(
            SessionConfig(games_per_session=1, between_games_s=0, first_move="user"), ctx
        ),
        ctx,
        probe,
    )


async def test_session_start_opens_the_first_game(machine):
    m, ctx, probe = machine
    await m.handle(ctx.make(SessionControl, action="set_subject", subject="S07"))
    started = probe.of(SessionStarted)[0]
    game = probe.of(GameStarted)[0]
    assert started.subject == "S07" and game.subject == "S07"
    assert game.user_color == "black" and not game.robot_first and game.level == 3


def verdict(ctx, verdict, pieces, *, game_id=0, move=None):
    return ctx.make(BoardVerdict, game_id=game_id, verdict=verdict, pieces=pieces,
                    fen=START.fen(), move=move)


async def test_an_illegal_verdict_is_a_fault_and_never_a_move(machine):
    """The session reports game control's ``illegal`` verdict once per reading; it never
    matches moves itself (it emits no UserMoved, consumes no BoardObserved)."""
    m, ctx, probe = machine
    assert BoardObserved not in SessionMachine.consumes
    assert UserMoved not in SessionMachine.emits
    await m.handle(ctx.make(SessionControl, action="set_subject", subject="S01"))
    await m.handle(status(ctx, ply=0, turn="user"))
    bad = list(START.pieces())
    bad[8], bad[16] = ".", "b"
    bad[9], bad[17] = ".", "b"
    bad = "".join(bad)
    for _ in range(3):
        await m.handle(verdict(ctx, "illegal", bad))
    faults = probe.of(Fault)
    assert [f.code for f in faults] == ["board_mismatch"]  # reported once per reading
    assert START.fen() in faults[0].message
    assert probe.of(ShowFace)[0].face == "neutral"
    assert probe.of(StepStarted) == []
    # the board was put right (unchanged), then the same wrong reading again: reported again
    await m.handle(verdict(ctx, "unchanged", START.pieces()))
    await m.handle(verdict(ctx, "illegal", bad))
    assert [f.code for f in probe.of(Fault)] == ["board_mismatch"] * 2


async def test_verdicts_for_another_game_or_legal_ones_make_no_fault(machine):
    m, ctx, probe = machine
    await m.handle(ctx.make(SessionControl, action="set_subject", subject="S01"))
    await m.handle(status(ctx, ply=0, turn="user"))
    await m.handle(verdict(ctx, "illegal", "." * 32, game_id=5))
    await m.handle(verdict(ctx, "legal", START.play("11-15").pieces(), move="11-15"))
    assert probe.of(Fault) == [] and probe.of(ShowFace) == []


async def test_decision_points_state_reward_and_terminal_transition(machine):
    m, ctx, probe = machine
    await m.handle(ctx.make(SessionControl, action="set_subject", subject="S01"))
    await m.handle(status(ctx, ply=0, turn="user"))
    # window 1: mostly happy, two SCR peaks, user ahead
    for label in ("happy", "happy", "angry"):
        await m.handle(face(ctx, label))
    await m.handle(peak(ctx))
    await m.handle(peak(ctx))
    await m.handle(status(ctx, ply=1, turn="robot", score=1, last_mover="user"))
    s0 = probe.of(StepStarted)[0]
    assert (s0.gs, s0.fe, s0.pa, s0.n_scr) == ("winning", "happy", "present", 2)
    assert s0.state == spaces.state_index("winning", "happy", "present") and s0.step == 0
    # a repeated status for the same ply makes no second decision
    await m.handle(status(ctx, ply=1, turn="robot", score=1, last_mover="user", level=4))
    assert len(probe.of(StepStarted)) == 1
    await m.handle(action(ctx, s0, 4))
    await m.handle(status(ctx, ply=2, turn="user", score=1, last_mover="robot"))
    # window 2: no face at all -> the last known (angry), no peaks, user behind
    await m.handle(status(ctx, ply=3, turn="robot", score=-1, last_mover="user"))
    s1 = probe.of(StepStarted)[1]
    assert (s1.gs, s1.fe, s1.pa, s1.n_scr) == ("losing", "angry", "absent", 0)
    t0 = probe.of(Transition)[0]
    assert (t0.state, t0.action, t0.next_state, t0.terminal) == (s0.state, 4, s1.state, False)
    assert t0.reward == pytest.approx(spaces.reward("losing", "angry", 0))
    await m.handle(action(ctx, s1, 7))
    # game over: final state observed, last transition terminal, session ends
    await m.handle(face(ctx, "neutral"))
    await m.handle(peak(ctx))
    await m.handle(status(ctx, ply=4, turn="robot", score=-3, over=True, result="robot_win",
                          last_mover="robot"))
    t1 = probe.of(Transition)[1]
    assert t1.terminal and t1.action == 7 and t1.step == 1
    assert t1.reward == pytest.approx((1 + 2 * 0 * (1 - math.exp(-1))) / 3)
    assert (t1.game_score, t1.fe_score, t1.n_scr) == (1, 0, 1)
    final = probe.of(StepStarted)[-1]
    assert final.terminal and final.state == t1.next_state
    assert probe.of(SessionEnded)[0].reason == "completed"


async def test_second_game_alternates_who_moves_first():
    ctx = make_context("session")
    probe = EventProbe(ctx.bus)
    m = SessionMachine(
        SessionConfig(games_per_session=2, between_games_s=0, first_move="alternate"), ctx
    )
    await m.handle(ctx.make(SessionControl, action="set_subject", subject="S01"))
    await m.handle(status(ctx, ply=0, turn="user", over=True, result="draw"))
    await probe.wait_for(GameStarted, 2)
    games = probe.of(GameStarted)
    assert [g.robot_first for g in games] == [False, True]
    assert [g.game_id for g in games] == [0, 1]


async def test_session_conformance():
    await check_component(
        SessionMachine,
        {"games_per_session": 1},
        feed=[lambda c: c.make(SessionControl, action="set_subject", subject="S01")],
    )


async def test_session_budget_stops_starting_new_games():
    from emobot.clock import VirtualClock

    clock = VirtualClock()
    ctx = make_context("session", clock=clock)
    probe = EventProbe(ctx.bus)
    m = SessionMachine(
        SessionConfig(games_per_session=3, session_budget_s=600, between_games_s=0), ctx
    )
    await m.handle(ctx.make(SessionControl, action="set_subject", subject="S01"))
    clock._advance_ns(700 * 10**9)  # the first game took longer than the budget
    await m.handle(status(ctx, ply=0, turn="user", over=True, result="draw"))
    assert len(probe.of(GameStarted)) == 1
    assert probe.of(SessionEnded)[0].reason == "completed"


async def test_steps_and_transitions_carry_the_affect_belief(machine):
    """Each decision folds its window into the belief; transitions carry both beliefs."""
    m, ctx, probe = machine
    await m.handle(ctx.make(SessionControl, action="set_subject", subject="S01"))
    await m.handle(status(ctx, ply=0, turn="user"))
    for label in ("happy",) * 5:
        await m.handle(face(ctx, label))
    await m.handle(peak(ctx))
    await m.handle(status(ctx, ply=1, turn="robot", score=1, last_mover="user"))
    s0 = probe.of(StepStarted)[0]
    b0 = np.asarray(s0.belief)
    assert b0.shape == (6,) and b0.sum() == pytest.approx(1.0, abs=1e-5)
    (_, p_happy, _), (_, _p_aroused) = marginals(b0)
    assert p_happy > 0.5
    await m.handle(action(ctx, s0, 4))
    for label in ("angry",) * 5:
        await m.handle(face(ctx, label))
    await m.handle(status(ctx, ply=3, turn="robot", score=0, last_mover="user"))
    s1 = probe.of(StepStarted)[1]
    t0 = probe.of(Transition)[0]
    assert t0.belief == s0.belief and t0.next_belief == s1.belief
    assert marginals(s1.belief)[0][0] > marginals(s0.belief)[0][0]  # angrier than before


async def test_handler_tests_run_on_the_virtual_clock():
    from emobot.testing.probe import current_clock

    clock = current_clock()
    assert clock.virtual
    t0 = clock.now_s()
    await clock.sleep(3600)  # an hour of clock time, no wall time
    assert clock.now_s() - t0 == pytest.approx(3600)


@pytest.mark.real_clock
async def test_real_clock_marker_opts_out():
    from emobot.testing.probe import current_clock

    assert not current_clock().virtual
