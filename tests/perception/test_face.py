"""The face pipeline on real photos: Haar detection, fer crop, mini-Xception under onnxruntime."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from emobot.cli import main
from emobot.perception.face import (
    EmotionClassifier,
    FaceDetector,
    FacePipeline,
    FaceTracker,
    InvalidImage,
    crop_face,
    reduce_scores,
    to_grey,
)
from emobot.perception.facemodel import ModelError


@pytest.fixture(scope="module")
def pipeline(face_model_path: Path) -> FacePipeline:
    return FacePipeline(EmotionClassifier(face_model_path))


def test_astronaut_is_one_happy_face(pipeline, astronaut_bgr):
    """scikit-image's astronaut photo: exactly one face, read as happy."""
    faces = pipeline.classify_all(astronaut_bgr)
    assert len(faces) == 1
    face = faces[0]
    assert face.label == "happy"
    assert face.probs[1] == max(face.probs) and face.probs[1] > 0.8
    assert sum(face.probs) == pytest.approx(1.0)
    # The head is in the upper middle of the 512×512 photo.
    x, y, w, h = face.box
    assert 120 < x + w / 2 < 330 and 50 < y + h / 2 < 200 and 60 < w < 160


def test_grey_and_bgra_inputs_give_the_same_answer(pipeline, astronaut_bgr):
    bgr = pipeline.classify_all(astronaut_bgr)[0]
    grey = pipeline.classify_all(cv2.cvtColor(astronaut_bgr, cv2.COLOR_BGR2GRAY))[0]
    bgra = pipeline.classify_all(cv2.cvtColor(astronaut_bgr, cv2.COLOR_BGR2BGRA))[0]
    assert grey.box == bgr.box == bgra.box
    np.testing.assert_allclose(grey.probs, bgr.probs, atol=1e-6)
    np.testing.assert_allclose(bgra.probs, bgr.probs, atol=1e-6)


def test_no_face_in_a_scene_without_people(pipeline):
    """A photo without faces (scikit-image's coffee cup) and flat frames give no face."""
    from skimage import data

    coffee = cv2.cvtColor(data.coffee(), cv2.COLOR_RGB2BGR)
    assert pipeline.classify_all(coffee) == []
    assert pipeline.classify_all(np.zeros((480, 640, 3), np.uint8)) == []
    assert pipeline.process(np.full((480, 640, 3), 255, np.uint8)) is None


@pytest.mark.parametrize("image", [None, np.zeros((0, 0, 3), np.uint8),
                                   np.zeros((0, 640), np.uint8)])
def test_empty_frames_are_no_face(pipeline, image):
    assert pipeline.classify_all(image) == []
    assert pipeline.process(image) is None


@pytest.mark.parametrize(("image", "match"), [
    (np.zeros((48, 48, 3), np.float32), "uint8"),
    (np.zeros((48, 48), np.uint16), "uint16"),
    (np.zeros((48, 48, 2), np.uint8), "shape"),
    (np.zeros((2, 48, 48, 3), np.uint8), "shape"),
    ([[0, 1], [2, 3]], "numpy"),
])
def test_wrong_images_raise_invalid_image(pipeline, image, match):
    with pytest.raises(InvalidImage, match=match):
        pipeline.classify_all(image)
    with pytest.raises(InvalidImage):
        to_grey(image)


def test_crop_is_64_square_in_minus_one_to_one_even_at_the_border():
    grey = np.zeros((100, 100), np.uint8)
    grey[:, 50:] = 255
    crop = crop_face(grey, (-20, -20, 60, 60), margin=0.1)  # sticks out top-left
    assert crop.shape == (64, 64) and crop.dtype == np.float32
    assert crop.min() == pytest.approx(-1.0) and crop.max() <= 1.0
    white = crop_face(np.full((80, 80), 255, np.uint8), (10, 10, 40, 40))
    np.testing.assert_allclose(white, 1.0, atol=1e-6)


def test_reduce_keeps_angry_happy_neutral_and_renormalises():
    seven = np.array([[0.1, 0.3, 0.1, 0.2, 0.1, 0.1, 0.1]])
    np.testing.assert_allclose(reduce_scores(seven), [[0.25, 0.5, 0.25]])
    logits = np.array([[0.0, np.log(3.0), 0.0]])  # not probabilities: softmaxed
    np.testing.assert_allclose(reduce_scores(logits), [[0.2, 0.6, 0.2]])


def test_missing_model_names_the_fetch_command(tmp_path, monkeypatch):
    monkeypatch.setenv("EMOBOT_MODEL_DIR", str(tmp_path))
    with pytest.raises(ModelError, match="emobot models fetch"):
        EmotionClassifier()
    with pytest.raises(ModelError, match="not found"):
        EmotionClassifier(tmp_path / "mine.onnx")


def test_corrupt_model_file_is_a_model_error(tmp_path):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x00not a protobuf" * 10)
    with pytest.raises(ModelError, match="onnxruntime cannot load"):
        EmotionClassifier(bad)


def _three_class_model(path: Path, *, nhwc: bool) -> Path:
    """A user's own 3-class model: logits = (mean pixel) × (-1, 1, 0)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    shape = ["N", 64, 64, 1] if nhwc else ["N", 1, 64, 64]
    nodes = [
        helper.make_node("ReduceMean", ["x"], ["m"], axes=[1, 2, 3], keepdims=0),
        helper.make_node("Unsqueeze", ["m", "ax"], ["m2"]),
        helper.make_node("MatMul", ["m2", "w"], ["logits"]),
    ]
    graph = helper.make_graph(
        nodes, "user3",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, shape)],
        [helper.make_tensor_value_info("logits", TensorProto.FLOAT, ["N", 3])],
        initializer=[numpy_helper.from_array(np.array([[-1.0, 1.0, 0.0]], np.float32), "w"),
                     numpy_helper.from_array(np.array([1], np.int64), "ax")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.save(model, path)
    return path


@pytest.mark.parametrize("nhwc", [False, True])
def test_users_own_three_class_model(tmp_path, nhwc):
    """A 3-class ONNX model (NCHW or NHWC, logits) is used as is, in angry/happy/neutral order."""
    clf = EmotionClassifier(_three_class_model(tmp_path / "own.onnx", nhwc=nhwc))
    assert clf.n_classes == 3
    bright, dark = np.ones((1, 64, 64), np.float32), -np.ones((1, 64, 64), np.float32)
    assert np.argmax(clf.predict(bright)[0]) == 1  # happy
    assert np.argmax(clf.predict(dark)[0]) == 0  # angry
    np.testing.assert_allclose(clf.predict(bright).sum(), 1.0)


def test_model_with_wrong_input_shape_is_refused(tmp_path):
    import onnx
    from onnx import TensorProto, helper

    graph = helper.make_graph(
        [helper.make_node("Identity", ["x"], ["y"])], "bad",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 3, 48, 48])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["N", 3, 48, 48])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.save(model, tmp_path / "bad.onnx")
    with pytest.raises(ModelError, match="64"):
        EmotionClassifier(tmp_path / "bad.onnx")


# --------------------------------------------------------------------------- tracking


def test_tracker_follows_a_moving_face_with_local_searches(face_frame):
    """After one full search the face is found near its last box; full searches stay periodic."""
    tracker = FaceTracker(FaceDetector(), redetect_interval=5)
    boxes = []
    for i in range(12):
        boxes.append(tracker.update(cv2.cvtColor(face_frame(dx=4 * i - 24, dy=2 * i - 10, size=300),
                                                 cv2.COLOR_BGR2GRAY)))
    assert all(b is not None for b in boxes)
    assert tracker.full_searches == 2  # frames 0 and 6 (every 5 local ones)
    assert tracker.local_searches == 10
    # The box moves with the face: 44 px right over the sequence, give or take detector jitter.
    assert 30 < boxes[-1][0] - boxes[0][0] < 60


def test_tracker_recovers_when_the_face_jumps(face_frame):
    """Losing the face locally falls back to a full search in the same frame."""
    tracker = FaceTracker(FaceDetector(), redetect_interval=50)
    grey = cv2.cvtColor(face_frame(dx=-110, size=260), cv2.COLOR_BGR2GRAY)
    first = tracker.update(grey)
    assert first is not None
    assert tracker.update(np.full_like(grey, 90)) is None
    moved = tracker.update(cv2.cvtColor(face_frame(dx=110, size=260), cv2.COLOR_BGR2GRAY))
    assert moved is not None and moved[0] > first[0] + 150


def test_stream_processing_keeps_the_label(pipeline, face_frame):
    pipeline.tracker.reset()
    labels = [pipeline.process(face_frame(dx=d)).label for d in range(0, 20, 4)]  # type: ignore[union-attr]
    assert labels == ["happy"] * 5


# --------------------------------------------------------------------------- CLI


def test_cli_classify_json_lines(face_model_path, astronaut_bgr, tmp_path, capsys):
    face_png, empty_png = tmp_path / "astronaut.png", tmp_path / "wall.png"
    cv2.imwrite(str(face_png), astronaut_bgr)
    cv2.imwrite(str(empty_png), np.full((200, 300, 3), 128, np.uint8))
    rc = main(["face", "classify", "--json", "--model", str(face_model_path),
               str(face_png), str(empty_png)])
    assert rc == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert len(lines) == 2
    assert lines[0]["image"] == str(face_png) and lines[0]["label"] == "happy"
    assert set(lines[0]["probs"]) == {"angry", "happy", "neutral"} and len(lines[0]["box"]) == 4
    assert lines[1] == {"image": str(empty_png), "face": None, "box": None, "label": None,
                        "probs": None}


def test_cli_classify_text_and_unreadable_files(face_model_path, astronaut_bgr, tmp_path, capsys):
    face_png, junk = tmp_path / "a.png", tmp_path / "junk.png"
    cv2.imwrite(str(face_png), astronaut_bgr)
    junk.write_text("not an image")
    rc = main(["face", "classify", "--model", str(face_model_path), str(face_png), str(junk),
               str(tmp_path / "missing.jpg")])
    assert rc == 2
    out, err = capsys.readouterr()
    assert "face 0 at x=" in out and ": happy (angry " in out
    assert "junk.png: not an image" in err and "missing.jpg: no such file" in err


def test_cli_classify_without_model_exits_2(tmp_path, astronaut_bgr, capsys, monkeypatch):
    monkeypatch.setenv("EMOBOT_MODEL_DIR", str(tmp_path / "empty"))
    png = tmp_path / "a.png"
    cv2.imwrite(str(png), astronaut_bgr)
    assert main(["face", "classify", str(png)]) == 2
    assert "emobot models fetch" in capsys.readouterr().err
