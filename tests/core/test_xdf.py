"""XDF export (written by hand) read back by pyxdf, and the dataset rebuilt from an XDF file."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import pyxdf

from emobot.cli import main
from emobot.events import AccSamples, EdaSamples, FaceEmotion, ScrPeak, StepStarted, Transition
from emobot.learning import dataset
from emobot.recording.xdf import XdfWriter, read_marker_events
from emobot.testing import make_context

SAMPLE = Path(__file__).parents[2] / "recordings" / "sample.jsonl"


def _events() -> list:
    ctx = make_context("x")
    t0 = 10_000_000_000
    return [
        ctx.make(EdaSamples, t_ns=t0, t0_ns=t0, rate_hz=4.0, values_us=(0.5, 0.51, math.nan, 0.6)),
        ctx.make(EdaSamples, t_ns=t0 + 10**9, t0_ns=t0 + 10**9, rate_hz=4.0, values_us=(0.7,) * 4),
        ctx.make(
            AccSamples,
            t_ns=t0,
            t0_ns=t0,
            rate_hz=32.0,
            x_g=(0.0, 1.0),
            y_g=(0.5, 0.5),
            z_g=(-1.0, 1.0),
        ),
        ctx.make(
            ScrPeak,
            t_ns=t0 + 2 * 10**9,
            peak_t_ns=t0 + 1_500_000_000,
            onset_t_ns=t0,
            amplitude_us=0.2,
        ),
        ctx.make(FaceEmotion, t_ns=t0 + 5, frame_seq=1, label="happy", probs=(0.1, 0.8, 0.1)),
        ctx.make(FaceEmotion, t_ns=t0 + 6, frame_seq=2, label=None),
        ctx.make(
            StepStarted,
            t_ns=t0 + 3 * 10**9,
            subject="S01",
            game_id=0,
            step=0,
            state=7,
            gs="winning",
            fe="happy",
            pa="present",
            n_scr=2,
            level=3,
            flags=('a<b>&"c"',),
        ),
        ctx.make(
            Transition,
            t_ns=t0 + 4 * 10**9,
            subject="S01",
            game_id=0,
            step=0,
            state=7,
            action=4,
            reward=-0.25,
            next_state=1,
            terminal=True,
            behaviour_prob=1 / 9,
            level=3,
            game_score=-1,
            fe_score=1,
            n_scr=0,
        ),
    ]


def test_pyxdf_reads_what_the_writer_writes(tmp_path: Path) -> None:
    """Every stream's header, values and time stamps come back through pyxdf."""
    w = XdfWriter()
    events = _events()
    for e in events:
        w.add(e)
    path = w.write(tmp_path / "run.xdf")
    streams, header = pyxdf.load_xdf(str(path), synchronize_clocks=False, dejitter_timestamps=False)
    assert header["info"]["version"] == ["1.0"]
    by_name = {s["info"]["name"][0]: s for s in streams}
    assert set(by_name) == {
        "emobot-E4-EDA", "emobot-E4-ACC", "emobot-SCR", "emobot-FaceEmotion", "emobot-markers"
    }
    eda = by_name["emobot-E4-EDA"]
    assert eda["info"]["nominal_srate"] == ["4"]
    assert eda["info"]["desc"][0]["channels"][0]["channel"][0]["unit"] == ["microsiemens"]
    values = eda["time_series"][:, 0]
    assert np.allclose(values[[0, 1, 3]], [0.5, 0.51, 0.6]) and np.isnan(values[2])
    assert np.allclose(eda["time_stamps"], 10.0 + np.arange(8) * 0.25)
    acc = by_name["emobot-E4-ACC"]
    assert np.allclose(acc["time_series"], [[0.0, 0.5, -1.0], [1.0, 0.5, 1.0]])
    assert by_name["emobot-SCR"]["time_stamps"][0] == pytest.approx(11.5)
    assert len(by_name["emobot-FaceEmotion"]["time_series"]) == 1  # no face: nothing to stream
    assert int(eda["footer"]["info"]["sample_count"][0]) == 8
    # Markers come back as the very events (XML-hostile characters included).
    markers = read_marker_events(path)
    assert markers == [events[6], events[7]]


def test_dataset_rebuilt_from_xdf_equals_the_one_from_recordings(tmp_path: Path, capsys) -> None:
    """`recording export --xdf`, then `dataset build --from-xdf`: the recording's transitions."""
    out = tmp_path / "sample.xdf"
    assert main(["recording", "export", str(SAMPLE), "--xdf", str(out)]) == 0
    assert "emobot-markers" in capsys.readouterr().out
    assert main(["dataset", "build", "--from-xdf", str(out), "-o", str(tmp_path / "x.csv")]) == 0
    assert main(["dataset", "build", str(SAMPLE), "-o", str(tmp_path / "j.csv")]) == 0
    from_xdf = dataset.load(tmp_path / "x.csv")
    from_jsonl = dataset.load(tmp_path / "j.csv")
    assert len(from_xdf) > 0
    assert (tmp_path / "x.csv").read_bytes() == (tmp_path / "j.csv").read_bytes()
    assert from_xdf.durations_s == from_jsonl.durations_s


def test_xdf_user_mistakes_exit_2(tmp_path: Path, capsys) -> None:
    out = tmp_path / "a.xdf"
    out.write_bytes(b"XDF:")
    assert main(["recording", "export", str(SAMPLE), "--xdf", str(out)]) == 2
    assert "exists" in capsys.readouterr().err
    assert main(["recording", "export", str(SAMPLE), "--xdf", str(tmp_path / "a.txt")]) == 2
    assert main(["recording", "export", str(tmp_path), "--xdf", str(tmp_path / "b.xdf")]) == 2
    bad = tmp_path / "bad.xdf"
    bad.write_bytes(b"not xdf at all")
    assert main(["dataset", "build", "--from-xdf", str(bad), "-o", str(tmp_path / "c.csv")]) == 2
    assert "not an XDF file" in capsys.readouterr().err
    empty = XdfWriter()
    empty.add(_events()[0])
    empty.write(tmp_path / "nomarkers.xdf")
    assert main(["dataset", "build", "--from-xdf", str(tmp_path / "nomarkers.xdf"), "-o",
                 str(tmp_path / "d.csv")]) == 2
    assert "no 'emobot-markers' stream" in capsys.readouterr().err
    assert main(["dataset", "build", "-o", str(tmp_path / "e.csv")]) == 2
