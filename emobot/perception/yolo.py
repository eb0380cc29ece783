"""An optional YOLOv8 piece detector, for a lab that trained one (ultralytics ONNX export).

Format facts of an ultralytics YOLOv8 detection export:

* input ``[1, 3, S, S]`` float32, RGB, scaled to [0, 1], the image *letterboxed* to S x S
  (aspect kept, centred, padded with grey 114);
* output ``[1, 4 + nc, N]`` (N = 8400 for S = 640): per anchor ``cx, cy, w, h`` in letterboxed
  pixels, then ``nc`` class scores that are already sigmoided; there is no objectness score;
* post-processing: keep anchors whose best class score exceeds the threshold, then class-aware
  NMS (a box suppresses another of the *same* class when their IoU exceeds 0.7).

Box centres are mapped to squares through the board homography found from the markers, so the
detector only has to find pieces, not the board.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from emobot.checkers.squares import cell_square
from emobot.errors import UserInputError

PAD_VALUE = 114
#: class offset for class-aware NMS (ultralytics' max_wh): boxes of different classes never overlap
_MAX_WH = 7680.0


class ModelError(UserInputError):
    """The detector model is missing, unreadable, or not in the expected export format."""


@dataclass(frozen=True)
class Detection:
    """One detected piece, in original image pixels."""

    x1: float
    y1: float
    x2: float
    y2: float
    score: float
    class_id: int

    @property
    def centre(self) -> tuple[float, float]:
        return ((self.x1 + self.x2) / 2, (self.y1 + self.y2) / 2)


@dataclass(frozen=True)
class Letterbox:
    """How an image was fitted into the square network input."""

    gain: float
    pad_x: int
    pad_y: int


def letterbox(image: np.ndarray, size: int = 640, pad_value: int = PAD_VALUE,
              ) -> tuple[np.ndarray, Letterbox]:
    """Resize keeping the aspect ratio, pad to ``size`` x ``size`` (centred, as ultralytics)."""
    h, w = image.shape[:2]
    gain = min(size / h, size / w)
    new_w, new_h = round(w * gain), round(h * gain)
    dw, dh = (size - new_w) / 2, (size - new_h) / 2
    if (new_w, new_h) != (w, h):
        image = cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
    # ultralytics rounds the two sides apart by +-0.1 so an odd padding goes to bottom/right.
    top, bottom = round(dh - 0.1), round(dh + 0.1)
    left, right = round(dw - 0.1), round(dw + 0.1)
    padded = cv2.copyMakeBorder(image, top, bottom, left, right, cv2.BORDER_CONSTANT,
                                value=(pad_value,) * 3)
    return padded, Letterbox(gain, left, top)


def preprocess(bgr: np.ndarray, size: int = 640) -> tuple[np.ndarray, Letterbox]:
    """The network input ``[1, 3, size, size]`` float32 RGB in [0, 1] and its letterbox."""
    padded, box = letterbox(bgr, size)
    rgb = cv2.cvtColor(padded, cv2.COLOR_BGR2RGB)
    tensor = np.ascontiguousarray(rgb.transpose(2, 0, 1)[None], dtype=np.float32) / 255.0
    return tensor, box


def nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Indices kept by greedy non-maximum suppression (xyxy boxes), best score first.

    A box is suppressed when its IoU with a kept, higher-scoring box is *above* the threshold.
    """
    order = np.argsort(-scores, kind="stable")
    widths = np.clip(boxes[:, 2] - boxes[:, 0], 0, None)
    areas = widths * np.clip(boxes[:, 3] - boxes[:, 1], 0, None)
    keep: list[int] = []
    while order.size:
        i = int(order[0])
        keep.append(i)
        rest = order[1:]
        xx1 = np.maximum(boxes[i, 0], boxes[rest, 0])
        yy1 = np.maximum(boxes[i, 1], boxes[rest, 1])
        xx2 = np.minimum(boxes[i, 2], boxes[rest, 2])
        yy2 = np.minimum(boxes[i, 3], boxes[rest, 3])
        inter = np.clip(xx2 - xx1, 0, None) * np.clip(yy2 - yy1, 0, None)
        iou = inter / np.maximum(areas[i] + areas[rest] - inter, 1e-9)
        order = rest[iou <= iou_threshold]
    return np.array(keep, dtype=np.int64)


def decode(output: np.ndarray, box: Letterbox, image_shape: tuple[int, ...], *,
           score_threshold: float = 0.25, iou_threshold: float = 0.7,
           max_detections: int = 300) -> list[Detection]:
    """Detections (original image pixels) from a raw ``[1, 4 + nc, N]`` YOLOv8 output.

    Raises:
        ModelError: the output does not have the YOLOv8 detection layout.
    """
    if output.ndim != 3 or output.shape[0] != 1 or output.shape[1] < 5:
        raise ModelError(
            f"expected a YOLOv8 output of shape [1, 4+nc, N], got {list(output.shape)}")
    pred = output[0].T.astype(np.float32)  # (N, 4 + nc)
    scores_all = pred[:, 4:]
    class_id = scores_all.argmax(axis=1)
    score = scores_all[np.arange(len(pred)), class_id]
    mask = score > score_threshold
    if not mask.any():
        return []
    cxcywh, score, class_id = pred[mask, :4], score[mask], class_id[mask]
    xyxy = np.empty_like(cxcywh)
    xyxy[:, 0] = cxcywh[:, 0] - cxcywh[:, 2] / 2
    xyxy[:, 1] = cxcywh[:, 1] - cxcywh[:, 3] / 2
    xyxy[:, 2] = cxcywh[:, 0] + cxcywh[:, 2] / 2
    xyxy[:, 3] = cxcywh[:, 1] + cxcywh[:, 3] / 2
    # Class-aware NMS in one pass: shifting each class to its own far-away region means boxes
    # of different classes never overlap.
    keep = nms(xyxy + class_id[:, None] * _MAX_WH, score, iou_threshold)[:max_detections]
    h, w = image_shape[:2]
    out: list[Detection] = []
    for i in keep:
        x1, y1, x2, y2 = xyxy[i]
        x1, x2 = ((np.array([x1, x2]) - box.pad_x) / box.gain).clip(0, w)
        y1, y2 = ((np.array([y1, y2]) - box.pad_y) / box.gain).clip(0, h)
        out.append(Detection(float(x1), float(y1), float(x2), float(y2), float(score[i]),
                             int(class_id[i])))
    return out


class YoloDetector:
    """onnxruntime session of a YOLOv8 export (one intra-op thread, CPU)."""

    def __init__(self, model_path: str | Path, *, input_size: int = 640,
                 score_threshold: float = 0.25, iou_threshold: float = 0.7) -> None:
        import onnxruntime as ort

        path = Path(model_path)
        if not path.is_file():
            raise ModelError(f"YOLO model not found: {path} (set yolo_model to an ONNX export)")
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        options.log_severity_level = 3
        try:
            self._session = ort.InferenceSession(str(path), options,
                                                 providers=["CPUExecutionProvider"])
        except Exception as err:  # onnxruntime raises its own exception types
            raise ModelError(f"cannot load YOLO model {path}: {err}") from None
        inputs = self._session.get_inputs()
        outputs = self._session.get_outputs()
        if len(inputs) != 1 or len(inputs[0].shape) != 4:
            raise ModelError(f"{path}: expected one image input [1, 3, S, S]")
        shape = outputs[0].shape
        if len(shape) != 3 or (isinstance(shape[1], int) and shape[1] < 5):
            raise ModelError(f"{path}: expected a YOLOv8 output [1, 4+nc, N], got {shape}")
        declared = inputs[0].shape[2]
        self.input_size = declared if isinstance(declared, int) else input_size
        self._input = inputs[0].name
        self.score_threshold = score_threshold
        self.iou_threshold = iou_threshold
        self.num_classes: int | None = shape[1] - 4 if isinstance(shape[1], int) else None

    def detect(self, bgr: np.ndarray, *, score_threshold: float | None = None) -> list[Detection]:
        """Pieces in one BGR image (original pixel coordinates)."""
        tensor, box = preprocess(bgr, self.input_size)
        (output, *_) = self._session.run(None, {self._input: tensor})
        thr = self.score_threshold if score_threshold is None else score_threshold
        return decode(np.asarray(output), box, bgr.shape, score_threshold=thr,
                      iou_threshold=self.iou_threshold)

    def read_squares(self, bgr: np.ndarray, homography: np.ndarray, *,
                     classes: tuple[str, ...], score_threshold: float,
                     ) -> tuple[str, np.ndarray]:
        """:class:`emobot.perception.board.PieceDetector`: detect, then map to squares.

        Weak candidates down to 0.05 are kept as doubt about "empty" (see
        :func:`detections_to_squares`).
        """
        dets = self.detect(bgr, score_threshold=min(0.05, score_threshold))
        return detections_to_squares(dets, homography, classes, score_threshold=score_threshold)


def detections_to_squares(detections: list[Detection], homography: np.ndarray,
                          classes: tuple[str, ...], *, score_threshold: float = 0.0,
                          ) -> tuple[str, np.ndarray]:
    """The ``pieces`` string and per-square confidence from detections.

    Each detection's box centre goes through the inverse of ``homography`` (board -> image)
    into the board frame. A centre on a dark square with a score of at least
    ``score_threshold`` and a class that maps to a piece puts that piece there (the best score
    wins a square); its confidence is that score. An empty square's confidence is 1 minus the
    best score of any other detection that landed on it (a weak candidate, or a class mapped to
    no piece), so doubt is never thrown away. Centres off the board or on light squares are
    ignored.
    """
    pieces = ["."] * 32
    conf = np.ones(32, dtype=np.float64)
    if not detections:
        return "".join(pieces), conf
    inv = np.linalg.inv(homography)
    centres = np.array([[d.centre for d in detections]], dtype=np.float64)
    board_pts = cv2.perspectiveTransform(centres, inv)[0]
    best = np.zeros(32, dtype=np.float64)
    doubt = np.zeros(32, dtype=np.float64)
    for det, (x, y) in zip(detections, board_pts, strict=True):
        square = cell_square(int(np.floor(y)), int(np.floor(x)))
        if square is None:
            continue
        i = square - 1
        ch = classes[det.class_id] if det.class_id < len(classes) else ""
        if ch and det.score >= score_threshold:
            if det.score > best[i]:
                best[i] = det.score
                pieces[i] = ch
        else:
            doubt[i] = max(doubt[i], det.score)
    occupied = best > 0
    conf[occupied] = best[occupied]
    conf[~occupied] = 1.0 - doubt[~occupied]
    return "".join(pieces), conf


def describe(detections: list[Detection]) -> list[dict[str, Any]]:
    """JSON-friendly list of detections."""
    return [{"box": [round(d.x1, 1), round(d.y1, 1), round(d.x2, 1), round(d.y2, 1)],
             "score": round(d.score, 4), "class_id": d.class_id} for d in detections]
