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


def _gzip_members(path: Path, pieces: list[tuple[bytes, int]]) -> None:
    """Write ``piece × count`` for each pair as concatenated gzip members (a valid gzip file,
    RFC 1952 §2.2), so that a huge decompressed text costs a small file and little time."""
    with path.open("wb") as f:
        for piece, count in pieces:
            member = gzip.compress(piece, compresslevel=9)
            for _ in range(count):
                f.write(member)


def _eda_line(i: int) -> bytes:
    from emobot.events import EdaSamples, to_json

    ev = EdaSamples(event_id=f"e#{i}", t_ns=i, source="e4", t0_ns=i, rate_hz=4.0, values_us=(0.5,))
    return to_json(ev).encode() + b"\n"


def test_gzip_lines_are_bounded_like_plain_ones(tmp_path: Path, monkeypatch) -> None:
    """A 64 MB line (a gzip bomb: ~70 KB on disk) and a huge torn tail in a .jsonl.gz are each
    one 'line longer than' problem at their line; the lines around them read; memory stays flat."""
    import tracemalloc

    from emobot.recording import reader as reader_mod

    monkeypatch.setattr(reader_mod, "MAX_LINE_BYTES", 1 << 20)
    header = tmp_path / "h.jsonl"
    with RecordingWriter(header, {"subject": "S01", "mono_anchor_ns": 0}):
        pass
    mib = b"x" * (1 << 20)
    path = tmp_path / "S01.jsonl.gz"
    _gzip_members(path, [(header.read_bytes(), 1), (_eda_line(0), 1), (mib, 64), (b"\n", 1),
                         (_eda_line(1), 1), (mib, 16)])
    assert path.stat().st_size < 200_000
    tracemalloc.start()
    try:
        rec = read_recording(path)
        events = rec.events()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert [e.event_id for e in events] == ["e#0", "e#1"]
    assert [(p.line, "longer than 1048576" in p.message) for p in rec.problems] == [
        (3, True),
        (5, True),
    ]
    assert peak < 8 << 20, f"peak {peak / 2**20:.1f} MiB while reading a 64 MiB line"


def test_gzip_line_reader_limit_follows_readline() -> None:
    """``readline(limit)`` returns at most ``limit`` bytes and continues the same line after."""
    import io
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "r.gz"
        path.write_bytes(gzip.compress(b"abcdef\nxy\n" + b"z" * 10))
        with GzipLineReader(path, chunk=3) as r:
            got = [
                r.readline(4),
                r.readline(4),
                r.readline(),
                r.readline(-1),
                r.readline(),
                r.readline(),
            ]
    plain = io.BytesIO(b"abcdef\nxy\n" + b"z" * 10)
    want = [plain.readline(4), plain.readline(4), plain.readline(), plain.readline(-1),
            plain.readline(), plain.readline()]
    assert got == want == [b"abcd", b"ef\n", b"xy\n", b"z" * 10, b"", b""]


def test_gzip_bomb_of_the_default_limit_is_refused_with_flat_memory(tmp_path: Path) -> None:
    """With the real limit (32 MiB): a 256 MiB line without a newline (a ~256 KB file)."""
    import tracemalloc

    from emobot.recording.reader import MAX_LINE_BYTES

    header = tmp_path / "h.jsonl"
    with RecordingWriter(header, {"subject": "S01", "mono_anchor_ns": 0}):
        pass
    path = tmp_path / "bomb.jsonl.gz"
    _gzip_members(path, [(header.read_bytes(), 1), (b"\0" * (1 << 20), 256)])
    tracemalloc.start()
    try:
        rec = read_recording(path)
        assert rec.events() == []
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert [p.line for p in rec.problems] == [2]
    assert f"longer than {MAX_LINE_BYTES}" in rec.problems[0].message
    # the buffer up to the limit plus the returned copy of it: bounded by the limit, not the line
    assert peak < 2 * MAX_LINE_BYTES + (8 << 20), f"peak {peak / 2**20:.1f} MiB"
