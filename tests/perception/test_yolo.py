"""The YOLOv8 decoder against tiny ONNX graphs with known outputs, run by real onnxruntime."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from emobot.perception.board import BoardReader, BoardReaderConfig
from emobot.perception.board_render import random_position, render_board_scene
from emobot.perception.yolo import (
    PAD_VALUE,
    Detection,
    Letterbox,
    ModelError,
    YoloDetector,
    decode,
    detections_to_squares,
    letterbox,
    nms,
)

CLASSES = ("b", "B", "w", "W")


def write_stub_model(path: Path, preds: np.ndarray, size: int = 640) -> Path:
    """An ONNX graph with a YOLOv8-shaped input whose output is the constant ``preds``."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    images = helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, size, size])
    output = helper.make_tensor_value_info("output0", TensorProto.FLOAT, list(preds.shape))
    const = helper.make_node("Constant", [], ["preds"],
                             value=numpy_helper.from_array(preds.astype(np.float32), "preds"))
    ident = helper.make_node("Identity", ["preds"], ["output0"])
    graph = helper.make_graph([const, ident], "yolov8_stub", [images], [output])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def _preds(anchors: list[tuple[float, float, float, float, int, float]], nc: int = 4,
           n: int = 8400) -> np.ndarray:
    """[1, 4+nc, n] with the given (cx, cy, w, h, class, score) in the first anchors."""
    out = np.zeros((1, 4 + nc, n), np.float32)
    for i, (cx, cy, w, h, cls, score) in enumerate(anchors):
        out[0, :4, i] = (cx, cy, w, h)
        out[0, 4 + cls, i] = score
    return out


def test_letterbox_follows_ultralytics():
    """640x480 -> 640x640: no scaling, 80 rows of grey 114 above and below."""
    image = np.full((480, 640, 3), 7, np.uint8)
    padded, box = letterbox(image, 640)
    assert padded.shape == (640, 640, 3)
    assert box == Letterbox(1.0, 0, 80)
    assert (padded[:80] == PAD_VALUE).all() and (padded[560:] == PAD_VALUE).all()
    assert (padded[80:560] == 7).all()
    big, box2 = letterbox(np.zeros((720, 1280, 3), np.uint8), 640)
    assert big.shape == (640, 640, 3) and box2 == Letterbox(0.5, 0, 140)


def test_nms_suppresses_above_the_iou_threshold_only():
    boxes = np.array([[0, 0, 10, 10], [0, 0, 10, 9], [0, 0, 10, 5]], np.float32)
    scores = np.array([0.9, 0.8, 0.7], np.float32)
    # IoU(0,1) = 0.9 > 0.7 -> suppressed; IoU(0,2) = 0.5 -> kept
    assert nms(boxes, scores, 0.7).tolist() == [0, 2]


def test_decoder_against_a_constant_onnx_graph(tmp_path):
    """Threshold, class-aware NMS and un-letterboxing on known outputs."""
    anchors = [
        (100, 200, 40, 40, 0, 0.90),  # kept
        (102, 201, 40, 40, 0, 0.80),  # same class, IoU > 0.7 with the first: suppressed
        (102, 201, 40, 40, 1, 0.85),  # other class at the same place: kept (class-aware)
        (300, 300, 30, 30, 2, 0.20),  # below the 0.25 threshold: dropped
        (400, 300, 50, 50, 3, 0.60),  # kept
        (420, 300, 50, 50, 3, 0.50),  # IoU 0.43 with the previous: kept
    ]
    path = write_stub_model(tmp_path / "stub.onnx", _preds(anchors))
    detector = YoloDetector(path)
    dets = detector.detect(np.zeros((480, 640, 3), np.uint8))
    got = [(round(d.x1), round(d.y1), round(d.x2), round(d.y2), d.class_id, round(d.score, 2))
           for d in dets]
    # pad_y = 80: letterboxed y - 80 is the original y.
    assert got == [
        (80, 100, 120, 140, 0, 0.90),
        (82, 101, 122, 141, 1, 0.85),
        (375, 195, 425, 245, 3, 0.60),
        (395, 195, 445, 245, 3, 0.50),
    ]
    # Scaled input: a 1280x720 frame is halved and padded 140 rows, so boxes double back.
    big = detector.detect(np.zeros((720, 1280, 3), np.uint8))
    assert (round(big[0].x1), round(big[0].y1), round(big[0].x2), round(big[0].y2)) == (
        160, 80, 240, 160)


def test_decoder_rejects_a_wrong_layout():
    with pytest.raises(ModelError, match=r"\[1, 4\+nc, N\]"):
        decode(np.zeros((1, 3, 10), np.float32), Letterbox(1.0, 0, 0), (480, 640))


def test_missing_or_corrupt_model_is_a_clear_error(tmp_path):
    with pytest.raises(ModelError, match="not found"):
        YoloDetector(tmp_path / "nope.onnx")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(ModelError, match="cannot load"):
        YoloDetector(bad)


def test_detections_map_to_squares_through_the_homography():
    """Board frame = 50 px per square, offset (10, 20): centres land on the right squares."""
    h = np.array([[50.0, 0, 10], [0, 50.0, 20], [0, 0, 1]])

    def at(col: float, row: float, cls: int, score: float) -> Detection:
        x, y = 10 + 50 * col, 20 + 50 * row
        return Detection(x - 15, y - 15, x + 15, y + 15, score, cls)

    dets = [at(1.5, 0.5, 0, 0.9),   # square 1, black man
            at(1.45, 0.55, 2, 0.6),  # also square 1, weaker: loses
            at(0.5, 1.5, 3, 0.8),   # square 5, white king
            at(0.5, 0.5, 0, 0.99),  # light square: ignored
            at(6.5, 7.5, 0, 0.1),   # square 32, below threshold: doubt on "empty"
            at(12, 3, 1, 0.9)]      # off the board: ignored
    pieces, conf = detections_to_squares(dets, h, CLASSES, score_threshold=0.25)
    assert pieces == "b...W" + "." * 27
    assert conf[0] == pytest.approx(0.9) and conf[4] == pytest.approx(0.8)
    assert conf[31] == pytest.approx(0.9)  # 1 - 0.1
    assert conf[10] == 1.0


def test_reader_with_the_yolo_method_end_to_end(tmp_path):
    """A rendered board; the stub 'detects' its pieces; the reader maps them through the
    marker homography into the right position — and a hand still makes it unconfident."""
    rng = np.random.default_rng(31)
    pieces = random_position(rng)
    scene = render_board_scene(pieces, rng=rng, perspective=0.6)
    _, box = letterbox(scene.image, 640)
    anchors = []
    for i, ch in enumerate(pieces):
        if ch == ".":
            continue
        r, c = divmod(i, 4)
        col = 2 * c + (1 if r % 2 == 0 else 0)
        x, y = cv2.perspectiveTransform(np.array([[[col + 0.5, r + 0.5]]]), scene.homography)[0, 0]
        anchors.append((x * box.gain + box.pad_x, y * box.gain + box.pad_y, 30, 30,
                        CLASSES.index(ch), 0.92))
    path = write_stub_model(tmp_path / "pieces.onnx", _preds(anchors))
    reader = BoardReader(BoardReaderConfig(method="yolo", yolo_model=path))
    reading = reader.read(scene.image)
    assert reading.method == "yolo"
    assert reading.pieces == pieces
    assert reading.confident

    covered = render_board_scene(pieces, rng=np.random.default_rng(31), perspective=0.6,
                                 occluder="hand")
    assert not reader.read(covered.image).confident


def test_the_reader_takes_any_piece_detector(tmp_path):
    """BoardReader depends on the PieceDetector protocol, not on YOLO: a detector of a lab's
    own (here one that knows the answer) is asked with the marker homography and the config's
    classes, and its reading comes back as the board's."""
    rng = np.random.default_rng(5)
    pieces = random_position(rng)
    scene = render_board_scene(pieces, rng=rng, perspective=0.4)
    calls = []

    class Oracle:
        def read_squares(self, bgr, homography, *, classes, score_threshold):
            calls.append((bgr.shape, homography.shape, classes, score_threshold))
            return pieces, np.full(32, 0.97)

    cfg = BoardReaderConfig(method="yolo", yolo_model=tmp_path / "never-loaded.onnx")
    reading = BoardReader(cfg, detector=Oracle()).read(scene.image)
    assert (reading.method, reading.pieces, reading.confident) == ("yolo", pieces, True)
    assert calls == [(scene.image.shape, (3, 3), CLASSES, cfg.yolo_score_threshold)]


def test_yolo_does_not_import_the_board_reader():
    """The detector maps to squares with the checkers geometry: no board <-> yolo cycle."""
    import grimp

    graph = grimp.build_graph("emobot")
    assert not graph.chain_exists("emobot.perception.yolo", "emobot.perception.board")
