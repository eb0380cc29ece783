"""Game control's move limit: a game still running after ``max_plies`` is adjudicated."""

from emobot.checkers import Position
from emobot.events import ArmMove, ArmStatus, GameStarted, GameStatus, SetDifficulty, UserMoved
from emobot.testing import EventProbe, make_context
from plugins.game.handler import GameControl


async def play(max_plies, fen="B:W21,22,23,24,25:B1,2,3"):
    ctx = make_context("game", seed=3)
    feeder = make_context("feeder", bus=ctx.bus, clock=ctx.clock)
    probe = EventProbe(ctx.bus)
    game = GameControl(GameControl.Config(max_plies=max_plies, start_fen=fen), ctx)

    async def send(cls, **fields):
        await game.handle(feeder.make(cls, **fields))

    await send(GameStarted, game_id=0, subject="S01", user_color="white", robot_first=True, level=0)
    for _ in range(12):
        status = probe.of(GameStatus)[-1]
        if status.over:
            break
        if status.turn == "robot":
            await send(SetDifficulty, change="constant")
            plan = probe.of(ArmMove)[-1]
            await send(ArmStatus, move=plan.move, step_index=-1, phase="done", ok=True)
        else:
            pos = Position.from_fen(status.fen)
            move = pos.legal_moves()[0]
            await send(UserMoved, game_id=0, move=str(move), fen_before=pos.fen(),
                       fen_after=pos.apply(move).fen())
    return probe.of(GameStatus)


async def test_the_game_is_adjudicated_by_material_at_the_limit():
    statuses = await play(max_plies=4)
    final = statuses[-1]
    assert final.over and final.ply == 4 and final.reason == "max_plies"
    expected = "user_win" if final.score > 0 else "robot_win" if final.score < 0 else "draw"
    assert final.result == expected
    assert sum(s.over for s in statuses) == 1


async def test_no_limit_by_default():
    statuses = await play(max_plies=None)
    assert not any(s.reason == "max_plies" for s in statuses)
