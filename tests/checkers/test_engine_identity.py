"""The optimised engine (issue 15) plays exactly as the engine it replaced.

``engine_reference.py`` beside this file is the engine as it was before (commit 868dbae), kept
verbatim. Every level's node budget binds in most searches, so "the same move" needs the same
search tree node for node: these tests compare the chosen move together with the score, the
completed depth, the node count, the stop reason, the principal variation, every root score and
the random stream the sampling levels draw from.

* Per level, 200 seeded games: a random opening of 0-40 plies (every fifth game a random king
  endgame instead, where positions repeat), then the level plays both sides for a few plies
  with one engine per side kept for the game and the game's recent positions as history, as
  game control does. The plies per game shrink with the level's budget to keep the suite's
  time bounded (the strong levels search ~10,000 nodes a move in both engines).
* Along 200 random games, every legal-move list (raw, in generation order, which breaks ties
  in the move ordering, and as sorted ``Move`` objects) and every static score.
"""

from __future__ import annotations

import random

import engine_reference as ref
import pytest

from emobot.checkers import Game, Position
from emobot.checkers import board as bb
from emobot.checkers.engine import Engine, SearchResult, Weights, _generate, evaluate_black
from emobot.checkers.levels import LEVELS, think

#: engine plies per game, per level (index)
PLIES = (6, 6, 6, 4, 2, 2, 1, 1)
GAMES = 200


def king_endgame(rng: random.Random) -> Position:
    """A random sparse position with kings on both sides (and a few men), a side to move."""
    while True:
        squares = rng.sample(range(32), rng.randrange(4, 9))
        half = len(squares) // 2
        black = sum(1 << s for s in squares[:half])
        white = sum(1 << s for s in squares[half:])
        kings = (black | white) & rng.getrandbits(32)
        kings |= black & -black  # at least one king each
        kings |= white & -white
        # Men on their crown row are not legal positions: crown them.
        kings |= (black & bb.BLACK_CROWN_ROW) | (white & bb.WHITE_CROWN_ROW)
        pos = Position(black, white, kings, rng.random() < 0.5)
        if pos.legal_moves():
            return pos


def opening(seed: int) -> tuple[Game, random.Random]:
    rng = random.Random(seed)
    if seed % 5 == 4:
        return Game(king_endgame(rng)), rng
    game = Game()
    for _ in range(rng.randrange(0, 41)):
        if game.over:
            break
        game.play(rng.choice(game.legal_moves()))
    return game, rng


def outcome(move: object, result: SearchResult) -> tuple[object, ...]:
    return (move, result.score, result.depth, result.nodes, result.stopped_by, result.pv,
            result.root_scores)


@pytest.mark.slow
@pytest.mark.timeout(1800)
@pytest.mark.parametrize("level", range(len(LEVELS)))
def test_every_level_plays_the_reference_moves(level: int) -> None:
    """200 seeded games per level: identical moves, searches and random draws at every ply."""
    assert len(PLIES) == len(LEVELS)
    searched = stopped_by_nodes = with_kings = 0
    for game_no in range(GAMES):
        game, _ = opening(level * 1_000_003 + game_no)
        new_rng, ref_rng = random.Random(game_no), random.Random(game_no)
        engines = {True: Engine(), False: Engine()}
        refs = {True: ref.Engine(), False: ref.Engine()}
        for _ in range(PLIES[level]):
            if game.over:
                break
            pos = game.position
            assert pos.legal_moves() == ref.legal_move_list(pos), pos.fen()
            history = game.positions[-(game.quiet_plies + 1):]
            move, result = think(pos, LEVELS[level], new_rng, engine=engines[pos.black_to_move],
                                 time_limit=False, history=history)
            want, want_result = ref.think(pos, LEVELS[level], ref_rng,
                                          engine=refs[pos.black_to_move], time_limit=False,
                                          history=history)
            assert outcome(move, result) == outcome(want, want_result), (level, game_no, pos.fen())
            assert new_rng.getstate() == ref_rng.getstate()
            searched += result.stopped_by not in ("only_move", "no_moves")
            stopped_by_nodes += result.stopped_by == "nodes"
            with_kings += bool(pos.kings)
            game.play(move)
    assert searched >= GAMES // 2
    assert with_kings >= GAMES // 5
    if LEVELS[level].temperature is None and LEVELS[level].depth >= 7:
        # The node budget binds: the test covers searches cut off mid-iteration.
        assert stopped_by_nodes >= 10


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_king_endgames_with_repetitions_play_the_reference_moves() -> None:
    """Kings shuffling for many plies (the repetition rule in the search and in the history)."""
    draws = 0
    for game_no in range(8):
        rng = random.Random(77 + game_no)
        game = Game(king_endgame(rng))
        level = LEVELS[5 + game_no % 2]
        engines = {True: Engine(), False: Engine()}
        refs = {True: ref.Engine(), False: ref.Engine()}
        for _ in range(12):
            if game.over:
                break
            pos = game.position
            history = game.positions[-(game.quiet_plies + 1):]
            move, result = think(pos, level, None, engine=engines[pos.black_to_move],
                                 time_limit=False, history=history)
            want, want_result = ref.think(pos, level, None, engine=refs[pos.black_to_move],
                                          time_limit=False, history=history)
            assert outcome(move, result) == outcome(want, want_result), (game_no, pos.fen())
            draws += result.score == 0
            game.play(move)
    assert draws >= 1  # some search saw a repetition draw


def test_legal_moves_and_scores_match_the_reference_along_random_games() -> None:
    """Raw move lists in generation order, sorted Move lists and static scores, every ply."""
    rng = random.Random(20261217)
    plies = captures = kings = 0
    for game_no in range(GAMES):
        game = Game(king_endgame(rng)) if game_no % 5 == 4 else Game()
        while not game.over and game.ply < 120:
            pos = game.position
            key = pos.key
            raw = bb.legal_moves(*key)
            assert raw == ref.legal_moves(*key), pos.fen()
            assert bb.captures(*key) == ref.captures(*key)
            assert bb.simple_moves(*key) == ref.simple_moves(*key)
            forced, moves = _generate(*key, True)
            assert forced == bool(ref.jumpers(*key))
            assert moves == (ref.captures(*key) if forced else ref.simple_moves(*key))
            assert _generate(*key, False) == (forced, moves if forced else [])
            assert pos.legal_moves() == ref.legal_move_list(pos)
            assert evaluate_black(*key[:3]) == ref.evaluate_black(*key[:3])
            plies += 1
            captures += forced
            kings += bool(pos.kings)
            game.play(rng.choice(game.legal_moves()))
    assert plies > 10_000 and captures > 1_000 and kings > 1_000


def test_evaluation_matches_the_reference_for_any_weights() -> None:
    """Random boards (not only reachable ones) under the default and random weights."""
    rng = random.Random(5)
    for i in range(20_000):
        black = rng.getrandbits(32) & rng.getrandbits(32)
        white = rng.getrandbits(32) & rng.getrandbits(32) & ~black
        kings = (black | white) & (rng.getrandbits(32) if i % 3 else 0)
        weights = Weights() if i % 2 else Weights(*(rng.randrange(-50, 200) for _ in range(11)))
        assert evaluate_black(black, white, kings, weights) == ref.evaluate_black(
            black, white, kings, weights), (black, white, kings, weights)
