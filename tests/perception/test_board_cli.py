"""``emobot board markers | read | calibrate`` end to end: files, exit codes, JSON."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest

from emobot.cli import main
from emobot.cli.board import replace_calibration_text
from emobot.perception.board import LOOK_BLUR, LOOK_SIZE, START_PIECES, pieces_to_fen
from emobot.perception.board_render import BoardLook, random_position, render_board


@pytest.fixture(scope="module")
def photos(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("boards")
    rng = np.random.default_rng(55)
    pos = random_position(rng)
    files = {
        "start": (START_PIECES, {}),
        "pos": (pos, {}),
        "hand": (START_PIECES, {"occluder": "hand"}),
    }
    out: dict[str, Path] = {}
    for name, (pieces, kw) in files.items():
        out[name] = d / f"{name}.png"
        cv2.imwrite(str(out[name]), render_board(pieces, rng=rng, **kw))
    out["pos_pieces"] = Path(pos)  # carried along for the assertions
    other = BoardLook(light_square=(200.0, 215.0, 215.0), dark_square=(70.0, 70.0, 140.0),
                      black_piece=(30.0, 30.0, 30.0), white_piece=(235.0, 235.0, 240.0))
    out["other_start"] = d / "other_start.png"
    cv2.imwrite(str(out["other_start"]), render_board(START_PIECES, rng=rng, config=other))
    out["other_pos"] = d / "other_pos.png"
    cv2.imwrite(str(out["other_pos"]), render_board(str(out["pos_pieces"]).lower(), rng=rng,
                                                    config=other))
    return out


def test_markers_sheet_holds_the_four_markers(tmp_path, capsys):
    sheet = tmp_path / "markers.png"
    assert main(["board", "markers", "-o", str(sheet)]) == 0
    assert "marker side 36.0 mm" in capsys.readouterr().out
    image = cv2.imread(str(sheet), cv2.IMREAD_GRAYSCALE)
    assert image.shape == (3508, 2480)  # A4 at 300 dpi
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    _, ids, _ = detector.detectMarkers(cv2.resize(image, (620, 877), interpolation=cv2.INTER_AREA))
    assert sorted(ids.ravel().tolist()) == [0, 1, 2, 3]


def test_markers_into_a_missing_directory_exits_2(tmp_path, capsys):
    assert main(["board", "markers", "-o", str(tmp_path / "no" / "m.png")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_read_prints_pieces_and_fen(photos, capsys):
    assert main(["board", "read", str(photos["start"]), str(photos["pos"])]) == 0
    out = capsys.readouterr().out.splitlines()
    pos = str(photos["pos_pieces"])
    assert START_PIECES in out[0] and pieces_to_fen(START_PIECES) in out[0]
    assert pos in out[1] and pieces_to_fen(pos) in out[1]


def test_read_json_has_confidences_and_exit_1_when_unsure(photos, capsys):
    code = main(["board", "read", "--json", "--turn", "W", str(photos["pos"]),
                 str(photos["hand"])])
    assert code == 1  # the hand frame is not a confident reading
    first, second = (json.loads(line) for line in capsys.readouterr().out.splitlines())
    assert first["confident"] and first["pieces"] == str(photos["pos_pieces"])
    assert first["fen"].startswith("W:W")
    assert len(first["confidence"]) == 32 and all(0 <= c <= 1 for c in first["confidence"].values())
    assert not second["confident"] and second["unsure_squares"]


def test_read_missing_or_unreadable_image_exits_2(tmp_path, capsys):
    assert main(["board", "read", str(tmp_path / "nope.png")]) == 2
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"no png here")
    assert main(["board", "read", str(junk)]) == 2
    err = capsys.readouterr().err
    assert "no such image" in err and "not an image" in err


def test_calibrate_prints_the_section(photos, capsys):
    assert main(["board", "calibrate", str(photos["start"])]) == 0
    table = tomllib.loads(capsys.readouterr().out)["interpreters"]["board_state"]["calibration"]
    assert set(table) == {"light_square", "dark_square", "black_piece", "white_piece", "king_mark",
                          "black_man_look", "white_man_look", "look_spread", "look_blur",
                          "look_resolution", "marker_corners", "look_anchored"}
    assert table["look_anchored"] is True  # the strips around each piece's base
    # Where the men were learned: pixels per square, min <= max, both axes, four looks.
    res = np.array(table["look_resolution"]).reshape(4, 2, 2)
    assert (res > 5).all() and (res[:, :, 0] <= res[:, :, 1]).all()
    # The men's looks at every blur of LOOK_BLUR (frames more blurred than the photo).
    assert table["look_blur"] == list(LOOK_BLUR)
    assert len(table["black_man_look"]) == LOOK_SIZE * len(LOOK_BLUR)
    # The markers as measured: the sheet's layout (centres 0.75 square out, side 0.9).
    tl = np.array(table["marker_corners"][0]).reshape(4, 2)
    np.testing.assert_allclose(tl, [[-1.2, -1.2], [-0.3, -1.2], [-0.3, -0.3], [-1.2, -0.3]],
                               atol=0.06)


def test_calibrate_writes_the_config_and_read_uses_it(photos, tmp_path, capsys):
    """Another board look: unreadable by default, read right after calibration; the rest of
    the config file is untouched."""
    config = tmp_path / "config.toml"
    original = ('seed = 7  # the master seed\n\n[clock]\nmode = "virtual"\n\n'
                '[interpreters.board_state]\ncamera = "arm"\nstable_frames = 3\n\n'
                '# the game\n[game]\nlevel = 2\n')
    config.write_text(original)
    assert main(["board", "read", "--config", str(config), str(photos["other_pos"])]) == 1
    capsys.readouterr()
    assert main(["board", "calibrate", str(photos["other_start"]), "--config", str(config)]) == 0
    text = config.read_text()
    data = tomllib.loads(text)
    assert data["seed"] == 7 and data["game"] == {"level": 2}
    assert data["interpreters"]["board_state"]["camera"] == "arm"
    assert "calibration" in data["interpreters"]["board_state"]
    assert "# the master seed" in text and "# the game\n[game]" in text
    # Calibrating again replaces the table instead of adding a second one.
    assert main(["board", "calibrate", str(photos["other_start"]), "--config", str(config)]) == 0
    again = config.read_text()
    assert again.count("[interpreters.board_state.calibration]") == 1

    def rest(t: str) -> str:
        return t[:t.index("[interpreters.board_state.calibration]")] + t[t.index("# the game"):]

    assert rest(again) == rest(text)
    # (The values may move in their last digits: the second run starts from the markers
    # measured by the first.)
    first = data["interpreters"]["board_state"]["calibration"]
    second = tomllib.loads(again)["interpreters"]["board_state"]["calibration"]
    np.testing.assert_allclose(second["light_square"], first["light_square"], atol=1.0)
    np.testing.assert_allclose(second["marker_corners"], first["marker_corners"], atol=0.02)
    capsys.readouterr()
    assert main(["board", "read", "--json", "--config", str(config), str(photos["other_pos"])]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["pieces"] == str(photos["pos_pieces"]).lower()


def test_calibrate_errors_exit_2(photos, tmp_path, capsys):
    assert main(["board", "calibrate", str(photos["start"]), "--config",
                 str(tmp_path / "missing.toml")]) == 2
    assert main(["board", "calibrate", str(photos["pos"])]) == 2
    err = capsys.readouterr().err
    assert "config file not found" in err and "start position" in err


def test_calibration_text_edit_keeps_everything_else():
    section = "[interpreters.board_state.calibration]\nlight_square = [1.0, 2.0, 3.0]\n"
    text = ('[interpreters.board_state]\ncalibration = { light_square = [9, 9, 9] }\n'
            'camera = "arm"\n\n[interpreters.board_state.calibration]\nold = 1\n\n'
            '[session]\nx = 1\n')
    new = replace_calibration_text(text, section)
    data = tomllib.loads(new)
    assert data["interpreters"]["board_state"] == {
        "camera": "arm", "calibration": {"light_square": [1.0, 2.0, 3.0]}}
    assert data["session"] == {"x": 1}
    appended = tomllib.loads(replace_calibration_text("seed = 1\n", section))
    assert appended == {"seed": 1, "interpreters": {"board_state": {
        "calibration": {"light_square": [1.0, 2.0, 3.0]}}}}


def test_calibrate_with_a_kings_photo_prints_the_learned_looks(tmp_path, capsys):
    from emobot.perception.board import KINGS_LAYOUT
    from emobot.perception.board_render import render_board_scene

    rng = np.random.default_rng(56)
    look = BoardLook(king_style="crown", king_mark=(190.0, 110.0, 40.0), piece_shadow=True)
    start, kings = tmp_path / "start.png", tmp_path / "kings.png"
    cv2.imwrite(str(start), render_board_scene(START_PIECES, rng=rng, config=look,
                                               pose_seed=2).image)
    cv2.imwrite(str(kings), render_board_scene(KINGS_LAYOUT, rng=rng, config=look,
                                               pose_seed=2).image)
    assert main(["board", "calibrate", str(start), "--kings", str(kings)]) == 0
    table = tomllib.loads(capsys.readouterr().out)["interpreters"]["board_state"]["calibration"]
    n = LOOK_SIZE * len(LOOK_BLUR)
    assert len(table["black_king_look"]) == n and len(table["look_spread"]) == n
    # The kings photo does not show the layout it is said to show: exit 2 with the squares.
    assert main(["board", "calibrate", str(start), "--kings", str(kings),
                 "--kings-at", "W:WK9:BK1"]) == 2
    assert "does not show the layout" in capsys.readouterr().err


def test_calibrate_kings_option_errors_exit_2(photos, capsys):
    assert main(["board", "calibrate", str(photos["start"]), "--kings-at", "W:WK9:BK1"]) == 2
    assert "--kings-at describes the --kings photo" in capsys.readouterr().err
    assert main(["board", "calibrate", str(photos["start"]), "--kings", str(photos["pos"]),
                 "--kings-at", "W:WK33:BK1"]) == 2
    assert "square 33 is outside 1..32" in capsys.readouterr().err
