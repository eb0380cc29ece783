"""The rendered face (emobot.display) as the Baxter display receives it."""

from __future__ import annotations

import numpy as np
import pytest

from emobot.display import HEIGHT, WIDTH, render_face


@pytest.mark.parametrize("face", ["angry", "happy", "neutral"])
def test_face_is_1024x600_bgr8_and_deterministic(face: str) -> None:
    """Same input, same bytes; the shape Baxter's xdisplay wants."""
    a, b = render_face(face, "Your move"), render_face(face, "Your move")  # type: ignore[arg-type]
    assert a.shape == (HEIGHT, WIDTH, 3) == (600, 1024, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b)
    assert a.flags.writeable
    a[:] = 0  # the caller owns a copy: scribbling on it leaves the cached face intact
    assert np.array_equal(render_face(face, "Your move"), b)


def test_faces_and_messages_differ_visibly() -> None:
    """Each expression and each message changes the pixels; the message sits in the bottom band."""
    faces = {f: render_face(f, "") for f in ("angry", "happy", "neutral")}  # type: ignore[misc]
    for x in faces:
        for y in faces:
            if x < y:
                assert np.mean(faces[x] != faces[y]) > 0.3  # background colours differ
    plain, text = render_face("happy", ""), render_face("happy", "Good game!")
    diff = np.any(plain != text, axis=2)
    rows = np.nonzero(diff.any(axis=1))[0]
    assert rows.size and rows.min() >= HEIGHT - 150
    # the mouth differs between happy and neutral in the face area, not only the colour
    grey = [
        np.abs(np.diff(f[300:460].astype(int), axis=0)).sum()
        for f in (faces["happy"], faces["neutral"])
    ]
    assert grey[0] != grey[1]


def test_long_messages_are_wrapped_not_overflowing() -> None:
    """A message longer than two lines is cut with an ellipsis and stays on screen."""
    img = render_face("neutral", "word " * 80)
    band = np.any(img[HEIGHT - 150 :] != img[HEIGHT - 150, 0], axis=2)
    cols = np.nonzero(band.any(axis=0))[0]
    assert cols.min() > 0 and cols.max() < WIDTH - 1


def test_unknown_face_is_refused() -> None:
    """A typo names the valid faces."""
    with pytest.raises(ValueError, match="angry, happy, neutral"):
        render_face("sad", "")  # type: ignore[arg-type]
