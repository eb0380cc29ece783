"""The faster ``BoardReader.read`` gives the readings the previous code gave (issue 14, point 4).

The functions the speed-up rewrote are kept here as they were (``_ref_cells``,
``_ref_top_view``); a reference read composed from them and the reader's unchanged parts
reads the same frames as the new code, and every reading must be equal: pieces, confidences
to the float, verdicts, homography. The scenes come from the robustness bench's own condition
generators (``bench/bench_board_robustness.py``), with this test's seed, not the bench's.
"""

from __future__ import annotations

from types import ModuleType
from typing import Any

import cv2
import numpy as np
import pytest

from emobot.perception import board as B
from emobot.perception.board import (
    TOP_PX,
    BoardReader,
    BoardReading,
    CalibrationError,
)
from emobot.perception.board_render import random_position, render_board_scene

SEED = 0x5EED14
SCENES = 104  # calibrated scenes, through the bench's eight conditions in turn


# ----------------------------------------------------------------- the code before the speed-up


def _ref_cells(top: np.ndarray) -> np.ndarray:
    ch = top.shape[2]
    return (top.reshape(8, TOP_PX, 8, TOP_PX, ch).transpose(0, 2, 4, 1, 3)
            .reshape(64, ch, TOP_PX * TOP_PX).astype(np.float32))


def _ref_dark_light_cells(top: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    cells = _ref_cells(top)
    return cells[B._DARK_CELL], cells[B._LIGHT_CELL]


def _ref_top_view(image: np.ndarray, homography: np.ndarray) -> np.ndarray:
    n = 8 * TOP_PX
    warp = B._TOP_SCALE @ np.linalg.inv(homography)
    ys, xs = np.mgrid[0:n, 0:n]
    src = np.linalg.inv(warp) @ np.stack([xs.ravel(), ys.ravel(), np.ones(n * n)])
    with np.errstate(divide="ignore", invalid="ignore"):
        mx = (src[0] / src[2]).reshape(n, n).astype(np.float32)
        my = (src[1] / src[2]).reshape(n, n).astype(np.float32)
    maps = cv2.convertMaps(mx, my, cv2.CV_16SC2)
    return cv2.remap(image, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def _ref_read(reader: BoardReader, image: Any, monkeypatch: pytest.MonkeyPatch) -> BoardReading:
    """``BoardReader.read`` as it was: the old top view and the old cell layout."""
    bgr, grey, mono = B.as_bgr8(image)
    thr = reader.config.confidence_threshold
    homography, how, markers, detail = reader.locate(
        grey, lambda: reader.chessboard_image(bgr, mono))
    if homography is None or how is None:
        return BoardReading.not_found(detail, thr, markers)
    refs = reader._refs[mono]
    with monkeypatch.context() as m:
        m.setattr(B, "_dark_light_cells", _ref_dark_light_cells)
        feats = B._features(_ref_top_view(bgr, homography), look=refs.looks is not None,
                            look_blur=refs.look_blur, dark_ref=refs.dark,
                            anchored=refs.anchored)
    pieces, conf, _ = B._classify(feats, refs, None if refs.look_res is None
                                  else B.square_resolution(homography))
    return BoardReading(True, "".join(pieces), tuple(round(float(c), 4) for c in conf),
                        how, thr, homography, "", markers)


# ----------------------------------------------------------------- the comparison


def _scenes(bench: ModuleType, count: int) -> list[tuple[Any, list[np.ndarray]]]:
    rng = np.random.default_rng(SEED)
    out: list[tuple[Any, list[np.ndarray]]] = []
    for n in range(2 * count):  # a scene whose photos do not calibrate is drawn again
        if len(out) >= count:
            break
        look, _, style, pose, perspective = bench._setup(rng)
        condition = bench.CONDITIONS[n % len(bench.CONDITIONS)]
        cfg = look.reader_config()
        render = {"config": look, "pose_seed": pose, "perspective": perspective}
        try:
            cal = bench.calibrate_scene(cfg, render, style, rng)
        except CalibrationError:
            continue
        frames = [render_board_scene(random_position(rng), rng=rng, **render,
                                     **bench._condition(condition, rng)).image
                  for _ in range(2)]
        out.append((cfg.model_copy(update={"calibration": cal}), frames))
    return out


def _same_features(reader: BoardReader, homography: np.ndarray, frame: np.ndarray,
                   monkeypatch: pytest.MonkeyPatch) -> None:
    """The unrounded features (what the confidences come from) are equal too."""
    bgr, _, mono = B.as_bgr8(frame)
    refs = reader._refs[mono]
    kw: dict[str, Any] = {"look": refs.looks is not None, "look_blur": refs.look_blur,
                          "dark_ref": refs.dark, "anchored": refs.anchored}
    new = B._features(reader.top_view(bgr, homography), **kw)
    with monkeypatch.context() as m:
        m.setattr(B, "_dark_light_cells", _ref_dark_light_cells)
        old = B._features(_ref_top_view(bgr, homography), **kw)
    for name in ("inner", "body", "corner", "body_spread", "inner_spread", "look"):
        x, y = getattr(new, name), getattr(old, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.dtype == y.dtype and np.array_equal(x, y), name
    assert new.light_outliers == old.light_outliers
    _, conf_new, bg_new = B._classify(new, refs)
    _, conf_old, bg_old = B._classify(old, refs)
    assert np.array_equal(conf_new, conf_old) and np.array_equal(bg_new, bg_old)


def test_new_read_equals_the_old_on_varied_scenes(monkeypatch: pytest.MonkeyPatch,
                                                  robustness_bench: ModuleType) -> None:
    scenes = _scenes(robustness_bench, SCENES)
    assert len(scenes) == SCENES
    read = compared = 0
    for cfg, frames in scenes:
        new, old = BoardReader(cfg), BoardReader(cfg)
        for frame in frames:
            a, b = new.read(frame), _ref_read(old, frame, monkeypatch)
            assert a.found == b.found and a.detail == b.detail
            assert a.pieces == b.pieces
            assert a.confidence == b.confidence  # rounded floats, compared exactly
            assert a.confident == b.confident and a.method == b.method
            assert a.markers_seen == b.markers_seen
            if a.homography is not None or b.homography is not None:
                assert np.array_equal(a.homography, b.homography)
                _same_features(new, a.homography, frame, monkeypatch)
            compared += 1
            read += a.found
    assert compared >= 200 and read >= 0.9 * compared


def test_cells_and_top_view_equal_the_old_exactly() -> None:
    """The rewritten pieces alone, on raw random images and both channel counts."""
    rng = np.random.default_rng(SEED + 1)
    reader = BoardReader()
    for ch in (3, 1):
        top = rng.integers(0, 256, size=(8 * TOP_PX, 8 * TOP_PX, ch), dtype=np.uint8)
        for a, b in zip(B._dark_light_cells(top), _ref_dark_light_cells(top), strict=True):
            assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
            assert a.flags.c_contiguous  # the layout the region-mean products were taken on
    image = rng.integers(0, 256, size=(480, 640, 3), dtype=np.uint8)
    for _ in range(5):
        h = np.array([[40.0, 3.0, 150.0], [-2.0, 38.0, 90.0], [0.0, 0.0, 1.0]])
        h[:2] += rng.uniform(-2, 2, size=(2, 3))
        h[2, :2] = rng.uniform(-1e-3, 1e-3, size=2)
        assert np.array_equal(reader.top_view(image, h), _ref_top_view(image, h))
