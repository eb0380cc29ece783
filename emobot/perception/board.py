"""Reading a physical American-checkers board from one camera image.

Pipeline (:class:`BoardReader`):

1. **Locate** the board: the four ArUco markers at its corners give a homography from the
   *board frame* to the image, which is then re-fitted to the squares' own 49 inner corners
   (:func:`refine_grid`), so hand-stuck markers a few tenths of a square off do not matter;
   ``calibrate`` measures the markers' actual corners. When the markers are hidden,
   ``cv2.findChessboardCornersSB`` on the 7x7 inner corners is the fallback (its 90-degree
   ambiguity is resolved by which cells are dark, the 180-degree one by ``black_edge``: the
   image edge on Black's side).
2. **Warp** to a top view, :data:`TOP_PX` pixels per square.
3. **Normalise the light**: the 32 light squares never carry pieces, so they are illumination
   probes; a robust quadratic fit of their colour over the board turns every measured colour
   into a ratio to "light square here", which cancels gradients and white balance.
4. **Classify** each of the 32 dark squares from three regions of its top-view cell: the corners
   (always bare board, so they check that the square is visible and not covered), the body ring
   of a piece and its centre (a king's mark). The per-square confidence is 1 at a reference
   colour and falls to 0 half-way to the nearest other class, so anything unlike every
   calibrated colour (a hand, the robot's gripper) reads as *no confident reading*. Kings are
   either men with a ``king_mark`` disc, or — after ``calibrate_kings`` on a photo of kings —
   told from men by learned looks (centre, emblem ring and whole-square colours).

Board frame: units of one square, x to the right and y down in the standard diagram, with
Black's home row (squares 1-4) at the top (y in [0, 1]) and square 1 on the second column.
Square 1 is ``b8`` and square 29 is ``a1``, as in standard American-checkers numbering.
Marker ids are listed for the corners top-left, top-right, bottom-right, bottom-left; each
marker is mounted upright (its own top edge towards Black's side).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal, Protocol

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from emobot.checkers.position import read_fen
from emobot.checkers.squares import PIECE_CHARS as PIECE_CHARS
from emobot.checkers.squares import SQUARE_CELLS as _SQUARE_CELLS
from emobot.checkers.squares import START_PIECES as START_PIECES
from emobot.checkers.squares import cell_square as cell_square
from emobot.checkers.squares import pieces_from_bits, pieces_to_fen, validate_pieces
from emobot.checkers.squares import square_cell as square_cell
from emobot.errors import UserInputError

BGR = tuple[float, float, float]
Method = Literal["aruco", "chessboard", "yolo"]
Edge = Literal["top", "bottom", "left", "right"]

#: numbers in a learned piece look (BGR ratios): the means of the centre, the emblem ring and
#: the whole square; the mean absolute deviations within the centre and the emblem ring (an
#: emblem's outline, at any turn of the piece); the means of four strips along the square's
#: top, bottom, left and right edges, beyond a man's rim (a stacked king's upper man, seen
#: from a camera off vertical, reaches over its base on the side away from the camera), and
#: of the two opposite pairs together (a man placed off centre covers more of one strip and
#: less of the other: the pair's mean hardly moves, and the king's reach shows against it)
#: and the piece's extent across the square up-down and left-right and its area (shares of
#: the square, not colours; see :func:`_extents`)
LOOK_SIZE = 36
#: the learned looks are measured on the top view blurred by these Gaussian sigmas (top-view
#: pixels, about image pixels): a frame is read at the first, and a calibration photo is
#: measured at each, so a frame more blurred than the photos (a camera out of focus, motion)
#: is read against the photo's looks at a matching blur (see :func:`_king_check`). The common
#: base blur makes the looks of photos of different sharpness alike to begin with: a
#: stacked king's second rim or a crown's outline is some 0.1 square (4 pixels) wide, and a
#: blur of 1.5 pixels keeps it while evening out one or two pixels of focus
LOOK_BLUR: tuple[float, ...] = (1.5, 2.0, 2.5)
# Square geometry, the pieces string (``BoardObserved.pieces``: PIECE_CHARS) and FEN writing
# are emobot.checkers.squares's, re-exported here for the reader's users.
#: top-view resolution in pixels per square
TOP_PX = 40

# Default look of the board, shared by the renderer (BoardLook) and the reader's calibration.
DEFAULT_LIGHT_SQUARE: BGR = (150.0, 200.0, 225.0)  # beige
DEFAULT_DARK_SQUARE: BGR = (50.0, 105.0, 40.0)  # green
DEFAULT_BLACK_PIECE: BGR = (38.0, 38.0, 42.0)
DEFAULT_WHITE_PIECE: BGR = (45.0, 50.0, 185.0)  # red, as on most American sets
DEFAULT_KING_MARK: BGR = (40.0, 175.0, 225.0)  # gold
DEFAULT_MARKER_DICTIONARY = "DICT_4X4_50"
DEFAULT_MARKER_IDS = (0, 1, 2, 3)
#: marker side, in squares
DEFAULT_MARKER_SIZE_SQ = 0.9
#: distance of a marker's centre from its board corner, along x and along y, in squares
DEFAULT_MARKER_OFFSET_SQ = 0.75

# Sampling regions of a dark square, as distances from its centre in squares. A piece has a
# radius of about 0.40, a king's mark about 0.17; the gaps absorb blur, piece placement
# (+-0.05) and homography error.
_INNER_R = 0.10
_BODY_R = (0.24, 0.32)
_CORNER_R = 0.48
_CELL_MARGIN = 0.07
_LIGHT_HALF = 0.30
# A piece's look beyond its body colour (kings: an emblem, a second man, a larger shadow):
# the ring an emblem covers, and the whole square.
_EMBLEM_R = (0.10, 0.24)
_SQUARE_HALF = 0.47
#: the edge strips: from the rim of a centred man (0.40) plus placement play to the square's
#: edge less the homography's error, and this wide across
_STRIP = (0.43, 0.48)
_STRIP_HALF = 0.2

#: smallest spread of each learned-look number (ratio units) — about what camera noise,
#: blur and placement alone move it: the centre and emblem ring (a few hundred pixels) more
#: than the whole square's mean (some 1,500)
_LOOK_SPREAD_MIN = np.array([0.03] * 6 + [0.015] * 3 + [0.015] * 6 + [0.03] * 12
                            + [0.015] * 6 + [0.01] * 3,
                            dtype=np.float32)
#: a blur next to the best-fitting one whose fit is within this factor of the best also
#: has its say in each square's confidence (see :func:`_king_check`)
_LEVEL_FIT_RATIO = 1.5
#: most blurs a calibration may measure the looks at
_MAX_LOOK_LEVELS = 6
#: a look further than this (in spreads) from both man and king is nobody's look
_LOOK_FAR = 20.0
#: kings and men closer than this (in spreads) cannot be told apart honestly
_LOOK_MIN_SEP = 6.0
#: a kings photo must show them at least this far apart (a margin over the reading's limit:
#: the photo's few kings measure the king's look less well than a dozen men measure a man's)
_LOOK_CAL_SEP = 8.0
#: a *man* read by learned looks is fully confident on a square seen at a resolution (image
#: pixels per square, each axis) at most this much (as a log) softer than the softest where
#: both its side's man and king looks were learned, and not confident at all at twice it. A
#: tilted camera sees the far rows foreshortened, softer than the near rows where one side's
#: men were learned; less resolution takes away what tells a king (a stacked king's second
#: rim, an emblem's outline) and a king there once read as a confident man (perspective 0.96:
#: 34 pixels per square against the men's 39 to 43). A *king* read keeps its confidence (a
#: softer view does not add a king's detail to a man), and so does a sharper square, and so
#: does a read that hardly depends on the blur (see :func:`_king_check`).
_LOOK_RES_TOL = 0.08
#: softer than this (as a log) even a man that reads a man at every learned blur is not
#: confident: the blurs of :data:`LOOK_BLUR` stand for about that much less resolution
_LOOK_RES_SPAN = 0.24
#: beyond the king's reference a look loses confidence at this share of the rate beyond the
#: man's (confidence 0.5 at half the separation beyond, none at a whole): a king's look
#: scatters along the man->king axis by about a tenth of the separation from frame to frame
#: (a crown's outline, turned, lit and focused otherwise than on the kings photo's four
#: kings a side) and lies beyond the king by a quarter or more often enough to take a
#: frame's confidence; nothing of this set looks more like a man there (see _king_check)
_LOOK_KING_BEYOND = 0.5

# Luminance weights (BGR order) used when the image is grey.
_LUMA = np.array([0.114, 0.587, 0.299], dtype=np.float32)


class PieceDetector(Protocol):
    """A detector of pieces in camera images that :class:`BoardReader` can use instead of its
    colour classifier (``method = "yolo"``): :class:`emobot.perception.yolo.YoloDetector`
    implements it, a lab may bring its own."""

    def read_squares(self, bgr: np.ndarray, homography: np.ndarray, *,
                     classes: tuple[str, ...], score_threshold: float,
                     ) -> tuple[str, np.ndarray]:
        """The 32-character pieces string and per-square confidence seen in ``bgr``, mapped
        to squares through ``homography`` (board -> image); ``classes`` maps class ids to
        piece characters; detections scoring under ``score_threshold`` only add doubt."""
        ...


class BoardImageError(UserInputError):
    """The image handed to the reader is not one it can read (empty, wrong dtype or shape)."""


class CalibrationError(UserInputError):
    """A calibration photo does not show the start position clearly enough to learn from."""


# --------------------------------------------------------------------------- squares and FEN


#: (row, col) of squares 1..32, index square-1
SQUARE_CELLS = np.array(_SQUARE_CELLS, dtype=np.int64)
#: (row, col) of the 32 light cells
LIGHT_CELLS = np.array([(r, c) for r in range(8) for c in range(8) if (r + c) % 2 == 0])


def fen_to_pieces(fen: str) -> str:
    """The ``.bBwW`` pieces string of a PDN-style FEN (``W:W21,K30:BK1,2``; the side to move is
    ignored), the inverse of :func:`pieces_to_fen`. Read by the checkers FEN reader without
    the rules' checks (a layout photo need not be a reachable position).

    Raises:
        ValueError: not a FEN of this form, a square outside 1..32, or a square given twice.
    """
    black, white, kings, _ = read_fen(fen)  # NotationError is a ValueError
    if both := black & white:
        raise ValueError(f"square {(both & -both).bit_length()} is given twice in {fen!r}")
    return pieces_from_bits(black, white, kings)


#: the default layout of the kings photo (``board calibrate --kings``): black kings on 1, 12,
#: 14, 23 and white kings on 10, 19, 21, 32 (spread over the board; 4 stacked kings a side use
#: 8 of a set's 12 men), every other square empty
KINGS_LAYOUT = "".join("B" if i in (1, 12, 14, 23) else "W" if i in (10, 19, 21, 32) else "."
                       for i in range(1, 33))


# --------------------------------------------------------------------------- configuration


class Calibration(BaseModel):
    """Reference colours (BGR, 0..255) of the board as the camera sees it.

    Only the ratios to ``light_square`` matter to the reader, so a calibration survives a
    change of overall brightness. ``king_mark`` is the colour of the crown mark on kings;
    a start-position photo has no kings, so :meth:`BoardReader.calibrate` keeps it.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    light_square: BGR = DEFAULT_LIGHT_SQUARE
    dark_square: BGR = DEFAULT_DARK_SQUARE
    black_piece: BGR = DEFAULT_BLACK_PIECE
    white_piece: BGR = DEFAULT_WHITE_PIECE
    king_mark: BGR = DEFAULT_KING_MARK
    #: the markers as they are stuck on this board, measured by ``board calibrate``: per
    #: corner (TL, TR, BR, BL, the order of ``marker_ids``) the board-frame corners of its
    #: marker, ``[x0, y0, x1, y1, x2, y2, x3, y3]`` in squares, or ``[]`` where that marker
    #: was not seen (the marker sheet's nominal geometry is used for it). Empty: all nominal.
    marker_corners: tuple[tuple[float, ...], ...] = ()
    #: how kings look, learned from a photo of kings (``board calibrate --kings``): per side
    #: a king's and a man's look, :data:`LOOK_SIZE` numbers each (BGR as ratios to the
    #: light squares): the mean colours of the piece's centre, of the ring where an emblem
    #: sits and of the whole square (a stacked king's larger shadow), the texture of the centre
    #: and the ring (an emblem's outline), and the mean colours of four strips along the
    #: square's edges (a stacked king's upper man reaches past its base); means, not
    #: medians, because a blur moves colour around but keeps its mean. Empty: kings are men
    #: with a ``king_mark`` centre.
    black_king_look: tuple[float, ...] = ()
    white_king_look: tuple[float, ...] = ()
    black_man_look: tuple[float, ...] = ()
    white_man_look: tuple[float, ...] = ()
    #: spread of those looks (same size and units); the man/king distance scale
    look_spread: tuple[float, ...] = ()
    #: the blurs the looks were measured at (:data:`LOOK_BLUR`): each look holds
    #: :data:`LOOK_SIZE` numbers per blur, in this order. Empty: one look, measured unblurred
    #: (calibrations written before the blurs existed).
    look_blur: tuple[float, ...] = ()
    #: where the looks were learned: per look (black man, black king, white man, white king)
    #: the smallest and largest resolution along x and then along y (image pixels per square,
    #: from the photo's homography at each square that showed that piece), 16 numbers. Empty:
    #: not measured (older calibrations; the reader then does not check the resolution).
    look_resolution: tuple[float, ...] = ()
    #: how the board's frame shows in the looks of the squares along it, learned from the
    #: empty squares of the kings photo: per edge (top, bottom, left, right: Black's home row,
    #: White's, the a-file, the h-file) the mean look of its empty squares less that of the
    #: empty squares inside, in the layout of the looks (:data:`LOOK_SIZE` numbers per blur;
    #: only the whole square's mean and the edge strips, the rest 0). A camera's blur mixes the
    #: frame's wood into an edge square's outer strip where every inner square gets a light
    #: square's colour, the same for an empty square, a man or a king (a blur adds what it
    #: brings from beyond the square): the learned looks are kept without it, and the reader
    #: adds it to the references of a square on an edge (a corner square: both edges'). Empty:
    #: not learned (squares on the edges are read as they are).
    edge_look: tuple[float, ...] = ()
    #: the looks' edge strips were measured around each piece's base disc, found alike for a
    #: man and a king (see :func:`_anchors`), so they do not move with where a piece stands
    #: on its square; False: at fixed places on the square (calibrations written before)
    look_anchored: bool = False

    @field_validator("edge_look")
    @classmethod
    def _edge_look(cls, value: tuple[float, ...]) -> tuple[float, ...]:
        if any(not math.isfinite(v) or abs(v) > 10.0 for v in value):
            raise ValueError(f"edge_look values must be within -10..10, got {list(value)}")
        return value

    @field_validator("look_resolution")
    @classmethod
    def _look_resolution(cls, value: tuple[float, ...]) -> tuple[float, ...]:
        if len(value) not in (0, 16):
            raise ValueError(f"look_resolution is [] or 16 numbers (4 looks x min/max x 2 "
                             f"axes), got {len(value)}; run board calibrate --kings again")
        if any(not math.isfinite(v) or not 0.5 <= v <= 10000.0 for v in value):
            raise ValueError(f"look_resolution values must be pixels per square within "
                             f"0.5..10000, got {list(value)}")
        return value

    @field_validator("light_square", "dark_square", "black_piece", "white_piece", "king_mark")
    @classmethod
    def _in_range(cls, value: BGR) -> BGR:
        if not all(0.0 <= v <= 255.0 for v in value):
            raise ValueError(f"colour components must be within 0..255, got {value}")
        return value

    @field_validator("marker_corners")
    @classmethod
    def _marker_corners(cls, value: tuple[tuple[float, ...], ...]) -> tuple[tuple[float, ...], ...]:
        if value and len(value) != 4:
            raise ValueError(f"marker_corners must list 4 markers (TL, TR, BR, BL), got "
                             f"{len(value)}")
        for k, quad in enumerate(value):
            if len(quad) not in (0, 8):
                raise ValueError(f"marker_corners[{k}] must be [] or 8 numbers, got {len(quad)}")
            if any(not math.isfinite(v) or abs(v) > 20 for v in quad):
                raise ValueError(f"marker_corners[{k}] is not a board-frame quad: {list(quad)}")
        return value

    @field_validator("black_king_look", "white_king_look", "black_man_look", "white_man_look",
                     "look_spread")
    @classmethod
    def _look(cls, value: tuple[float, ...]) -> tuple[float, ...]:
        if len(value) % LOOK_SIZE or len(value) > LOOK_SIZE * _MAX_LOOK_LEVELS:
            raise ValueError(f"a piece look is [] or {LOOK_SIZE} numbers per blur (11 "
                             f"statistics x BGR ratios), got {len(value)}; run board calibrate "
                             "--kings again")
        if any(not math.isfinite(v) or not 0.0 <= v <= 10.0 for v in value):
            raise ValueError(f"piece look values must be within 0..10, got {list(value)}")
        return value

    @field_validator("look_blur")
    @classmethod
    def _look_blur(cls, value: tuple[float, ...]) -> tuple[float, ...]:
        if len(value) > _MAX_LOOK_LEVELS or any(not 0.0 <= v <= 10.0 for v in value):
            raise ValueError(f"look_blur must be at most {_MAX_LOOK_LEVELS} sigmas within "
                             f"0..10, got {list(value)}")
        return value

    @property
    def look_levels(self) -> tuple[float, ...]:
        """The blurs of the learned looks (``(0.0,)`` for a calibration without them)."""
        return self.look_blur or (0.0,)

    @property
    def kings_learned(self) -> bool:
        """True when the king and man looks come from photos (``--kings``)."""
        n = LOOK_SIZE * len(self.look_levels)
        return all(len(v) == n for v in (self.black_king_look, self.white_king_look,
                                        self.black_man_look, self.white_man_look,
                                        self.look_spread))

    @model_validator(mode="after")
    def _looks_consistent(self) -> Calibration:
        n = LOOK_SIZE * len(self.look_levels)
        for key in ("black_king_look", "white_king_look", "black_man_look", "white_man_look",
                    "look_spread"):
            if len(getattr(self, key)) not in (0, n):
                raise ValueError(f"{key} has {len(getattr(self, key))} numbers, but look_blur "
                                 f"{list(self.look_blur)} needs {n}; run board calibrate again")
        if len(self.edge_look) not in (0, 4 * n):
            raise ValueError(f"edge_look has {len(self.edge_look)} numbers, but look_blur "
                             f"{list(self.look_blur)} needs {4 * n} (4 edges); run board "
                             "calibrate --kings again")
        return self

    @model_validator(mode="after")
    def _light_not_black(self) -> Calibration:
        if min(self.light_square) < 1.0:
            raise ValueError("light_square must be brighter than 1 in every channel")
        return self

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of lists (TOML/JSON friendly; colours rounded to 0.1, marker corners to
        0.001 square, looks to 0.01; empty optional fields left out)."""
        out: dict[str, Any] = {}
        for k, v in self.model_dump().items():
            if k == "look_anchored":
                if v:
                    out[k] = True
            elif k == "marker_corners":
                if v:
                    out[k] = [[round(float(x), 3) for x in quad] for quad in v]
            elif k.endswith("_look") or k in ("look_spread", "look_blur", "look_resolution"):
                if v:
                    out[k] = [round(float(x), 4) for x in v]
            else:
                out[k] = [round(float(x), 1) for x in v]
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Calibration:
        """Inverse of :meth:`to_dict` (missing colours keep their defaults)."""
        return cls.model_validate(data)

    def to_toml(self, table: str = "interpreters.board_state.calibration") -> str:
        """A TOML table holding this calibration."""
        lines = [f"[{table}]"]
        for key, value in self.to_dict().items():
            if key == "look_anchored":
                lines.append(f"{key} = {'true' if value else 'false'}")
            elif key == "marker_corners":
                quads = ", ".join("[" + ", ".join(f"{x:.3f}" for x in q) + "]" for q in value)
                lines.append(f"{key} = [{quads}]")
            elif key.endswith("_look") or key in ("look_spread", "look_blur", "look_resolution"):
                lines.append(f"{key} = [{', '.join(repr(float(x)) for x in value)}]")
            else:
                lines.append(f"{key} = [{', '.join(f'{x:.1f}' for x in value)}]")
        return "\n".join(lines) + "\n"


_MarkerId = Annotated[int, Field(ge=0, le=1023)]  # the largest ArUco dictionary has 1024


class BoardReaderConfig(BaseModel):
    """How to find and read the board (the ``[interpreters.board_state]`` keys of the reader)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    method: Method = "aruco"
    #: try the marker-free chessboard search when the markers are not found
    fallback: bool = True
    marker_dictionary: str = DEFAULT_MARKER_DICTIONARY
    #: marker ids at the corners top-left, top-right, bottom-right, bottom-left (board frame)
    marker_ids: tuple[_MarkerId, _MarkerId, _MarkerId, _MarkerId] = DEFAULT_MARKER_IDS
    marker_size_sq: float = Field(default=DEFAULT_MARKER_SIZE_SQ, gt=0, le=2)
    marker_offset_sq: float = Field(default=DEFAULT_MARKER_OFFSET_SQ, gt=0, le=3)
    #: markers needed for a homography (3 tolerates a hand over one corner)
    min_markers: int = Field(default=3, ge=2, le=4)
    #: markers enough when the squares' own corners then confirm the grid (refine_grid on)
    min_markers_confirmed: int = Field(default=2, ge=2, le=4)
    #: physical side of one square (for the printable marker sheet)
    square_mm: float = Field(default=40.0, gt=0, le=1000)
    #: chessboard fallback: the image edge nearest Black's home row (from the robot's known side)
    black_edge: Edge = "top"
    #: re-fit the marker homography to the squares' own corners (see :func:`refine_grid`)
    refine_grid: bool = True
    #: a square below this confidence makes the whole reading unconfident
    confidence_threshold: float = Field(default=0.5, gt=0, lt=1)
    calibration: Calibration = Calibration()
    yolo_model: Path | None = None
    #: piece character of each YOLO class index ("" ignores that class)
    yolo_classes: tuple[str, ...] = ("b", "B", "w", "W")
    yolo_score_threshold: float = Field(default=0.25, gt=0, lt=1)
    yolo_iou: float = Field(default=0.7, gt=0, le=1)
    yolo_input_size: int = Field(default=640, ge=32, le=4096)

    @field_validator("marker_dictionary")
    @classmethod
    def _known_dictionary(cls, value: str) -> str:
        if not value.startswith("DICT_") or not hasattr(cv2.aruco, value):
            known = ", ".join(d for d in dir(cv2.aruco) if d.startswith("DICT_4X4"))
            raise ValueError(f"unknown ArUco dictionary {value!r} (e.g. {known})")
        return value

    @field_validator("yolo_classes")
    @classmethod
    def _piece_classes(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        bad = [c for c in value if c not in ("", "b", "B", "w", "W")]
        if bad or not value:
            raise ValueError(f"yolo_classes must be piece characters b/B/w/W or '', got {value}")
        return value

    @model_validator(mode="after")
    def _consistent(self) -> BoardReaderConfig:
        if len(set(self.marker_ids)) != 4:
            raise ValueError(f"marker_ids must be four different ids, got {self.marker_ids}")
        if self.method == "yolo" and self.yolo_model is None:
            raise ValueError("method 'yolo' needs yolo_model (path to an ONNX file)")
        if self.marker_offset_sq < self.marker_size_sq / 2:
            raise ValueError("marker_offset_sq must be at least half marker_size_sq (markers "
                             "sit outside the squares)")
        return self


def marker_board_corners(config: BoardReaderConfig, *,
                         measured: bool = True) -> dict[int, np.ndarray]:
    """Board-frame corners (4x2, ArUco order TL, TR, BR, BL) of each configured marker id.

    The calibration's measured ``marker_corners`` replace the sheet's nominal geometry
    (``marker_offset_sq``, ``marker_size_sq``) where present, unless ``measured`` is False.
    """
    o, h = config.marker_offset_sq, config.marker_size_sq / 2
    centres = [(-o, -o), (8 + o, -o), (8 + o, 8 + o), (-o, 8 + o)]
    taken = config.calibration.marker_corners if measured else ()
    out: dict[int, np.ndarray] = {}
    for k, (marker_id, (cx, cy)) in enumerate(zip(config.marker_ids, centres, strict=True)):
        if taken and len(taken[k]) == 8:
            out[marker_id] = np.array(taken[k], dtype=np.float64).reshape(4, 2)
            continue
        out[marker_id] = np.array(
            [(cx - h, cy - h), (cx + h, cy - h), (cx + h, cy + h), (cx - h, cy + h)],
            dtype=np.float64,
        )
    return out


# --------------------------------------------------------------------------- results


@dataclass(frozen=True)
class BoardReading:
    """What :meth:`BoardReader.read` saw.

    ``found`` False: no board located (``pieces`` None). A found board may still be
    unconfident (``confident`` False) — e.g. a hand over it — and must then not be acted on.
    """

    found: bool
    pieces: str | None
    confidence: tuple[float, ...]
    method: Method | None
    threshold: float
    #: board frame (squares) -> image pixels
    homography: np.ndarray | None = None
    detail: str = ""
    markers_seen: tuple[int, ...] = field(default=())

    @property
    def min_confidence(self) -> float:
        return min(self.confidence) if self.confidence else 0.0

    @property
    def confident(self) -> bool:
        """True when a board was found and every square reached the threshold."""
        return self.found and self.pieces is not None and self.min_confidence >= self.threshold

    @property
    def unsure_squares(self) -> tuple[int, ...]:
        """Squares (1..32) below the confidence threshold."""
        return tuple(i + 1 for i, c in enumerate(self.confidence) if c < self.threshold)

    def fen(self, turn: Literal["B", "W"] = "B") -> str | None:
        return pieces_to_fen(self.pieces, turn) if self.pieces is not None else None

    @classmethod
    def not_found(cls, detail: str, threshold: float,
                  markers: tuple[int, ...] = ()) -> BoardReading:
        return cls(False, None, (0.0,) * 32, None, threshold, None, detail, markers)


# --------------------------------------------------------------------------- image checks


def as_bgr8(image: Any) -> tuple[np.ndarray, np.ndarray, bool]:
    """Validate a camera image; returns (bgr, grey, was_mono).

    Accepts uint8 arrays of shape HxW, HxWx1, HxWx3 (BGR) or HxWx4 (BGRA, alpha ignored).

    Raises:
        BoardImageError: not an array, empty, not uint8, or an unsupported shape.
    """
    if not isinstance(image, np.ndarray):
        raise BoardImageError(f"board image must be a numpy array, got {type(image).__name__}")
    if image.size == 0 or image.ndim < 2 or min(image.shape[:2]) == 0:
        raise BoardImageError(f"board image is empty (shape {image.shape})")
    if image.dtype != np.uint8:
        raise BoardImageError(f"board image must be uint8 (bgr8/mono8), got {image.dtype}")
    if min(image.shape[:2]) < 64:
        raise BoardImageError(f"board image too small to read ({image.shape[1]}x{image.shape[0]})")
    if image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 1):
        grey = np.ascontiguousarray(image.reshape(image.shape[:2]))
        return cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR), grey, True
    if image.ndim == 3 and image.shape[2] in (3, 4):
        bgr = np.ascontiguousarray(image[:, :, :3])
        return bgr, cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY), False
    raise BoardImageError(f"board image must be HxW, HxWx3 or HxWx4, got shape {image.shape}")


# --------------------------------------------------------------------------- sampling layout


def _region_offsets(kind: str) -> np.ndarray:
    """Flat pixel offsets (within a TOP_PX x TOP_PX cell, row-major in the top view)."""
    px = TOP_PX
    coords = (np.arange(px) + 0.5) / px - 0.5  # pixel centres, squares from the cell centre
    dy, dx = np.meshgrid(coords, coords, indexing="ij")
    r = np.hypot(dx, dy)
    inside = (np.abs(dx) < 0.5 - _CELL_MARGIN) & (np.abs(dy) < 0.5 - _CELL_MARGIN)
    if kind == "inner":
        mask = r < _INNER_R
    elif kind == "body":
        mask = (r > _BODY_R[0]) & (r < _BODY_R[1])
    elif kind == "corner":
        mask = inside & (r > _CORNER_R)
    elif kind == "light":
        mask = (np.abs(dx) < _LIGHT_HALF) & (np.abs(dy) < _LIGHT_HALF)
    elif kind == "emblem":
        mask = (r > _EMBLEM_R[0]) & (r < _EMBLEM_R[1])
    elif kind == "square":
        mask = (np.abs(dx) < _SQUARE_HALF) & (np.abs(dy) < _SQUARE_HALF)
    elif kind.startswith("strip_"):
        along, across = (dy, dx) if kind in ("strip_top", "strip_bottom") else (dx, dy)
        sign = -1.0 if kind in ("strip_top", "strip_left") else 1.0
        mask = ((sign * along > _STRIP[0]) & (sign * along < _STRIP[1])
                & (np.abs(across) < _STRIP_HALF))
    else:  # pragma: no cover - internal
        raise ValueError(kind)
    ys, xs = np.nonzero(mask)
    return ys * (8 * px) + xs


def _cell_index(cells: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    base = cells[:, 0] * TOP_PX * 8 * TOP_PX + cells[:, 1] * TOP_PX
    index: np.ndarray = base[:, None] + offsets[None, :]
    return index


_IDX_INNER = _cell_index(SQUARE_CELLS, _region_offsets("inner"))
_IDX_BODY = _cell_index(SQUARE_CELLS, _region_offsets("body"))
_IDX_CORNER = _cell_index(SQUARE_CELLS, _region_offsets("corner"))
_IDX_LIGHT = _cell_index(LIGHT_CELLS, _region_offsets("light"))
_IDX_LIGHT_CORNER = _cell_index(LIGHT_CELLS, _region_offsets("corner"))
_IDX_EMBLEM = _cell_index(SQUARE_CELLS, _region_offsets("emblem"))
_IDX_SQUARE = _cell_index(SQUARE_CELLS, _region_offsets("square"))
_IDX_STRIPS = tuple(_cell_index(SQUARE_CELLS, _region_offsets(f"strip_{side}"))
                    for side in ("top", "bottom", "left", "right"))
_TOP_SCALE = np.diag([float(TOP_PX), float(TOP_PX), 1.0])


def _top_grid() -> np.ndarray:
    """(3, n*n) homogeneous pixel coordinates (x, y, 1) of the top view, row-major."""
    n = 8 * TOP_PX
    ys, xs = np.mgrid[0:n, 0:n]
    grid: np.ndarray = np.stack([xs.ravel(), ys.ravel(), np.ones(n * n)])
    grid.setflags(write=False)
    return grid


#: the top view's pixel grid, built once (see :meth:`BoardReader.top_view`)
_TOP_GRID = _top_grid()

# Grid refinement (see refine_grid): the 7x7 inner corners of the squares in the board frame,
# and the sign of each corner's checker pattern (+1: light squares top-left and bottom-right).
_GRID_RC = np.array([(i, j) for i in range(1, 8) for j in range(1, 8)], dtype=np.int64)
_GRID_XY = _GRID_RC[:, ::-1].astype(np.float64)
_GRID_SIGN = np.where((_GRID_RC.sum(axis=1) % 2) == 0, 1.0, -1.0).astype(np.float32)
_REFINE_PX = 20  # pixels per square of the refinement's top view
_REFINE_BOX = 5  # box side (pixels of that view) of each quadrant sample, ~0.25 square
_REFINE_OFF = 3  # quadrant sample centre from the corner, ~0.15 square per axis
_REFINE_WIN = 9  # search half-width around the predicted corner, 0.45 square
#: the corners' places in that view, and the flat indices of their search windows there
_REFINE_CY = _GRID_RC[:, 0] * _REFINE_PX
_REFINE_CX = _GRID_RC[:, 1] * _REFINE_PX
_REFINE_OFFS = np.arange(-_REFINE_WIN, _REFINE_WIN + 1)
_REFINE_TAKE = ((_REFINE_CY[:, None, None] + _REFINE_OFFS[None, :, None]) * (8 * _REFINE_PX)
                + _REFINE_CX[:, None, None] + _REFINE_OFFS[None, None, :])


def refine_grid(channel: np.ndarray, homography: np.ndarray,
                ) -> tuple[np.ndarray | None, int, str]:
    """The board->image homography re-fitted to the squares' own 49 inner corners.

    ``homography`` (from the markers) only needs to be right to within about 0.4 square: each
    inner corner is searched within 0.45 square of where it predicts, as the maximum of a
    checker-corner (saddle) response in a top view, then located to a fraction of a pixel in the
    image with ``cv2.cornerSubPix``; a RANSAC fit of the corners found gives the new
    homography. Neighbouring corners have the opposite pattern sign, so the search cannot jump
    one square. Pieces do not break the pattern as long as the light squares outshine them in
    ``channel`` (see :meth:`BoardReader.chessboard_image`); corners under a hand fail the
    strength test or the RANSAC fit and are left out.

    Written here rather than taken from ``cv2.findChessboardCornersSB``: that one searches the
    whole image from nothing (about 8 ms at 640x480 and it fails when pieces break many
    corners); this one only confirms a grid it has already been given (about 1 ms).

    Returns (homography or None, corners used, why not).
    """
    p = _REFINE_PX
    scale = np.diag([float(p), float(p), 1.0])
    try:
        to_top = scale @ np.linalg.inv(homography)
    except np.linalg.LinAlgError:
        return None, 0, "singular homography"
    top = cv2.warpPerspective(channel, to_top, (8 * p, 8 * p), flags=cv2.INTER_LINEAR)
    win = _saddle_windows(cv2.boxFilter(top.astype(np.float32), -1, (_REFINE_BOX, _REFINE_BOX)))
    w = _REFINE_WIN
    cy, cx = _REFINE_CY, _REFINE_CX
    flat = win.reshape(len(win), -1)
    best = flat.argmax(axis=1)
    peak = flat[np.arange(len(flat)), best]
    by, bx = np.divmod(best, 2 * w + 1)
    # Parabolic sub-pixel peak along each axis (at the window's edge: no correction).
    def _sub(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
        den = a - 2 * b + c
        return np.where(np.abs(den) > 1e-6, 0.5 * (a - c) / np.where(den == 0, 1, den), 0.0)
    inner = (by > 0) & (by < 2 * w) & (bx > 0) & (bx < 2 * w)
    iy, ix = np.clip(by, 1, 2 * w - 1), np.clip(bx, 1, 2 * w - 1)
    rows = np.arange(len(win))
    dy = np.where(inner, _sub(win[rows, iy - 1, ix], win[rows, iy, ix], win[rows, iy + 1, ix]), 0)
    dx = np.where(inner, _sub(win[rows, iy, ix - 1], win[rows, iy, ix], win[rows, iy, ix + 1]), 0)
    strong = inner & (peak > 0.35 * float(np.median(peak))) & (peak > 8.0)
    if int(strong.sum()) < 16:
        return None, int(strong.sum()), f"only {int(strong.sum())} of 49 square corners found"
    top_xy = np.stack([(cx + bx - w + np.clip(dx, -0.5, 0.5)) / p,
                       (cy + by - w + np.clip(dy, -0.5, 0.5)) / p], axis=1)[strong]
    img_pts = cv2.perspectiveTransform(top_xy[None].astype(np.float64), homography)[0]
    # Square size in the image near the board centre, for the sub-pixel window and tolerances.
    ends = cv2.perspectiveTransform(np.array([[[3.5, 4.0], [4.5, 4.0], [4.0, 3.5], [4.0, 4.5]]]),
                                    homography)[0]
    sq_px = float(min(np.linalg.norm(ends[1] - ends[0]), np.linalg.norm(ends[3] - ends[2])))
    half = max(2, min(8, int(round(0.16 * sq_px))))
    coarse = img_pts.astype(np.float32).reshape(-1, 1, 2)
    fine = coarse.copy()
    cv2.cornerSubPix(channel, fine, (half, half), (-1, -1),
                     (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 12, 0.02))
    moved = np.linalg.norm((fine - coarse).reshape(-1, 2), axis=1)
    fine = np.where((moved < 0.12 * sq_px)[:, None, None], fine, coarse)
    src = _GRID_XY[strong]
    refined, mask = cv2.findHomography(src, fine.reshape(-1, 2).astype(np.float64), cv2.RANSAC,
                                       max(1.0, 0.06 * sq_px))
    if refined is None or mask is None:
        return None, 0, "square corners do not fit a homography"
    used = int(mask.sum())
    if used < 16:
        return None, used, f"only {used} square corners fit one plane"
    refined = refined / refined[2, 2]
    # A refined grid far from the given one found something else (a printed board nearby).
    box_pts = np.array([[[0.0, 0.0], [8.0, 0.0], [8.0, 8.0], [0.0, 8.0]]])
    shift = np.linalg.norm(cv2.perspectiveTransform(box_pts, refined)[0]
                           - cv2.perspectiveTransform(box_pts, homography)[0], axis=1).max()
    if shift > 0.8 * sq_px:
        return None, used, f"square corners disagree with the markers by {shift / sq_px:.2f} square"
    return refined, used, ""


def _saddle_windows(box: np.ndarray) -> np.ndarray:
    """(49, 2w+1, 2w+1) checker-corner (saddle) response of :func:`refine_grid`'s box-filtered
    top view ``box`` in the search window around each inner corner, signed so that the
    corner's own pattern is positive: the sum of the quadrant samples on one diagonal minus
    those on the other.

    The response is taken in place, in the order ``(a + b) - c - d``, and the windows are one
    ``take`` of precomputed flat indices (:data:`_REFINE_TAKE`) rather than a gather by
    broadcast row and column indices built per call: the same floats, some 0.15 ms less.
    """
    o = _REFINE_OFF
    n = 8 * _REFINE_PX
    pad = cv2.copyMakeBorder(box, o, o, o, o, cv2.BORDER_REPLICATE)
    response = np.add(pad[0:n, 0:n], pad[2 * o:n + 2 * o, 2 * o:n + 2 * o])
    response -= pad[0:n, 2 * o:n + 2 * o]
    response -= pad[2 * o:n + 2 * o, 0:n]
    win: np.ndarray = response.take(_REFINE_TAKE) * _GRID_SIGN[:, None, None]
    return win


def _quad_design(cells: np.ndarray) -> np.ndarray:
    u = (cells[:, 1] + 0.5 - 4.0) / 4.0
    v = (cells[:, 0] + 0.5 - 4.0) / 4.0
    return np.stack([np.ones_like(u), u, v, u * u, u * v, v * v], axis=1)


_A_LIGHT = _quad_design(LIGHT_CELLS)
_A_DARK = _quad_design(SQUARE_CELLS)


def _light_neighbours() -> np.ndarray:
    """(32, 4) indices into LIGHT_CELLS of each dark square's edge neighbours (-1: off board)."""
    index = {(int(r), int(c)): i for i, (r, c) in enumerate(LIGHT_CELLS)}
    out = np.full((32, 4), -1, dtype=np.int64)
    for i, (r, c) in enumerate(SQUARE_CELLS):
        for j, (dr, dc) in enumerate(((-1, 0), (1, 0), (0, -1), (0, 1))):
            out[i, j] = index.get((int(r) + dr, int(c) + dc), -1)
    return out


_LIGHT_NEIGHBOURS = _light_neighbours()


@dataclass(frozen=True)
class _Features:
    """Per dark square colours as ratios to the fitted light-square colour at that square."""

    inner: np.ndarray  # (32, 3)
    body: np.ndarray
    corner: np.ndarray
    body_spread: np.ndarray  # (32,) std of the body ring, ratio units
    light_outliers: int
    #: (32,) mean absolute deviation within the centre (ratio units): a man's top and a
    #: king's disc mark are plain there, an emblem (a crown's outline) is not
    inner_spread: np.ndarray | None = None
    #: (32, 9) mean colours of the centre, the emblem ring and the square (ratio units);
    #: None unless asked
    look: np.ndarray | None = None


def _fit_light(light: np.ndarray) -> tuple[np.ndarray, int]:
    """Robust quadratic fit of the light-square colours; returns (field at dark squares, outliers).

    Light squares covered by a hand or an arm are rejected as outliers (two reweighting
    passes), so a partial occluder does not bend the illumination model. Squares with a
    channel near saturation are left out from the start: a clipped channel understates the
    light there, and every ratio taken against it would come out too high.
    """
    keep = light.max(axis=1) < 240
    if keep.sum() < 10:
        keep = np.ones(len(light), dtype=bool)
    unsaturated = keep.copy()  # (not near saturation)
    coef = pred = pred_norm = None
    for _ in range(3):
        if keep.sum() < 10:
            break
        coef, *_ = np.linalg.lstsq(_A_LIGHT[keep], light[keep], rcond=None)
        pred = _A_LIGHT @ coef
        pred_norm = np.linalg.norm(pred, axis=1)
        rel = np.linalg.norm(light - pred, axis=1) / np.maximum(pred_norm, 1.0)
        new_keep = (rel < 0.12) & unsaturated
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
    if coef is None or pred is None or pred_norm is None or keep.sum() < 10:
        # Too much is hidden for a quadratic model: fall back to a constant (and let the
        # per-square checks decide what is still readable).
        med = np.median(light, axis=0)
        return np.repeat(med[None, :], 32, axis=0), int((~keep).sum())
    fitted = np.maximum(_A_DARK @ coef, 1.0)
    # Real light is not quadratic (a lamp's cone, a window): where two or more of a square's
    # edge neighbours are trusted, their mean is the better local estimate (exact for a
    # linear field); the global fit covers the rest.
    # A light square in a shadow is a darker light square, not an occluder: same colour
    # direction, less light. It is no good for the smooth global fit but exactly what the
    # local estimate of its neighbours needs (a spot shadow's edge crosses the board).
    # (pred and its norms: the loop's last, from this coef)
    light_norm = np.linalg.norm(light, axis=1)
    cos = (light * pred).sum(axis=1) / np.maximum(light_norm * pred_norm, 1e-6)
    level = light_norm / np.maximum(pred_norm, 1e-6)
    shaded = (cos > 0.99) & (level > 0.3) & (level < 1.1) & unsaturated
    idx = np.maximum(_LIGHT_NEIGHBOURS, 0)
    ok = (_LIGHT_NEIGHBOURS >= 0) & (keep | shaded)[idx]
    count = ok.sum(axis=1)
    local = (light[idx] * ok[:, :, None]).sum(axis=1)
    local /= np.maximum(count, 1)[:, None]
    field = np.where((count >= 2)[:, None], local, fitted)
    return np.maximum(field, 1.0), int((~keep).sum())


def _cell_pixels(kind: str) -> np.ndarray:
    """Flat pixel indices of a sampling region within one TOP_PX x TOP_PX cell."""
    offsets = _region_offsets(kind)
    pixels: np.ndarray = (offsets // (8 * TOP_PX)) * TOP_PX + offsets % (8 * TOP_PX)
    return pixels


_DARK_CELL = SQUARE_CELLS[:, 0] * 8 + SQUARE_CELLS[:, 1]
_LIGHT_CELL = LIGHT_CELLS[:, 0] * 8 + LIGHT_CELLS[:, 1]
_PIX = {kind: _cell_pixels(kind) for kind in (
    "inner", "body", "corner", "light", "emblem", "square",
    "strip_top", "strip_bottom", "strip_left", "strip_right")}
#: regions whose mean is wanted: one matrix product gives them all for every square
_MEAN_KINDS = ("inner", "emblem", "square", "strip_top", "strip_bottom", "strip_left",
               "strip_right")


def _mean_weights(kinds: tuple[str, ...]) -> np.ndarray:
    w = np.zeros((TOP_PX * TOP_PX, len(kinds)), np.float32)
    for j, kind in enumerate(kinds):
        w[_PIX[kind], j] = 1.0 / len(_PIX[kind])
    return w


_W_DARK = _mean_weights(_MEAN_KINDS)
_W_LIGHT = _mean_weights(("light",))

#: the pixels of a cell the colour features read when no learned looks are asked for: the
#: centre, the body ring and the corners of a dark cell, the middle of a light cell (see
#: :meth:`BoardReader.sampled_cells`)
_SAMPLED_DARK = np.union1d(np.union1d(_PIX["inner"], _PIX["body"]), _PIX["corner"])
_SAMPLED_LIGHT = _PIX["light"]


def _sampled_top_pixels() -> np.ndarray:
    """Flat top-view indices of those pixels: every dark cell's (square order), then every
    light cell's."""
    def flat(cells: np.ndarray, pix: np.ndarray) -> np.ndarray:
        py, px = np.divmod(pix, TOP_PX)
        rows = cells[:, 0:1] * TOP_PX + py[None, :]
        cols = cells[:, 1:2] * TOP_PX + px[None, :]
        index: np.ndarray = (rows * (8 * TOP_PX) + cols).ravel()
        return index
    return np.concatenate([flat(SQUARE_CELLS, _SAMPLED_DARK), flat(LIGHT_CELLS, _SAMPLED_LIGHT)])


_SAMPLED_TOP = _sampled_top_pixels()


def _median_last(x: np.ndarray) -> np.ndarray:
    """``np.median(x, axis=-1)``, by a full sort: numpy's vectorised sort of short rows is
    about ten times faster here than the partition ``np.median`` uses."""
    n = x.shape[-1]
    srt = np.sort(x, axis=-1)
    median: np.ndarray = (
        srt[..., n // 2] if n % 2 else 0.5 * (srt[..., n // 2 - 1] + srt[..., n // 2])
    )
    return median


def _dark_light_cells(top: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The top view's 32 dark and 32 light cells, each as (cells, channels, TOP_PX * TOP_PX
    pixels) float32, cells in row-major order: one cast of each half of the board (an array
    of all 64 cells and a gather from it cost some 40 % more).

    Rows of cells in pairs: in an even row the dark cells are the odd columns, in an odd row
    the even ones (square 1 is ``b8``); cells stay in row-major order.
    """
    ch = top.shape[2]
    v = top.reshape(4, 2, TOP_PX, 4, 2, TOP_PX, ch)  # (row pair, row, y, col pair, col, x, ch)
    out = []
    for col_even_row, col_odd_row in ((1, 0), (0, 1)):  # dark, then light
        half = np.empty((4, 2, 4, ch, TOP_PX, TOP_PX), np.float32)
        half[:, 0] = v[:, 0, :, :, col_even_row].transpose(0, 2, 4, 1, 3)
        half[:, 1] = v[:, 1, :, :, col_odd_row].transpose(0, 2, 4, 1, 3)
        out.append(half.reshape(32, ch, TOP_PX * TOP_PX))
    return out[0], out[1]


def _features(top: np.ndarray | None, *, look: bool = False, look_blur: float = 0.0,
              dark_ref: np.ndarray | None = None,
              cells: tuple[np.ndarray, np.ndarray] | None = None,
              anchored: bool = False) -> _Features:
    """Colours of the 32 dark squares; ``look`` also asks for the learned-look features
    (:data:`LOOK_SIZE` per square), measured on the top view blurred by ``look_blur`` and
    relative to the local light level there (``dark_ref``: the dark squares' ratio colour;
    see :func:`_looks`). ``cells``: the dark and light cells when they are at hand, e.g.
    :meth:`BoardReader.sampled_cells` (only the pixels these colours read; ``top`` is then
    only needed for looks, which are measured on ``top`` itself).

    The region means come from one matrix product per cell set (the regions as weight
    columns), not from gathering each region's pixels: the per-frame cost is a few
    milliseconds less. Medians and deviations are taken on the few pixels they need.
    """
    given = cells is not None
    if cells is None:
        if top is None:
            raise ValueError("the colour features need the top view or its cells")
        cells = _dark_light_cells(top)
    dark, light_cells = cells
    light = (light_cells @ _W_LIGHT)[:, :, 0]
    fld, outliers = _fit_light(light)
    fld = fld.astype(np.float32)
    means = dark @ _W_DARK  # (32, channels, len(_MEAN_KINDS))
    inner_mean = means[:, :, 0]
    # Statistics first, then the division: the light field is constant within one square.
    # Medians for the ring and the corners: a king's mark, a piece's rim or the frame's wood
    # blurred into the edge of a region must not pull its colour.
    body_px = dark[:, :, _PIX["body"]]
    body_med = _median_last(body_px)
    # Spread as the mean absolute deviation from the median (cheap, robust enough).
    body_dev = np.abs(body_px - body_med[:, :, None]).mean(axis=2)
    corner = _median_last(dark[:, :, _PIX["corner"]]) / fld
    inner_dev = np.abs(dark[:, :, _PIX["inner"]] - inner_mean[:, :, None]).mean(axis=2)
    looks = None
    if look:
        if dark_ref is None or top is None:
            raise ValueError("learned looks need the top view and the dark squares' colour "
                             "(dark_ref)")
        looks = (_looks(top, look_blur, dark_ref, anchored=anchored) if look_blur > 0 or given
                 else _looks(top, 0.0, dark_ref, (dark, fld, corner), anchored=anchored))
    return _Features(
        inner=inner_mean / fld,
        inner_spread=(inner_dev / fld).mean(axis=1),
        body=body_med / fld,
        corner=corner,
        body_spread=(body_dev / fld).mean(axis=1),
        light_outliers=outliers,
        look=looks,
    )


def _looks(top: np.ndarray, blur: float, dark_ref: np.ndarray,
           unblurred: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None, *,
           anchored: bool = False) -> np.ndarray:
    """(32, LOOK_SIZE) learned-look features of the top view blurred by ``blur``: ratios to
    the light field, divided by each square's local light level (its corners against
    ``dark_ref``), all measured on the blurred view (``unblurred``: the dark cells, light
    field and corner colours of the top view itself, when ``blur`` is 0 and they are at hand).

    The local light level comes from the same blurred view as the looks: a blur spreads a
    light piece and the light squares into a square's corners, so the level it measures is
    off by an amount that depends on the blur and the piece, and a look divided by it is off
    too; measured alike in the photo and the frame, at the same total blur, it is off alike.

    ``anchored``: the edge strips move with each square's piece (:func:`_anchored_strips`,
    ``Calibration.look_anchored``); else they stay at their places on the square.
    """
    view = top
    if unblurred is None:
        view = top if blur <= 0 else _blur_board(top, blur)
        dark, light_cells = _dark_light_cells(view)
        fld = _fit_light((light_cells @ _W_LIGHT)[:, :, 0])[0].astype(np.float32)
        corner = _median_last(dark[:, :, _PIX["corner"]]) / fld
    else:
        dark, fld, corner = unblurred
    s_local = _local_brightness(corner, dark_ref)
    means = dark @ _W_DARK
    inner_dev = np.abs(dark[:, :, _PIX["inner"]] - means[:, :, 0:1]).mean(axis=2)
    emblem_dev = np.abs(dark[:, :, _PIX["emblem"]] - means[:, :, 1:2]).mean(axis=2)
    if anchored:
        # Where the pieces stand, from the view as sharp as it comes (a blur brings more of
        # the light neighbours into a cell's ends).
        # A grey camera has no colour to tell a piece's shadow from the piece by: its strips
        # stay at their places.
        sharp = dark if view is top else _dark_light_cells(top)[0]
        if not _grey(sharp):
            off = (_anchors(dark, means[:, :, 0], corner * fld) if view is top else
                   _anchors(sharp, sharp @ _W_DARK[:, 0],
                            _median_last(sharp[:, :, _PIX["corner"]])))
            means = means.copy()
            means[:, :, 3:7] = _anchored_strips(view, off)
    looks = np.concatenate(
        [means[:, :, 0], means[:, :, 1], means[:, :, 2], inner_dev, emblem_dev]
        + [means[:, :, k] for k in range(3, 7)]
        + [0.5 * (means[:, :, 3] + means[:, :, 4]), 0.5 * (means[:, :, 5] + means[:, :, 6])],
        axis=1)
    looks /= np.tile(fld, (1, LOOK_SIZE // 3 - 1)) * s_local[:, None]
    return np.concatenate([looks, _extents(dark, means[:, :, 0], corner * fld)], axis=1)


#: pixels at each end of a cell left out where a piece's edges are found: a blur brings the
#: light neighbours' colour that far in, and it would count as piece
_EDGE_CUT = 3
#: the anchored strips stay within this much of the cell's centre (squares): moved out with
#: a man placed off centre they would reach into the light neighbour
_ANCHOR_CLIP = 0.49


def _grey(dark: np.ndarray) -> bool:
    """True for a grey camera's cells (one channel, or three equal ones)."""
    return dark.shape[1] == 1 or bool(np.array_equal(dark[:, 0], dark[:, 1])
                                      and np.array_equal(dark[:, 1], dark[:, 2]))


def _piece_edges(dark: np.ndarray, centre: np.ndarray, bare: np.ndarray) -> np.ndarray:
    """(32, 4) where each square's piece ends left, right, up and down (squares from the
    cell's centre), along the band through the middle: the piece-ness summed over each half
    of the cell, as in :func:`_extents`, but of the colour's part across the bare board's
    colour (a shadow darkens the board without turning it: a piece's shadow, larger and
    darker under a stacked king, then does not count as piece), and without the
    :data:`_EDGE_CUT` pixels at the cell's ends."""
    n, ch = dark.shape[0], dark.shape[1]
    cells = dark.reshape(n, ch, TOP_PX, TOP_PX)
    d = centre - bare
    grey = _grey(dark)
    u = bare / np.maximum(np.linalg.norm(bare, axis=1, keepdims=True), 1e-6)
    if not grey:
        d = d - (d * u).sum(axis=1, keepdims=True) * u
    span = np.maximum(np.linalg.norm(d, axis=1), 1.0)[:, None, None]

    def piece_ness(band: np.ndarray) -> np.ndarray:  # (n, ch, a, b) -> (n, a, b)
        px = band - bare[:, :, None, None]
        if not grey:
            px = px - np.einsum("nc,ncab->nab", u, px)[:, None] * u[:, :, None, None]
        out: np.ndarray = np.minimum(np.sqrt((px * px).sum(axis=1)) / span, 1.0)
        return out

    qy = piece_ness(cells[:, :, :, _ACROSS]).mean(axis=2)
    qx = piece_ness(cells[:, :, _ACROSS, :]).mean(axis=1)
    k, h = _EDGE_CUT, TOP_PX // 2
    return np.stack([-qx[:, k:h].sum(1), qx[:, h:TOP_PX - k].sum(1), -qy[:, k:h].sum(1),
                     qy[:, h:TOP_PX - k].sum(1)], axis=1) / TOP_PX


def _anchors(dark: np.ndarray, centre: np.ndarray, bare: np.ndarray) -> np.ndarray:
    """(32, 2) where each square's piece's base disc is centred (x, y, squares off the cell's
    centre), found alike for a man and a king. Along an axis on which the piece is no longer
    than across (a man, either way; a stacked king across its stacking): the middle of its
    two edges. Along an axis on which it is longer (a stacked king's upper man reaches past
    its base on one side): a radius back from the edge nearer the cell's centre, the base's
    (the radius the piece's half width across); in between, blended. 0 without a piece."""
    e = _piece_edges(dark, centre, bare)
    lo, hi = e[:, 0::2], e[:, 1::2]
    half = 0.5 * (hi - lo)  # (32, 2) half lengths along x and along y
    radius = half.min(axis=1, keepdims=True)
    near = np.where(-lo < hi, lo + radius, hi - radius)
    w = np.clip((half - half[:, ::-1] - 0.015) / 0.03, 0.0, 1.0)
    c = (1.0 - w) * 0.5 * (lo + hi) + w * near
    piece = radius > 0.25
    out: np.ndarray = (np.clip(c, -0.08, 0.08) * piece).astype(np.float32)
    return out


def _anchored_strips(view: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """(32, channels, 4) the means of the four edge strips (top, bottom, left, right) moved
    with each square's base disc (:func:`_anchors`) and kept within :data:`_ANCHOR_CLIP` of
    the cell's centre: box sums of the view's integral image at sub-pixel corners."""
    off = anchors * TOP_PX
    ii = cv2.integral(np.ascontiguousarray(view), sdepth=cv2.CV_64F)
    ii = ii.reshape(ii.shape[0], ii.shape[1], -1)
    size = ii.shape[0] - 1

    def at(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        x = np.clip(x, 0.0, size - 1e-6)
        y = np.clip(y, 0.0, size - 1e-6)
        x0, y0 = np.floor(x).astype(np.intp), np.floor(y).astype(np.intp)
        fx, fy = (x - x0)[:, None], (y - y0)[:, None]
        top = ii[y0, x0] * (1 - fx) + ii[y0, x0 + 1] * fx
        bottom = ii[y0 + 1, x0] * (1 - fx) + ii[y0 + 1, x0 + 1] * fx
        out: np.ndarray = top * (1 - fy) + bottom * fy
        return out

    cyc = (SQUARE_CELLS[:, 0] + 0.5) * TOP_PX
    cxc = (SQUARE_CELLS[:, 1] + 0.5) * TOP_PX
    cx, cy = cxc + off[:, 0], cyc + off[:, 1]
    a0, a1, b = _STRIP[0] * TOP_PX, _STRIP[1] * TOP_PX, _STRIP_HALF * TOP_PX
    lim = _ANCHOR_CLIP * TOP_PX
    box = np.array([(-b, b, -a1, -a0), (-b, b, a0, a1), (-a1, -a0, -b, b), (a0, a1, -b, b)])
    x0 = np.clip(cx[:, None] + box[:, 0], (cxc - lim)[:, None], (cxc + lim)[:, None])
    x1 = np.clip(cx[:, None] + box[:, 1], (cxc - lim)[:, None], (cxc + lim)[:, None])
    y0 = np.clip(cy[:, None] + box[:, 2], (cyc - lim)[:, None], (cyc + lim)[:, None])
    y1 = np.clip(cy[:, None] + box[:, 3], (cyc - lim)[:, None], (cyc + lim)[:, None])
    # A strip pushed wholly past the limit: the half pixel inside it.
    x0, y0 = np.minimum(x0, x1 - 0.5), np.minimum(y0, y1 - 0.5)
    x1, y1 = np.maximum(x1, x0 + 0.5), np.maximum(y1, y0 + 0.5)
    xs = np.stack([x1, x0, x1, x0]).ravel()
    ys = np.stack([y1, y1, y0, y0]).ravel()
    corners = at(xs, ys).reshape(4, 32, 4, -1)  # (corner, square, strip, channel)
    total = corners[0] - corners[1] - corners[2] + corners[3]
    area = ((x1 - x0) * (y1 - y0))[:, :, None]
    out: np.ndarray = (total / area).transpose(0, 2, 1).astype(np.float32)
    return out


def _blur_board(top: np.ndarray, blur: float) -> np.ndarray:
    """The top view blurred by a Gaussian of sigma ``blur`` as if the board went on beyond its
    edges. A blur reaches across a square's edge into the next square, and every dark square
    not on the board's edge has a light square there; OpenCV's default border (the square
    mirrored) gave an edge square's outer strip a dark neighbour instead, so the looks of
    pieces on the edges came out unlike those the calibration averaged over the board (a man
    on the left edge read a third of the way towards a stacked king, a king there near
    half-way). The view is padded, before the blur, with itself shifted by two squares (the
    colours a board continued would have there) and cropped back after. Written out because
    no OpenCV border mode repeats an image with a period other than its own size.
    """
    pad = min(math.ceil(3.0 * blur), 2 * TOP_PX)
    two = 2 * TOP_PX
    wide = np.concatenate([top[:, two - pad:two], top, top[:, -two:-two + pad]], axis=1)
    tall = np.concatenate([wide[two - pad:two], wide, wide[-two:-two + pad]], axis=0)
    out: np.ndarray = cv2.GaussianBlur(tall, (0, 0), blur)[pad:-pad, pad:-pad]
    return out


#: rows (or columns) of a cell inside the square, and the band across its middle
_ALONG = np.abs((np.arange(TOP_PX) + 0.5) / TOP_PX - 0.5) < 0.49
_ACROSS = np.abs((np.arange(TOP_PX) + 0.5) / TOP_PX - 0.5) < _STRIP_HALF


def _extents(dark: np.ndarray, centre: np.ndarray, bare: np.ndarray) -> np.ndarray:
    """(32, 3) how far each square's piece reaches: the share of the square's height, and of
    its width, that the piece covers along a band through the middle, and of its area.

    Each pixel counts by its colour's distance from the bare board (``bare``: the corners'
    colour) relative to the piece's (``centre``: its centre's colour), capped at 1 (a glare
    spot or a rim of another shade still counts as piece, a piece's shadow on the board as
    part of it, for a man and a king alike): an integral, so a piece
    placed off centre covers the same length (a man's diameter, 0.8 square), and a blur moves
    colour about but keeps it. A stacked king's upper man, seen from a camera off vertical,
    reaches past its base (about 0.9 square) and its shadow is larger; a crowned piece is a
    man's size. Measured on a square's own colours, so it needs no light field.
    """
    n, ch = dark.shape[0], dark.shape[1]
    span = np.maximum(np.linalg.norm(centre - bare, axis=1), 1.0)  # (32,)
    # Every second pixel each way: a quarter of the work, and an integral hardly moves.
    px = dark.reshape(n, ch, TOP_PX, TOP_PX)[:, :, ::2, ::2] - bare[:, :, None, None]
    q = np.minimum(np.sqrt((px * px).sum(axis=1)) / span[:, None, None], 1.0)
    along, across = _ALONG[::2], _ACROSS[::2]
    inside = q[:, along][:, :, along]
    up_down = q[:, along][:, :, across].mean(axis=(1, 2))
    left_right = q[:, across][:, :, along].mean(axis=(1, 2))
    area = inside.mean(axis=(1, 2))
    return np.stack([up_down, left_right, area], axis=1).astype(np.float32)


# --------------------------------------------------------------------------- classification


#: (32, 4) which edges of the board (top, bottom, left, right) each dark square lies on
_SQUARE_EDGES = np.stack([SQUARE_CELLS[:, 0] == 0, SQUARE_CELLS[:, 0] == 7,
                          SQUARE_CELLS[:, 1] == 0, SQUARE_CELLS[:, 1] == 7],
                         axis=1).astype(np.float32)
#: the numbers of a look a board's frame reaches (the whole square's mean and the edge strips,
#: one by one and in pairs); the centre, the emblem ring and the extents are left as they are
_EDGE_PART = np.zeros(LOOK_SIZE, np.float32)
_EDGE_PART[6:9] = 1.0
_EDGE_PART[15:33] = 1.0


@dataclass(frozen=True)
class _Refs:
    dark: np.ndarray
    black: np.ndarray
    white: np.ndarray
    king: np.ndarray
    #: per class (empty, black, white): half the distance to the nearest other class
    tau: np.ndarray
    tau_cls: float
    tau_king_black: float
    tau_king_white: float
    #: learned looks (ratio units, one row of LOOK_SIZE per blur of ``look_blur``) and their
    #: spread, when kings were calibrated
    looks: dict[str, np.ndarray] | None = None
    look_spread: np.ndarray | None = None
    #: the blur a frame's looks are measured at (the first of the calibration's)
    look_blur: float = 0.0
    #: (4 looks b B w W, 2 axes, min/max) resolutions the looks were learned at, or None
    look_res: np.ndarray | None = None
    #: (levels, 32, LOOK_SIZE) the frame's part in each square's look (the sum of its edges'
    #: ``edge_look``), added to the references there; None where not learned
    edge: np.ndarray | None = None
    #: the looks' edge strips move with each piece (``Calibration.look_anchored``)
    anchored: bool = False

    @classmethod
    def from_calibration(cls, cal: Calibration, *, mono: bool) -> _Refs:
        light = np.array(cal.light_square, dtype=np.float32)

        def ratio(c: BGR) -> np.ndarray:
            col = np.array(c, dtype=np.float32)
            if mono:  # a grey camera sees luminance ratios in all three (replicated) channels
                return np.full(3, float(col @ _LUMA) / max(float(light @ _LUMA), 1.0), np.float32)
            return col / light

        dark, black, white, king = (ratio(c) for c in (
            cal.dark_square, cal.black_piece, cal.white_piece, cal.king_mark))
        classes = np.stack([dark, black, white])
        dist = np.linalg.norm(classes[:, None, :] - classes[None, :, :], axis=2)
        np.fill_diagonal(dist, np.inf)
        tau = np.maximum(dist.min(axis=1) / 2, 1e-3)
        looks = spread = None
        if cal.kings_learned:
            def look_ratio(v: tuple[float, ...]) -> np.ndarray:
                arr = np.array(v, dtype=np.float32).reshape(-1, LOOK_SIZE)
                if mono:  # a grey camera: each region's luminance ratio in all three channels
                    # (the last three numbers are shares of the square, not colours)
                    rings = arr[:, :-3].reshape(-1, 3) * light
                    lum = (rings @ _LUMA) / max(float(light @ _LUMA), 1.0)
                    colour = np.repeat(lum, 3).reshape(len(arr), -1)
                    return np.concatenate([colour, arr[:, -3:]], axis=1).astype(np.float32)
                return arr
            levels = len(cal.look_levels)
            looks = {k: look_ratio(v).reshape(levels, LOOK_SIZE) for k, v in (
                ("b", cal.black_man_look), ("B", cal.black_king_look),
                ("w", cal.white_man_look), ("W", cal.white_king_look))}
            spread = np.maximum(np.array(cal.look_spread, dtype=np.float32)
                                .reshape(levels, LOOK_SIZE), _LOOK_SPREAD_MIN)
        edge = None
        if looks is not None and cal.edge_look:
            # Differences of looks: the grey camera's conversion is linear, so it applies too.
            per_edge = np.stack([look_ratio(tuple(part)) for part in np.split(
                np.array(cal.edge_look, dtype=np.float32), 4)])  # (4, levels, LOOK_SIZE)
            edge = np.einsum("se,elk->lsk", _SQUARE_EDGES, per_edge).astype(np.float32)
        return cls(dark, black, white, king, tau, float(tau.min()),
                   max(float(np.linalg.norm(king - black)) / 2, 1e-3),
                   max(float(np.linalg.norm(king - white)) / 2, 1e-3), looks, spread,
                   cal.look_levels[0],
                   np.array(cal.look_resolution, dtype=np.float64).reshape(4, 2, 2)
                   if looks is not None and cal.look_resolution else None, edge,
                   cal.look_anchored)


def square_resolution(homography: np.ndarray) -> np.ndarray:
    """(32, 2) image pixels per square along the board's x and y at each dark square's
    centre (the lengths of the image of the square's two middle lines)."""
    centre = SQUARE_CELLS[:, ::-1].astype(np.float64) + 0.5  # (x, y) in squares
    pts = np.concatenate([centre + d for d in ((-0.5, 0), (0.5, 0), (0, -0.5), (0, 0.5))])
    img = cv2.perspectiveTransform(pts[None], np.asarray(homography, np.float64))[0]
    img = img.reshape(4, 32, 2)
    res: np.ndarray = np.stack([np.linalg.norm(img[1] - img[0], axis=1),
                                np.linalg.norm(img[3] - img[2], axis=1)], axis=1)
    return res


def _res_range(res: np.ndarray, squares: list[int] | range) -> list[float]:
    """[min x, max x, min y, max y] of ``res`` (:func:`square_resolution`) over ``squares``."""
    part = res[list(squares)]
    return [float(part[:, 0].min()), float(part[:, 0].max()),
            float(part[:, 1].min()), float(part[:, 1].max())]


def _res_off(refs: _Refs, res: np.ndarray, is_black: np.ndarray) -> np.ndarray:
    """(32,) how far each square's resolution ``res`` (:func:`square_resolution`) lies outside
    the range where both its side's man and king looks were learned, as a log: positive
    where the square is seen softer than that (fewer pixels), negative where sharper, 0
    within (see :data:`_LOOK_RES_TOL`)."""
    if refs.look_res is None:
        return np.zeros(len(res))
    lr = refs.look_res
    lo = np.where(is_black[:, None], np.maximum(lr[0, :, 0], lr[1, :, 0]),
                  np.maximum(lr[2, :, 0], lr[3, :, 0]))  # (32, 2 axes)
    hi = np.where(is_black[:, None], np.minimum(lr[0, :, 1], lr[1, :, 1]),
                  np.minimum(lr[2, :, 1], lr[3, :, 1]))
    r = np.maximum(res, 1e-3)
    # Where the two ranges do not overlap, no resolution is covered by both: the nearer end.
    softer = np.maximum(np.log(lo / r), 0.0).max(axis=1)
    sharper = np.maximum(np.log(r / hi), 0.0).max(axis=1)
    off: np.ndarray = np.where(softer >= sharper, softer, -sharper)
    return off


def _king_check(f: _Features, refs: _Refs, s: np.ndarray, is_black: np.ndarray,
                occupied: np.ndarray | None = None,
                res: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(king?, confidence of that) per square, its colours divided by the light level ``s``
    (``occupied``: the squares holding a piece, which choose the blur of learned looks;
    ``res``: each square's resolution, :func:`square_resolution`, checked against where the
    looks were learned)."""
    # Learned looks are divided by their own local light level already (see _looks).
    looks = None if refs.looks is None else f.look
    if looks is not None and refs.looks is not None and refs.look_spread is not None:
        # Learned looks, in units of their spread: the position along the man->king axis
        # decides (1 at either reference, 0 half-way), and a look far off that axis is
        # neither a man nor a king of this set (0: a hand, a stray object). All squares at
        # once, each against its side's man and king, at every blur the calibration measured
        # (level, square, number).
        sel = is_black[None, :, None]
        man = np.where(sel, refs.looks["b"][:, None, :], refs.looks["w"][:, None, :])
        king = np.where(sel, refs.looks["B"][:, None, :], refs.looks["W"][:, None, :])
        if refs.edge is not None:  # the references as a square on an edge shows them
            man = man + refs.edge
            king = king + refs.edge
        spread = refs.look_spread[:, None, :]
        axis = (king - man) / spread
        sep = np.linalg.norm(axis, axis=2)
        v = (looks[None] - man) / spread
        t = (v * axis).sum(axis=2) / np.maximum(sep, 1e-6)
        off_axis = np.linalg.norm(v - axis * (t / np.maximum(sep, 1e-6))[:, :, None], axis=2)
        # Two limits, the lower counts. The margin from the half-way point: 1 at either
        # reference and beyond it, 0 half-way. And how plausible the look is: beyond either
        # reference (a man "more man than the men", a king "more king than the kings") the
        # look is still on its side but is something the calibration did not see (a shadow,
        # a glare, another blur). Beyond the man it loses confidence with the distance it
        # overshoots as fast as inside (a quarter of the separation beyond reaches the
        # threshold: at half the separation, a stacked king under a spot shadow's edge once
        # read as a confident man). Beyond the king at half that rate (_LOOK_KING_BEYOND):
        # kings scatter along the axis further than men do (standard deviation about 0.1 of
        # the separation against 0.06), and a look further from the man than the king is, is
        # no man; a look that is neither piece lies off the axis (_LOOK_FAR).
        half = np.maximum(sep / 2, 1e-3)
        margin = np.minimum(1.0, np.abs(t - sep / 2) / half)
        overshoot = np.maximum(np.maximum(0.0, -t), _LOOK_KING_BEYOND * np.maximum(0.0, t - sep))
        conf_k = np.clip(np.minimum(margin, 1 - overshoot / half), 0.0, 1.0)
        conf_k[(off_axis > _LOOK_FAR) | (sep < _LOOK_MIN_SEP)] = 0.0
        kingly = t > sep / 2  # (levels, squares)
        if res is not None:
            # A square seen softer than where its side's man and king looks were both learned
            # (see _LOOK_RES_TOL) is something the calibration did not see.
            soft = np.maximum(_res_off(refs, res, is_black), 0.0)
            cap = np.clip(2.0 - soft / _LOOK_RES_TOL, 0.0, 1.0)[None]
            # Only where the read depends on the blur (a softer view is a larger blur): the
            # position along the axis moving by a tenth of the separation or more from one
            # measured blur to the next (a stacked king's rims; a crown's colour hardly).
            rel = t / np.maximum(sep, 1e-6)
            moves = (np.abs(np.diff(rel, axis=0)).max(axis=0) >= 0.1 if len(rel) > 1
                     else np.ones(rel.shape[1], bool))[None]
            # A softer view is a larger blur, and the calibration measured its looks at
            # larger blurs: a man that reads a man at every one of them, by the margin the
            # reading needs (a quarter of the separation from half-way: half the confidence),
            # is no king seen soft, up to the softness those blurs span (_LOOK_RES_SPAN).
            if len(rel) > 1:
                man_everywhere = np.clip((0.5 - rel.max(axis=0)) / 0.5, 0.0, 1.0)
                within = soft <= _LOOK_RES_SPAN
                cap = np.where(within[None], np.maximum(cap, man_everywhere[None]), cap)
            conf_k = np.where((t > sep / 2) | ~moves, conf_k, np.minimum(conf_k, cap))
        if len(man) == 1:
            return kingly[0], conf_k[0]
        # The frame's blur is one for the whole frame (the camera's focus), like its light:
        # the calibration's blur whose men and kings the frame's pieces fit best is the
        # frame's, and every square is read at it. Each piece's fit is its distance to the
        # nearer of its side's man and king, capped so one odd square (a hand) does not choose
        # the blur for the others. The fit tells neighbouring blurs apart only roughly, so a
        # square's confidence is the mean over the chosen blur and those of its neighbours
        # that fit nearly as well (within _LEVEL_FIT_RATIO), each counted against where it
        # reads the square otherwise.
        d = np.minimum(np.linalg.norm(v, axis=2), np.linalg.norm(v - axis, axis=2))
        use = np.ones(d.shape[1], bool) if occupied is None else occupied
        fit = np.minimum(d[:, use], _LOOK_FAR).sum(axis=1) if use.any() else np.arange(len(d))
        level = int(fit.argmin())
        near = [k for k in (level - 1, level, level + 1)
                if 0 <= k < len(fit) and fit[k] <= _LEVEL_FIT_RATIO * fit[level]]
        signed = np.where(kingly[near] == kingly[level], conf_k[near], -conf_k[near])
        return kingly[level], np.maximum(signed.mean(axis=0), 0.0)
        return t > sep / 2, conf_k
    inner = f.inner / s[:, None]
    body_ref = np.where(is_black[:, None], refs.black, refs.white)
    tau_k = np.where(is_black, refs.tau_king_black, refs.tau_king_white)
    d_man = np.linalg.norm(inner - body_ref, axis=1)
    d_king = np.linalg.norm(inner - refs.king, axis=1)
    # The scale is the nearer of half the man/king-mark distance and the scale of the
    # classes themselves: a centre far from both a man's top and the king mark (a crown
    # in a colour never calibrated) is nobody's look, even if it is nearer the man.
    scale = np.minimum(tau_k, 2.0 * refs.tau_cls)
    # A blur mixes the mark with the man's colour around it: a centre *between* the two, on
    # the line through them, is a mark seen soft, and how far along that line decides (1 at
    # either colour, 0 half-way), as for learned looks. Off the line, and beyond either end,
    # the distance counts at the classes' scale as before (a crown in another colour, a glare).
    seg = refs.king[None, :] - body_ref
    length = np.maximum(np.linalg.norm(seg, axis=1), 1e-6)
    t = ((inner - body_ref) * seg).sum(axis=1) / length ** 2
    off = np.linalg.norm(inner - body_ref - t[:, None] * seg, axis=1)
    beyond = np.maximum(0.0, np.maximum(-t, t - 1.0)) * length
    margin = np.minimum(1.0, np.abs(t - 0.5) / 0.5)
    conf_k = np.maximum(0.0, np.minimum(margin, 1 - np.maximum(off, beyond) / scale))
    if f.inner_spread is not None:
        # A patterned centre (an emblem this calibration never saw) is neither a man's
        # plain top nor the plain king mark: not confident, whatever its mean colour.
        pattern = f.inner_spread / s
        conf_k = np.minimum(conf_k, np.maximum(
            0.0, 1 - (pattern - 0.5 * refs.tau_cls) / refs.tau_cls))
    return d_king < d_man, conf_k


def _classify(f: _Features, refs: _Refs,
              res: np.ndarray | None = None) -> tuple[list[str], np.ndarray, np.ndarray]:
    """(pieces, confidence, background confidence) for the 32 dark squares (``res``: their
    resolution, :func:`square_resolution`, for the man/king check of learned looks)."""
    # Local brightness of the bare board at this square (shadows, a lamp's hot spot) from its
    # corners; the body and centre are compared after dividing it out, so only a level far
    # off the light field (a third, or three times) costs confidence: a spot shadow's edge
    # halves the light within a square or two.
    s = _local_brightness(f.corner, refs.dark)
    bg_err = np.linalg.norm(f.corner / s[:, None] - refs.dark, axis=1) / float(
        np.linalg.norm(refs.dark))
    conf_bg = (np.clip(1 - bg_err / 0.35, 0, 1)
               * np.clip(1 - np.abs(np.log(s)) / math.log(3.0), 0, 1))

    body = f.body / s[:, None]
    classes = np.stack([refs.dark, refs.black, refs.white])  # empty, black, white
    d = np.linalg.norm(body[:, None, :] - classes[None, :, :], axis=2)  # (32, 3)
    best = d.argmin(axis=1)
    # Inside half the distance to the nearest other class the answer is unambiguous; the
    # confidence is 1 at the reference colour and 0 at that boundary.
    conf_cls = np.clip(1 - d[np.arange(32), best] / refs.tau[best], 0, 1)
    # The same against the light field alone (see the man-or-king check below for why): where
    # it names the same class, the surer of the two counts; where it names another, the
    # local brightness decides as before (a dark square in a shadow is no black piece).
    d1 = np.linalg.norm(f.body[:, None, :] - classes[None, :, :], axis=2)
    best1 = d1.argmin(axis=1)
    conf_cls1 = np.clip(1 - d1[np.arange(32), best1] / refs.tau[best1], 0, 1)
    conf_cls = np.where(best1 == best, np.maximum(conf_cls, conf_cls1), conf_cls)
    # A ring that is not uniform is a partly covered square or a piece badly off-centre.
    conf_spread = np.clip(1 - (f.body_spread / s - 0.5 * refs.tau_cls) / refs.tau_cls, 0, 1)

    conf = np.minimum(np.minimum(conf_bg, conf_cls), conf_spread)
    is_black = best == 1
    side = np.where(is_black, "b", "w")
    # Man or king, with the centre taken both against the square's local brightness and
    # against the light field alone, each square keeping the reading it is surer of. The local
    # brightness comes from the square's corners, and a blur spreads
    # a bright piece (or the light squares) into them: a white man under a blur looks a
    # tenth too bright there, and divided by that, nothing like a white man. Either scale is
    # a plausible light; neither makes one piece look like another (a man and a king differ
    # by far more than a tenth of the light).
    # Only for kings told by a mark's colour: learned looks (a stacked king's strips, a crown's
    # texture) differ from a man's by less than a wrong light scale can move them, and under a
    # spot shadow's edge the light field alone once read such a king as a confident man (the
    # robustness bench); they keep the local brightness only.
    occupied = best != 0
    kingly, conf_k = _king_check(f, refs, s, is_black, occupied, res)
    if refs.looks is None or f.look is None:
        kingly1, conf_k1 = _king_check(f, refs, np.ones_like(s), is_black)
        other = conf_k1 > conf_k
        kingly, conf_k = np.where(other, kingly1, kingly), np.where(other, conf_k1, conf_k)
    conf = np.where(occupied, np.minimum(conf, conf_k), conf)
    chars = np.where(kingly, np.char.upper(side), side)
    pieces = [str(c) if o else "." for c, o in zip(chars, occupied, strict=True)]
    return pieces, conf, conf_bg


# --------------------------------------------------------------------------- the reader

#: OpenCV's default bounds on a marker candidate's contour length, as rates of the image side
_MIN_PERIMETER_RATE = 0.03
_MAX_PERIMETER_RATE = 4.0


def _fast_marker_params() -> Any:
    """The first marker pass's detector parameters: one adaptive-threshold window size (see
    :class:`BoardReader`), sub-pixel corners."""
    fast = cv2.aruco.DetectorParameters()
    fast.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    fast.adaptiveThreshWinSizeMin = fast.adaptiveThreshWinSizeMax = 7
    return fast


class BoardReader:
    """Find, warp and classify a checkers board (see the module docstring).

    Not thread-safe (it owns an OpenCV detector); give each thread its own reader.
    """

    def __init__(self, config: BoardReaderConfig | None = None, *,
                 detector: PieceDetector | None = None) -> None:
        self.config = config or BoardReaderConfig()
        dictionary = cv2.aruco.getPredefinedDictionary(
            getattr(cv2.aruco, self.config.marker_dictionary))
        # Two passes: one adaptive-threshold window size (about 2.5x faster than OpenCV's
        # three and enough for the markers in most frames), then the full default set only when
        # the first pass found too few. Sub-pixel corners in both: the homography comes from
        # 16 marker corners.
        full = cv2.aruco.DetectorParameters()
        full.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        self._aruco_passes = (cv2.aruco.ArucoDetector(dictionary, _fast_marker_params()),
                              cv2.aruco.ArucoDetector(dictionary, full))
        #: the first pass's detector for the search near the last markers, its contour sizes
        #: bounded per window (see :meth:`_markers_near_last`)
        self._near_detector = cv2.aruco.ArucoDetector(dictionary, _fast_marker_params())
        #: (the full search's markers, image size, windows) (see :meth:`_near_windows`)
        self._near_plan: tuple[dict[int, np.ndarray], tuple[int, ...],
                               list[tuple[int, slice, slice, Any, np.ndarray]]] | None = None
        self._marker_corners = marker_board_corners(self.config)
        self._last_quads: dict[int, np.ndarray] = {}
        #: the markers of the last full-frame search (see :meth:`_markers_near_last`)
        self._full_quads: dict[int, np.ndarray] = {}
        self._since_full = 0
        self._last_refined = False
        self._needs_confirmation = False
        #: the refined grid of the last frame the markers located, with its markers (see
        #: :meth:`locate`)
        self._last_grid: tuple[np.ndarray, dict[int, np.ndarray]] | None = None
        #: (marker quads, refined homography) of the last refined frame: a fixed camera sees
        #: the markers in the same place frame after frame, and the refinement need not be redone
        self._refine_cache: tuple[dict[int, np.ndarray], np.ndarray] | None = None
        #: (image shape, homography, remap maps) of the last top view (see :meth:`top_view`)
        self._warp_cache: tuple[tuple[int, ...], np.ndarray,
                                tuple[np.ndarray, np.ndarray] | None] | None = None
        #: (the top view's maps, the sampled pixels' maps) (see :meth:`sampled_cells`)
        self._sampled_maps: tuple[tuple[np.ndarray, np.ndarray],
                                  tuple[np.ndarray, np.ndarray]] | None = None
        self._refs = {m: _Refs.from_calibration(self.config.calibration, mono=m)
                      for m in (False, True)}
        self._fallback_channel = _contrast_channel(self.config.calibration)
        self._detector: PieceDetector | None = detector
        if self.config.method == "yolo" and detector is None:
            from emobot.perception.yolo import YoloDetector

            assert self.config.yolo_model is not None  # checked by the config
            self._detector = YoloDetector(self.config.yolo_model,
                                          input_size=self.config.yolo_input_size,
                                          score_threshold=self.config.yolo_score_threshold,
                                          iou_threshold=self.config.yolo_iou)

    # ------------------------------------------------------------------ locating

    def locate_markers(self, grey: np.ndarray) -> tuple[np.ndarray | None, tuple[int, ...], str]:
        """Board->image homography from the ArUco markers (None when too few are seen)."""
        usable = self._markers_near_last(grey)
        if usable is None:
            usable = {}
            for detector in self._aruco_passes:
                corners, ids, _ = detector.detectMarkers(grey)
                if ids is None:
                    continue
                seen: dict[int, list[np.ndarray]] = {}
                for marker_id, quad in zip((int(i) for i in ids.ravel()), corners, strict=True):
                    if marker_id in self._marker_corners:
                        seen.setdefault(marker_id, []).append(quad.reshape(4, 2))
                # An id seen twice is ambiguous (a stray printed sheet in view): use neither.
                usable = {k: v[0] for k, v in seen.items() if len(v) == 1}
                if len(usable) >= self.config.min_markers:
                    break
            self._since_full = 0
            self._full_quads = dict(usable) if len(usable) >= self.config.min_markers else {}
        found = tuple(sorted(usable))
        self._last_quads = usable
        self._needs_confirmation = False
        if not usable:
            return None, (), "no ArUco markers found"
        if len(usable) < self.config.min_markers:
            enough = (self.config.refine_grid
                      and len(usable) >= min(self.config.min_markers_confirmed,
                                             self.config.min_markers))
            if not enough:
                return None, found, (f"{len(usable)} of the board markers "
                                     f"{list(self.config.marker_ids)} found, "
                                     f"need {self.config.min_markers}")
            # Fewer markers than asked for: usable only if the squares confirm the grid.
            self._needs_confirmation = True
        src = np.concatenate([self._marker_corners[k] for k in found])
        dst = np.concatenate([usable[k] for k in found]).astype(np.float64)
        homography, _ = cv2.findHomography(src, dst, 0)
        if homography is None:
            return None, found, "degenerate marker layout"
        proj = cv2.perspectiveTransform(src[None], homography)[0]
        err = float(np.sqrt(((proj - dst) ** 2).sum(axis=1)).max())
        side = float(np.linalg.norm(dst[1] - dst[0]))
        # Markers stuck by hand are off by up to a few tenths of a square: the grid refinement
        # corrects that, so only a layout off by more than about half a square is refused.
        limit = 0.65 if self.config.refine_grid else 0.25
        if err > max(2.0, limit * side):
            return None, found, f"markers do not fit the board layout (error {err:.1f} px)"
        return homography, found, ""

    #: a full-frame marker search at least this often (frames) while one is missing: it may
    #: come back (a hand moved away), and the search near the last markers cannot see it
    _FULL_EVERY = 15

    def _markers_near_last(self, grey: np.ndarray) -> dict[int, np.ndarray] | None:
        """The markers of the last full search, searched for again only around where they were.

        A fixed camera sees its markers where it saw them last; the ArUco search's cost grows
        with the image area, and a window of twice a marker's size around each costs a small
        fraction of the frame's. None (search the whole frame) when there is no last search,
        when any of its markers is not found again, or every :attr:`_FULL_EVERY` frames while
        a marker is missing.

        In each window only contours of :attr:`_NEAR_PERIMETER` times the last marker's
        perimeter are candidates. The first pass's own bound is a share of the image side:
        in a window some twice a marker wide that lets every speck of camera noise through,
        and each candidate costs a polygon fit (about two thirds of the window's time on a
        noisy frame). The marker itself is the same contour as before and its corners come out
        the same; one that shrank that much is a moved camera, searched for in the whole frame.
        The windows and their bounds depend only on the last full search's markers and the
        image size (:meth:`_near_windows`): they are worked out once per full search.
        """
        last = self._full_quads
        if len(last) < self.config.min_markers:
            return None
        self._since_full += 1
        if len(last) < len(self._marker_corners) and self._since_full >= self._FULL_EVERY:
            return None
        found: dict[int, np.ndarray] = {}
        detector = self._near_detector
        for marker_id, rows, cols, params, origin in self._near_windows(grey.shape[:2]):
            detector.setDetectorParameters(params)
            corners, ids, _ = detector.detectMarkers(grey[rows, cols])
            if ids is None:
                return None
            hits = [c.reshape(4, 2) for i, c in zip(ids.ravel().tolist(), corners, strict=True)
                    if i == marker_id]
            if len(hits) != 1:
                return None
            found[marker_id] = hits[0] + origin
        return found

    def _near_windows(self, shape: tuple[int, ...]) -> list[tuple[int, slice, slice, Any,
                                                                  np.ndarray]]:
        """(marker id, rows, columns, detector parameters, window origin) of each window of
        :meth:`_markers_near_last`, worked out once per full-frame search (they depend only on
        its markers and the image size) rather than on every frame."""
        plan = self._near_plan
        if plan is not None and plan[0] is self._full_quads and plan[1] == shape:
            return plan[2]
        h, w = shape[:2]
        least, most = self._NEAR_PERIMETER
        windows: list[tuple[int, slice, slice, Any, np.ndarray]] = []
        if not self._full_quads:
            return windows
        # All markers at once (the per-marker numpy calls were most of this): each marker's
        # bounding box, and its perimeter as the sum of its sides' float32 lengths.
        quads = np.stack(list(self._full_quads.values()))
        lows, highs = quads.min(axis=1), quads.max(axis=1)
        extents = (highs - lows).max(axis=1)
        sides = quads - quads[:, (3, 0, 1, 2)]
        perimeters = np.sqrt(np.add.reduce(sides * sides, axis=2)).sum(axis=1)
        for k, marker_id in enumerate(self._full_quads):
            lo, hi = lows[k], highs[k]
            pad = 0.6 * float(extents[k]) + 4
            x0, y0 = (max(0, int(v - pad)) for v in lo)
            x1, y1 = min(w, int(hi[0] + pad) + 1), min(h, int(hi[1] + pad) + 1)
            # Bounds on a candidate's contour length (pixels), as rates of the window's side.
            perimeter = float(perimeters[k])
            side = float(max(x1 - x0, y1 - y0))
            params = _fast_marker_params()
            params.minMarkerPerimeterRate = max(_MIN_PERIMETER_RATE, least * perimeter / side)
            params.maxMarkerPerimeterRate = max(_MAX_PERIMETER_RATE, most * perimeter / side)
            windows.append((marker_id, slice(y0, y1), slice(x0, x1), params,
                            np.array([x0, y0], np.float32)))
        self._near_plan = (self._full_quads, tuple(shape[:2]), windows)
        return windows

    #: contour lengths a marker searched for near its last place may have, as shares of its
    #: last perimeter: a contour of an upright marker's border has about as many pixels as
    #: the perimeter is long, one of a marker at 45 degrees some 0.7 as many (diagonal steps)
    _NEAR_PERIMETER = (0.5, 2.0)

    #: markers this close to where they were (image pixels, each marker's centre) are the same
    #: view: marker centres move by a few tenths of a pixel with camera noise alone, and a
    #: pixel is about 0.03 square on a board some 300 px wide, within what the refinement
    #: achieves
    _CACHE_PX = 1.0

    def _refined(self, homography: np.ndarray, channel: Callable[[], np.ndarray],
                 ) -> tuple[np.ndarray | None, str]:
        """:func:`refine_grid` of ``homography`` in the image ``channel()`` gives (only asked
        for when the refinement runs), reused while the camera has not moved.

        The camera has not moved when at least two markers seen now were seen in the frame
        the refinement came from, each within :attr:`_CACHE_PX` of where it was. The markers
        themselves, not the homography fitted to them, are compared: a marker that comes and
        goes (a hand, a glare) changes the fit by the markers' own placement error, not the view.
        """
        quads = self._last_quads
        if self._refine_cache is not None:
            prev, refined = self._refine_cache
            common = [k for k in quads if k in prev]
            # Each marker's centre: its corners' sub-pixel noise (up to a pixel or so) averages out.
            if len(common) >= 2 and max(
                    float(np.linalg.norm((quads[k] - prev[k]).mean(axis=0))) for k in common
            ) < self._CACHE_PX:
                return refined, ""
        refined_new, _, why = refine_grid(channel(), homography)
        self._refine_cache = (None if refined_new is None or len(quads) < 2
                              else ({k: v.copy() for k, v in quads.items()}, refined_new))
        return refined_new, why

    #: markers within this many pixels (each marker's centre) of where they were: the camera
    #: has not moved (looser than :attr:`_CACHE_PX`: the squares' corners then confirm the grid)
    _STILL_PX = 3.0

    def _camera_still(self) -> bool:
        """True when this frame saw at least one marker, and every marker it saw is within
        :attr:`_STILL_PX` of where it was in the frame of the last grid."""
        if self._last_grid is None or not self._last_quads:
            return False
        prev = self._last_grid[1]
        return all(k in prev and float(np.linalg.norm((q - prev[k]).mean(axis=0)))
                   < self._STILL_PX for k, q in self._last_quads.items())

    def chessboard_image(self, bgr: np.ndarray, mono: bool) -> np.ndarray:
        """The single channel in which light squares stand out most from everything else.

        Pieces and kings' marks must look *dark* to ``findChessboardCornersSB``, or they break
        the checker pattern; the channel is chosen from the calibration (blue, for the default
        green squares with black and red pieces).
        """
        if mono or self._fallback_channel < 0:
            return cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
        return np.ascontiguousarray(bgr[:, :, self._fallback_channel])

    def locate_chessboard(self, grey: np.ndarray) -> tuple[np.ndarray | None, str]:
        """Board->image homography from the squares' 7x7 inner corners (markers hidden).

        ``grey`` is best :meth:`chessboard_image`. Images wider than 480 px are searched at half
        resolution (the search costs ~4x less; the corners stay within a pixel).
        """
        scale = 2.0 if grey.shape[1] > 480 else 1.0
        small = grey if scale == 1.0 else cv2.resize(
            grey, (grey.shape[1] // 2, grey.shape[0] // 2), interpolation=cv2.INTER_AREA)
        flags = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE
        found, corners = cv2.findChessboardCornersSB(small, (7, 7), flags=flags)
        if not found or corners is None:
            return None, "no 7x7 chessboard corner grid found"
        if scale != 1.0:
            # Back to full resolution, then a local sub-pixel refinement there.
            corners = np.ascontiguousarray(corners * scale, dtype=np.float32)
            win = max(2, min(6, int(_grid_pitch(corners) / 4)))
            cv2.cornerSubPix(grey, corners, (win, win), (-1, -1),
                             (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 0.03))
        grid = corners.reshape(7, 7, 2).astype(np.float64)
        board = np.stack(np.meshgrid(np.arange(1, 8), np.arange(1, 8), indexing="xy"), axis=-1)
        board = board.reshape(-1, 2).astype(np.float64)  # (x, y) of grid[row, col]
        candidates: list[np.ndarray] = []
        for flip in (False, True):
            g = grid.transpose(1, 0, 2) if flip else grid
            for k in range(4):
                h, _ = cv2.findHomography(board, np.rot90(g, k).reshape(-1, 2), 0)
                if h is not None and _orientation(h) > 0:
                    candidates.append(h)
        scored = [(self._parity_score(grey, h), h) for h in candidates]
        good = [h for score, h in scored if score > 0]
        if len(good) != 2:
            return None, "chessboard found but its dark squares are ambiguous"
        return max(good, key=lambda h: _edge_score(h, self.config.black_edge)), ""

    @staticmethod
    def _parity_score(grey: np.ndarray, homography: np.ndarray) -> float:
        """Mean brightness of light-cell corners minus dark-cell corners (>0: parity right)."""
        top = cv2.warpPerspective(grey, _TOP_SCALE @ np.linalg.inv(homography),
                                  (8 * TOP_PX, 8 * TOP_PX))
        flat = top.reshape(-1).astype(np.float32)
        return float(flat[_IDX_LIGHT_CORNER].mean() - flat[_IDX_CORNER].mean())

    def locate(self, grey: np.ndarray,
               board_grey: np.ndarray | Callable[[], np.ndarray] | None = None,
               ) -> tuple[np.ndarray | None, Method | None, tuple[int, ...], str]:
        """(homography, how it was found, markers seen, why not).

        ``grey`` is searched for markers, ``board_grey`` (default ``grey``; a callable is only
        called when needed) for the chessboard.
        """
        markers: tuple[int, ...] = ()
        detail = ""
        made: list[np.ndarray] = []

        def board_channel() -> np.ndarray:
            """``board_grey`` (or ``grey``), made once and only when needed: a fixed camera's
            frame reuses its grid and needs no channel at all."""
            if not made:
                made.append(board_grey() if callable(board_grey)
                            else grey if board_grey is None else board_grey)
            return made[0]

        if self.config.method in ("aruco", "yolo"):
            h, markers, detail = self.locate_markers(grey)
            if h is not None:
                if self.config.refine_grid:
                    refined, why = self._refined(h, board_channel)
                    self._last_refined = refined is not None
                    if refined is not None:
                        h = refined
                    elif self._needs_confirmation:
                        detail = (f"{len(markers)} of the board markers found and the squares' "
                                  f"corners do not confirm the grid ({why})")
                        h = None
                if h is not None:
                    if self._last_refined:
                        self._last_grid = (h, {k: v.copy() for k, v in self._last_quads.items()})
                    return h, "aruco", markers, ""
            if self.config.refine_grid and self._camera_still():
                # Too few markers in this frame (a hand over two, a blur), but those seen are
                # where they were: the camera has not moved, the board is where it was last,
                # and the squares' own corners, found around that grid, confirm it (or not) as
                # they confirm a grid from the markers.
                assert self._last_grid is not None
                again, _, _ = refine_grid(board_channel(), self._last_grid[0])
                if again is not None:
                    return again, "aruco", markers, ""
            if not self.config.fallback:
                return None, None, markers, detail
        h, why = self.locate_chessboard(board_channel())
        if h is not None:
            return h, "chessboard", markers, ""
        return None, None, markers, "; ".join(x for x in (detail, why) if x)

    # ------------------------------------------------------------------ reading

    def top_view(self, image: np.ndarray, homography: np.ndarray) -> np.ndarray:
        """The board's 8x8 squares seen from above, TOP_PX pixels per square.

        The per-pixel source coordinates are kept as fixed-point maps and the warp is a
        ``cv2.remap`` of them: while the homography stays the same (a fixed camera: the refined
        grid is reused) that is about half the cost of ``warpPerspective`` recomputing them
        (the two agree to within 2 grey levels, in one pixel of some ten thousand).
        """
        maps = self._top_maps(image, homography)
        return cv2.remap(image, maps[0], maps[1], cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT)

    def sampled_cells(self, image: np.ndarray,
                      homography: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The dark and light cells of the top view (:func:`_dark_light_cells`) with only the
        pixels the colour features read warped (:data:`_SAMPLED_DARK`, :data:`_SAMPLED_LIGHT`:
        some 30 % of the view), the others 0.

        Each pixel comes from the top view's own map entry (:meth:`top_view`), and a remap
        computes every output pixel from its entry alone: the pixels are those of the top
        view to the bit. The zeros only meet zero weights in the region means (``_W_DARK``'s
        centre column, ``_W_LIGHT``), so those come out the same too; the region means that
        would read them (the looks' rings, the whole square) are not used without looks.
        """
        maps = self._top_maps(image, homography)
        cache = self._sampled_maps
        if cache is None or cache[0] is not maps:
            sampled = (np.ascontiguousarray(maps[0].reshape(-1, 2)[_SAMPLED_TOP][None]),
                       np.ascontiguousarray(maps[1].reshape(-1)[_SAMPLED_TOP][None]))
            self._sampled_maps = cache = (maps, sampled)
        px = cv2.remap(image, cache[1][0], cache[1][1], cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_CONSTANT).reshape(len(_SAMPLED_TOP), -1)
        ch = px.shape[1]
        n_dark = 32 * len(_SAMPLED_DARK)
        out = []
        for part, pix in ((px[:n_dark], _SAMPLED_DARK), (px[n_dark:], _SAMPLED_LIGHT)):
            cells = np.zeros((32, ch, TOP_PX * TOP_PX), np.float32)
            cells[:, :, pix] = part.reshape(32, len(pix), ch).transpose(0, 2, 1)
            out.append(cells)
        return out[0], out[1]

    def _top_maps(self, image: np.ndarray,
                  homography: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The top view's fixed-point remap maps for ``homography``, kept while it stays."""
        n = 8 * TOP_PX
        cache = self._warp_cache
        same = (cache is not None and cache[0] == image.shape[:2]
                and np.array_equal(cache[1], homography))
        # Always through the maps, also for a homography seen once: the same frame must give
        # the same top view however often it is read (warpPerspective rounds differently).
        maps = cache[2] if same and cache is not None else None
        if maps is None:
            # The pixel grid is a constant (building it each time was most of the maps' cost).
            warp = _TOP_SCALE @ np.linalg.inv(homography)
            src = np.linalg.inv(warp) @ _TOP_GRID
            # Divided in float64 and rounded to float32 as it is written (what ``astype`` of
            # the quotient gives), without the two float64 temporaries.
            mxy = np.empty((2, n, n), np.float32)
            with np.errstate(divide="ignore", invalid="ignore"):
                np.divide(src[:2], src[2], out=mxy.reshape(2, n * n), casting="same_kind")
            maps = cv2.convertMaps(mxy[0], mxy[1], cv2.CV_16SC2)
            self._warp_cache = (tuple(image.shape[:2]), homography.copy(), maps)
        return maps

    def read(self, image: Any) -> BoardReading:
        """Read the position in one camera image.

        Raises:
            BoardImageError: the image is not a readable uint8 image (see :func:`as_bgr8`).
        """
        bgr, grey, mono = as_bgr8(image)
        thr = self.config.confidence_threshold
        homography, how, markers, detail = self.locate(
            grey, lambda: self.chessboard_image(bgr, mono))
        if homography is None or how is None:
            return BoardReading.not_found(detail, thr, markers)
        refs = self._refs[mono]
        if refs.looks is None:  # the colours alone: only the pixels they read
            feats = _features(None, cells=self.sampled_cells(bgr, homography))
        else:
            feats = _features(self.top_view(bgr, homography), look=True,
                              look_blur=refs.look_blur, dark_ref=refs.dark,
                              anchored=refs.anchored)
        pieces, conf, conf_bg = _classify(
            feats, refs, square_resolution(homography) if refs.look_res is not None else None)
        method: Method = how
        if self.config.method == "yolo" and self._detector is not None:
            pieces, conf = self._read_yolo(bgr, homography, conf_bg)
            method = "yolo"
        return BoardReading(True, "".join(pieces), tuple(round(float(c), 4) for c in conf),
                            method, thr, homography, "", markers)

    def _read_yolo(self, bgr: np.ndarray, homography: np.ndarray,
                   conf_bg: np.ndarray) -> tuple[list[str], np.ndarray]:
        assert self._detector is not None
        pieces, conf = self._detector.read_squares(
            bgr, homography, classes=self.config.yolo_classes,
            score_threshold=self.config.yolo_score_threshold)
        # The detector cannot tell a hand from an empty square; the bare-board check can.
        return list(pieces), np.minimum(conf, conf_bg)

    # ------------------------------------------------------------------ calibration

    def calibrate(self, image: Any) -> Calibration:
        """Learn the board's colours, the men's looks and the markers' actual geometry from a
        photo of the start position.

        Black men on 1-12, white men on 21-32, 13-20 empty. The board is located by its
        markers and the grid refined from the squares' corners (so markers stuck a few tenths
        of a square off do not matter); each marker seen is then measured in the board frame
        (``marker_corners``). ``king_mark`` and any learned king looks are kept from the
        current calibration (there are no kings to learn from; see :meth:`calibrate_kings`).

        Raises:
            BoardImageError: unreadable image.
            CalibrationError: no board found, or the photo does not look like the start position.
        """
        bgr, grey, mono = as_bgr8(image)
        self._last_refined = False
        self._last_quads = {}
        self._full_quads = {}
        self._refine_cache = None
        self._last_grid = None
        homography, how, _, detail = self.locate(grey, self.chessboard_image(bgr, mono))
        if homography is None:
            raise CalibrationError(f"no board found in the calibration photo: {detail}")
        top = self.top_view(bgr, homography)
        flat = top.reshape(-1, 3).astype(np.float32)
        light_px = flat[_IDX_LIGHT].mean(axis=1)
        light_mean = light_px.mean(axis=0)
        if float(light_mean.min()) < 10:
            raise CalibrationError("the light squares are almost black: too dark to calibrate")
        fld, outliers = _fit_light(light_px)
        if outliers > 4:
            raise CalibrationError(f"{outliers} light squares look unlike the others: is something "
                                   "covering the board, or is the photo overexposed?")
        ratio_body = (flat[_IDX_BODY] / fld[:, None, :]).mean(axis=1)
        ratio_corner = (flat[_IDX_CORNER] / fld[:, None, :]).mean(axis=1)
        groups = {"black_piece": ratio_body[:12], "white_piece": ratio_body[20:],
                  "dark_square": np.concatenate([ratio_body[12:20], ratio_corner])}
        means = {k: v.mean(axis=0) for k, v in groups.items()}
        names = list(means)
        d_min = min(float(np.linalg.norm(means[a] - means[b]))
                    for i, a in enumerate(names) for b in names[i + 1:])
        if d_min < 0.08:
            raise CalibrationError(
                "pieces and dark squares are too alike in this photo (contrast "
                f"{d_min:.3f}); is it the start position, with black on 1-12?")
        for key, values in groups.items():
            worst = int(np.linalg.norm(values - means[key], axis=1).argmax())
            dev = float(np.linalg.norm(values[worst] - means[key]))
            if dev > d_min / 2:
                raise CalibrationError(
                    f"{key.replace('_', ' ')} colours disagree (deviation {dev:.2f} vs contrast "
                    f"{d_min:.2f}): the photo does not look like the start position")
        # Black's pieces are the darker set in every American convention (black/red, red/white):
        # lighter pieces on 1-12 mean the colours were set up swapped or the view is turned.
        lum = {k: float(v @ _LUMA) for k, v in means.items()}
        if lum["black_piece"] >= lum["white_piece"]:
            raise CalibrationError(
                "the pieces on squares 1-12 are lighter than those on 21-32: set up the start "
                "position with Black (the darker pieces) on 1-12, or check marker_ids/black_edge")
        colours = {k: tuple(float(np.clip(x, 0, 255)) for x in v * light_mean)
                   for k, v in means.items()}
        old = self.config.calibration
        king = old.king_mark
        if not mono:
            # Keep the king mark's ratio to the light squares under the new lighting.
            old_light = np.array(old.light_square)
            king = _rgb(np.clip(np.array(king) / old_light * light_mean, 0, 255))
        # The men's looks (centre, rim, skirt), as colours at this photo's light level.
        dark_ratio = means["dark_square"].astype(np.float32)
        # At every blur of LOOK_BLUR, level after level in one row per look. Strips around
        # each piece's base (look_anchored), unless kings learned the old way are kept below.
        keep_kings = old.kings_learned and old.look_blur == LOOK_BLUR
        anchored = old.look_anchored if keep_kings else True
        looks = _looks_at_levels(top, dark_ratio, LOOK_BLUR, anchored=anchored)
        men = {"black_man_look": looks[:12], "white_man_look": looks[20:]}
        man_looks = {k: tuple(float(np.clip(x, 0, 10)) for x in v.mean(axis=0).ravel())
                     for k, v in men.items()}
        spread = np.sqrt((np.concatenate([v - v.mean(axis=0) for v in men.values()]) ** 2)
                         .mean(axis=0)).ravel()
        # The men's spread is kept even before kings are learned: a dozen men per side measure
        # it better than the kings photo's few kings can.
        kept: dict[str, Any] = {"look_spread": tuple(float(np.clip(x, 0, 10)) for x in spread),
                                "look_blur": LOOK_BLUR, "look_anchored": anchored}
        if keep_kings:
            # Looks are ratios to the light squares: they carry over to the new light as they are.
            for key in ("black_king_look", "white_king_look", "edge_look"):
                kept[key] = getattr(old, key)
            if old.edge_look:  # the men's looks without the frame's part (see edge_look)
                edge = np.array(old.edge_look).reshape(4, -1)
                for key, sq in (("black_man_look", range(12)), ("white_man_look", range(20, 32))):
                    man_looks[key] = tuple(float(x) for x in np.clip(np.array(man_looks[key])
                                           - _SQUARE_EDGES[list(sq)].mean(axis=0) @ edge, 0, 10))
            kept["look_spread"] = tuple(float(x) for x in np.clip(np.maximum(
                spread, np.array(old.look_spread)), 0, 10))
        # Where the men's looks were learned; the kings' stay where their photo showed them
        # (until a kings photo, the men's own: kings are then not read by looks anyway).
        res = square_resolution(homography)
        men_res = _res_range(res, range(12)), _res_range(res, range(20, 32))
        kings_res = ((old.look_resolution[4:8], old.look_resolution[12:16])
                     if "black_king_look" in kept and len(old.look_resolution) == 16 else men_res)
        kept["look_resolution"] = tuple(men_res[0]) + tuple(kings_res[0]) + tuple(
            men_res[1]) + tuple(kings_res[1])
        marker_corners = old.marker_corners
        if how == "aruco" and self._last_refined and self._last_quads:
            marker_corners = self.measure_markers(homography, self._last_quads)
        # Validated by the model at run time: the keys are the model's fields named above.
        looks_and_colours: dict[str, Any] = {**man_looks, **kept, **colours}
        return Calibration(light_square=_rgb(light_mean), king_mark=king,
                           marker_corners=marker_corners, **looks_and_colours)


    def measure_markers(self, homography: np.ndarray,
                        quads: dict[int, np.ndarray]) -> tuple[tuple[float, ...], ...]:
        """Board-frame corners of the markers seen (``Calibration.marker_corners``).

        ``homography`` must come from the squares themselves (the refined grid); markers not
        in ``quads`` keep what the configuration had for them (measured or nominal).
        """
        inv = np.linalg.inv(homography)
        out: list[tuple[float, ...]] = []
        old = self.config.calibration.marker_corners
        for k, marker_id in enumerate(self.config.marker_ids):
            if marker_id in quads:
                board = cv2.perspectiveTransform(quads[marker_id][None].astype(np.float64), inv)[0]
                out.append(tuple(round(float(v), 4) for v in board.reshape(8)))
            elif old and len(old[k]) == 8:
                out.append(tuple(old[k]))
            else:
                out.append(())  # not seen: the sheet's nominal geometry applies
        return tuple(out)

    def calibrate_kings(self, image: Any, pieces: str) -> Calibration:
        """Learn how kings look from a photo of kings (and nothing else) on known squares.

        ``pieces`` is the position in the photo (``.bBwW``, 32 characters); it must hold at
        least one king of each side, and may hold men too (they refine the men's looks). The
        current calibration (from the start photo) must already know the board and the men.

        Raises:
            BoardImageError: unreadable image.
            CalibrationError: no board found, no king of a side, or a square that does not look
                like what ``pieces`` says it holds.
        """
        validate_pieces(pieces)
        for side in "BW":
            if side not in pieces:
                name = "black" if side == "B" else "white"
                raise CalibrationError(f"the kings layout has no {name} king (a 'K' square of "
                                       f"{'B' if side == 'B' else 'W'} in the FEN)")
        cal = self.config.calibration
        levels = cal.look_levels
        n_look = LOOK_SIZE * len(levels)
        if not (len(cal.black_man_look) == n_look and len(cal.white_man_look) == n_look):
            raise CalibrationError("calibrate the start position first (the kings photo is "
                                   "read against the men's looks learned from it)")
        bgr, grey, mono = as_bgr8(image)
        homography, _, _, detail = self.locate(grey, self.chessboard_image(bgr, mono))
        if homography is None:
            raise CalibrationError(f"no board found in the kings photo: {detail}")
        top = self.top_view(bgr, homography)
        refs = _Refs.from_calibration(cal, mono=mono)
        feats = _features(top, look=True, look_blur=levels[0], dark_ref=refs.dark,
                          anchored=cal.look_anchored)
        # Body colours against the start photo's classes: every square must hold what the
        # layout says (by colour; man or king is what we are here to learn).
        got, _, _ = _classify(feats, _Refs.from_calibration(
            cal.model_copy(update={"black_king_look": (), "white_king_look": ()}), mono=mono))
        wrong = [f"{i + 1} ({'empty' if want == '.' else want} expected)"
                 for i, (want, have) in enumerate(zip(pieces, got, strict=True))
                 if want.lower() != have.lower()]
        if wrong:
            raise CalibrationError("the kings photo does not show the layout: squares "
                                   + ", ".join(wrong[:6]) + (" ..." if len(wrong) > 6 else ""))
        # At each blur the men were measured at (one row per blur, flattened in that order).
        looks = _looks_at_levels(top, refs.dark, levels,
                                 anchored=cal.look_anchored).reshape(32, -1)
        idx = {ch: [i for i, c in enumerate(pieces) if c == ch] for ch in "bBwW"}
        update: dict[str, Any] = {}
        # The frame's part in the looks of the squares along it, from this photo's empty
        # squares (see Calibration.edge_look): the looks learned from here on are without it
        # (the kings' square by square, the men's by their squares' mean of it; learned from
        # the start photo, they still held it).
        edge = _edge_looks(looks, pieces, len(levels))
        old_edge = (np.array(cal.edge_look, dtype=np.float64).reshape(4, -1) if cal.edge_look
                    else np.zeros_like(edge))
        update["edge_look"] = tuple(float(x) for x in edge.ravel())
        for key, men in (("black_man_look", range(12)), ("white_man_look", range(20, 32))):
            shift = _SQUARE_EDGES[list(men)].mean(axis=0) @ (edge - old_edge)
            update[key] = tuple(float(x) for x in np.clip(
                np.array(getattr(cal, key)) - shift, 0, 10))
            cal = cal.model_copy(update={key: update[key]})
        residuals = []
        for ch, key in (("B", "black_king_look"), ("W", "white_king_look")):
            vals = looks[idx[ch]] - _SQUARE_EDGES[idx[ch]] @ edge
            update[key] = tuple(float(np.clip(x, 0, 10)) for x in vals.mean(axis=0))
            residuals.append(vals - vals.mean(axis=0))
        king_spread = np.sqrt((np.concatenate(residuals) ** 2).mean(axis=0))
        old_spread = (np.array(cal.look_spread) if len(cal.look_spread) == n_look
                      else king_spread)
        update["look_spread"] = tuple(float(x) for x in np.sqrt((old_spread ** 2
                                                                  + king_spread ** 2) / 2))
        if len(cal.look_resolution) == 16:  # the men's are known: the kings' from this photo
            res = square_resolution(homography)
            old_res = cal.look_resolution
            update["look_resolution"] = (tuple(old_res[0:4]) + tuple(_res_range(res, idx["B"]))
                                         + tuple(old_res[8:12]) + tuple(_res_range(res, idx["W"])))
        new = cal.model_copy(update=update)
        # Separation at the blur frames are read at (the first).
        spread = np.maximum(np.array(update["look_spread"][:LOOK_SIZE], dtype=np.float32),
                            _LOOK_SPREAD_MIN)
        for side, man_key, king_key in (("black", "black_man_look", "black_king_look"),
                                        ("white", "white_man_look", "white_king_look")):
            sep = float(np.linalg.norm((np.array(update[king_key][:LOOK_SIZE]) - np.array(
                getattr(cal, man_key)[:LOOK_SIZE])) / spread))
            if sep < _LOOK_CAL_SEP:
                raise CalibrationError(
                    f"{side} kings look too much like {side} men in this photo (separation "
                    f"{sep:.1f} spreads, need {_LOOK_CAL_SEP:.0f}): use kings with a mark or "
                    "a crown in a contrasting colour, or a sharper, better lit photo")
        # Every man and king of the photo must now read back right and confidently, or the
        # looks do not separate (a king style the rings cannot tell from a man).
        check, conf, _ = _classify(feats, _Refs.from_calibration(new, mono=mono))
        bad = [i + 1 for i, (want, have) in enumerate(zip(pieces, check, strict=True))
               if want != "." and (want != have or conf[i] < self.config.confidence_threshold)]
        if bad:
            raise CalibrationError(
                "kings and men do not look different enough in this photo to tell apart "
                f"(squares {', '.join(map(str, bad))} are not read back confidently); use "
                "kings with a mark or a crown, or a sharper, better lit photo")
        return Calibration.model_validate(new.model_dump())


def _edge_looks(looks: np.ndarray, pieces: str, levels: int) -> np.ndarray:
    """(4, levels * LOOK_SIZE) ``Calibration.edge_look`` from a photo's looks (32, levels *
    LOOK_SIZE) and its position: per edge the mean look of its empty squares (not in a
    corner) less the mean of the empty squares off every edge; 0 for an edge without such a
    square, or when fewer than two inner squares are empty. Only :data:`_EDGE_PART`."""
    empty = np.array([c == "." for c in pieces])
    on_edges = _SQUARE_EDGES.sum(axis=1)
    inside = empty & (on_edges == 0)
    out = np.zeros((4, looks.shape[1]))
    if inside.sum() < 2:
        return out
    base = looks[inside].mean(axis=0)
    part = np.tile(_EDGE_PART, levels)
    for e in range(4):
        sel = empty & (on_edges == 1) & (_SQUARE_EDGES[:, e] > 0)
        if sel.any():
            out[e] = (looks[sel].mean(axis=0) - base) * part
    return out


def _looks_at_levels(top: np.ndarray, dark_ref: np.ndarray,
                     levels: tuple[float, ...], *, anchored: bool = False) -> np.ndarray:
    """(32, levels, LOOK_SIZE) learned looks (:func:`_looks`) of a calibration photo's top
    view at each blur of ``levels``."""
    return np.stack([_looks(top, blur, dark_ref, anchored=anchored) for blur in levels], axis=1)


def _local_brightness(corner: np.ndarray, dark: np.ndarray) -> np.ndarray:
    """Per square light level of the bare board at its corners, relative to ``dark`` (the dark
    square's ratio colour): a shadow or a lamp's hot spot, after the light-square fit."""
    s = (corner @ dark) / float(dark @ dark)
    level: np.ndarray = np.clip(s, 0.05, None)
    return level


def _contrast_channel(cal: Calibration) -> int:
    """Channel (0-2, or -1 for luminance) where light squares outshine every other colour most."""
    light = np.array(cal.light_square)
    others = np.array([cal.dark_square, cal.black_piece, cal.white_piece, cal.king_mark])
    weights = [np.eye(3)[i] for i in range(3)] + [_LUMA.astype(np.float64)]
    contrast = [float((w @ light - (others @ w).max()) / max(w @ light, 1.0)) for w in weights]
    best = int(np.argmax(contrast))
    return -1 if best == 3 else best


def _grid_pitch(corners: np.ndarray) -> float:
    """Smallest distance between neighbouring corners of a 7x7 grid, in pixels."""
    g = corners.reshape(7, 7, 2)
    d = min(float(np.linalg.norm(g[:, 1:] - g[:, :-1], axis=2).min()),
            float(np.linalg.norm(g[1:] - g[:-1], axis=2).min()))
    return d


def _orientation(homography: np.ndarray) -> float:
    """Sign of the board->image map's Jacobian at the board centre (>0: seen from above)."""
    p = cv2.perspectiveTransform(np.array([[[4.0, 4.0], [5.0, 4.0], [4.0, 5.0]]]), homography)[0]
    a, b = p[1] - p[0], p[2] - p[0]
    return float(a[0] * b[1] - a[1] * b[0])


def _edge_score(homography: np.ndarray, edge: Edge) -> float:
    """How far towards ``edge`` of the image Black's home row lies (bigger: closer)."""
    p = cv2.perspectiveTransform(np.array([[[4.0, 0.5], [4.0, 7.5]]]), homography)[0]
    d = p[0] - p[1]  # from White's home row towards Black's
    return float({"top": -d[1], "bottom": d[1], "left": -d[0], "right": d[0]}[edge])


def _rgb(values: np.ndarray) -> tuple[float, float, float]:
    """Three channel values as floats."""
    r, g, b = (float(x) for x in values)
    return r, g, b
