"""The board-state interpreter on a real bus: stability, occlusion, bad frames, conformance."""

from __future__ import annotations

import numpy as np
import pytest

from emobot.errors import PluginError
from emobot.events import BoardObserved, Frame
from emobot.perception.board import START_PIECES
from emobot.perception.board_render import render_board
from emobot.plugin import Context, load
from emobot.testing import EventProbe, make_context
from emobot.testing.conformance import check_component
from plugins.board_state.handler import BoardState, BoardStateConfig

AFTER_11_15 = START_PIECES[:10] + "." + START_PIECES[11:14] + "b" + START_PIECES[15:]


def _frame(ctx: Context, seq: int, image: np.ndarray | None, camera: str = "arm") -> Frame:
    h, w = image.shape[:2] if isinstance(image, np.ndarray) and image.ndim >= 2 else (0, 0)
    return ctx.make(Frame, camera=camera, seq=seq, width=w, height=h, image=image)


@pytest.fixture(scope="module")
def frames() -> dict[str, list[np.ndarray]]:
    """Rendered frames (each with its own pose, light and noise) of a few situations."""
    rng = np.random.default_rng(404)
    return {
        "start": [render_board(START_PIECES, rng=rng) for _ in range(4)],
        "moved": [render_board(AFTER_11_15, rng=rng) for _ in range(3)],
        "hand": [render_board(START_PIECES, rng=rng, occluder="hand") for _ in range(3)]
        + [render_board(AFTER_11_15, rng=rng, occluder="hand") for _ in range(3)],
    }


def _component(ctx: Context, **cfg: object) -> BoardState:
    return BoardState(BoardStateConfig.model_validate(cfg), ctx)


def test_entry_point_resolves_to_the_handler():
    assert load("emobot.handlers", "board_state") is BoardState


async def test_conformance(frames):
    """Starts, stops on cancel, emits only BoardObserved; default config round-trips."""
    probe = await check_component(
        BoardState, {"stable_frames": 2},
        feed=[lambda c, i=i: _frame(c, i, frames["start"][i]) for i in range(2)],
    )
    out = probe.of(BoardObserved)
    assert len(out) == 1 and out[0].pieces == START_PIECES and out[0].method == "aruco"


async def test_emits_once_per_stable_change(frames):
    """Three identical confident readings -> one BoardObserved; unchanged -> nothing more;
    a new position -> one more after three frames."""
    ctx = make_context("board_state")
    probe = EventProbe(ctx.bus, BoardObserved)
    comp = _component(ctx)
    seq = 0
    for img in frames["start"][:2]:
        await comp.handle(_frame(ctx, seq, img))
        seq += 1
    assert probe.of(BoardObserved) == []  # only two so far
    await comp.handle(_frame(ctx, seq, frames["start"][2]))
    seq += 1
    first = probe.of(BoardObserved)
    assert len(first) == 1 and first[0].pieces == START_PIECES
    assert first[0].cause_id is not None and len(first[0].confidence) == 32
    assert min(first[0].confidence) >= 0.5

    await comp.handle(_frame(ctx, seq, frames["start"][3]))  # unchanged: nothing new
    seq += 1
    assert len(probe.of(BoardObserved)) == 1
    for img in frames["moved"]:
        await comp.handle(_frame(ctx, seq, img))
        seq += 1
    out = probe.of(BoardObserved)
    assert [e.pieces for e in out] == [START_PIECES, AFTER_11_15]


async def test_a_hand_over_the_board_yields_no_observation(frames):
    """Occluded frames never produce BoardObserved, and they break a stable run."""
    ctx = make_context("board_state")
    probe = EventProbe(ctx.bus, BoardObserved)
    comp = _component(ctx)
    for i, img in enumerate(frames["hand"]):
        await comp.handle(_frame(ctx, i, img))
    assert probe.of(BoardObserved) == []
    assert comp.frames_unconfident == len(frames["hand"])

    # start, start, hand, start: the hand resets the count, so nothing yet.
    imgs = [frames["start"][0], frames["start"][1], frames["hand"][0], frames["start"][2]]
    for i, img in enumerate(imgs):
        await comp.handle(_frame(ctx, 100 + i, img))
    assert probe.of(BoardObserved) == []
    await comp.handle(_frame(ctx, 200, frames["start"][3]))
    await comp.handle(_frame(ctx, 201, frames["start"][0]))
    assert [e.pieces for e in probe.of(BoardObserved)] == [START_PIECES]


async def test_other_cameras_and_bad_frames_are_ignored(frames):
    ctx = make_context("board_state")
    probe = EventProbe(ctx.bus, BoardObserved)
    comp = _component(ctx, stable_frames=1)
    await comp.handle(_frame(ctx, 0, frames["start"][0], camera="head"))
    await comp.handle(_frame(ctx, 1, None))
    await comp.handle(_frame(ctx, 2, np.zeros((480, 640, 3), np.float32)))
    await comp.handle(_frame(ctx, 3, np.zeros((0, 0, 3), np.uint8)))
    await comp.handle(_frame(ctx, 4, np.full((480, 640), 128, np.uint8)))  # grey, no board
    assert probe.of(BoardObserved) == []
    await comp.handle(_frame(ctx, 5, frames["start"][0]))
    assert len(probe.of(BoardObserved)) == 1


async def test_on_the_virtual_clock_reads_inline(frames):
    """Virtual time: reading runs inline (deterministic) and stamps the clock's time."""
    from emobot.clock import VirtualClock

    ctx = make_context("board_state", clock=VirtualClock(start_ns=5_000))
    probe = EventProbe(ctx.bus, BoardObserved)
    comp = _component(ctx, stable_frames=2)
    for i in range(2):
        await comp.handle(_frame(ctx, i, frames["moved"][i]))
    (event,) = probe.of(BoardObserved)
    assert event.pieces == AFTER_11_15 and event.t_ns == 5_000


async def test_configured_camera_name(frames):
    ctx = make_context("board_state")
    probe = EventProbe(ctx.bus, BoardObserved)
    comp = _component(ctx, camera="overhead", stable_frames=1)
    await comp.handle(_frame(ctx, 0, frames["start"][0]))
    assert probe.of(BoardObserved) == []
    await comp.handle(_frame(ctx, 1, frames["start"][0], camera="overhead"))
    assert len(probe.of(BoardObserved)) == 1


def test_yolo_without_a_model_file_is_a_plugin_error(tmp_path):
    ctx = make_context("board_state")
    with pytest.raises(PluginError, match="not found"):
        _component(ctx, method="yolo", yolo_model=str(tmp_path / "missing.onnx"))


def test_config_is_validated():
    from pydantic import ValidationError

    with pytest.raises(ValidationError):
        BoardStateConfig.model_validate({"stable_frames": 0})
    with pytest.raises(ValidationError):
        BoardStateConfig.model_validate({"no_such_key": 1})
    cfg = BoardStateConfig.model_validate({"calibration": {"dark_square": [1, 2, 3]}})
    assert cfg.reader_config().calibration.dark_square == (1.0, 2.0, 3.0)


async def test_a_byte_identical_frame_gets_the_cached_reading(frames):
    """A frame with the same bytes as one read before is answered from the cache, with the
    very reading the reader gave; a frame one grey level off at one pixel is read afresh."""
    ctx = make_context("board_state")
    probe = EventProbe(ctx.bus, BoardObserved)
    comp = _component(ctx)
    calls: list[np.ndarray] = []
    real_read = comp._reader.read

    def read(image: np.ndarray):  # counts the reader's calls, reads for real
        calls.append(image)
        return real_read(image)

    comp._reader.read = read  # type: ignore[method-assign]
    image = frames["start"][0]
    for seq in range(3):
        await comp.handle(_frame(ctx, seq, image.copy()))  # new objects, same bytes
    assert len(calls) == 1 and comp.frames_cached == 2 and comp.frames_read == 3
    assert [e.pieces for e in probe.of(BoardObserved)] == [START_PIECES]  # still 3 readings
    nudged = image.copy()
    nudged[0, 0, 0] ^= 1
    await comp.handle(_frame(ctx, 3, nudged))
    assert len(calls) == 2 and comp.frames_cached == 2
    # off the key's sample of every 8th pixel: the same key, caught by comparing the bytes
    hidden = image.copy()
    hidden[3, 5, 2] ^= 1
    from plugins.board_state.handler import _same_bytes, frame_key

    assert frame_key(hidden) == frame_key(image)
    await comp.handle(_frame(ctx, 4, hidden))
    assert len(calls) == 3 and comp.frames_cached == 2
    # the word-wise compare and the element-wise one (a non-contiguous view) agree
    assert _same_bytes(image, image.copy()) and not _same_bytes(image, hidden)
    assert _same_bytes(image[:, ::2], hidden[:, ::2])  # column 5 is not in these views
    assert not _same_bytes(image[:, 1::2], hidden[:, 1::2])
    assert not _same_bytes(image, image[:, :-1])
    off = _component(make_context("board_state"), read_cache=0)
    off._reader.read = read  # type: ignore[method-assign]
    for seq in range(2):
        await off.handle(_frame(off.ctx, seq, image))
    assert len(calls) == 5 and off.frames_cached == 0
