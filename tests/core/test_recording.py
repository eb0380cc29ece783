"""Recordings: header, 0600, flushed lines, torn/corrupt lines reported by number, replay."""

import json
import stat

import pytest

from emobot.errors import RecordingError
from emobot.events import EdaSamples, SessionStarted, to_json
from emobot.recording import RecordingWriter, read_recording


def eda(i):
    return EdaSamples(t_ns=i * 250_000_000, t0_ns=i * 250_000_000, rate_hz=4.0,
                      source="drivers.e4", event_id=f"drivers.e4#{i}", values_us=(1.0 + i / 100,))


def write(path, n=10, **header):
    with RecordingWriter(path, {"subject": "S01", **header}) as w:
        for i in range(n):
            w.write(eda(i))
    return path


def test_header_first_then_events_and_mode_0600(tmp_path):
    p = write(tmp_path / "r.jsonl", 5)
    assert stat.S_IMODE(p.stat().st_mode) == 0o600
    lines = p.read_text().splitlines()
    header = json.loads(lines[0])
    assert header["schema"] == "emobot.recording" and header["schema_version"] == 1
    assert header["subject"] == "S01"
    rec = read_recording(p)
    assert [e.event_id for e in rec] == [f"drivers.e4#{i}" for i in range(5)]
    assert rec.problems == []


def test_lines_are_on_disk_before_close(tmp_path):
    p = tmp_path / "live.jsonl"
    w = RecordingWriter(p, {})
    w.write(eda(1))
    assert len(p.read_text().splitlines()) == 2  # flushed per line
    w.close()


def test_writer_never_clobbers(tmp_path):
    p = write(tmp_path / "r.jsonl", 1)
    with pytest.raises(FileExistsError):
        RecordingWriter(p, {})


def test_torn_last_line_is_reported_with_its_number_and_skipped(tmp_path):
    p = write(tmp_path / "torn.jsonl", 3)
    with p.open("a") as f:
        f.write(to_json(eda(99))[:25])  # a crash mid-write
    rec = read_recording(p)
    events = list(rec)
    assert len(events) == 3
    assert len(rec.problems) == 1 and rec.problems[0].line == 5
    assert "torn" in rec.problems[0].message


def test_corrupt_line_in_the_middle_is_reported_and_the_rest_read(tmp_path):
    p = write(tmp_path / "c.jsonl", 4)
    lines = p.read_text().splitlines(keepends=True)
    lines[2] = '{"kind": "eda_samples", "t_ns": "soon"}\n'
    lines.insert(3, "not json at all\n")
    p.write_text("".join(lines))
    rec = read_recording(p)
    assert len(list(rec)) == 3
    assert [pr.line for pr in rec.problems] == [3, 4]
    assert "t_ns" in rec.problems[0].message


def test_wrong_schema_version_and_missing_header_are_clear_errors(tmp_path):
    p = tmp_path / "v2.jsonl"
    p.write_text(json.dumps({"schema": "emobot.recording", "schema_version": 99}) + "\n")
    with pytest.raises(RecordingError, match="schema version 99"):
        read_recording(p)
    q = tmp_path / "plain.jsonl"
    q.write_text(to_json(eda(1)) + "\n")
    with pytest.raises(RecordingError, match="not an emobot recording"):
        read_recording(q)
    with pytest.raises(RecordingError, match="no such recording"):
        read_recording(tmp_path / "missing.jsonl")


def test_replay_republishes_the_same_events_in_the_same_order(tmp_path):
    from emobot.bus import Bus
    from emobot.clock import run
    from emobot.recording.replay import ReplayConfig, ReplayDriver
    from emobot.testing import EventProbe, make_context

    p = tmp_path / "r.jsonl"
    with RecordingWriter(p, {}) as w:
        w.write(SessionStarted(t_ns=0, source="drivers.sim", event_id="drivers.sim#1",
                               subject="S01", session_id="x"))
        for i in range(1, 40):
            w.write(eda(i))
    recorded = read_recording(p).events()

    async def main(clock):
        bus = Bus()
        probe = EventProbe(bus)
        driver = ReplayDriver(
            ReplayConfig(path=str(p)), make_context("replay", bus=bus, clock=clock)
        )
        await driver.run()
        return probe.events, clock.now_ns()

    replayed, end_ns = run(main, "virtual")
    assert replayed == recorded
    assert end_ns == recorded[-1].t_ns  # original timing on the virtual clock
