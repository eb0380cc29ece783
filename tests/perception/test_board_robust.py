"""The board reader on boards it was not drawn for: hand-stuck markers, learned kings, light.

Seeds here are the tests' own; ``bench/bench_board_robustness.py`` draws its scenes from
another seed (the reader is not tuned to either).
"""

from __future__ import annotations

import numpy as np
import pytest

from emobot.perception.board import (
    KINGS_LAYOUT,
    START_PIECES,
    BoardReader,
    BoardReaderConfig,
    Calibration,
    CalibrationError,
    fen_to_pieces,
    marker_board_corners,
    pieces_to_fen,
)
from emobot.perception.board_render import BoardLook, random_position, render_board_scene

#: red/white set on a cream/brown board, as in the issue
CREAM_BROWN = {"light_square": (165.0, 210.0, 235.0), "dark_square": (45.0, 75.0, 125.0),
               "black_piece": (45.0, 50.0, 180.0), "white_piece": (220.0, 228.0, 232.0)}


def _reader_with_kings(cfg: BoardReaderConfig, rng: np.random.Generator,
                       kw: dict[str, object]) -> tuple[BoardReader, Calibration]:
    """A reader calibrated as a lab does it: the start photo, then the kings photo, both
    rendered with ``kw`` (the scene's look, pose and room) from ``rng``."""
    cal = BoardReader(cfg).calibrate(render_board_scene(START_PIECES, rng=rng, **kw).image)
    cal = BoardReader(cfg.model_copy(update={"calibration": cal})).calibrate_kings(
        render_board_scene(KINGS_LAYOUT, rng=rng, **kw).image, KINGS_LAYOUT)
    return BoardReader(cfg.model_copy(update={"calibration": cal})), cal


def _hand_stuck(rng: np.random.Generator, **look: object) -> BoardLook:
    shift = tuple(tuple(float(v) for v in rng.uniform(-0.3, 0.3, size=2)) for _ in range(4))
    rotation = tuple(float(v) for v in rng.uniform(-5, 5, size=4))
    return BoardLook(marker_shift_sq=shift, marker_rotation_deg=rotation,  # type: ignore[arg-type]
                     **look)


def _true_marker_corners(look: BoardLook, k: int) -> np.ndarray:
    """Board-frame corners (TL, TR, BR, BL) of marker ``k`` as the renderer stuck it."""
    o, h = look.marker_offset_sq, look.marker_size_sq / 2
    cx, cy = [(-o, -o), (8 + o, -o), (8 + o, 8 + o), (-o, 8 + o)][k]
    cx += look.marker_shift_sq[k][0]
    cy += look.marker_shift_sq[k][1]
    a = np.radians(look.marker_rotation_deg[k])
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    quad = np.array([(-h, -h), (h, -h), (h, h), (-h, h)]) @ rot.T
    return quad + (cx, cy)  # noqa: RUF005 - numpy addition, not concatenation


# --------------------------------------------------------------------------- registration


def test_hand_stuck_markers_calibrate_and_are_measured():
    """Markers off by up to 0.3 square and turned by up to 5 degrees: the start photo
    calibrates, and each marker's measured corners are where it really is."""
    rng = np.random.default_rng(1401)
    for trial in range(4):
        look = _hand_stuck(rng)
        scene = render_board_scene(START_PIECES, rng=rng, config=look, pose_seed=trial,
                                   perspective=0.8)
        cal = BoardReader(look.reader_config()).calibrate(scene.image)
        assert len(cal.marker_corners) == 4
        for k in range(4):
            got = np.array(cal.marker_corners[k]).reshape(4, 2)
            np.testing.assert_allclose(got, _true_marker_corners(look, k), atol=0.06,
                                       err_msg=f"trial {trial} marker {k}")


def test_misplaced_markers_are_corrected_by_the_squares():
    """Without a calibration, marker errors up to 0.3 square misplace the sampling grid;
    refined from the squares' corners every frame is read right and confidently."""
    rng = np.random.default_rng(1402)
    wrong_without = 0
    for trial in range(6):
        look = _hand_stuck(rng)
        pieces = random_position(rng)
        scene = render_board_scene(pieces, rng=rng, config=look, perspective=0.6)
        reading = BoardReader(look.reader_config()).read(scene.image)
        assert reading.pieces == pieces and reading.confident, (trial, reading.unsure_squares)
        plain = BoardReader(look.reader_config(refine_grid=False)).read(scene.image)
        wrong_without += plain.pieces != pieces or not plain.confident
    assert wrong_without >= 3  # the refinement is what makes it work


def test_one_marker_missing_and_measured_geometry_reads_frames():
    rng = np.random.default_rng(1403)
    look = _hand_stuck(rng, missing_markers=(2,))
    cfg = look.reader_config()
    start = render_board_scene(START_PIECES, rng=rng, config=look, pose_seed=4).image
    cal = BoardReader(cfg).calibrate(start)
    assert cal.marker_corners[2] == ()  # never seen: the sheet's geometry stays for it
    reader = BoardReader(cfg.model_copy(update={"calibration": cal}))
    nominal = marker_board_corners(cfg, measured=False)
    measured = marker_board_corners(reader.config)
    assert np.array_equal(measured[2], nominal[2]) and not np.array_equal(measured[0], nominal[0])
    for _ in range(4):
        pieces = random_position(rng)
        reading = reader.read(render_board_scene(pieces, rng=rng, config=look, pose_seed=4).image)
        assert reading.pieces == pieces and reading.confident and reading.markers_seen == (0, 1, 3)


# --------------------------------------------------------------------------- kings


def _crown_look() -> BoardLook:
    # A crown emblem in a colour the default calibration has never seen (blue).
    return BoardLook(**CREAM_BROWN, king_style="crown", king_mark=(190.0, 110.0, 40.0),
                     piece_shadow=True)


def test_uncalibrated_kings_are_not_confident_and_never_confidently_wrong():
    rng = np.random.default_rng(1404)
    look = _crown_look()
    cfg = look.reader_config(calibration=Calibration(**CREAM_BROWN))
    start = render_board_scene(START_PIECES, rng=rng, config=look, pose_seed=5).image
    reader = BoardReader(cfg.model_copy(update={"calibration": BoardReader(cfg).calibrate(start)}))
    unsure_kings = 0
    for _ in range(6):
        pieces = random_position(rng, kings=0.4)
        reading = reader.read(render_board_scene(pieces, rng=rng, config=look, pose_seed=5).image)
        assert reading.pieces is not None
        for s in range(32):
            if reading.confidence[s] >= reading.threshold:
                assert reading.pieces[s] == pieces[s], s + 1
        unsure_kings += sum(1 for s in reading.unsure_squares if pieces[s - 1] in "BW")
    assert unsure_kings > 0


def test_kings_photo_teaches_the_kings_look():
    rng = np.random.default_rng(1405)
    look = _crown_look()
    cfg = look.reader_config()
    start = render_board_scene(START_PIECES, rng=rng, config=look, pose_seed=6).image
    kings = render_board_scene(KINGS_LAYOUT, rng=rng, config=look, pose_seed=6).image
    cal = BoardReader(cfg).calibrate(start)
    assert not cal.kings_learned
    cal = BoardReader(cfg.model_copy(update={"calibration": cal})).calibrate_kings(kings,
                                                                                   KINGS_LAYOUT)
    assert cal.kings_learned
    reader = BoardReader(cfg.model_copy(update={"calibration": cal}))
    for i in range(8):
        pieces = random_position(rng, kings=0.4)
        reading = reader.read(render_board_scene(pieces, rng=rng, config=look, pose_seed=6,
                                                 blur=1.0, noise=4.0).image)
        assert reading.pieces == pieces, i
        assert reading.confident, (i, reading.unsure_squares)
    # The learned looks survive the TOML round trip.
    import tomllib

    table = tomllib.loads(cal.to_toml("c"))["c"]
    assert Calibration.from_dict(table).kings_learned


#: a red/white stacked set on a green vinyl board (white men are where stacked kings'
#: second rims are softest against the board)
VINYL = {"light_square": (200.0, 225.0, 235.0), "dark_square": (60.0, 120.0, 60.0),
         "black_piece": (40.0, 40.0, 170.0), "white_piece": (225.0, 230.0, 235.0)}


@pytest.mark.parametrize("pose", [13, 24])
def test_stacked_kings_in_a_tilted_cameras_far_rows_are_never_confidently_wrong(pose):
    """A camera tilted about as far as the renderer goes sees the far rows with ~15 % fewer
    pixels than the near rows where the white men were learned: there a white stacked king
    looks like a man. Such squares may be unsure, never confidently wrong (these poses once
    read a king on square 2 or 3 as a man at confidence 0.63)."""
    rng = np.random.default_rng((1414, pose))
    look = BoardLook(**VINYL, king_style="stacked", piece_shadow=True)  # type: ignore[arg-type]
    cfg = look.reader_config()
    kw = {"config": look, "pose_seed": pose, "perspective": float(rng.uniform(0.9, 1.0))}

    def room() -> dict[str, float]:
        return {"blur": float(rng.uniform(0.5, 1.2)), "noise": float(rng.uniform(2, 5)),
                "illumination_gradient": float(rng.uniform(0.05, 0.3))}

    cal = BoardReader(cfg).calibrate(render_board_scene(START_PIECES, rng=rng, **kw,
                                                        **room()).image)
    assert len(cal.look_resolution) == 16
    cal = BoardReader(cfg.model_copy(update={"calibration": cal})).calibrate_kings(
        render_board_scene(KINGS_LAYOUT, rng=rng, **kw, **room()).image, KINGS_LAYOUT)
    res = np.array(cal.look_resolution).reshape(4, 2, 2)
    assert (res[:, :, 0] <= res[:, :, 1]).all()
    # The white men (near rows) were learned sharper than the black men (far rows).
    assert res[2, :, 0].max() > res[0, :, 1].max()
    reader = BoardReader(cfg.model_copy(update={"calibration": cal}))
    confident = total = 0
    for i in range(3):
        p = list(random_position(rng, kings=0.3))
        for s in range(8):  # white kings on the far row's squares
            if rng.random() < 0.5:
                p[s] = "W"
        pieces = "".join(p)
        reading = reader.read(render_board_scene(
            pieces, rng=rng, **kw, **room(),
            white_balance_k=float(rng.choice([-1, 1]) * rng.uniform(300, 500))).image)
        assert reading.pieces is not None
        for s in range(32):
            total += 1
            if reading.confidence[s] >= reading.threshold:
                confident += 1
                assert reading.pieces[s] == pieces[s], (i, s + 1, pieces[s], reading.pieces[s])
    # Unsure where the looks were not learned, not everywhere.
    assert confident >= 0.75 * total


@pytest.mark.parametrize("pose", [1, 2])
def test_stacked_kings_read_as_confidently_on_the_boards_edges_as_inside(pose):
    """A blur reaches across a square's edge into its neighbour. The learned looks were once
    blurred with each square on the board's edge mirrored into itself where the others have
    a light square, so pieces on the edges looked unlike those the calibration averaged:
    black stacked kings on the left edge read near half-way to a man (confidence 0.3 to
    0.5; two to five squares of a board of them unsure). A board of black kings, and one of
    black men, must read right, and confidently on all squares but at most one (the left
    edge is still the least sure: the camera's own blur there takes in the frame)."""
    rng = np.random.default_rng((1415, pose))
    scheme = {"light_square": (150.0, 200.0, 225.0), "dark_square": (50.0, 105.0, 40.0),
              "black_piece": (38.0, 38.0, 42.0), "white_piece": (45.0, 50.0, 185.0)}
    look = BoardLook(**scheme, king_style="stacked", piece_shadow=True)  # type: ignore[arg-type]
    cfg = look.reader_config()
    kw = {"config": look, "pose_seed": pose, "perspective": 0.7, "blur": 0.8, "noise": 3.0,
          "illumination_gradient": 0.1}
    reader, _ = _reader_with_kings(cfg, rng, kw)
    for pieces in ("B" * 32, "b" * 32):
        reading = reader.read(render_board_scene(pieces, rng=rng, **kw).image)
        assert reading.pieces == pieces
        unsure = reading.unsure_squares
        assert len(unsure) <= 1, (pieces[0], unsure, [reading.confidence[s - 1] for s in unsure])


MAPLE_WALNUT = {"light_square": (150.0, 200.0, 225.0), "dark_square": (40.0, 65.0, 100.0),
                "black_piece": (30.0, 30.0, 35.0), "white_piece": (225.0, 230.0, 235.0)}


def test_kings_where_they_are_crowned_read_right_with_the_frames_part_learned():
    """A camera's blur mixes the board's frame into the outer strip of a square on the edge,
    where every inner square gets a light square's colour: men on the home rows once read a
    third of the way to a stacked king, kings there half-way (on these scenes 18 of 80
    squares unsure, and one king read as a man). The kings photo's empty squares on each edge
    teach the frame's part (``edge_look``); the references on an edge carry it."""
    unsure = 0
    for pose in range(1, 6):
        rng = np.random.default_rng((1419, pose))
        look = BoardLook(**(MAPLE_WALNUT if pose % 2 else CREAM_BROWN),  # type: ignore[arg-type]
                         king_style="stacked", piece_shadow=True)
        cfg = look.reader_config()
        kw = {"config": look, "pose_seed": pose, "perspective": 0.5, "blur": 0.8,
              "noise": 3.0, "illumination_gradient": 0.1}
        reader, cal = _reader_with_kings(cfg, rng, kw)
        edge = np.array(cal.edge_look).reshape(4, len(cal.look_blur), -1)
        assert np.abs(edge).max() > 0.01  # learned, and only where the frame reaches
        assert not edge[:, :, :6].any() and not edge[:, :, 33:].any()
        # White's kings on Black's home row, Black's on White's; then men there
        for pieces in ("WWWW" + "." * 24 + "BBBB", "wwww" + "." * 24 + "bbbb"):
            reading = reader.read(render_board_scene(pieces, rng=rng, **kw).image)
            assert reading.pieces == pieces, (pose, reading.pieces)
            unsure += len(reading.unsure_squares)
    assert unsure <= 10


@pytest.mark.parametrize("pose", [2, 3, 5, 6])
def test_men_on_the_far_rows_of_a_tilted_camera_read_confidently(pose):
    """A tilted camera sees the far rows softer than where the men were learned; a man read
    there was capped to no confidence at 16 % fewer pixels, however plainly a man (these
    poses: white men on Black's home rows unsure). A softer view is a larger blur, and the
    looks were measured at larger blurs too: a man that reads a man at every one of them is
    confident; kings there still read right (and the stacked kings' test above keeps them
    never confidently wrong)."""
    rng = np.random.default_rng((1418, pose))
    look = BoardLook(**VINYL, king_style="crown", piece_shadow=True)  # type: ignore[arg-type]
    cfg = look.reader_config()
    kw = {"config": look, "pose_seed": pose, "perspective": 1.0, "blur": 0.8, "noise": 3.0,
          "illumination_gradient": 0.1}
    reader, _ = _reader_with_kings(cfg, rng, kw)
    for pieces in ("w" * 12 + "." * 8 + "b" * 12, "W" * 12 + "." * 8 + "B" * 12):
        reading = reader.read(render_board_scene(pieces, rng=rng, **kw).image)
        assert reading.pieces == pieces
        assert reading.confident, (pieces[0], reading.unsure_squares)


def test_looks_are_blurred_as_if_the_board_went_on():
    """The looks' blur at the board's edge is the blur of the board continued (squares of the
    same colours beyond the edge), and inside it is OpenCV's own."""
    import cv2

    from emobot.perception.board import TOP_PX, _blur_board

    rng = np.random.default_rng(1416)
    tile = rng.integers(0, 256, size=(2 * TOP_PX, 2 * TOP_PX, 3), dtype=np.uint8)
    wide = np.tile(tile, (6, 6, 1))  # 12 x 12 squares, repeating every two
    board = wide[2 * TOP_PX:10 * TOP_PX, 2 * TOP_PX:10 * TOP_PX]
    for sigma in (1.5, 2.5):
        want = cv2.GaussianBlur(wide, (0, 0), sigma)[2 * TOP_PX:10 * TOP_PX,
                                                        2 * TOP_PX:10 * TOP_PX]
        got = _blur_board(np.ascontiguousarray(board), sigma)
        assert got.shape == board.shape and got.dtype == board.dtype
        assert np.array_equal(got, want)
        plain = cv2.GaussianBlur(board, (0, 0), sigma)
        inner = slice(3 * TOP_PX // 4, -3 * TOP_PX // 4)
        assert np.array_equal(got[inner, inner], plain[inner, inner])
        assert not np.array_equal(got[:, :4], plain[:, :4])  # the edge differs


def test_look_resolution_is_checked_and_survives_toml():
    with pytest.raises(ValueError, match="look_resolution is"):
        Calibration(look_resolution=(40.0,) * 3)
    with pytest.raises(ValueError, match="pixels per square"):
        Calibration(look_resolution=(0.0,) * 16)
    import tomllib

    cal = Calibration(look_resolution=tuple(float(30 + i) for i in range(16)))
    back = Calibration.from_dict(tomllib.loads(cal.to_toml("c"))["c"])
    assert back.look_resolution == cal.look_resolution


def test_edge_look_is_checked_and_survives_toml():
    import tomllib

    from emobot.perception.board import LOOK_BLUR, LOOK_SIZE

    n = LOOK_SIZE * len(LOOK_BLUR)
    looks = {k: (0.5,) * n for k in ("black_man_look", "black_king_look", "white_man_look",
                                     "white_king_look", "look_spread")}
    with pytest.raises(ValueError, match="edge_look has 3 numbers"):
        Calibration(look_blur=LOOK_BLUR, edge_look=(0.1,) * 3, **looks)
    with pytest.raises(ValueError, match="edge_look values must be within"):
        Calibration(look_blur=LOOK_BLUR, edge_look=(11.0,) * (4 * n), **looks)
    edge = tuple(round(-0.05 + 0.001 * i, 4) for i in range(4 * n))  # negative ones too
    cal = Calibration(look_blur=LOOK_BLUR, edge_look=edge, **looks)
    back = Calibration.from_dict(tomllib.loads(cal.to_toml("c"))["c"])
    assert back.edge_look == cal.edge_look


def test_kings_photo_that_does_not_show_the_layout_is_refused():
    rng = np.random.default_rng(1406)
    look = _crown_look()
    cfg = look.reader_config()
    cal = BoardReader(cfg).calibrate(render_board_scene(START_PIECES, rng=rng, config=look,
                                                        pose_seed=7).image)
    reader = BoardReader(cfg.model_copy(update={"calibration": cal}))
    kings = render_board_scene(KINGS_LAYOUT, rng=rng, config=look, pose_seed=7).image
    other = fen_to_pieces("W:WK9,K18:BK1,K2")
    with pytest.raises(CalibrationError, match="does not show the layout"):
        reader.calibrate_kings(kings, other)
    with pytest.raises(CalibrationError, match="no white king"):
        reader.calibrate_kings(kings, fen_to_pieces("W:W9:BK1"))
    fresh = BoardReader(cfg)
    with pytest.raises(CalibrationError, match="start position first"):
        fresh.calibrate_kings(kings, KINGS_LAYOUT)


def test_kings_that_look_like_men_are_refused_not_guessed():
    """Black kings whose mark is the black pieces' own colour cannot be told from men: the
    kings photo is refused with a reason, rather than calibrating a guess."""
    rng = np.random.default_rng(1407)
    look = BoardLook(king_mark=(38.0, 38.0, 42.0))  # invisible on black, visible on red
    cfg = look.reader_config()
    cal = BoardReader(cfg).calibrate(render_board_scene(START_PIECES, rng=rng, config=look,
                                                        pose_seed=8).image)
    kings = render_board_scene(KINGS_LAYOUT, rng=rng, config=look, pose_seed=8).image
    with pytest.raises(CalibrationError, match=r"black kings look too much like black men|"
                                               "not read back confidently"):
        BoardReader(cfg.model_copy(update={"calibration": cal})).calibrate_kings(kings,
                                                                                 KINGS_LAYOUT)


def test_fen_to_pieces_inverts_pieces_to_fen():
    rng = np.random.default_rng(1408)
    for _ in range(20):
        pieces = random_position(rng)
        assert fen_to_pieces(pieces_to_fen(pieces)) == pieces
    assert fen_to_pieces("W:WK10,K19,K21,K32:BK1,K12,K14,K23") == KINGS_LAYOUT
    for bad, match in [("W:W33:B1", "outside 1..32"), ("X:W1:B2", "expected '<B|W>"),
                       ("W:W1:B1", "given twice"), ("W:Q1:B2", "must start with W or B")]:
        with pytest.raises(ValueError, match=match):
            fen_to_pieces(bad)


# --------------------------------------------------------------------------- light and colour


@pytest.mark.parametrize(("condition", "kw"), [
    ("gradient", {"illumination_gradient": 0.55}),
    ("spot shadow", {"spot_shadow": 0.45}),
    ("glare", {"glare": 0.8}),
    ("white balance +450 K", {"white_balance_k": 450.0}),
    ("white balance -450 K", {"white_balance_k": -450.0}),
])
def test_light_conditions_read_right_after_a_plain_calibration(condition, kw):
    rng = np.random.default_rng(1409)
    look = BoardLook(**CREAM_BROWN)
    cfg = look.reader_config()
    cal = BoardReader(cfg).calibrate(render_board_scene(START_PIECES, rng=rng, config=look,
                                                        pose_seed=9).image)
    reader = BoardReader(cfg.model_copy(update={"calibration": cal}))
    confident = 0
    for _ in range(5):
        pieces = random_position(rng)
        reading = reader.read(render_board_scene(pieces, rng=rng, config=look, pose_seed=9,
                                                 **kw).image)
        for s in range(32):
            if reading.confidence[s] >= reading.threshold:
                assert reading.pieces is not None and reading.pieces[s] == pieces[s]
        confident += reading.confident and reading.pieces == pieces
    # A spot shadow's edge across a corner square still costs confidence there now and then
    # (see the robustness bench's spot_shadow figures); never a wrong confident square.
    assert confident >= (3 if condition == "spot shadow" else 4), condition


def test_renderer_variations_are_deterministic_and_off_by_default():
    look = BoardLook(king_style="stacked", piece_shadow=True, missing_markers=(1,),
                     marker_shift_sq=((0.2, 0.1),) * 4, marker_rotation_deg=(3.0, 0, 0, 0))
    pieces = "B" * 4 + "." * 24 + "W" * 4
    a = render_board_scene(pieces, rng=np.random.default_rng(3), config=look, glare=0.7,
                           spot_shadow=0.4, white_balance_k=300.0).image
    b = render_board_scene(pieces, rng=np.random.default_rng(3), config=look, glare=0.7,
                           spot_shadow=0.4, white_balance_k=300.0).image
    assert np.array_equal(a, b)
    plain = render_board_scene(pieces, rng=np.random.default_rng(3)).image
    zero = render_board_scene(pieces, rng=np.random.default_rng(3), glare=0.0, spot_shadow=0.0,
                              white_balance_k=0.0, config=BoardLook()).image
    assert np.array_equal(plain, zero) and not np.array_equal(plain, a)
    # The missing marker is really missing: three markers found.
    reading = BoardReader(look.reader_config()).read(a)
    assert reading.markers_seen == (0, 2, 3)


def test_reader_config_keys_for_the_new_settings():
    cfg = BoardReaderConfig.model_validate({"refine_grid": False, "min_markers_confirmed": 3})
    assert not cfg.refine_grid and cfg.min_markers_confirmed == 3
    with pytest.raises(ValueError, match="marker_corners"):
        Calibration(marker_corners=((0.0,) * 8,) * 3)
    with pytest.raises(ValueError, match="piece look"):
        Calibration(black_king_look=(0.5,) * 4)



def test_stacked_kings_photos_calibrate_wherever_each_piece_stands(robustness_bench):
    """Each piece stands up to 0.04 square off its square's centre; a stacked king's upper
    man reaches through the edge strips, so strips measured at fixed places on the square
    moved with the placement and a kings photo's own kings scattered along the man-king axis
    (refused: "not read back confidently"; 2 of these 12 labs, 5 of the first 40 of this
    seed). The strips are now measured around each piece's base disc, found alike for a man
    and a king (``Calibration.look_anchored``). Scenes drawn as the bench draws them, from
    this test's own seed."""
    bench = robustness_bench
    refused = []
    for n in range(12):
        rng = np.random.default_rng((1421, n))
        look, _, style, pose, persp = bench._setup(rng, ("stacked",))
        render = {"config": look, "pose_seed": pose, "perspective": persp}
        try:
            cal = bench.calibrate_scene(look.reader_config(), render, style, rng)
        except CalibrationError as e:
            refused.append((n, str(e)[:80]))
            continue
        assert cal.kings_learned
    assert not refused, refused


def test_a_calibration_written_before_anchored_strips_loads_and_reads_as_before():
    """A calibration without ``look_anchored`` (files written before it) loads, says False,
    and its looks are read with the strips at their fixed places; a new one round-trips the
    flag through TOML."""
    import tomllib

    cal = Calibration(black_man_look=(0.5,) * 36, white_man_look=(0.6,) * 36,
                      black_king_look=(0.7,) * 36, white_king_look=(0.8,) * 36,
                      look_spread=(0.05,) * 36)
    assert not cal.look_anchored
    assert "look_anchored" not in cal.to_dict()
    table = tomllib.loads(cal.to_toml())["interpreters"]["board_state"]["calibration"]
    assert not Calibration.from_dict(table).look_anchored
    new = cal.model_copy(update={"look_anchored": True})
    table = tomllib.loads(new.to_toml())["interpreters"]["board_state"]["calibration"]
    assert Calibration.from_dict(table).look_anchored
