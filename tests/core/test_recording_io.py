"""The recordings' file layer: plain and gzip JSONL, read back line by line, even after SIGKILL."""

from __future__ import annotations

import gzip
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from emobot.events import Fault
from emobot.recording import RecordingWriter, read_recording
from emobot.recording.io import GzipLineReader, open_read, open_write


@pytest.mark.parametrize("name", ["r.jsonl", "r.jsonl.gz"])
def test_round_trip_and_mode(tmp_path: Path, name: str) -> None:
    path = tmp_path / name
    f = open_write(path)
    lines = [json.dumps({"i": i, "pad": "x" * (i % 300)}) for i in range(20_000)]
    for line in lines:
        f.write(line + "\n")
        f.flush()
    f.close()
    assert path.stat().st_mode & 0o777 == 0o600
    with open_read(path) as r:
        got = [raw.decode().rstrip("\n") for raw in r]
    assert got == lines
    if name.endswith(".gz"):
        # a standard gzip file: the stdlib reads it too, and it is much smaller than the text
        assert gzip.decompress(path.read_bytes()).decode().splitlines() == lines
        assert path.stat().st_size < sum(map(len, lines)) / 4


def test_never_clobbers(tmp_path: Path) -> None:
    path = tmp_path / "r.jsonl.gz"
    open_write(path).close()
    with pytest.raises(FileExistsError):
        open_write(path)


def test_recording_writer_and_reader_on_gzip(tmp_path: Path) -> None:
    path = tmp_path / "S01.jsonl.gz"
    events = [
        Fault(event_id=f"e{i}", t_ns=i, source="test", code="x", message=f"fault {i}")
        for i in range(50)
    ]
    with RecordingWriter(path, {"subject": "S01"}) as w:
        for e in events:
            w.write(e)
    rec = read_recording(path)
    assert rec.header["subject"] == "S01"
    assert [e.message for e in rec] == [e.message for e in events]
    assert rec.problems == []


_CHILD = textwrap.dedent(
    """
    import sys, time
    from emobot.recording.io import open_write
    f = open_write(sys.argv[1])
    i = 0
    def line(i):
        f.write('{"i": %d, "pad": "%s"}\\n' % (i, "y" * (i % 200)))
        f.flush()
    while i < 3000:
        line(i); i += 1
    time.sleep(0.4)          # past the flush interval: the next write makes all of it decodable
    line(i); i += 1
    print(i, flush=True)     # every line so far is now on disk
    if sys.argv[2] == "pause":
        time.sleep(60)
    while True:              # or keep writing until killed mid-stream
        line(i); i += 1
    """
)


@pytest.mark.parametrize("mode", ["pause", "busy"])
def test_gzip_readable_after_sigkill(tmp_path: Path, mode: str) -> None:
    path = tmp_path / "killed.jsonl.gz"
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    child = subprocess.Popen([sys.executable, "-c", _CHILD, str(path), mode],
                             stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert child.stdout is not None
        safe = int(child.stdout.readline())
        if mode == "busy":
            time.sleep(0.5)
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=10)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(timeout=10)
        if child.stdout is not None:
            child.stdout.close()
    with pytest.raises(EOFError):  # the stdlib reader gives up on the missing trailer
        gzip.decompress(path.read_bytes())
    reader = open_read(path)
    assert isinstance(reader, GzipLineReader)
    with reader:
        raws = list(reader)
    assert reader.truncated and reader.error is None
    complete = [r for r in raws if r.endswith(b"\n")]
    assert raws[: len(complete)] == complete  # at most the last piece is torn
    assert len(raws) - len(complete) <= 1
    assert [json.loads(r)["i"] for r in complete] == list(range(len(complete)))
    assert len(complete) >= safe


def test_recording_reader_reports_torn_gzip_tail(tmp_path: Path) -> None:
    path = tmp_path / "S01.jsonl.gz"
    w = RecordingWriter(path, {"subject": "S01"})
    for i in range(10):
        w.write(Fault(event_id=f"e{i}", t_ns=i, source="test", code="x", message=f"fault {i}"))
    w._file.sync()  # everything so far decodable, as after a periodic flush
    w._file._raw.write(w._file._z.compress(b'{"kind": "fault", "t_ns": 99, "sou') +
                       w._file._z.flush(2))  # Z_SYNC_FLUSH of half a line, then "crash"
    w._file._raw.close()
    rec = read_recording(path)
    assert len(rec.events()) == 10
    assert len(rec.problems) == 1 and "torn" in rec.problems[0].message
