"""Byte-identity of the optimised renderer: every frame equals the pre-optimisation renderer's.

``_reference_scene`` is :func:`emobot.perception.board_render.render_board_scene` as it was
before the fixed-pose warp cache, copied here with ``_draw_pieces`` as it was before the
per-square warp and blur (the other helpers, unchanged, are the module's).
Scenes are drawn with the benchmark's condition generators (``bench/perception_board.py``),
with and without a fixed pose, occluders, every BoardLook variation and per-frame effect.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from emobot.checkers.squares import validate_pieces
from emobot.perception import board_render as br


def _reference_scene(
    pieces: str,
    *,
    rng: np.random.Generator,
    width: int = 640,
    height: int = 480,
    perspective: float = 0.5,
    blur: float = 0.8,
    noise: float = 3.0,
    illumination_gradient: float = 0.25,
    occluder: br.Occluder | None = None,
    markers: bool = True,
    config: br.BoardLook = br.BoardLook(),  # noqa: B008 (as in the module copied)
    pose_seed: int | None = None,
    glare: float = 0.0,
    spot_shadow: float = 0.0,
    white_balance_k: float = 0.0,
) -> br.RenderedBoard:
    """The renderer as it was before the fixed-pose warp cache (commit 91eef32)."""
    validate_pieces(pieces)
    if width < 64 or height < 64:
        raise ValueError(f"image size must be at least 64x64, got {width}x{height}")
    look = config
    tex = br._texture(look, markers).copy()
    _reference_draw_pieces(tex, pieces, look, rng, glare=float(glare))
    pose_rng = rng if pose_seed is None else np.random.default_rng(pose_seed)
    tex_to_image = br._camera(look, pose_rng, width, height, float(np.clip(perspective, 0.0, 1.0)))
    offset = np.array([[1, 0, look.border_sq], [0, 1, look.border_sq], [0, 0, 1.0]])
    board_to_image = tex_to_image @ np.diag([look.texture_px, look.texture_px, 1.0]) @ offset
    board_to_image /= board_to_image[2, 2]
    img = cv2.warpPerspective(tex, tex_to_image, (width, height), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=look.table)

    # Draw order of the random numbers is fixed: occluder, light, noise.
    mask_out: np.ndarray | None = None
    if occluder is not None:
        if occluder not in ("hand", "arm"):
            raise ValueError(f"occluder must be None, 'hand' or 'arm', got {occluder!r}")
        mask, colour = br._occluder_mask(occluder, rng, board_to_image, width, height, look.skin)
        shift = rng.uniform(6, 14, size=2)
        mask_out = br._apply_occluder(img, mask, colour, shift)
    if blur > 0:
        img = cv2.GaussianBlur(img, (0, 0), float(blur))
    theta = rng.uniform(0, 2 * math.pi)
    gain = float(illumination_gradient) * rng.uniform(0.6, 1.0)
    oy, ox = (int(v) for v in rng.integers(0, br._NOISE_PAD, size=2))
    sign = 1 if rng.random() < 0.5 else -1
    if gain > 0:
        # A linear ramp along theta, -1 at the darkest image corner and +1 at the brightest,
        # exposed like an auto-exposing camera: the brightest corner keeps the board's
        # colours and the rest is darker (a camera does not clip a lamp's gradient). The
        # gain map is in x255 fixed point so cv2.multiply stays in uint8.
        # Computed on a 1/8 grid whose samples sit where cv2.resize expects them, so the
        # bilinear upsampling reproduces the linear ramp exactly (a full-size map costs ~1 ms).
        c, s_ = math.cos(theta), math.sin(theta)
        f = 8
        xs = ((np.arange(-(-width // f)) + 0.5) * f - 0.5) * (2.0 / (width - 1)) - 1.0
        ys = ((np.arange(-(-height // f)) + 0.5) * f - 0.5) * (2.0 / (height - 1)) - 1.0
        ramp = np.add.outer(ys * s_, xs * c) / (abs(c) + abs(s_))
        small = np.clip((1.0 + gain * ramp) * (255.0 / (1.0 + gain)), 0, 255).astype(np.uint8)
        light = cv2.resize(small, (small.shape[1] * f, small.shape[0] * f),
                           interpolation=cv2.INTER_LINEAR)[:height, :width]
        img = cv2.multiply(img, cv2.merge([light, light, light]), scale=1 / 255)
    if spot_shadow > 0:
        img = br._apply_spot_shadow(img, rng, board_to_image, float(spot_shadow))
    if white_balance_k:
        # Gains of a camera whose white balance is off by dK kelvin near daylight (about 6 %
        # per 500 K on red and blue in opposite directions; green the reference).
        k = 0.00012 * float(white_balance_k)
        gains = np.array([1.0 + k, 1.0, 1.0 - k])
        gains /= gains.max()
        img = cv2.transform(img, np.diag(gains).astype(np.float32))
    if noise > 0:
        tile = br._noise_tile(height, width, round(float(noise), 2), sign)
        img = cv2.add(img, tile[oy:oy + height, ox:ox + width], dtype=cv2.CV_8U)
    return br.RenderedBoard(img, board_to_image, mask_out)


def _reference_draw_pieces(tex: np.ndarray, pieces: str, look: br.BoardLook,
                           rng: np.random.Generator, glare: float = 0.0) -> None:
    """The module's ``_draw_pieces`` as it was before its loop used Python scalars."""
    px = look.texture_px
    o = look.border_sq * px
    scale = 1 << br._SHIFT
    jit = rng.uniform(-look.piece_jitter_sq, look.piece_jitter_sq, size=(32, 2))
    r_piece = round(look.piece_radius_sq * px * scale)
    r_rim = round((look.piece_radius_sq - 0.03) * px * scale)
    r_king = round(look.king_radius_sq * px * scale)
    if look.piece_shadow:
        # Shadows first (they fall on the board, under every piece).
        shade = np.zeros(tex.shape[:2], np.uint8)
        for i, ch in enumerate(pieces):
            if ch == ".":
                continue
            r, c = br.SQUARE_CELLS[i]
            stacked = ch in "BW" and look.king_style == "stacked"
            d = 0.07 if stacked else 0.04
            centre = (round((o + (c + 0.5 + jit[i, 0] + d) * px) * scale),
                      round((o + (r + 0.5 + jit[i, 1] + d) * px) * scale))
            rad = round((look.piece_radius_sq + (0.03 if stacked else 0.01)) * px * scale)
            cv2.circle(shade, centre, rad, 255 if stacked else 170, -1, cv2.LINE_AA, br._SHIFT)
        blurred = cv2.GaussianBlur(shade, (0, 0), max(1.0, px / 20))
        mult = (255 - 0.45 * blurred.astype(np.float32)) / 255.0
        tex[:] = (tex.astype(np.float32) * mult[:, :, None]).astype(np.uint8)
    shift = np.array(look.stack_shift_sq)
    for i, ch in enumerate(pieces):
        if ch == ".":
            continue
        r, c = br.SQUARE_CELLS[i]
        centre_f = np.array([o + (c + 0.5 + jit[i, 0]) * px, o + (r + 0.5 + jit[i, 1]) * px])
        body = look.black_piece if ch in "bB" else look.white_piece
        # A rim a shade off the body, as turned pieces have.
        rim = (tuple(0.75 * v for v in body) if ch in "wW"
               else tuple(min(255.0, v + 25) for v in body))
        layers = [centre_f]
        if ch in "BW" and look.king_style == "stacked":
            layers.append(centre_f + shift * px)
        for k, at in enumerate(layers):
            centre = (round(at[0] * scale), round(at[1] * scale))
            if k + 1 < len(layers):
                # The lower man's edge seen under the upper one: a darker band.
                cv2.circle(tex, centre, r_piece, tuple(0.6 * v for v in rim), -1,
                           cv2.LINE_AA, br._SHIFT)
                continue
            cv2.circle(tex, centre, r_piece, rim, -1, cv2.LINE_AA, br._SHIFT)
            cv2.circle(tex, centre, r_rim, body, -1, cv2.LINE_AA, br._SHIFT)
        top = layers[-1]
        if ch in "BW" and look.king_style == "mark":
            centre = (round(top[0] * scale), round(top[1] * scale))
            cv2.circle(tex, centre, r_king, look.king_mark, -1, cv2.LINE_AA, br._SHIFT)
            ring = tuple(0.7 * v for v in look.king_mark)
            cv2.circle(tex, centre, r_king, ring, max(1, px // 40), cv2.LINE_AA, br._SHIFT)
        elif ch in "BW" and look.king_style == "crown":
            pts = br._crown_points((top[0], top[1]), look.king_radius_sq * 1.3 * px)
            cv2.fillPoly(tex, [np.round(pts * scale).astype(np.int32)], look.king_mark,
                         cv2.LINE_AA, br._SHIFT)
        if glare > 0:
            # A lamp's highlight on the lacquer, up-left of the top face's centre.
            a = float(glare) * rng.uniform(0.5, 1.0)
            spot = top + np.array([-0.17, -0.17]) * px
            rad = max(1, round(0.07 * px))
            x0, y0 = int(spot[0]) - 2 * rad, int(spot[1]) - 2 * rad
            part = tex[y0:y0 + 4 * rad, x0:x0 + 4 * rad]
            blob = np.zeros(part.shape[:2], np.float32)
            cv2.circle(blob, (2 * rad, 2 * rad), rad, 1.0, -1, cv2.LINE_AA)
            blob = cv2.GaussianBlur(blob, (0, 0), rad / 2)[:, :, None] * a
            part[:] = (part * (1 - blob) + 255 * blob).astype(np.uint8)


_LOOKS = (
    br.BoardLook(),
    br.BoardLook(king_style="stacked", piece_shadow=True),
    br.BoardLook(king_style="crown", light_square=(200.0, 215.0, 225.0),
                 dark_square=(60.0, 90.0, 70.0), table=(120.4, 80.6, 60.5)),
    br.BoardLook(marker_shift_sq=((0.1, -0.05), (0.0, 0.0), (-0.08, 0.04), (0.0, 0.0)),
                 marker_rotation_deg=(4.0, 0.0, -6.0, 0.0), missing_markers=(1,)),
)


def _scene_args(rng: np.random.Generator, i: int) -> tuple[str, dict[str, object]]:
    """The bench's effects, plus the variations the simulator and robustness tests use."""
    pieces = br.random_position(rng)
    kw: dict[str, object] = {
        "perspective": rng.uniform(0.3, 1.0), "blur": rng.uniform(0.5, 1.4),
        "noise": rng.uniform(2.0, 6.0), "illumination_gradient": rng.uniform(0.1, 0.4)}
    kw["config"] = _LOOKS[i % len(_LOOKS)]
    kw["occluder"] = (None, "hand", "arm")[i % 3]
    kw["markers"] = i % 7 != 3
    if i % 5 == 0:
        kw.update(glare=rng.uniform(0.2, 1.0), spot_shadow=rng.uniform(0.2, 0.8),
                  white_balance_k=rng.uniform(-900, 900))
    if i % 4 == 1:
        kw.update(width=512, height=384)
    # A fixed camera (as the simulator's) for most frames: a few poses, each seen many times.
    kw["pose_seed"] = None if i % 6 == 5 else int(rng.integers(4))
    return pieces, kw


@pytest.mark.parametrize("chunk", range(4))
def test_render_is_byte_identical_to_the_reference(chunk: int) -> None:
    rng = np.random.default_rng([0xB0A2D, chunk])
    for i in range(60):  # 240 scenes in all
        pieces, kw = _scene_args(rng, i)
        seed = int(rng.integers(1 << 32))
        want = _reference_scene(pieces, rng=np.random.default_rng(seed), **kw)  # type: ignore[arg-type]
        got = br.render_board_scene(pieces, rng=np.random.default_rng(seed), **kw)  # type: ignore[arg-type]
        assert np.array_equal(got.image, want.image), (chunk, i, kw)
        assert np.array_equal(got.homography, want.homography)
        if want.occluder_mask is None:
            assert got.occluder_mask is None
        else:
            assert got.occluder_mask is not None
            assert np.array_equal(got.occluder_mask, want.occluder_mask)


def test_a_fixed_pose_frame_after_other_scenes_is_still_exact() -> None:
    """The cached empty-board warp is not disturbed by the frames rendered from it."""
    look = br.BoardLook(piece_shadow=True)
    full = "bbbbbbbbbbbb........wwwwwwwwwwww"
    kings = "BBBBBBBBBBBB........WWWWWWWWWWWW"
    for k, pieces in enumerate((full, kings, "." * 32, full)):
        want = _reference_scene(pieces, rng=np.random.default_rng(k), pose_seed=9, config=look,
                                glare=0.5)
        got = br.render_board_scene(pieces, rng=np.random.default_rng(k), pose_seed=9,
                                    config=look, glare=0.5)
        assert np.array_equal(got.image, want.image)


@pytest.mark.parametrize("look", [br.BoardLook(), _LOOKS[2], _LOOKS[3],
                                  br.BoardLook(king_style="stacked")])
def test_the_per_square_split_is_in_use_for_a_fixed_camera(look: br.BoardLook) -> None:
    """The simulator's camera (and the looks without piece shadows) take the per-square warp
    and blur, which the identity test above then checks frame by frame."""
    for seed, (w, h) in enumerate([(512, 384), (640, 480), (512, 384)]):
        pose = br._fixed_camera(look, seed, w, h, 0.4)
        assert br._cell_warp(look, True, w, h, pose.tobytes()) is not None


def test_piece_shadows_keep_the_whole_texture_comparison() -> None:
    look = br.BoardLook(piece_shadow=True)
    pose = br._fixed_camera(look, 1, 512, 384, 0.4)
    assert br._fixed_pose_warp(look, True, 512, 384, pose.tobytes()) is not None
    assert br._cell_warp(look, True, 512, 384, pose.tobytes()) is None
