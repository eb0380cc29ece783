"""The facial-emotion interpreter on the bus: real frames, real model, sim mode statistics."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from emobot.bus import Bus
from emobot.errors import EmobotError
from emobot.events import FaceEmotion, Fault, Frame
from emobot.perception import facemodel
from emobot.plugin import Context, load
from emobot.testing import EventProbe, make_context
from emobot.testing.conformance import check_component
from plugins.facial_emotion.handler import DEFAULT_CONFUSION, FacialEmotion, FacialEmotionConfig


@pytest.fixture(scope="module")
def face_model_path() -> Path:
    """The cached mini-Xception (``emobot models fetch``; fetched here if absent)."""
    try:
        return facemodel.ensure_model()
    except EmobotError as err:
        pytest.fail(f"the face model is not cached and fetching it failed: {err}")


@pytest.fixture(scope="module")
def astronaut_frame() -> np.ndarray:
    import cv2
    from skimage import data

    frame = np.full((480, 640, 3), 90, np.uint8)
    frame[40:440, 120:520] = cv2.resize(cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR),
                                        (400, 400), interpolation=cv2.INTER_AREA)
    return frame


def _frame(ctx: Context, seq: int, image: np.ndarray | None, *, camera: str = "head",
           sim: str | None = None) -> Frame:
    h, w = (image.shape[:2] if image is not None and image.ndim >= 2 else (0, 0))
    return ctx.make(Frame, camera=camera, seq=seq, width=w, height=h, image=image,
                    sim_expression=sim)


def test_entry_point_resolves_to_the_handler():
    assert load("emobot.handlers", "facial_emotion") is FacialEmotion


async def test_conformance_and_happy_astronaut(face_model_path, astronaut_frame):
    """Head frames give FaceEmotion (happy, with box); arm frames are ignored."""
    probe = await check_component(
        FacialEmotion, {"model_path": str(face_model_path)},
        feed=[lambda c: _frame(c, 0, astronaut_frame),
              lambda c: _frame(c, 1, astronaut_frame, camera="arm"),
              lambda c: _frame(c, 2, astronaut_frame)],
    )
    out = probe.of(FaceEmotion)
    assert [e.frame_seq for e in out] == [0, 2]
    assert all(e.label == "happy" and e.box is not None for e in out)
    assert out[0].probs is not None and sum(out[0].probs) == pytest.approx(1.0)
    assert out[0].cause_id is not None and out[0].camera == "head"
    assert probe.of(Fault) == []


async def test_sim_mode_conformance_needs_no_model(tmp_path, monkeypatch):
    monkeypatch.setenv("EMOBOT_MODEL_DIR", str(tmp_path))  # nothing cached there
    probe = await check_component(
        FacialEmotion, {"mode": "sim"},
        feed=[lambda c, i=i: _frame(c, i, None, sim="happy") for i in range(5)],
    )
    assert [e.frame_seq for e in probe.of(FaceEmotion)] == [0, 1, 2, 3, 4]
    assert probe.of(Fault) == []


async def test_bad_frames_are_no_face_not_a_crash(face_model_path):
    """Empty, float and wrongly shaped frames give label None; the handler keeps working."""
    ctx = make_context("face", bus=Bus())
    probe = EventProbe(ctx.bus)
    comp = FacialEmotion(FacialEmotionConfig(model_path=face_model_path), ctx)
    bad = [None, np.zeros((0, 0, 3), np.uint8), np.zeros((64, 64, 3), np.float32),
           np.zeros((64, 64, 5), np.uint8), np.zeros((480, 640), np.uint8)]
    for i, image in enumerate(bad):
        await comp.handle(_frame(ctx, i, image))
    out = probe.of(FaceEmotion)
    assert [e.label for e in out] == [None] * len(bad)
    assert all(e.probs is None and e.box is None for e in out)


async def test_missing_model_is_one_fault_and_frames_are_ignored(tmp_path, astronaut_frame):
    ctx = make_context("face", bus=Bus())
    probe = EventProbe(ctx.bus)
    comp = FacialEmotion(FacialEmotionConfig(model_path=tmp_path / "absent.onnx"), ctx)
    for i in range(3):
        await comp.handle(_frame(ctx, i, astronaut_frame))
    faults = probe.of(Fault)
    assert len(faults) == 1
    assert faults[0].code == "face_model_unavailable" and "absent.onnx" in faults[0].message
    assert probe.of(FaceEmotion) == []


async def test_corrupt_model_is_a_fault(tmp_path, astronaut_frame):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"garbage")
    ctx = make_context("face", bus=Bus())
    probe = EventProbe(ctx.bus)
    comp = FacialEmotion(FacialEmotionConfig(model_path=bad), ctx)
    await comp.handle(_frame(ctx, 0, astronaut_frame))
    assert [f.code for f in probe.of(Fault)] == ["face_model_unavailable"]


async def _sim_labels(seed: int, truth: str, n: int, **cfg) -> list[FaceEmotion]:
    ctx = make_context("face", bus=Bus(), seed=seed)
    probe = EventProbe(ctx.bus)
    comp = FacialEmotion(FacialEmotionConfig(mode="sim", **cfg), ctx)
    for i in range(n):
        await comp.handle(_frame(ctx, i, None, sim=truth))
    return probe.of(FaceEmotion)


@pytest.mark.parametrize("truth", ["angry", "happy", "neutral"])
async def test_sim_mode_follows_the_confusion_matrix(truth):
    """Reported labels are distributed as the matrix row; no-face at the configured rate."""
    n = 4000
    out = await _sim_labels(7, truth, n, no_face_rate=0.1)
    labels = [e.label for e in out]
    assert len(labels) == n
    assert labels.count(None) / n == pytest.approx(0.1, abs=0.02)
    faces = [lab for lab in labels if lab is not None]
    row = DEFAULT_CONFUSION[("angry", "happy", "neutral").index(truth)]
    for name, p in zip(("angry", "happy", "neutral"), row, strict=True):
        assert faces.count(name) / len(faces) == pytest.approx(p, abs=0.03)
    for e in out:
        if e.label is not None:
            assert e.probs is not None and sum(e.probs) == pytest.approx(1.0)
            assert ("angry", "happy", "neutral")[int(np.argmax(e.probs))] == e.label


async def test_sim_mode_is_reproducible_for_a_seed():
    a = [e.label for e in await _sim_labels(3, "neutral", 200)]
    b = [e.label for e in await _sim_labels(3, "neutral", 200)]
    c = [e.label for e in await _sim_labels(4, "neutral", 200)]
    assert a == b and a != c


async def test_sim_mode_with_identity_matrix_reports_the_truth():
    eye = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    out = await _sim_labels(0, "angry", 100, confusion=eye, no_face_rate=0.0)
    assert {e.label for e in out} == {"angry"}


@pytest.mark.parametrize(("confusion", "match"), [
    ([[0.5, 0.5, 0.1], [0, 1, 0], [0, 0, 1]], "sums to"),
    ([[1.2, -0.2, 0], [0, 1, 0], [0, 0, 1]], "negative"),
    ([[1, 0, 0], [0, 1, 0]], "confusion"),
    ([[1, 0], [0, 1], [0, 0]], "confusion"),
])
def test_confusion_matrix_is_validated(confusion, match):
    with pytest.raises(ValidationError, match=match):
        FacialEmotionConfig(confusion=confusion)


def test_config_rejects_unknown_keys_and_bad_ranges():
    with pytest.raises(ValidationError):
        FacialEmotionConfig(modle="sim")  # type: ignore[call-arg]
    with pytest.raises(ValidationError):
        FacialEmotionConfig(no_face_rate=1.5)
    with pytest.raises(ValidationError):
        FacialEmotionConfig(redetect_interval=0)


def test_frames_are_a_drop_oldest_sensor_stream():
    """Under load the interpreter skips to new frames instead of lagging (small queue)."""
    bus = Bus()
    sub = bus.subscribe(FacialEmotion.consumes, maxsize=FacialEmotion.queue_size,
                        overflow=FacialEmotion.overflow, name="face")
    ctx = make_context("cam", bus=bus)
    for i in range(10):
        bus.publish(_frame(ctx, i, None))
    assert FacialEmotion.queue_size <= 8
    assert sub.drops == 10 - FacialEmotion.queue_size


def test_sim_label_lookup_draws_what_generator_choice_draws():
    """The precomputed lookup of a uniform in a confusion row is Generator.choice(3, p=row)."""
    from plugins.facial_emotion.handler import _cdf

    rows = np.asarray(FacialEmotionConfig().confusion, dtype=np.float64)
    rows = np.vstack([rows, [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.2, 0.3, 0.5]]])
    for row in rows:
        cdf = _cdf(row)
        for seed in range(500):
            want = int(np.random.default_rng(seed).choice(3, p=row))
            got = int(cdf.searchsorted(np.random.default_rng(seed).random(), side="right"))
            assert got == want, (row, seed)


def test_sim_frame_draws_depend_on_the_frame_only():
    """A frame's draws are fixed by the seed words and its seq, whatever came before (a replay
    that skips frames draws the same), and frames, cameras and seeds get different draws."""
    from plugins.facial_emotion.handler import _FrameDraws

    a, b = _FrameDraws([7, 0xFACE, 1]), _FrameDraws([7, 0xFACE, 1])
    first = {seq: a.at(seq).random(6).tolist() for seq in range(50)}
    for seq in reversed(range(50)):
        assert b.at(seq).random(6).tolist() == first[seq]
    assert len({tuple(v) for v in first.values()}) == 50
    assert _FrameDraws([7, 0xFACE, 2]).at(3).random(6).tolist() != first[3]
    assert _FrameDraws([8, 0xFACE, 1]).at(3).random(6).tolist() != first[3]
    # a big seq, and draws beyond one Philox block (4 words), stay the frame's own
    assert a.at(2**63 + 5).random(20).tolist() == b.at(2**63 + 5).random(20).tolist()
    # uniform enough: the mean of many frames' first draws
    assert abs(np.mean([a.at(s).random() for s in range(4000)]) - 0.5) < 0.02
