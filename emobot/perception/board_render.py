"""A fast, deterministic renderer of the physical board as the arm camera sees it.

The simulator's fake arm camera calls :func:`render_board` every frame, and the board reader's
tests use it as their ground truth. Everything random is drawn from the ``rng`` argument in a
fixed order, so the same generator state gives the same image. The static parts (board,
markers, the noise tile) are cached per :class:`BoardLook`.

Variation for robustness tests and benchmarks (all off by default, so the simulator's frames
are unchanged): :class:`BoardLook` colour schemes, king styles (gold mark, crown emblem, two
stacked men), piece shadows, hand-stuck, turned or missing markers; per frame glare, a spot
shadow, white balance, besides blur, noise, the light gradient, the pose and an occluder.

Typical cost on one core: about 5 ms per 640x480 frame with every effect on, 6-7 ms with an
occluder (``bench/perception_board.py``). With ``pose_seed`` (a fixed camera, as the
simulator's) the pose and the empty board's warp are kept and only the pixels the pieces change
are warped again (:class:`_FixedPoseWarp`), found per occupied square without comparing the
whole texture, and without an occluder only the pieces' box is blurred again
(:class:`_CellWarp`): byte-identical to a full warp and blur, about half the frame's time.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from emobot.checkers.squares import validate_pieces
from emobot.perception.board import (
    BGR,
    DEFAULT_BLACK_PIECE,
    DEFAULT_DARK_SQUARE,
    DEFAULT_KING_MARK,
    DEFAULT_LIGHT_SQUARE,
    DEFAULT_MARKER_DICTIONARY,
    DEFAULT_MARKER_IDS,
    DEFAULT_MARKER_OFFSET_SQ,
    DEFAULT_MARKER_SIZE_SQ,
    DEFAULT_WHITE_PIECE,
    SQUARE_CELLS,
    BoardReaderConfig,
    Calibration,
)

Occluder = Literal["hand", "arm"]
#: how a king looks: the project's gold disc, two stacked men, or a man with a crown emblem
KingStyle = Literal["mark", "stacked", "crown"]

_SHIFT = 4  # sub-pixel bits for cv2 drawing
_NOISE_PAD = 64


@dataclass(frozen=True)
class BoardLook:
    """What the physical board looks like (colours BGR 0..255, sizes in squares)."""

    light_square: BGR = DEFAULT_LIGHT_SQUARE
    dark_square: BGR = DEFAULT_DARK_SQUARE
    black_piece: BGR = DEFAULT_BLACK_PIECE
    white_piece: BGR = DEFAULT_WHITE_PIECE
    king_mark: BGR = DEFAULT_KING_MARK
    border: BGR = (40.0, 75.0, 110.0)  # wood
    table: BGR = (95.0, 95.0, 100.0)
    #: the user's hand (the "hand" occluder); its brightness varies by +-15% per frame
    skin: BGR = (105.0, 140.0, 195.0)
    #: frame around the 8x8 squares, holding the markers
    border_sq: float = 1.5
    piece_radius_sq: float = 0.40
    #: kings carry a gold crown disc of this radius
    king_radius_sq: float = 0.17
    #: pieces are placed by hand: uniform offset up to this, per axis
    piece_jitter_sq: float = 0.04
    marker_dictionary: str = DEFAULT_MARKER_DICTIONARY
    marker_ids: tuple[int, int, int, int] = DEFAULT_MARKER_IDS
    marker_size_sq: float = DEFAULT_MARKER_SIZE_SQ
    marker_offset_sq: float = DEFAULT_MARKER_OFFSET_SQ
    #: texture resolution of the board, pixels per square
    texture_px: int = 40
    #: how kings look ("mark": the gold disc; "stacked": two men, the top one shifted by
    #: ``stack_shift_sq`` as a camera about 30 degrees off vertical sees it (a man is about
    #: 0.2 square high: 0.2 * tan 30 = 0.12), with a second rim and a larger
    #: shadow; "crown": a crown-shaped emblem in ``king_mark`` colour)
    king_style: KingStyle = "mark"
    stack_shift_sq: tuple[float, float] = (0.0, -0.12)
    #: a soft shadow under each piece (offset down-right), darker under stacked kings
    piece_shadow: bool = False
    #: hand-stuck markers: per corner (TL, TR, BR, BL) offset of the centre from the marker
    #: sheet's position, in squares, and rotation in degrees
    marker_shift_sq: tuple[tuple[float, float], ...] = ((0.0, 0.0),) * 4
    marker_rotation_deg: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    #: corners (0..3: TL, TR, BR, BL) whose marker is not on the board at all
    missing_markers: tuple[int, ...] = ()

    def calibration(self) -> Calibration:
        """The colours a reader should expect from this look."""
        return Calibration(light_square=self.light_square, dark_square=self.dark_square,
                           black_piece=self.black_piece, white_piece=self.white_piece,
                           king_mark=self.king_mark)

    def reader_config(self, **overrides: object) -> BoardReaderConfig:
        """A :class:`BoardReaderConfig` matching this look's markers and colours."""
        fields: dict[str, object] = {
            "marker_dictionary": self.marker_dictionary, "marker_ids": self.marker_ids,
            "marker_size_sq": self.marker_size_sq, "marker_offset_sq": self.marker_offset_sq,
            "calibration": self.calibration()}
        fields.update(overrides)
        return BoardReaderConfig.model_validate(fields)


@dataclass(frozen=True)
class RenderedBoard:
    """A rendered frame with its ground truth."""

    image: np.ndarray  # HxWx3 uint8 BGR
    #: board frame (squares) -> image pixels
    homography: np.ndarray
    #: True where the occluder (or its shadow) covers the image; None without an occluder
    occluder_mask: np.ndarray | None

    def occluded_squares(self) -> tuple[int, ...]:
        """Squares (1..32) whose cell the occluder or its shadow touches."""
        if self.occluder_mask is None:
            return ()
        px = 16
        warp = np.diag([px, px, 1.0]) @ np.linalg.inv(self.homography)
        top = cv2.warpPerspective(self.occluder_mask.astype(np.uint8), warp, (8 * px, 8 * px),
                                  flags=cv2.INTER_NEAREST)
        out = []
        for i, (r, c) in enumerate(SQUARE_CELLS):
            if top[r * px:(r + 1) * px, c * px:(c + 1) * px].any():
                out.append(i + 1)
        return tuple(out)


# --------------------------------------------------------------------------- cached parts


@functools.lru_cache(maxsize=8)
def _texture(look: BoardLook, markers: bool) -> np.ndarray:
    """The empty board with its frame (and markers), seen straight from above."""
    px = look.texture_px
    b = look.border_sq
    size = round((8 + 2 * b) * px)
    tex = np.empty((size, size, 3), np.uint8)
    tex[:] = np.array(look.border, np.uint8)
    o = round(b * px)
    for r in range(8):
        for c in range(8):
            colour = look.light_square if (r + c) % 2 == 0 else look.dark_square
            cell = np.array(colour, np.uint8)
            tex[o + r * px:o + (r + 1) * px, o + c * px:o + (c + 1) * px] = cell
    if markers:
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, look.marker_dictionary))
        side = round(look.marker_size_sq * px)
        quiet = max(2, round(0.15 * px))
        off = look.marker_offset_sq
        centres = [(-off, -off), (8 + off, -off), (8 + off, 8 + off), (-off, 8 + off)]
        for k, (marker_id, (cx, cy)) in enumerate(zip(look.marker_ids, centres, strict=True)):
            if k in look.missing_markers:
                continue
            img = cv2.aruco.generateImageMarker(dictionary, marker_id, side)
            dx, dy = look.marker_shift_sq[k]
            angle = look.marker_rotation_deg[k]
            if dx == 0 and dy == 0 and angle == 0:
                x0 = round((b + cx) * px - side / 2)
                y0 = round((b + cy) * px - side / 2)
                tex[y0 - quiet:y0 + side + quiet, x0 - quiet:x0 + side + quiet] = 245
                tex[y0:y0 + side, x0:x0 + side] = img[:, :, None]
                continue
            # A marker stuck by hand: its sheet (marker and white quiet zone) rotated about
            # its centre and placed off the nominal position.
            patch = np.full((side + 2 * quiet, side + 2 * quiet), 245, np.uint8)
            patch[quiet:quiet + side, quiet:quiet + side] = img
            centre = ((patch.shape[1] - 1) / 2, (patch.shape[0] - 1) / 2)
            affine = np.asarray(cv2.getRotationMatrix2D(centre, -float(angle), 1.0), np.float64)
            affine[:, 2] += np.array([(b + cx + dx) * px, (b + cy + dy) * px]) - 0.5 - centre
            warped = cv2.warpAffine(patch, affine, (size, size), flags=cv2.INTER_LINEAR)
            cover = cv2.warpAffine(np.full(patch.shape, 255, np.uint8), affine, (size, size),
                                   flags=cv2.INTER_LINEAR)
            alpha = (cover.astype(np.float32) / 255.0)[:, :, None]
            tex[:] = (tex * (1 - alpha) + warped[:, :, None] * alpha).astype(np.uint8)
    return tex


@functools.lru_cache(maxsize=8)
def _noise_tile(height: int, width: int, sigma: float, sign: int) -> np.ndarray:
    # A fixed int16 tile, sampled at a random offset and sign per frame: drawing fresh
    # Gaussian noise for 640x480x3 costs more than the rest of the frame.
    gen = np.random.default_rng(0x5EED)
    tile = gen.standard_normal((height + _NOISE_PAD, width + _NOISE_PAD, 3), dtype=np.float32)
    return np.round(sign * sigma * tile).astype(np.int16)


@functools.lru_cache(maxsize=8)
def _noise_parts(height: int, width: int, sigma: float, sign: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_noise_tile` split into its positive and negative parts (uint8): a saturating
    uint8 add then subtract gives ``saturate(img + tile)`` exactly (one part is 0 at every
    pixel), at half the cost of the mixed-type add."""
    tile = _noise_tile(height, width, sigma, sign)
    pos = np.clip(tile, 0, 255).astype(np.uint8)
    neg = np.clip(-tile.astype(np.int32), 0, 255).astype(np.uint8)
    return pos, neg


def _apply_occluder(img: np.ndarray, mask: np.ndarray, colour: tuple[float, float, float],
                    shift: np.ndarray) -> np.ndarray:
    """Paint the occluder and its soft shadow into ``img`` (in place); returns the covered mask."""
    height, width = mask.shape
    x, y, w, h = cv2.boundingRect(mask)
    covered = np.zeros((height, width), dtype=bool)
    if w == 0 or h == 0:
        return covered
    pad = 24
    x0, y0 = max(0, x - pad), max(0, y - pad)
    x1 = min(width, x + w + pad + int(shift[0]) + 1)
    y1 = min(height, y + h + pad + int(shift[1]) + 1)
    roi = mask[y0:y1, x0:x1]
    shadow = cv2.warpAffine(roi, np.array([[1, 0, shift[0]], [0, 1, shift[1]]]), roi.shape[::-1])
    # A soft edge (sigma ~5 px) blurred at quarter resolution: a full-size blur this wide
    # costs more than the rest of the frame.
    small = cv2.resize(shadow, (max(1, shadow.shape[1] // 4), max(1, shadow.shape[0] // 4)),
                       interpolation=cv2.INTER_AREA)
    shadow = cv2.resize(cv2.GaussianBlur(small, (0, 0), 1.25), shadow.shape[::-1],
                        interpolation=cv2.INTER_LINEAR)
    shade = (255 - (0.45 * shadow.astype(np.float32))).astype(np.uint8)
    part = img[y0:y1, x0:x1]
    part[:] = cv2.multiply(part, cv2.merge([shade, shade, shade]), scale=1 / 255)
    part[roi > 0] = np.array(colour, np.uint8)
    covered[y0:y1, x0:x1] = (roi > 0) | (shadow > 25)
    return covered


# --------------------------------------------------------------------------- fixed-pose warp


def _warp(tex: np.ndarray, tex_to_image: np.ndarray, width: int, height: int,
          table: BGR) -> np.ndarray:
    return cv2.warpPerspective(tex, tex_to_image, (width, height), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=table)


_REMAP_COLS = 1024  # cv2.remap wants maps under SHRT_MAX wide: pixels go in rows of this


@dataclass(frozen=True)
class _FixedPoseWarp:
    """The warp of one camera pose, kept so that a frame re-warps only what its pieces changed.

    ``warpPerspective`` computes, per image pixel, a fixed-point source position (integer
    pixel plus 1/32 fractions) and then bilinearly interpolates with those. ``base`` is the
    empty board (markers included) warped once; ``map1``/``map2`` are the exact fixed-point
    positions (``cv2.remap``'s CV_16SC2 + CV_16UC1 encoding) of every image pixel whose four
    source neighbours lie inside the texture, read back from a warp of a coordinate image. A
    frame's pixels are then ``base`` except where the four neighbours touch a texture pixel
    that the pieces changed; only those are interpolated again, with the same positions, so
    the frame is byte-identical to a full warp. Written by hand because OpenCV has no
    incremental warp; verified against the full warp when built (else not used).
    """

    homography: np.ndarray  # texture -> image
    base: np.ndarray  # HxWx3 uint8: the empty board warped
    src: np.ndarray  # int32: source pixel (sy * (tw - 1) + sx) per interior image pixel
    dst: np.ndarray  # int32: flat image index of each interior pixel
    map1: np.ndarray  # Nx2 int16 (sx, sy), C-contiguous
    map2: np.ndarray  # N uint16 (fy * 32 + fx)

    def render(self, tex: np.ndarray, empty: np.ndarray, table: BGR) -> np.ndarray:
        diff = np.asarray(cv2.absdiff(tex, empty), np.uint8)
        changed = (diff[:, :, 0] | diff[:, :, 1] | diff[:, :, 2]) > 0
        img = self.base.copy()
        ring = changed[:2].any() or changed[-2:].any() or changed[:, :2].any() \
            or changed[:, -2:].any()
        if ring:  # a change at the texture's edge reaches pixels without a kept position
            return _warp(tex, self.homography, img.shape[1], img.shape[0], table)
        near = changed[:-1, :-1] | changed[1:, :-1] | changed[:-1, 1:] | changed[1:, 1:]
        sel = np.flatnonzero(near.ravel()[self.src])
        if sel.size == 0:
            return img
        pad = -sel.size % _REMAP_COLS
        sel = np.concatenate([sel, np.full(pad, sel[-1], sel.dtype)])
        rows = sel.size // _REMAP_COLS
        # map1 gathered as one int32 per pixel (its two int16), cheaper than an Nx2 gather
        map1 = self.map1.view(np.int32)[sel].view(np.int16)
        part = cv2.remap(tex, map1.reshape(rows, _REMAP_COLS, 2),
                         self.map2[sel].reshape(rows, _REMAP_COLS), cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=table)
        img.reshape(-1, 3)[self.dst[sel]] = part.reshape(-1, 3)
        return img


@dataclass(frozen=True)
class _CellWarp:
    """A fixed pose's warp and blur split by square, for frames whose pieces stay in their cells.

    A piece (with its jitter, rim, king mark, crown, glare or stacked top) changes texture
    pixels only within ``margin`` pixels of its own square's cell (:func:`_piece_reach_px`),
    so the image pixels to warp again are known before drawing: per square, the interior
    pixels (of :class:`_FixedPoseWarp`) whose four source neighbours touch the square's
    widened cell, their positions gathered once. A frame concatenates the occupied squares'
    lists instead of comparing the whole texture with the empty board; a pixel listed twice
    (widened cells overlap at their corners) is interpolated twice to the same value.

    The Gaussian blur is local as well: a pixel farther than the kernel's radius from every
    re-warped pixel keeps the blurred empty board's value, so ``blur`` starts from that
    (blurred once per sigma) and blurs again only each occupied square's re-warped box
    widened by the radius, from a slice widened by the radius once more, and keeps the
    inner part; at the image's edges the slice ends where the image does, so the border
    rule is the full blur's. Both are checked against the full warp and blur when built
    (else not used). Written by hand: OpenCV has no incremental warp or blur.
    """

    dst: tuple[np.ndarray, ...]  # per square (0..31): flat image indices (int32)
    map1: tuple[np.ndarray, ...]  # per square: packed (sx, sy) int16 pairs as int32
    map2: tuple[np.ndarray, ...]  # per square: uint16 fractions
    #: per square: (y0, y1, x0, x1) bounding box of its image pixels (empty: y0 == y1)
    boxes: tuple[tuple[int, int, int, int], ...]
    #: sigma -> the empty board's warp, blurred: the last sigma's only (a fixed camera's
    #: blur is one setting; a new sigma replaces it, so memory stays one frame per pose)
    blurred: dict[float, np.ndarray]

    def render(self, base: np.ndarray, tex: np.ndarray, occupied: list[int],
               table: BGR) -> np.ndarray:
        img = base.copy()
        if not occupied:
            return img
        dst = np.concatenate([self.dst[k] for k in occupied])
        if dst.size == 0:
            return img
        map1 = np.concatenate([self.map1[k] for k in occupied])
        map2 = np.concatenate([self.map2[k] for k in occupied])
        pad = -dst.size % _REMAP_COLS
        if pad:
            map1 = np.concatenate([map1, np.full(pad, map1[-1], map1.dtype)])
            map2 = np.concatenate([map2, np.full(pad, map2[-1], map2.dtype)])
        rows = map1.size // _REMAP_COLS
        part = cv2.remap(tex, map1.view(np.int16).reshape(rows, _REMAP_COLS, 2),
                         map2.reshape(rows, _REMAP_COLS), cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=table)
        img.reshape(-1, 3)[dst] = part.reshape(-1, 3)[:dst.size]
        return img

    def blur(self, img: np.ndarray, base: np.ndarray, occupied: list[int],
             sigma: float) -> np.ndarray:
        blurred = self.blurred.get(sigma)
        if blurred is None:
            blurred = cv2.GaussianBlur(base, (0, 0), sigma)
            blurred.setflags(write=False)
            self.blurred.clear()
            self.blurred[sigma] = blurred
        boxes = [self.boxes[k] for k in occupied if self.boxes[k][0] < self.boxes[k][1]]
        if not boxes:
            return blurred.copy()
        height, width = img.shape[:2]
        r = _blur_radius(sigma)
        # One box around them all: a blur call costs ~50 us before its first pixel, so
        # one per square would cost as much as the whole frame's.
        oy0 = max(0, min(b[0] for b in boxes) - r)
        oy1 = min(height, max(b[1] for b in boxes) + r)
        ox0 = max(0, min(b[2] for b in boxes) - r)
        ox1 = min(width, max(b[3] for b in boxes) + r)
        iy0, iy1 = max(0, oy0 - r), min(height, oy1 + r)
        ix0, ix1 = max(0, ox0 - r), min(width, ox1 + r)
        out = blurred.copy()
        part = cv2.GaussianBlur(img[iy0:iy1, ix0:ix1], (0, 0), sigma)
        out[oy0:oy1, ox0:ox1] = part[oy0 - iy0:oy1 - iy0, ox0 - ix0:ox1 - ix0]
        return out


def _blur_radius(sigma: float) -> int:
    """At least the radius of OpenCV's Gaussian kernel for ``sigma`` (8-bit: 3 sigma, else 4)."""
    return math.ceil(4 * sigma) + 1


def _piece_reach_px(look: BoardLook) -> float | None:
    """How far (texture pixels, per axis) past its cell a piece may change the texture; None
    where it may reach anywhere (``piece_shadow`` darkens the whole texture's pixels)."""
    if look.piece_shadow:
        return None
    px = look.texture_px
    rad = max(1, round(0.07 * px))
    reach = max(look.piece_radius_sq * px,
                0.17 * px + 2 * rad,  # the glare's patch
                look.king_radius_sq * 1.3 * px)  # the crown
    if look.king_style == "stacked":
        reach += max(abs(v) for v in look.stack_shift_sq) * px
    reach += look.piece_jitter_sq * px + 2  # anti-aliasing and rounding
    return max(0.0, reach - px / 2)


@functools.lru_cache(maxsize=8)
def _cell_warp(look: BoardLook, markers: bool, width: int, height: int,
               homography: bytes) -> _CellWarp | None:
    """The per-square split of a fixed pose's warp (see :class:`_CellWarp`); None if unusable."""
    fixed = _fixed_pose_warp(look, markers, width, height, homography)
    margin = _piece_reach_px(look)
    if fixed is None or margin is None:
        return None
    empty = _texture(look, markers)
    th, tw = empty.shape[:2]
    px = look.texture_px
    o = look.border_sq * px
    sx = fixed.src % (tw - 1)
    sy = fixed.src // (tw - 1)
    dst, map1, map2, boxes = [], [], [], []
    packed = fixed.map1.view(np.int32).ravel()
    for r, c in SQUARE_CELLS:
        x0 = math.floor(o + c * px - margin)
        x1 = math.ceil(o + (c + 1) * px + margin)
        y0 = math.floor(o + r * px - margin)
        y1 = math.ceil(o + (r + 1) * px + margin)
        if x0 < 2 or y0 < 2 or x1 > tw - 2 or y1 > th - 2:
            return None  # a change there would reach pixels without a kept position
        sel = np.flatnonzero((sx + 1 >= x0) & (sx < x1) & (sy + 1 >= y0) & (sy < y1))
        dst.append(fixed.dst[sel])
        map1.append(np.ascontiguousarray(packed[sel]))
        map2.append(np.ascontiguousarray(fixed.map2[sel]))
        if sel.size:
            iy, ix = np.divmod(fixed.dst[sel], width)
            boxes.append((int(iy.min()), int(iy.max()) + 1, int(ix.min()), int(ix.max()) + 1))
        else:
            boxes.append((0, 0, 0, 0))
    cells = _CellWarp(tuple(dst), tuple(map1), tuple(map2), tuple(boxes), {})
    # Check once, on a full board of men and kings, that the split reproduces the full warp and
    # blur (the fractions of a pixel and OpenCV's kernels are its, not ours).
    pieces = "bBbBbBbBbBbBwWwWwWwWwWwWbWbWbWbW"
    tex = empty.copy()
    _draw_pieces(tex, pieces, look, np.random.default_rng(0), glare=0.5)
    occupied = list(range(32))
    got = cells.render(fixed.base, tex, occupied, look.table)
    want = _warp(tex, fixed.homography, width, height, look.table)
    if not np.array_equal(got, want):
        return None
    for sigma in (0.8, 1.3):
        if not np.array_equal(cells.blur(got, fixed.base, occupied, sigma),
                              cv2.GaussianBlur(want, (0, 0), sigma)):
            return None
    cells.blurred.clear()
    return cells


@functools.lru_cache(maxsize=8)
def _fixed_pose_warp(look: BoardLook, markers: bool, width: int, height: int,
                     homography: bytes) -> _FixedPoseWarp | None:
    """The kept warp of one pose (``homography``: the 3x3 float64 bytes); None if unusable."""
    tex_to_image = np.frombuffer(homography, np.float64).reshape(3, 3).copy()
    empty = _texture(look, markers)
    th, tw = empty.shape[:2]
    base = _warp(empty, tex_to_image, width, height, look.table)
    coords = np.dstack(np.meshgrid(np.arange(tw, dtype=np.float32),
                                   np.arange(th, dtype=np.float32)))
    # Off-texture neighbours pull a pixel far negative (weights are multiples of 1/1024).
    pos = cv2.warpPerspective(coords, tex_to_image, (width, height), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=(-1e6, -1e6))
    px, py = pos[:, :, 0].ravel(), pos[:, :, 1].ravel()
    inside = (px >= 0) & (px < tw - 1) & (py >= 0) & (py < th - 1)
    dst = np.flatnonzero(inside)
    x, y = px[dst], py[dst]
    sx, sy = np.floor(x), np.floor(y)
    fx, fy = np.rint((x - sx) * 32), np.rint((y - sy) * 32)
    if not (np.array_equal(fx / 32, x - sx) and np.array_equal(fy / 32, y - sy)):
        return None  # not the exact 1/32 grid: this OpenCV interpolates differently
    map1 = np.ascontiguousarray(np.stack([sx, sy], axis=1).astype(np.int16))
    map2 = (fy * 32 + fx).astype(np.uint16)
    src = (sy * (tw - 1) + sx).astype(np.int32)
    warp = _FixedPoseWarp(tex_to_image, base, src, dst.astype(np.int32), map1, map2)
    # Check once that the kept positions reproduce the full warp.
    pad = -dst.size % _REMAP_COLS
    idx = np.concatenate([np.arange(dst.size), np.full(pad, max(dst.size - 1, 0))])
    if dst.size == 0:
        return None
    rows = idx.size // _REMAP_COLS
    again = cv2.remap(empty, map1[idx].reshape(rows, _REMAP_COLS, 2),
                      map2[idx].reshape(rows, _REMAP_COLS), cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_CONSTANT, borderValue=look.table)
    if not np.array_equal(again.reshape(-1, 3)[:dst.size], base.reshape(-1, 3)[dst]):
        return None
    return warp


# --------------------------------------------------------------------------- rendering


def _camera(look: BoardLook, rng: np.random.Generator, width: int, height: int,
            perspective: float) -> np.ndarray:
    """Texture -> image homography for a random camera pose (tilt grows with ``perspective``)."""
    tsize = (8 + 2 * look.border_sq) * look.texture_px
    near = rng.uniform(0.82, 0.95) * min(width, height)
    top_w = 1.0 - perspective * rng.uniform(0.12, 0.30)
    depth = 1.0 - perspective * rng.uniform(0.05, 0.20)
    angle = math.radians(perspective * rng.uniform(-10.0, 10.0))
    jitter = perspective * 0.02 * near * rng.uniform(-1, 1, size=(4, 2))
    quad = np.array([[-top_w / 2, -depth / 2], [top_w / 2, -depth / 2],
                     [0.5, depth / 2], [-0.5, depth / 2]]) * near + jitter
    rot = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    quad = quad @ rot.T
    # Keep the whole board in view, then shift it randomly within the room left.
    span = quad.max(axis=0) - quad.min(axis=0)
    fit = min(1.0, 0.97 * width / span[0], 0.97 * height / span[1])
    quad *= fit
    span *= fit
    room = np.array([width, height]) - span
    centre = np.array([width, height]) / 2 + rng.uniform(-0.4, 0.4, size=2) * room
    quad += centre - (quad.max(axis=0) + quad.min(axis=0)) / 2
    src = np.array([[0, 0], [tsize, 0], [tsize, tsize], [0, tsize]], np.float32)
    return cv2.getPerspectiveTransform(src, quad.astype(np.float32))


@functools.lru_cache(maxsize=16)
def _fixed_camera(look: BoardLook, pose_seed: int, width: int, height: int,
                  perspective: float) -> np.ndarray:
    """:func:`_camera` drawn from ``pose_seed`` (a fixed camera's pose), kept; read-only."""
    pose = _camera(look, np.random.default_rng(pose_seed), width, height, perspective)
    pose.setflags(write=False)
    return pose


def _crown_points(centre: tuple[float, float], radius: float) -> np.ndarray:
    """A five-point crown outline (pixels) centred on ``centre``, about ``radius`` wide."""
    cx, cy = centre
    r = radius
    pts = [(-1.0, 0.55), (-1.0, -0.35), (-0.6, 0.05), (-0.3, -0.6), (0.0, -0.05), (0.3, -0.6),
           (0.6, 0.05), (1.0, -0.35), (1.0, 0.55)]
    return np.array([(cx + x * r, cy + y * r) for x, y in pts], np.float64)


_CELLS = [(int(r), int(c)) for r, c in SQUARE_CELLS]  # (row, column) per square, Python ints


def _draw_pieces(tex: np.ndarray, pieces: str, look: BoardLook, rng: np.random.Generator,
                 glare: float = 0.0) -> None:
    px = look.texture_px
    o = look.border_sq * px
    scale = 1 << _SHIFT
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
            r, c = SQUARE_CELLS[i]
            stacked = ch in "BW" and look.king_style == "stacked"
            d = 0.07 if stacked else 0.04
            centre = (round((o + (c + 0.5 + jit[i, 0] + d) * px) * scale),
                      round((o + (r + 0.5 + jit[i, 1] + d) * px) * scale))
            rad = round((look.piece_radius_sq + (0.03 if stacked else 0.01)) * px * scale)
            cv2.circle(shade, centre, rad, 255 if stacked else 170, -1, cv2.LINE_AA, _SHIFT)
        blurred = cv2.GaussianBlur(shade, (0, 0), max(1.0, px / 20))
        mult = (255 - 0.45 * blurred.astype(np.float32)) / 255.0
        tex[:] = (tex.astype(np.float32) * mult[:, :, None]).astype(np.uint8)
    shift = np.array(look.stack_shift_sq)
    # Python floats and ints (the same IEEE doubles as numpy's scalars, without their cost).
    jitter = jit.tolist()
    rims = {"b": tuple(min(255.0, v + 25) for v in look.black_piece),
            "w": tuple(0.75 * v for v in look.white_piece)}
    for i, ch in enumerate(pieces):
        if ch == ".":
            continue
        r, c = _CELLS[i]
        jx, jy = jitter[i]
        centre_f = (o + (c + 0.5 + jx) * px, o + (r + 0.5 + jy) * px)
        body = look.black_piece if ch in "bB" else look.white_piece
        # A rim a shade off the body, as turned pieces have.
        rim = rims[ch.lower()]
        layers: list[tuple[float, float]] = [centre_f]
        if ch in "BW" and look.king_style == "stacked":
            top_f = np.array(centre_f) + shift * px
            layers.append((float(top_f[0]), float(top_f[1])))
        for k, at in enumerate(layers):
            centre = (round(at[0] * scale), round(at[1] * scale))
            if k + 1 < len(layers):
                # The lower man's edge seen under the upper one: a darker band.
                cv2.circle(tex, centre, r_piece, tuple(0.6 * v for v in rim), -1,
                           cv2.LINE_AA, _SHIFT)
                continue
            cv2.circle(tex, centre, r_piece, rim, -1, cv2.LINE_AA, _SHIFT)
            cv2.circle(tex, centre, r_rim, body, -1, cv2.LINE_AA, _SHIFT)
        top = layers[-1]
        if ch in "BW" and look.king_style == "mark":
            centre = (round(top[0] * scale), round(top[1] * scale))
            cv2.circle(tex, centre, r_king, look.king_mark, -1, cv2.LINE_AA, _SHIFT)
            ring = tuple(0.7 * v for v in look.king_mark)
            cv2.circle(tex, centre, r_king, ring, max(1, px // 40), cv2.LINE_AA, _SHIFT)
        elif ch in "BW" and look.king_style == "crown":
            pts = _crown_points((top[0], top[1]), look.king_radius_sq * 1.3 * px)
            cv2.fillPoly(tex, [np.round(pts * scale).astype(np.int32)], look.king_mark,
                         cv2.LINE_AA, _SHIFT)
        if glare > 0:
            # A lamp's highlight on the lacquer, up-left of the top face's centre.
            a = float(glare) * rng.uniform(0.5, 1.0)
            spot = np.array(top) + np.array([-0.17, -0.17]) * px
            rad = max(1, round(0.07 * px))
            x0, y0 = int(spot[0]) - 2 * rad, int(spot[1]) - 2 * rad
            part = tex[y0:y0 + 4 * rad, x0:x0 + 4 * rad]
            blob = np.zeros(part.shape[:2], np.float32)
            cv2.circle(blob, (2 * rad, 2 * rad), rad, 1.0, -1, cv2.LINE_AA)
            blob = cv2.GaussianBlur(blob, (0, 0), rad / 2)[:, :, None] * a
            part[:] = (part * (1 - blob) + 255 * blob).astype(np.uint8)


def _ellipse(mask: np.ndarray, centre: np.ndarray, axes: tuple[float, float], angle_deg: float,
             value: int = 255) -> None:
    cv2.ellipse(mask, (round(centre[0]), round(centre[1])), (max(1, round(axes[0])),
                max(1, round(axes[1]))), angle_deg, 0, 360, value, -1, cv2.LINE_8)


def _occluder_mask(kind: Occluder, rng: np.random.Generator, board_to_image: np.ndarray,
                   width: int, height: int, skin: BGR,
                   ) -> tuple[np.ndarray, tuple[float, float, float]]:
    """The occluder's silhouette (uint8 0/255) and its colour."""
    target_board = rng.uniform(1.0, 7.0, size=2)
    target = cv2.perspectiveTransform(target_board[None, None, :].astype(np.float64),
                                      board_to_image)[0, 0]
    sq = float(np.linalg.norm(
        cv2.perspectiveTransform(np.array([[[4.0, 4.0], [5.0, 4.0]]]), board_to_image)[0, 1]
        - cv2.perspectiveTransform(np.array([[[4.0, 4.0]]]), board_to_image)[0, 0]))
    mask = np.zeros((height, width), np.uint8)
    if kind == "hand":
        # The user reaches in from their side (the bottom of the image, roughly).
        start = np.array([rng.uniform(0.2, 0.8) * width, height + 20.0])
        direction = target - start
        direction /= max(float(np.linalg.norm(direction)), 1.0)
        angle = math.degrees(math.atan2(direction[1], direction[0]))
        forearm_w = 0.9 * sq
        normal = np.array([-direction[1], direction[0]])
        pts = np.array([start + normal * forearm_w, start - normal * forearm_w,
                        target - normal * forearm_w, target + normal * forearm_w])
        cv2.fillConvexPoly(mask, np.round(pts).astype(np.int32), 255)
        _ellipse(mask, target, (1.0 * sq, 0.85 * sq), angle)
        for spread in (-0.6, -0.2, 0.2, 0.6):
            length = (0.9 + 0.25 * (1 - abs(spread))) * sq * rng.uniform(0.9, 1.1)
            base = target + direction * 0.7 * sq + normal * spread * sq
            tip = base + direction * length * 0.5
            _ellipse(mask, tip, (length * 0.55, 0.17 * sq), angle)
        thumb = target + normal * 0.9 * sq * rng.choice([-1.0, 1.0])
        _ellipse(mask, thumb, (0.55 * sq, 0.2 * sq), angle + 40)
        colour = _rgb(np.clip(np.array(skin) * rng.uniform(0.85, 1.15), 0, 255))
    else:
        # The robot's arm comes in from the robot's side (top) with a two-finger gripper.
        start = np.array([rng.uniform(0.2, 0.8) * width, -20.0])
        direction = target - start
        direction /= max(float(np.linalg.norm(direction)), 1.0)
        normal = np.array([-direction[1], direction[0]])
        w = 0.8 * sq
        pts = np.array([start + normal * w, start - normal * w, target - normal * w,
                        target + normal * w])
        cv2.fillConvexPoly(mask, np.round(pts).astype(np.int32), 255)
        for side in (-1, 1):
            f0 = target + normal * side * 0.55 * sq
            f1 = f0 + direction * 0.9 * sq
            fp = np.array([f0 + normal * 0.12 * sq, f0 - normal * 0.12 * sq,
                           f1 - normal * 0.12 * sq, f1 + normal * 0.12 * sq])
            cv2.fillConvexPoly(mask, np.round(fp).astype(np.int32), 255)
        colour = _rgb(np.array([70.0, 72.0, 78.0]) * rng.uniform(0.8, 1.3))
    return mask, colour


def _rgb(values: np.ndarray) -> tuple[float, float, float]:
    r, g, b = (float(v) for v in values)
    return r, g, b


def render_board_scene(
    pieces: str,
    *,
    rng: np.random.Generator,
    width: int = 640,
    height: int = 480,
    perspective: float = 0.5,
    blur: float = 0.8,
    noise: float = 3.0,
    illumination_gradient: float = 0.25,
    occluder: Occluder | None = None,
    markers: bool = True,
    config: BoardLook = BoardLook(),
    pose_seed: int | None = None,
    glare: float = 0.0,
    spot_shadow: float = 0.0,
    white_balance_k: float = 0.0,
) -> RenderedBoard:
    """Render one arm-camera frame and return it with its ground truth.

    Args:
        pieces: the 32-character ``BoardObserved.pieces`` string (``.bBwW``).
        rng: every random choice (pose, piece placement, light, noise offset, occluder).
        width, height: image size in pixels.
        perspective: 0 looks straight down; 1 is a strongly tilted, rotated camera.
        blur: Gaussian blur sigma in pixels (0: sharp).
        noise: Gaussian sensor noise sigma in grey levels (0: none).
        illumination_gradient: relative brightness change from the image centre to its
            brightest corner along a random direction; the darkest corner is then
            (1 - g) / (1 + g) of the brightest (0: even light; 0.4: about 0.43).
        occluder: ``"hand"`` (the user's, from the bottom) or ``"arm"`` (the robot's gripper,
            from the top) over a random square, with a soft shadow; None for a clear view.
        markers: draw the four ArUco corner markers (False exercises the chessboard fallback).
        config: colours and geometry (:class:`BoardLook`).
        pose_seed: pin the camera pose: drawn from this seed instead of ``rng``, so a fixed
            camera sees the same board pose in every frame (None: a new pose per frame).
        glare: strength (0..1) of a lamp's highlight on every piece's lacquer (0: none).
        spot_shadow: depth (0..1) of a soft shadow over about a third of the board, at a
            random place (a person or a lamp arm between the light and the board; 0: none).
        white_balance_k: the camera's white balance off by this many kelvin (positive: the
            image too blue, negative: too warm; 0: balanced).

    The variation arguments (``glare``, ``spot_shadow``, ``white_balance_k``, and the
    :class:`BoardLook` fields for king style, shadows and hand-stuck markers) draw their random
    numbers after all the others, so with their defaults a frame is the same as before they
    existed.

    Raises:
        ValueError: ``pieces`` is not a 32-character ``.bBwW`` string or a size is too small.
    """
    validate_pieces(pieces)
    if width < 64 or height < 64:
        raise ValueError(f"image size must be at least 64x64, got {width}x{height}")
    look = config
    tex = _texture(look, markers).copy()
    _draw_pieces(tex, pieces, look, rng, glare=float(glare))
    tilt = float(np.clip(perspective, 0.0, 1.0))
    tex_to_image = (_camera(look, rng, width, height, tilt) if pose_seed is None
                    else _fixed_camera(look, pose_seed, width, height, tilt))
    offset = np.array([[1, 0, look.border_sq], [0, 1, look.border_sq], [0, 0, 1.0]])
    board_to_image = tex_to_image @ np.diag([look.texture_px, look.texture_px, 1.0]) @ offset
    board_to_image /= board_to_image[2, 2]
    fixed = cells = None
    if pose_seed is not None:
        key = (look, markers, width, height, tex_to_image.tobytes())
        fixed = _fixed_pose_warp(*key)
        cells = _cell_warp(*key)
    occupied = [i for i, ch in enumerate(pieces) if ch != "."]
    if cells is not None and fixed is not None:
        img = cells.render(fixed.base, tex, occupied, look.table)
    elif fixed is not None:
        img = fixed.render(tex, _texture(look, markers), look.table)
    else:
        img = _warp(tex, tex_to_image, width, height, look.table)

    # Draw order of the random numbers is fixed: occluder, light, noise.
    mask_out: np.ndarray | None = None
    if occluder is not None:
        if occluder not in ("hand", "arm"):
            raise ValueError(f"occluder must be None, 'hand' or 'arm', got {occluder!r}")
        mask, colour = _occluder_mask(occluder, rng, board_to_image, width, height, look.skin)
        shift = rng.uniform(6, 14, size=2)
        mask_out = _apply_occluder(img, mask, colour, shift)
    if blur > 0:
        if cells is not None and fixed is not None and occluder is None:
            img = cells.blur(img, fixed.base, occupied, float(blur))
        else:
            img = cv2.GaussianBlur(img, (0, 0), float(blur))
    theta = rng.uniform(0, 2 * math.pi)
    gain = float(illumination_gradient) * rng.uniform(0.6, 1.0)
    oy, ox = (int(v) for v in rng.integers(0, _NOISE_PAD, size=2))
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
        img = _apply_spot_shadow(img, rng, board_to_image, float(spot_shadow))
    if white_balance_k:
        # Gains of a camera whose white balance is off by dK kelvin near daylight (about 6 %
        # per 500 K on red and blue in opposite directions; green the reference).
        k = 0.00012 * float(white_balance_k)
        gains = np.array([1.0 + k, 1.0, 1.0 - k])
        gains /= gains.max()
        img = cv2.transform(img, np.diag(gains).astype(np.float32))
    if noise > 0:
        pos, neg = _noise_parts(height, width, round(float(noise), 2), sign)
        img = cv2.subtract(cv2.add(img, pos[oy:oy + height, ox:ox + width]),
                           neg[oy:oy + height, ox:ox + width])
    return RenderedBoard(img, board_to_image, mask_out)


def _apply_spot_shadow(img: np.ndarray, rng: np.random.Generator, board_to_image: np.ndarray,
                       depth: float) -> np.ndarray:
    """A soft-edged elliptical shadow over about a third of the board (``depth``: 0..1)."""
    height, width = img.shape[:2]
    a = rng.uniform(2.2, 3.4)
    b = 6.8 / a  # pi * a * b ~ a third of the 64 squares
    centre = rng.uniform(1.5, 6.5, size=2)
    angle = rng.uniform(0, math.pi)
    t = np.linspace(0, 2 * math.pi, 48, endpoint=False)
    ca, sa = math.cos(angle), math.sin(angle)
    pts = np.stack([centre[0] + a * np.cos(t) * ca - b * np.sin(t) * sa,
                    centre[1] + a * np.cos(t) * sa + b * np.sin(t) * ca], axis=1)
    img_pts = cv2.perspectiveTransform(pts[None].astype(np.float64), board_to_image)[0]
    f = 4
    small = np.zeros((-(-height // f), -(-width // f)), np.float32)
    cv2.fillPoly(small, [np.round(img_pts / f).astype(np.int32)], 1.0)
    ends = cv2.perspectiveTransform(np.array([[[4.0, 4.0], [5.0, 4.0]]]), board_to_image)[0]
    sq = float(np.linalg.norm(ends[1] - ends[0]))
    small = cv2.GaussianBlur(small, (0, 0), max(1.0, 0.35 * sq / f))
    gain = 1.0 - depth * rng.uniform(0.7, 1.0) * small
    full = cv2.resize(gain, (small.shape[1] * f, small.shape[0] * f),
                      interpolation=cv2.INTER_LINEAR)[:height, :width]
    return (img.astype(np.float32) * full[:, :, None]).astype(np.uint8)


def render_board(
    pieces: str,
    *,
    rng: np.random.Generator,
    width: int = 640,
    height: int = 480,
    perspective: float = 0.5,
    blur: float = 0.8,
    noise: float = 3.0,
    illumination_gradient: float = 0.25,
    occluder: Occluder | None = None,
    markers: bool = True,
    config: BoardLook = BoardLook(),
    pose_seed: int | None = None,
    glare: float = 0.0,
    spot_shadow: float = 0.0,
    white_balance_k: float = 0.0,
) -> np.ndarray:
    """Render one arm-camera frame (HxWx3 uint8 BGR); see :func:`render_board_scene`."""
    return render_board_scene(
        pieces, rng=rng, width=width, height=height, perspective=perspective, blur=blur,
        noise=noise, illumination_gradient=illumination_gradient, occluder=occluder,
        markers=markers, config=config, pose_seed=pose_seed, glare=glare,
        spot_shadow=spot_shadow, white_balance_k=white_balance_k).image


def random_position(rng: np.random.Generator, *, kings: float = 0.2) -> str:
    """A random legal-looking position: up to 12 pieces a side, men never on their own
    crowning row, and about ``kings`` of the pieces crowned."""
    cells = ["."] * 32
    free = list(range(32))
    rng.shuffle(free)
    n_black, n_white = (int(x) for x in rng.integers(1, 13, size=2))
    for colour, n in (("b", n_black), ("w", n_white)):
        for placed, sq in enumerate(list(free)):
            if placed == n:
                break
            king = rng.random() < kings
            # A man on its crowning row would already be a king.
            if not king and ((colour == "b" and sq >= 28) or (colour == "w" and sq < 4)):
                king = True
            cells[sq] = colour.upper() if king else colour
            free.remove(sq)
    return "".join(cells)
