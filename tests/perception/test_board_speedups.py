"""Stacked kings, blurred frames, and the per-frame shortcuts of a fixed camera.

Seeds are this file's own (the robustness bench draws from another).
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from emobot.perception.board import (
    KINGS_LAYOUT,
    LOOK_BLUR,
    LOOK_SIZE,
    START_PIECES,
    BoardReader,
    Calibration,
    _median_last,
)
from emobot.perception.board_render import BoardLook, random_position, render_board_scene

MAPLE_WALNUT = {"light_square": (150.0, 200.0, 225.0), "dark_square": (40.0, 65.0, 100.0),
                "black_piece": (30.0, 30.0, 35.0), "white_piece": (225.0, 230.0, 235.0)}


def _assert_honest(reading, pieces: str) -> None:
    assert reading.pieces is not None
    for s in range(32):
        if reading.confidence[s] >= reading.threshold:
            assert reading.pieces[s] == pieces[s], (s + 1, pieces, reading.pieces)


@pytest.mark.parametrize("pose", [21])
def test_stacked_kings_without_an_emblem_are_learned(pose):
    """Two stacked men, no emblem, black ones on a dark board: the kings photo teaches them."""
    rng = np.random.default_rng(1500 + pose)
    look = BoardLook(**MAPLE_WALNUT, king_style="stacked", piece_shadow=True)
    cfg = look.reader_config()
    cal = BoardReader(cfg).calibrate(render_board_scene(
        START_PIECES, rng=rng, config=look, pose_seed=pose, perspective=0.5).image)
    cal = BoardReader(cfg.model_copy(update={"calibration": cal})).calibrate_kings(
        render_board_scene(KINGS_LAYOUT, rng=rng, config=look, pose_seed=pose,
                           perspective=0.5).image, KINGS_LAYOUT)
    assert cal.kings_learned
    reader = BoardReader(cfg.model_copy(update={"calibration": cal}))
    confident = 0
    for _ in range(6):
        pieces = random_position(rng, kings=0.4)
        reading = reader.read(render_board_scene(pieces, rng=rng, config=look, pose_seed=pose,
                                                 perspective=0.5, blur=0.8, noise=3.0).image)
        _assert_honest(reading, pieces)
        confident += reading.confident
    # Stacked kings are read confidently in about half of such frames (the bench's figures):
    # every frame here has some ten kings.
    assert confident >= 2


def test_blurred_frames_are_read_confidently_and_never_wrongly():
    """A blur spreads the pieces into the squares' corners (the local light level); the
    reader still reads most blurred frames confidently, and no confident square is wrong."""
    rng = np.random.default_rng(1510)
    look = BoardLook(piece_shadow=True)
    cfg = look.reader_config()
    cal = BoardReader(cfg).calibrate(render_board_scene(
        START_PIECES, rng=rng, config=look, pose_seed=30, perspective=0.6).image)
    reader = BoardReader(cfg.model_copy(update={"calibration": cal}))
    confident = 0
    for _ in range(8):
        pieces = random_position(rng)
        reading = reader.read(render_board_scene(pieces, rng=rng, config=look, pose_seed=30,
                                                 perspective=0.6, blur=2.0).image)
        _assert_honest(reading, pieces)
        confident += reading.confident and reading.pieces == pieces
    assert confident >= 4  # the reader before the light-field-alone check: 1 of these 8


def test_marker_search_near_the_last_markers_matches_a_full_search():
    """Frames of a fixed camera: the reader that searches near its last markers gets the same
    board as a fresh reader searching the whole frame; when the camera moves it finds the
    board again."""
    rng = np.random.default_rng(1520)
    look = BoardLook()
    cfg = look.reader_config()
    kept = BoardReader(cfg)
    box = np.array([[[0.0, 0.0], [8.0, 0.0], [8.0, 8.0], [0.0, 8.0]]])
    for pose in (40, 40, 40, 41, 41):
        pieces = random_position(rng)
        scene = render_board_scene(pieces, rng=rng, config=look, pose_seed=pose,
                                   perspective=0.7, noise=3.0)
        a, b = kept.read(scene.image), BoardReader(cfg).read(scene.image)
        assert a.found and b.found and a.pieces == b.pieces == pieces
        corners = [cv2.perspectiveTransform(box, r.homography)[0] for r in (a, b)]
        truth = cv2.perspectiveTransform(box, scene.homography)[0]
        assert np.abs(corners[0] - truth).max() < 1.5
        assert np.abs(corners[0] - corners[1]).max() < 1.5
    # The camera moved (pose 40 -> 41): the near search found nothing where the markers were
    # and the full search ran again; at pose 41's second frame it is near again.
    assert set(kept._full_quads) == {0, 1, 2, 3}


def test_median_by_sort_is_numpys_median():
    rng = np.random.default_rng(1530)
    for n in (7, 8, 240):
        x = rng.uniform(0, 255, size=(5, 3, n)).astype(np.float32)
        np.testing.assert_array_equal(_median_last(x), np.median(x, axis=-1))


def test_top_view_by_kept_maps_matches_the_direct_warp():
    """The top view is a remap of kept maps: the same as ``warpPerspective`` to within
    rounding, the same bits every time one frame is read, new maps for a new homography."""
    import cv2 as _cv2

    from emobot.perception.board import _TOP_SCALE, TOP_PX

    rng = np.random.default_rng(1540)
    scene = render_board_scene(random_position(rng), rng=rng, perspective=0.6)
    reader = BoardReader()
    h = scene.homography
    first = reader.top_view(scene.image, h)
    maps = reader._warp_cache[2]
    direct = _cv2.warpPerspective(scene.image, _TOP_SCALE @ np.linalg.inv(h),
                                  (8 * TOP_PX, 8 * TOP_PX), flags=_cv2.INTER_LINEAR)
    diff = np.abs(first.astype(np.int16) - direct.astype(np.int16))
    assert diff.max() <= 3 and (diff > 0).mean() < 1e-3
    second = reader.top_view(scene.image, h.copy())
    assert reader._warp_cache[2] is maps and np.array_equal(first, second)
    moved = h @ np.array([[1, 0, 0.05], [0, 1, 0], [0, 0, 1.0]])
    again = reader.top_view(scene.image, moved)
    assert reader._warp_cache[2] is not maps and not np.array_equal(again, second)


def _embossed_look() -> BoardLook:
    """Maple/walnut with black and white men, kings with a crown inlaid in a mid grey."""
    return BoardLook(**MAPLE_WALNUT, king_style="crown", king_mark=(127.0, 130.0, 135.0),
                     piece_shadow=True)


def test_learned_kings_under_a_heavy_blur_are_read_at_the_photos_matching_blur():
    """Photos taken in focus, frames out of focus: the looks the photos gave at each blur of
    LOOK_BLUR let the blurred frames be read; without the blurred levels (the first only) the
    same frames are read confidently less often, and no confident square is ever wrong."""
    rng = np.random.default_rng(1530)
    look = _embossed_look()
    cfg = look.reader_config()
    render = {"config": look, "pose_seed": 31, "perspective": 0.6}
    cal = BoardReader(cfg).calibrate(render_board_scene(
        START_PIECES, rng=rng, blur=0.6, **render).image)
    cal = BoardReader(cfg.model_copy(update={"calibration": cal})).calibrate_kings(
        render_board_scene(KINGS_LAYOUT, rng=rng, blur=0.6, **render).image, KINGS_LAYOUT)
    assert cal.look_blur == LOOK_BLUR and len(cal.black_king_look) == LOOK_SIZE * len(LOOK_BLUR)
    n = LOOK_SIZE
    first_only = cal.model_copy(update={
        "look_blur": LOOK_BLUR[:1], **{k: getattr(cal, k)[:n] for k in (
            "black_king_look", "white_king_look", "black_man_look", "white_man_look",
            "look_spread")}})
    readers = [BoardReader(cfg.model_copy(update={"calibration": c})) for c in (cal, first_only)]
    confident = [0, 0]
    for _ in range(8):
        pieces = random_position(rng, kings=0.3)
        image = render_board_scene(pieces, rng=rng, blur=2.1, **render).image
        for k, reader in enumerate(readers):
            reading = reader.read(image)
            _assert_honest(reading, pieces)
            confident[k] += reading.confident
    assert confident[0] >= 4 and confident[0] > confident[1], confident


def test_looks_of_another_shape_are_refused_with_a_reason():
    """A calibration of 33-number looks (before the extents) or looks not matching look_blur:
    refused, naming what to do."""
    with pytest.raises(ValueError, match="run board calibrate --kings again"):
        Calibration(black_man_look=(0.5,) * 33)
    with pytest.raises(ValueError, match="look_blur"):
        Calibration(black_man_look=(0.5,) * LOOK_SIZE, look_blur=LOOK_BLUR)
    ok = Calibration(black_man_look=(0.5,) * (LOOK_SIZE * 3), look_blur=LOOK_BLUR)
    assert Calibration.from_dict(ok.to_dict()) == ok


def test_a_king_look_the_calibration_never_saw_is_not_read_confidently_wrong():
    """Kings learned as inlaid crowns, then a set whose kings carry a blue disc (and a hand's
    colour on men): every confident square is right, and the unseen kings are mostly unsure."""
    rng = np.random.default_rng(1540)
    look = _embossed_look()
    cfg = look.reader_config()
    render = {"pose_seed": 32, "perspective": 0.5}
    cal = BoardReader(cfg).calibrate(render_board_scene(
        START_PIECES, rng=rng, config=look, **render).image)
    cal = BoardReader(cfg.model_copy(update={"calibration": cal})).calibrate_kings(
        render_board_scene(KINGS_LAYOUT, rng=rng, config=look, **render).image, KINGS_LAYOUT)
    reader = BoardReader(cfg.model_copy(update={"calibration": cal}))
    unseen = BoardLook(**MAPLE_WALNUT, king_style="mark", king_mark=(200.0, 90.0, 30.0),
                       piece_shadow=True)
    unsure = kings = 0
    for _ in range(6):
        pieces = random_position(rng, kings=0.4)
        reading = reader.read(render_board_scene(pieces, rng=rng, config=unseen, **render).image)
        _assert_honest(reading, pieces)
        kings += sum(ch in "BW" for ch in pieces)
        unsure += sum(1 for s in reading.unsure_squares if pieces[s - 1] in "BW")
    assert unsure >= kings // 2, (unsure, kings)


def test_a_frame_with_too_few_markers_is_read_on_the_last_grid_the_squares_confirm():
    """A fixed camera: after a frame located by its markers, a frame where three of the four
    are hidden is still read, on the last grid confirmed by the squares' own corners; a fresh
    reader (no last grid) finds no board in it, nor does this one once the camera has moved
    (the fallback is off here)."""
    rng = np.random.default_rng(1550)
    look = BoardLook()
    hidden = BoardLook(missing_markers=(0, 1, 2))
    cfg = look.reader_config(fallback=False)
    render = {"pose_seed": 33, "perspective": 0.6}
    reader = BoardReader(cfg)
    first = random_position(rng)
    assert reader.read(render_board_scene(first, rng=rng, config=look, **render).image).confident
    pieces = random_position(rng)
    image = render_board_scene(pieces, rng=rng, config=hidden, **render).image
    assert not BoardReader(cfg).read(image).found
    reading = reader.read(image)
    assert reading.found and reading.pieces == pieces and reading.confident
    # The camera moved (its one marker seen elsewhere): the last grid is not used.
    moved = render_board_scene(pieces, rng=rng, config=hidden, pose_seed=34,
                               perspective=0.6).image
    assert not reader.read(moved).found
