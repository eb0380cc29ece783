"""Man or king: kings seen otherwise than calibrated read confidently, and men stay strict.

Learned looks: a crowned king's look scatters along the man->king axis by about a tenth of
the separation from frame to frame (the crown's outline turned, lit and focused otherwise
than on the kings photo's four kings a side), and a look a quarter of the separation beyond
the king once took the frame's confidence. Beyond the king a look now loses confidence at
half the rate (``_LOOK_KING_BEYOND``); beyond the man as fast as inside.

A king mark's colour (no kings photo): a heavy blur mixes the mark with the man's colour
around it, and a centre on the line between the two is now judged by how far along it lies
(as learned looks are), not by its distance from the mark at the classes' scale. Seeds are
these tests' own.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from emobot.perception import board
from emobot.perception.board import KINGS_LAYOUT, START_PIECES, BoardReader
from emobot.perception.board_render import BoardLook, random_position, render_board_scene

#: black/red set on a beige/green board, the crown inlaid in a colour between the sides
BEIGE_GREEN = {"light_square": (150.0, 200.0, 225.0), "dark_square": (50.0, 105.0, 40.0),
               "black_piece": (38.0, 38.0, 42.0), "white_piece": (45.0, 50.0, 185.0)}
INLAID = tuple(float(v) for v in 0.5 * (np.array(BEIGE_GREEN["black_piece"])
                                        + np.array(BEIGE_GREEN["white_piece"])))


def _room(rng: np.random.Generator) -> dict[str, float]:
    return {"blur": float(rng.uniform(0.5, 1.2)), "noise": float(rng.uniform(2.0, 5.0)),
            "illumination_gradient": float(rng.uniform(0.05, 0.3))}


def _inlaid_reader(pose: int, rng: np.random.Generator) -> tuple[BoardReader, dict[str, object]]:
    look = BoardLook(**BEIGE_GREEN, king_style="crown", king_mark=INLAID,  # type: ignore[arg-type]
                     piece_shadow=True)
    cfg = look.reader_config()
    kw: dict[str, object] = {"config": look, "pose_seed": pose, "perspective": 0.6}
    cal = BoardReader(cfg).calibrate(
        render_board_scene(START_PIECES, rng=rng, **kw, **_room(rng)).image)
    cal = BoardReader(cfg.model_copy(update={"calibration": cal})).calibrate_kings(
        render_board_scene(KINGS_LAYOUT, rng=rng, **kw, **_room(rng)).image, KINGS_LAYOUT)
    return BoardReader(cfg.model_copy(update={"calibration": cal})), kw


def test_inlaid_crowns_where_they_are_crowned_read_confidently_and_right():
    """Kings crowned on the far home rows (White's on row 1, Black's on row 8), where the
    kings photo has none, in the room's ordinary light: before, 12 of these 24 frames were
    confident (Black's kings reading 1.15-1.3 of the way from man to king); now 21. No
    confident square is wrong."""
    confident = 0
    for pose in range(1, 7):
        rng = np.random.default_rng((1431, pose))
        reader, kw = _inlaid_reader(pose, rng)
        for i in range(4):
            pieces = ("WWWW" + "." * 24 + "BBBB" if i % 2 == 0
                      else "WWWW" + "bw.." * 6 + "BBBB")
            reading = reader.read(render_board_scene(pieces, rng=rng, **kw, **_room(rng)).image)
            assert reading.pieces is not None
            for s in range(32):
                if reading.confidence[s] >= reading.threshold:
                    assert reading.pieces[s] == pieces[s], (pose, i, s + 1)
            confident += reading.confident
    assert confident >= 18


@pytest.mark.parametrize(("rel", "king", "confident"), [
    (1.0, True, True), (1.3, True, True), (1.45, True, True),  # beyond the king: half rate
    (1.8, True, False),  # far beyond: something the calibration never saw
    (0.0, False, True), (-0.2, False, True),  # beyond the man: as fast as inside
    (-0.3, False, False), (-0.45, False, False),
    (0.6, True, False), (0.4, False, False),  # near half-way: unsure either way
])
def test_beyond_the_king_half_the_rate_beyond_the_man_as_fast(rel, king, confident):
    """Looks placed on a rendered calibration's man->king axis (the first blur only, on
    every square): a look beyond the king keeps confidence to half the separation beyond, a
    look beyond the man only to a quarter (a stacked king under a spot shadow's edge once read
    as a confident man at half the separation)."""
    rng = np.random.default_rng((1432, 1))
    reader, _ = _inlaid_reader(1, rng)
    refs = reader._refs[False]
    assert refs.looks is not None and refs.look_spread is not None
    one = dataclasses.replace(refs, looks={k: v[:1] for k, v in refs.looks.items()},
                              look_spread=refs.look_spread[:1], edge=None, look_res=None)
    is_black = np.arange(32) < 16
    man = np.where(is_black[:, None], one.looks["b"][0], one.looks["w"][0])  # type: ignore[index]
    kng = np.where(is_black[:, None], one.looks["B"][0], one.looks["W"][0])  # type: ignore[index]
    zeros = np.zeros((32, 3), np.float32)
    feats = board._Features(inner=zeros, body=zeros, corner=zeros, body_spread=np.zeros(32),
                            light_outliers=0, look=(man + rel * (kng - man)).astype(np.float32))
    kingly, conf = board._king_check(feats, one, np.ones(32), is_black)
    assert (kingly == king).all()
    assert ((conf >= reader.config.confidence_threshold) == confident).all(), conf


#: black/red set on a buff/green tournament board (the dark squares and Black's pieces are
#: close: the classes' scale is half the man/mark one)
BUFF_GREEN = {"light_square": (140.0, 190.0, 220.0), "dark_square": (45.0, 100.0, 35.0),
              "black_piece": (35.0, 35.0, 40.0), "white_piece": (50.0, 45.0, 190.0)}


def test_gold_mark_kings_under_a_heavy_blur_read_confidently_and_right():
    """A camera out of focus (blur 1.8-2.2 px) mixes the gold mark with the man's colour: its
    centre lay 0.7-0.8 of the way from the man's colour to the mark's, 0.2-0.3 of the
    man/mark distance from the mark, which the classes' scale (half of it here) made
    unsure: 14 of these 24 frames were confident, now every one. No confident square is
    wrong (uncalibrated crowns stay unsure: ``test_board_robust``)."""
    confident = 0
    for pose in range(1, 7):
        rng = np.random.default_rng((1433, pose))
        look = BoardLook(**BUFF_GREEN, piece_shadow=True)  # type: ignore[arg-type]
        cfg = look.reader_config()
        kw: dict[str, object] = {"config": look, "pose_seed": pose, "perspective": 0.6}
        cal = BoardReader(cfg).calibrate(render_board_scene(
            START_PIECES, rng=rng, **kw, blur=0.8, noise=3.0, illumination_gradient=0.1).image)
        reader = BoardReader(cfg.model_copy(update={"calibration": cal}))
        for _ in range(4):
            pieces = random_position(rng, kings=0.4)
            reading = reader.read(render_board_scene(
                pieces, rng=rng, **kw, blur=float(rng.uniform(1.8, 2.2)), noise=3.0,
                illumination_gradient=0.1).image)
            assert reading.pieces is not None
            for s in range(32):
                if reading.confidence[s] >= reading.threshold:
                    assert reading.pieces[s] == pieces[s], (pose, s + 1)
            confident += reading.confident
    assert confident >= 20
