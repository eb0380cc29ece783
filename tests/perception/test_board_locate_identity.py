"""The faster locating and light fit give the readings the previous code gave (issue 14: the
reader's speed, the same readings).

What the speed-up rewrote is kept here as it was: the search near the last markers with the
first pass's own detector (``_ref_markers_near_last``) and the light fit (``_ref_fit_light``).
A reference reader runs them, a new reader the new code, both read the same frame sequences
(one camera kept still for a while, a hand over the board, the camera moved, markers missing
in some scenes), and every reading must be equal: pieces, confidences, verdicts, markers,
homography to the bit. The scenes come from the robustness bench's own generators, with this
file's seed.
"""

from __future__ import annotations

from types import MethodType, ModuleType

import cv2
import numpy as np
import pytest

from emobot.perception import board as B
from emobot.perception.board import BoardReader, CalibrationError
from emobot.perception.board_render import random_position, render_board_scene

SEED = 0x10CA7E


# ----------------------------------------------------------------- the code before the speed-up


def _ref_markers_near_last(self: BoardReader, grey: np.ndarray) -> dict[int, np.ndarray] | None:
    last = self._full_quads
    if len(last) < self.config.min_markers:
        return None
    self._since_full += 1
    if len(last) < len(self._marker_corners) and self._since_full >= self._FULL_EVERY:
        return None
    h, w = grey.shape[:2]
    found: dict[int, np.ndarray] = {}
    for marker_id, quad in last.items():
        lo, hi = quad.min(axis=0), quad.max(axis=0)
        pad = 0.6 * float((hi - lo).max()) + 4
        x0, y0 = (max(0, int(v - pad)) for v in lo)
        x1, y1 = min(w, int(hi[0] + pad) + 1), min(h, int(hi[1] + pad) + 1)
        corners, ids, _ = self._aruco_passes[0].detectMarkers(grey[y0:y1, x0:x1])
        if ids is None:
            return None
        hits = [c.reshape(4, 2) for i, c in zip(ids.ravel().tolist(), corners, strict=True)
                if i == marker_id]
        if len(hits) != 1:
            return None
        found[marker_id] = hits[0] + np.array([x0, y0], np.float32)
    return found


def _ref_fit_light(light: np.ndarray) -> tuple[np.ndarray, int]:
    keep = light.max(axis=1) < 240
    if keep.sum() < 10:
        keep = np.ones(len(light), dtype=bool)
    saturated = ~keep
    coef = None
    for _ in range(3):
        if keep.sum() < 10:
            break
        coef, *_ = np.linalg.lstsq(B._A_LIGHT[keep], light[keep], rcond=None)
        pred = B._A_LIGHT @ coef
        rel = np.linalg.norm(light - pred, axis=1) / np.maximum(np.linalg.norm(pred, axis=1), 1.0)
        new_keep = (rel < 0.12) & ~saturated
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
    if coef is None or keep.sum() < 10:
        med = np.median(light, axis=0)
        return np.repeat(med[None, :], 32, axis=0), int((~keep).sum())
    fitted = np.maximum(B._A_DARK @ coef, 1.0)
    pred = B._A_LIGHT @ coef
    cos = (light * pred).sum(axis=1) / np.maximum(
        np.linalg.norm(light, axis=1) * np.linalg.norm(pred, axis=1), 1e-6)
    level = np.linalg.norm(light, axis=1) / np.maximum(np.linalg.norm(pred, axis=1), 1e-6)
    shaded = (cos > 0.99) & (level > 0.3) & (level < 1.1) & ~saturated
    idx = np.maximum(B._LIGHT_NEIGHBOURS, 0)
    ok = (B._LIGHT_NEIGHBOURS >= 0) & (keep | shaded)[idx]
    count = ok.sum(axis=1)
    local = (light[idx] * ok[:, :, None]).sum(axis=1)
    local /= np.maximum(count, 1)[:, None]
    field = np.where((count >= 2)[:, None], local, fitted)
    return np.maximum(field, 1.0), int((~keep).sum())


# ----------------------------------------------------------------- the comparison


def _sequences(bench: ModuleType,
               count: int) -> list[tuple[B.BoardReaderConfig, list[np.ndarray]]]:
    """Calibrated scenes, each with six frames: three of the still camera (the second with a
    hand over the board), then the camera moved, and still again."""
    out: list[tuple[B.BoardReaderConfig, list[np.ndarray]]] = []
    for n in range(3 * count):
        if len(out) >= count:
            break
        rng = np.random.default_rng((SEED, n))
        look, _, style, pose, perspective = bench._setup(rng)
        condition = bench.CONDITIONS[n % len(bench.CONDITIONS)]
        cfg = look.reader_config()
        render = {"config": look, "pose_seed": pose, "perspective": perspective}
        try:
            cal = bench.calibrate_scene(cfg, render, style, rng)
        except CalibrationError:
            continue
        frames = []
        for k in range(6):
            kw = {**render, "pose_seed": pose + 1} if k >= 4 else render
            frames.append(render_board_scene(
                random_position(rng), rng=rng, **kw,
                **bench._condition("hand" if k == 1 else condition, rng)).image)
        out.append((cfg.model_copy(update={"calibration": cal}), frames))
    return out


@pytest.mark.slow
def test_new_locating_reads_as_the_old_on_frame_sequences(
        monkeypatch: pytest.MonkeyPatch, robustness_bench: ModuleType) -> None:
    scenes = _sequences(robustness_bench, 36)
    assert len(scenes) == 36
    compared = found = near = missing = 0
    for cfg, frames in scenes:
        new, old = BoardReader(cfg), BoardReader(cfg)
        old._markers_near_last = MethodType(_ref_markers_near_last, old)  # type: ignore[method-assign]
        for frame in frames:
            a = new.read(frame)
            with monkeypatch.context() as m:
                m.setattr(B, "_fit_light", _ref_fit_light)
                b = old.read(frame)
            assert a.found == b.found and a.detail == b.detail
            assert a.pieces == b.pieces
            assert a.confidence == b.confidence  # rounded floats, compared exactly
            assert a.confident == b.confident and a.method == b.method
            assert a.markers_seen == b.markers_seen
            assert (a.homography is None) == (b.homography is None)
            if a.homography is not None:
                assert np.array_equal(a.homography, b.homography)
            assert new._full_quads.keys() == old._full_quads.keys()
            compared += 1
            found += a.found
            near += new._since_full > 0  # this frame's markers came from the near search
            missing += 0 < len(a.markers_seen) < 4
    # The comparison covered what it is about: near searches, full ones, missing markers.
    assert compared == 6 * 36 and found >= 0.9 * compared
    assert 0.3 * compared <= near <= 0.8 * compared and missing >= 10


def test_near_search_bounds_the_candidates_and_finds_the_same_corners() -> None:
    """The search near the last markers gives each marker's corners to the bit as the first
    pass's detector did in the same windows, on a noisy frame; a marker drawn at half its
    size (the camera moved closer or away) is not taken from there."""
    rng = np.random.default_rng(SEED + 1)
    scene = render_board_scene(random_position(rng), rng=rng, perspective=0.5, noise=9.0)
    reader, ref = BoardReader(), BoardReader()
    assert reader.read(scene.image).found and ref.read(scene.image).found
    grey = B.as_bgr8(scene.image)[1]
    got, want = reader._markers_near_last(grey), _ref_markers_near_last(ref, grey)
    assert got is not None and want is not None and got.keys() == want.keys() == {0, 1, 2, 3}
    for k in got:
        assert got[k].dtype == want[k].dtype and np.array_equal(got[k], want[k])
    # The last search remembered markers twice their size: none is where it was.
    reader._full_quads = {k: 2.0 * (q - q.mean(axis=0)) + q.mean(axis=0)
                          for k, q in reader._full_quads.items()}
    assert reader._markers_near_last(grey) is None


def test_light_fit_equals_the_old_on_hard_cases() -> None:
    """Smooth light, an occluder over some light squares, saturated squares, and too few
    trusted squares for a quadratic model (the constant fallback)."""
    rng = np.random.default_rng(SEED + 2)
    u, v = B._A_LIGHT[:, 1], B._A_LIGHT[:, 2]
    base = (np.array([150.0, 200.0, 225.0])[None, :] * (1 + 0.3 * u + 0.1 * v * v)[:, None])
    cases = []
    for _ in range(40):
        light = base * rng.uniform(0.9, 1.1) + rng.normal(0, 3, size=base.shape)
        hidden = rng.choice(32, size=int(rng.integers(0, 20)), replace=False)
        light[hidden] *= rng.uniform(0.2, 0.6, size=(len(hidden), 1))
        light[rng.choice(32, size=int(rng.integers(0, 6)), replace=False), 1] = 250.0
        cases.append(light.astype(np.float32))
    cases.append(np.full((32, 3), 250.0, np.float32))  # everything saturated
    for light in cases:
        (f_new, n_new), (f_old, n_old) = B._fit_light(light), _ref_fit_light(light)
        assert n_new == n_old and f_new.dtype == f_old.dtype and np.array_equal(f_new, f_old)


def test_sampled_cells_are_the_top_views_pixels_and_give_the_same_colours() -> None:
    """Only the pixels the colour features read are warped without looks: each is the top
    view's pixel to the bit, the rest are 0, and the features from them are the same."""
    rng = np.random.default_rng(SEED + 3)
    reader = BoardReader()
    for pose in range(6):
        scene = render_board_scene(random_position(rng), rng=rng, pose_seed=pose,
                                   perspective=0.8, noise=4.0)
        dark, light = reader.sampled_cells(scene.image, scene.homography)
        top = reader.top_view(scene.image, scene.homography)
        full_dark, full_light = B._dark_light_cells(top)
        for got, want, pix in ((dark, full_dark, B._SAMPLED_DARK),
                               (light, full_light, B._SAMPLED_LIGHT)):
            assert got.dtype == want.dtype and got.shape == want.shape
            assert np.array_equal(got[:, :, pix], want[:, :, pix])
            rest = np.setdiff1d(np.arange(B.TOP_PX * B.TOP_PX), pix)
            assert not got[:, :, rest].any()
        new, old = B._features(None, cells=(dark, light)), B._features(top)
        for name in ("inner", "body", "corner", "body_spread", "inner_spread"):
            assert np.array_equal(getattr(new, name), getattr(old, name)), name
        assert new.light_outliers == old.light_outliers
    # A moved camera gets new maps for its pixels too.
    moved = scene.homography @ np.array([[1, 0, 0.1], [0, 1, 0], [0, 0, 1.0]])
    again = reader.sampled_cells(scene.image, moved)[0]
    assert np.array_equal(again[:, :, B._SAMPLED_DARK],
                          B._dark_light_cells(reader.top_view(scene.image, moved))[0][
                              :, :, B._SAMPLED_DARK])
    with pytest.raises(ValueError, match="top view"):
        B._features(None)


def test_looks_come_from_the_top_view_even_when_sampled_cells_are_given() -> None:
    """Sampled cells (zeros outside the colour regions) never reach the looks."""
    rng = np.random.default_rng(SEED + 4)
    scene = render_board_scene(random_position(rng), rng=rng, perspective=0.4)
    reader = BoardReader()
    top = reader.top_view(scene.image, scene.homography)
    sampled = reader.sampled_cells(scene.image, scene.homography)
    dark_ref = reader._refs[False].dark
    for blur in (0.0, 1.5):
        a = B._features(top, look=True, look_blur=blur, dark_ref=dark_ref, cells=sampled)
        b = B._features(top, look=True, look_blur=blur, dark_ref=dark_ref)
        assert a.look is not None and b.look is not None and np.array_equal(a.look, b.look)


# ----------------------------------------------------------------- near windows, corner response


def _ref_near_windows(quads: dict[int, np.ndarray], shape: tuple[int, int],
                      ) -> list[tuple[int, int, int, int, int, float, float]]:
    """The per-marker window arithmetic as :meth:`_markers_near_last` did it on every frame."""
    h, w = shape
    out = []
    for marker_id, quad in quads.items():
        lo, hi = quad.min(axis=0), quad.max(axis=0)
        pad = 0.6 * float((hi - lo).max()) + 4
        x0, y0 = (max(0, int(v - pad)) for v in lo)
        x1, y1 = min(w, int(hi[0] + pad) + 1), min(h, int(hi[1] + pad) + 1)
        perimeter = float(np.linalg.norm(quad - np.roll(quad, 1, axis=0), axis=1).sum())
        side = float(max(x1 - x0, y1 - y0))
        out.append((marker_id, y0, y1, x0, x1,
                    max(B._MIN_PERIMETER_RATE, 0.5 * perimeter / side),
                    max(B._MAX_PERIMETER_RATE, 2.0 * perimeter / side)))
    return out


def test_near_windows_are_the_per_marker_arithmetic_and_follow_the_full_search() -> None:
    """The windows worked out once per full search are those the per-frame arithmetic gave
    (bounds and contour-length rates to the bit), on markers anywhere in the image, on its
    edges too, any number of them; a new full search or another image size gets new windows."""
    rng = np.random.default_rng(SEED + 5)
    reader = BoardReader()
    assert reader._near_windows((480, 640)) == []
    for _ in range(2000):
        shape = (int(rng.integers(64, 1200)), int(rng.integers(64, 1600)))
        # Markers as a detection gives them: corners within the image, near its edges too.
        size = (shape[1], shape[0])
        quads = {int(i): np.clip(rng.uniform(0, 1, 2) * size
                                 + rng.normal(0, rng.uniform(2, 60), (4, 2)),
                                 0, np.array(size) - 1).astype(np.float32)
                 for i in rng.permutation(4)[:int(rng.integers(1, 5))]}
        reader._full_quads = quads
        got = [(m, r.start, r.stop, c.start, c.stop, p.minMarkerPerimeterRate,
                p.maxMarkerPerimeterRate) for m, r, c, p, _ in reader._near_windows(shape)]
        assert got == _ref_near_windows(quads, shape)
        for _, r, c, _, origin in reader._near_windows(shape):
            assert origin.dtype == np.float32 and tuple(origin) == (c.start, r.start)
    kept = reader._near_windows((480, 640))
    assert reader._near_windows((480, 640)) is kept  # the same full search: the same windows
    assert reader._near_windows((240, 320)) is not kept
    reader._full_quads = dict(reader._full_quads)  # a new full search (the same markers)
    assert reader._near_windows((240, 320)) is not kept


def _ref_saddle_windows(box: np.ndarray) -> np.ndarray:
    """:func:`refine_grid`'s corner response and its windows as they were written."""
    p, o, w = B._REFINE_PX, B._REFINE_OFF, B._REFINE_WIN
    pad = cv2.copyMakeBorder(box, o, o, o, o, cv2.BORDER_REPLICATE)
    n = 8 * p
    response = (pad[0:n, 0:n] + pad[2 * o:n + 2 * o, 2 * o:n + 2 * o]
                - pad[0:n, 2 * o:n + 2 * o] - pad[2 * o:n + 2 * o, 0:n])
    offs = np.arange(-w, w + 1)
    cy = B._GRID_RC[:, 0] * p
    cx = B._GRID_RC[:, 1] * p
    ys = cy[:, None, None] + offs[None, :, None]
    xs = cx[:, None, None] + offs[None, None, :]
    win: np.ndarray = response[ys, xs] * B._GRID_SIGN[:, None, None]
    return win


def test_saddle_windows_equal_the_old_gather() -> None:
    """The corner response windows are the old expression's floats, on raw random views and
    on the box-filtered views of rendered boards (pieces, noise, tilt)."""
    rng = np.random.default_rng(SEED + 6)
    n = 8 * B._REFINE_PX
    boxes = [rng.uniform(-300, 300, size=(n, n)).astype(np.float32) for _ in range(20)]
    for pose in range(10):
        scene = render_board_scene(random_position(rng), rng=rng, pose_seed=pose,
                                   perspective=0.9, noise=6.0)
        grey = B.as_bgr8(scene.image)[1]
        to_top = np.diag([float(B._REFINE_PX), float(B._REFINE_PX), 1.0]) @ np.linalg.inv(
            scene.homography)
        top = cv2.warpPerspective(grey, to_top, (n, n), flags=cv2.INTER_LINEAR)
        boxes.append(cv2.boxFilter(top.astype(np.float32), -1, (B._REFINE_BOX, B._REFINE_BOX)))
    for box in boxes:
        got, want = B._saddle_windows(box), _ref_saddle_windows(box)
        assert got.dtype == want.dtype == np.float32 and got.shape == want.shape == (
            49, 2 * B._REFINE_WIN + 1, 2 * B._REFINE_WIN + 1)
        assert np.array_equal(got, want)
