"""The robot's face: a 1024x600 bgr8 image of an angry, happy or neutral face with a message.

Shared by the real Baxter driver (published on ``/robot/xdisplay``) and the simulator's fake
Baxter, so both show the same pixels. Rendering is pure OpenCV drawing and deterministic: the
same face and message give the same bytes (for one OpenCV build).
"""

from __future__ import annotations

import functools
from typing import Final, get_args

import cv2
import numpy as np

from emobot.events import FaceLabel

WIDTH: Final = 1024
HEIGHT: Final = 600
FACES: Final[tuple[str, ...]] = get_args(FaceLabel)

# Background and feature colours per face (BGR). Colour carries the expression at a glance
# from across the table; the features carry it for colour-blind subjects.
_BACKGROUND = {"angry": (60, 60, 200), "happy": (80, 200, 250), "neutral": (200, 190, 180)}
_INK = (40, 40, 40)
_WHITE = (255, 255, 255)
_MESSAGE_BAND = 150  # pixels at the bottom reserved for the message
_MAX_LINES = 2


def _wrap(message: str, font: int, scale: float, thickness: int, max_width: int) -> list[str]:
    """Greedy word wrap to at most ``_MAX_LINES`` lines; an overflow ends in an ellipsis."""
    words = message.split()
    lines: list[str] = []
    current = ""
    for word in words:
        trial = f"{current} {word}".strip()
        if cv2.getTextSize(trial, font, scale, thickness)[0][0] <= max_width or not current:
            current = trial
        else:
            lines.append(current)
            current = word
    if current:
        lines.append(current)
    if len(lines) > _MAX_LINES:
        lines = lines[:_MAX_LINES]
        lines[-1] += " ..."
    # A single word wider than the screen is cut character by character.
    out = []
    for line in lines:
        while len(line) > 1 and cv2.getTextSize(line, font, scale, thickness)[0][0] > max_width:
            line = line[:-4] + "..." if len(line) > 4 else line[:-1]
        out.append(line)
    return out


@functools.lru_cache(maxsize=16)
def _render(face: str, message: str) -> np.ndarray:
    img = np.empty((HEIGHT, WIDTH, 3), np.uint8)
    img[:] = _BACKGROUND[face]
    cx, eye_y = WIDTH // 2, 190
    aa = cv2.LINE_AA
    for side in (-1, 1):
        ex = cx + side * 190
        cv2.ellipse(img, (ex, eye_y), (80, 62), 0, 0, 360, _WHITE, -1, aa)
        cv2.ellipse(img, (ex, eye_y), (80, 62), 0, 0, 360, _INK, 6, aa)
        pupil_dy = 8 if face == "angry" else 0
        cv2.circle(img, (ex + side * -10, eye_y + pupil_dy), 28, _INK, -1, aa)
        # Eyebrows: slanted down toward the nose (angry), raised arcs (happy), flat (neutral).
        if face == "angry":
            inner, outer = (ex - side * 85, eye_y - 70), (ex + side * 85, eye_y - 120)
            cv2.line(img, inner, outer, _INK, 18, aa)
        elif face == "happy":
            cv2.ellipse(img, (ex, eye_y - 85), (85, 35), 0, 200, 340, _INK, 14, aa)
        else:
            cv2.line(img, (ex - 80, eye_y - 100), (ex + 80, eye_y - 100), _INK, 14, aa)
    mouth_y = 385
    if face == "happy":
        cv2.ellipse(img, (cx, mouth_y - 40), (170, 70), 0, 10, 170, _INK, 16, aa)
    elif face == "angry":
        cv2.ellipse(img, (cx, mouth_y + 40), (150, 55), 0, 195, 345, _INK, 16, aa)
    else:
        cv2.line(img, (cx - 140, mouth_y), (cx + 140, mouth_y), _INK, 16, aa)
    if message:
        font, scale, thickness = cv2.FONT_HERSHEY_SIMPLEX, 1.4, 3
        lines = _wrap(message, font, scale, thickness, WIDTH - 80)
        line_h = cv2.getTextSize("Ag", font, scale, thickness)[0][1] + 22
        top = HEIGHT - _MESSAGE_BAND + (_MESSAGE_BAND - line_h * len(lines)) // 2 + line_h - 12
        for i, line in enumerate(lines):
            w = cv2.getTextSize(line, font, scale, thickness)[0][0]
            cv2.putText(
                img, line, ((WIDTH - w) // 2, top + i * line_h), font, scale, _INK, thickness, aa
            )
    img.setflags(write=False)
    return img


def render_face(face: FaceLabel, message: str = "") -> np.ndarray:
    """The display image for ``face`` with ``message`` (wrapped to two lines) beneath it.

    Returns:
        A new, writable ``HEIGHTxWIDTHx3`` uint8 array in BGR order (``bgr8``).

    Raises:
        ValueError: ``face`` is not one of ``angry``, ``happy``, ``neutral``.
    """
    if face not in _BACKGROUND:
        raise ValueError(f"unknown face {face!r}; expected one of {', '.join(FACES)}")
    return _render(face, " ".join(message.split())).copy()
