"""Bad recordings (issue 12): every bad line is reported by number and skipped, never fatal;
an unusable header is one clear RecordingError."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from emobot.errors import RecordingError
from emobot.events import EdaSamples, Frame, to_json
from emobot.recording import RecordingWriter, read_recording
from emobot.recording import reader as reader_mod


def eda(i: int, t_ns: int | None = None, source: str = "drivers.e4") -> EdaSamples:
    t = i * 250_000_000 if t_ns is None else t_ns
    return EdaSamples(t_ns=t, t0_ns=t, rate_hz=4.0, source=source, event_id=f"e#{i}",
                      values_us=(1.0 + i / 100,))


def write(path: Path, events: list, **header) -> Path:
    header.setdefault("mono_anchor_ns", 0)
    header.setdefault("session_id", "S")
    with RecordingWriter(path, header) as w:
        for e in events:
            w.write(e)
    return path


def append(path: Path, *lines: bytes) -> None:
    with path.open("ab") as f:
        for line in lines:
            f.write(line)


def test_timestamps_outside_the_session_and_backwards_are_bad_lines(tmp_path: Path) -> None:
    p = write(tmp_path / "r.jsonl", [eda(0), eda(1)])
    append(p, to_json(eda(2, t_ns=10**18)).encode() + b"\n",  # issue 12: hung replay
           to_json(eda(3, t_ns=-(2 * 3600 * 10**9))).encode() + b"\n",
           to_json(eda(4, t_ns=100)).encode() + b"\n",  # before e#1 of the same stream
           to_json(eda(5, t_ns=100, source="drivers.other")).encode() + b"\n",  # another stream
           to_json(eda(6)).encode() + b"\n")
    rec = read_recording(p)
    assert [e.event_id for e in rec] == ["e#0", "e#1", "e#5", "e#6"]
    assert [(q.line, q.message.split(" ")[0]) for q in rec.problems] == [
        (4, "eda_samples"), (5, "eda_samples"), (6, "eda_samples")]
    assert "outside the session" in rec.problems[0].message
    assert "goes back in time" in rec.problems[2].message
    # a longer span may be allowed explicitly
    wide = read_recording(p, max_span_s=1e10)
    assert [e.event_id for e in wide] == ["e#0", "e#1", "e#2", "e#5"]


@pytest.mark.parametrize("image", [5, None, [1, 2], {"png_b64": 5}, {"png_b64": None},
                                   {"png_b64": "!!not base64"}, {"png_b64": "aGVsbG8="}, {}, "x"])
def test_frame_image_of_any_wrong_shape_is_a_bad_line(tmp_path: Path, image) -> None:
    p = write(tmp_path / "r.jsonl", [eda(0)])
    frame = {"kind": "frame", "t_ns": 1, "source": "drivers.camera", "event_id": "f#1",
             "camera": "arm", "seq": 0, "width": 4, "height": 4, "image": image}
    append(p, json.dumps(frame).encode() + b"\n", to_json(eda(1)).encode() + b"\n")
    rec = read_recording(p)
    events = rec.events()
    if image is None:
        assert not rec.problems and isinstance(events[1], Frame)
    else:
        assert [e.event_id for e in events] == ["e#0", "e#1"]
        assert rec.problems[0].line == 3 and "frame.image" in rec.problems[0].message


def test_a_real_png_frame_round_trips_and_a_size_mismatch_is_refused(tmp_path: Path) -> None:
    import numpy as np

    img = np.zeros((3, 5, 3), np.uint8)
    f = Frame(t_ns=1, source="c", event_id="f#1", camera="arm", seq=0, width=5, height=3, image=img)
    p = tmp_path / "r.jsonl"
    with RecordingWriter(p, {"mono_anchor_ns": 0}, raw_frames=True) as w:
        w.write(f)
    text = p.read_text().splitlines()[1]
    back = read_recording(p).events()
    assert back[0].image.shape == (3, 5, 3)
    wrong = json.loads(text) | {"width": 6}
    append(p, json.dumps(wrong).encode() + b"\n")
    rec = read_recording(p)
    assert len(rec.events()) == 1 and "image is 5x3" in rec.problems[0].message


def test_overlong_line_is_skipped_without_reading_it_whole(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(reader_mod, "MAX_LINE_BYTES", 1000)
    p = write(tmp_path / "r.jsonl", [eda(0)])
    append(p, b"x" * 5000 + b"\n", to_json(eda(1)).encode() + b"\n", b"y" * 3000)
    rec = read_recording(p)
    assert [e.event_id for e in rec] == ["e#0", "e#1"]
    assert [(q.line, "longer than 1000" in q.message) for q in rec.problems] == [
        (3, True),
        (5, True),
    ]


@pytest.mark.parametrize(
    ("old", "new"),
    [
        ("eda_sample", "eda_samples"),
        ("bvp_sample", "bvp_samples"),
        ("acc_sample", "acc_samples"),
        ("temp_sample", "temp_samples"),
    ],
)
def test_a_one_sample_line_of_an_older_version_is_named(tmp_path: Path, old: str, new: str) -> None:
    """Recordings made before the packet events: each old line is one clear problem."""
    p = write(tmp_path / "r.jsonl", [eda(0)])
    old_line = {"kind": old, "t_ns": 1, "source": "drivers.e4", "event_id": "o#1", "value_us": 1.0}
    append(p, json.dumps(old_line).encode() + b"\n", to_json(eda(1)).encode() + b"\n")
    rec = read_recording(p)
    assert [e.event_id for e in rec] == ["e#0", "e#1"]
    [problem] = rec.problems
    assert problem.line == 3
    assert f"{old} is a one-sample event of an older emobot" in problem.message
    assert new in problem.message


def test_dev_zero_and_directories_are_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="not an emobot recording"):
        read_recording("/dev/zero")
    with pytest.raises(RecordingError, match="is a directory"):
        read_recording(tmp_path)


@pytest.mark.parametrize(("field", "value", "needle"), [
    ("config", [1, 2], "'config' must be a table"),
    ("config", "x", "'config' must be a table"),
    ("mono_anchor_ns", "0", "'mono_anchor_ns' must be an integer"),
    ("mono_anchor_ns", True, "'mono_anchor_ns' must be an integer"),
    ("session_id", 5, "'session_id' must be a string"),
])
def test_header_fields_of_the_wrong_type(tmp_path: Path, field: str, value, needle: str) -> None:
    p = write(tmp_path / "r.jsonl", [eda(0)])
    lines = p.read_bytes().split(b"\n", 1)
    header = json.loads(lines[0]) | {field: value}
    p.write_bytes(json.dumps(header).encode() + b"\n" + lines[1])
    with pytest.raises(RecordingError, match=needle):
        read_recording(p)


def test_deep_nesting_in_a_line_is_a_bad_line(tmp_path: Path) -> None:
    p = write(tmp_path / "r.jsonl", [eda(0)])
    append(p, b"[" * 100_000 + b"\n", b'{"kind": "eda_samples", "x": ' + b"{" * 5000 + b"\n")
    rec = read_recording(p)
    assert len(rec.events()) == 1 and [q.line for q in rec.problems] == [3, 4]
