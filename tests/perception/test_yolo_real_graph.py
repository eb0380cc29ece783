"""The YOLOv8 decoder on a real ultralytics YOLOv8 export (reduced width, untrained weights).

The fixture ``data/yolov8n_w0625_nc4.onnx`` is written by ultralytics' own ONNX exporter from
its ``yolov8n.yaml`` (recipe: ``data/make_yolov8_fixture.py``), so these tests run the real
graph's ops in onnxruntime. Untrained weights detect nothing useful, so the semantic test sets
the head's last convolutions to known constants (zero weights, chosen biases) and checks what
the graph's own DFL / anchor / stride arithmetic makes of them against the layout that
:mod:`emobot.perception.yolo` documents, and what the decoder then reports.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import numpy_helper

from emobot.perception.yolo import YoloDetector, decode, preprocess

FIXTURE = Path(__file__).parent / "data" / "yolov8n_w0625_nc4.onnx"
STRIDES = (8, 16, 32)
REG_MAX = 16
NC = 4
#: DFL bin chosen per side (left, top, right, bottom): distinct so that a swapped order shows
SIDES = (1, 2, 3, 0)
#: per stride level: (class, score) that every anchor of that level gets; other classes ~0
LEVEL_CLASS = {0: (0, 0.2), 1: (2, 0.6), 2: (3, 0.9)}


def _logit(p: float) -> float:
    return float(np.log(p / (1 - p)))


def test_the_fixture_is_a_real_yolov8_detect_export():
    model = onnx.load(str(FIXTURE))
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["author"] == "Ultralytics" and meta["task"] == "detect"
    assert meta["head"] == "Detect" and meta["end2end"] == "False"
    ops = {n.op_type for n in model.graph.node}
    assert {"Conv", "Sigmoid", "Softmax", "Resize", "MaxPool", "Concat", "Split"} <= ops
    assert FIXTURE.stat().st_size < 2_000_000
    detector = YoloDetector(FIXTURE)
    assert detector.input_size == 640 and detector.num_classes == NC
    # The untrained graph's raw output has the documented layout: 8400 anchors for 640 input.
    tensor, _ = preprocess(np.full((480, 640, 3), 90, np.uint8), 640)
    (out,) = detector._session.run(None, {detector._input: tensor})
    assert out.shape == (1, 4 + NC, sum((640 // s) ** 2 for s in STRIDES)) == (1, 8, 8400)
    assert ((out[0, 4:] >= 0) & (out[0, 4:] <= 1)).all()  # sigmoided class scores
    assert (out[0, 2:4] > 0).all()  # widths and heights


def _set_head(path: Path) -> Path:
    """A copy of the fixture whose head's last convolutions output known constants."""
    model = onnx.load(str(FIXTURE))
    inits = {i.name: i for i in model.graph.initializer}
    pattern = re.compile(r"model\.\d+\.cv([23])\.(\d)\.2\.weight$")
    seen = set()
    for node in model.graph.node:
        if node.op_type != "Conv" or len(node.input) < 3:
            continue
        match = pattern.match(node.input[1])
        if not match:
            continue
        branch, level = match.group(1), int(match.group(2))
        weight = numpy_helper.to_array(inits[node.input[1]])
        if branch == "2":  # box branch: 4 sides x 16 DFL bins, one-hot-ish at the chosen bin
            bias = np.zeros(4 * REG_MAX, np.float32)
            for side, j in enumerate(SIDES):
                bias[side * REG_MAX + j] = 50.0
        else:  # class branch
            bias = np.full(NC, -30.0, np.float32)
            cls, score = LEVEL_CLASS[level]
            bias[cls] = _logit(score)
        w_name, b_name = f"test.cv{branch}.{level}.w", f"test.cv{branch}.{level}.b"
        model.graph.initializer.extend([
            numpy_helper.from_array(np.zeros_like(weight), w_name),
            numpy_helper.from_array(bias, b_name)])
        node.input[1], node.input[2] = w_name, b_name
        seen.add((branch, level))
    assert seen == {(b, lv) for b in "23" for lv in range(3)}, seen
    onnx.save(model, str(path))
    return path


def _expected(size: int = 640) -> np.ndarray:
    """[1, 8, 8400] by the documented layout: per anchor (row-major per stride, strides 8, 16,
    32 in turn) cx, cy, w, h in letterboxed pixels, then the sigmoided class scores."""
    cols = []
    l_, t_, r_, b_ = SIDES
    for level, s in enumerate(STRIDES):
        n = size // s
        ys, xs = np.meshgrid(np.arange(n) + 0.5, np.arange(n) + 0.5, indexing="ij")
        ax, ay = xs.ravel(), ys.ravel()
        x1, y1, x2, y2 = ax - l_, ay - t_, ax + r_, ay + b_
        block = np.zeros((4 + NC, n * n), np.float32)
        block[0], block[1] = (x1 + x2) / 2 * s, (y1 + y2) / 2 * s
        block[2], block[3] = (x2 - x1) * s, (y2 - y1) * s
        cls, score = LEVEL_CLASS[level]
        block[4:] = 1 / (1 + np.exp(30.0))
        block[4 + cls] = score
        cols.append(block)
    return np.concatenate(cols, axis=1)[None]


def test_the_real_graph_produces_the_documented_layout(tmp_path):
    detector = YoloDetector(_set_head(tmp_path / "known.onnx"))
    tensor, _ = preprocess(np.zeros((480, 640, 3), np.uint8), 640)
    (out,) = detector._session.run(None, {detector._input: tensor})
    np.testing.assert_allclose(out, _expected(), atol=1e-3)


def test_the_decoder_reads_the_real_graph(tmp_path):
    """640x480 frame: letterboxed with 80 rows above. Every stride-32 anchor says class 3 at
    0.9 with a 128 x 64 box centred 32 px right and 32 px above its anchor; the stride-16 ones
    say class 2 at 0.6; the stride-8 ones (0.2) are under the threshold."""
    detector = YoloDetector(_set_head(tmp_path / "known.onnx"))
    dets = detector.detect(np.zeros((480, 640, 3), np.uint8))
    # Neighbours overlap with IoU 0.6 or 0.33 (< 0.7), so NMS keeps all; the best 300 are the
    # stride-32 ones, in anchor order.
    assert len(dets) == 300
    assert {d.class_id for d in dets} == {3}
    assert all(d.score == pytest.approx(0.9, abs=1e-4) for d in dets)
    boxes = {(round(d.x1), round(d.y1), round(d.x2), round(d.y2)) for d in dets}
    # anchor (col 5, row 7): centre (176, 240) letterboxed -> box x 144..272, y 176..240,
    # i.e. original y 96..160
    assert (144, 96, 272, 160) in boxes
    # clipped to the image, as ultralytics' scale_boxes does (anchors in the padding clip flat)
    assert all(0 <= d.x1 < d.x2 <= 640 and 0 <= d.y1 <= d.y2 <= 480 for d in dets)
    # Lower the threshold and cap: the decoder also finds the stride-16 class-2 layer.
    (out,) = detector._session.run(None, {detector._input: preprocess(
        np.zeros((480, 640, 3), np.uint8), 640)[0]})
    more = decode(out, preprocess(np.zeros((480, 640, 3), np.uint8), 640)[1], (480, 640),
                  score_threshold=0.5, max_detections=2000)
    assert {d.class_id for d in more} == {2, 3}
    assert sum(d.class_id == 2 for d in more) == 1600 and sum(d.class_id == 3 for d in more) == 400
