"""``emobot run`` with the simulator: one run per subject, several at once (``--jobs``).

Real parts: the CLI as a subprocess, the simulator, the real interpreters and recorder, forked
workers. The guarantees: any ``--jobs`` writes the same bytes; a subject's session does not
depend on the subjects around it; a stop or a failing subject loses nothing recorded.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from emobot.cli import run_subjects as rs
from emobot.errors import UserInputError
from emobot.recording import read_recording
from emobot.testing.sim_config import LATE_FEN, short_study

REPO = Path(__file__).resolve().parents[2]

def write_config(path: Path, *, subjects: int = 3, max_session_s: float = 3600, plies: int = 10,
                 think: float = 10.0, fen: str = LATE_FEN, extra: str = "") -> Path:
    path.write_text(short_study(seed=5, subjects=subjects, max_session_s=max_session_s,
                                plies=plies, think_s=think, fen=fen, extra=extra))
    return path


def emobot(*args: str, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("EMOBOT")}
    return subprocess.run([sys.executable, "-m", "emobot.cli", *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=timeout)


def tree(out: Path) -> dict[str, bytes]:
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}


def body(path: Path) -> list[str]:
    """A recording's event lines (its header names the whole study's config)."""
    return path.read_text().splitlines()[1:]


@pytest.mark.slow
def test_any_number_of_jobs_writes_the_same_files_and_subjects_keep_their_slots(tmp_path):
    cfg = write_config(tmp_path / "c.toml")
    one, two = tmp_path / "one", tmp_path / "two"
    for out, jobs in ((one, "1"), (two, "2")):
        proc = emobot("run", "--config", str(cfg), "--out", str(out), "-q", "--jobs", jobs)
        assert proc.returncode == 0, proc.stderr[-2000:]
    a, b = tree(one), tree(two)
    assert a == b, sorted(k for k in a.keys() | b.keys() if a.get(k) != b.get(k))
    assert not (one / rs.PARTS).exists()
    sessions = sorted(one.glob("S*.jsonl"))
    assert [f.name[:3] for f in sessions] == ["S01", "S02", "S03"]
    assert len(list(one.glob("daemon-*.jsonl"))) == 3  # one per subject's run
    every_ns = round((3600 + 30) * 1e9)
    for k, f in enumerate(sessions):
        rec = read_recording(f)
        assert rec.problems == []
        assert rec.header["ids"] == {"first_game_id": 2 * k}
        assert rec.header["clock_origin_ns"] == k * every_ns
        games = {e.game_id for e in rec.events() if e.kind == "game_started"}
        assert games and games <= {2 * k, 2 * k + 1}
    # the joined transitions: one header, the subjects in order, the rows of each recording
    lines = (one / "transitions.csv").read_text().splitlines()
    assert lines[0].startswith("subject,episode,step") and lines.count(lines[0]) == 1
    subjects = [ln.split(",")[0] for ln in lines[1:]]
    assert subjects == sorted(subjects) and set(subjects) == {"S01", "S02", "S03"}
    assert oct((one / "transitions.csv").stat().st_mode & 0o777) == "0o600"
    # every subject's recording, later ones included, replays exactly
    for f in sessions[1:]:
        proc = emobot("replay", str(f), "--check")
        assert proc.returncode == 0 and "re-derived identically" in proc.stdout, proc.stderr


@pytest.mark.slow
def test_a_subjects_session_does_not_depend_on_the_subjects_around_it(tmp_path):
    small, big = tmp_path / "small", tmp_path / "big"
    for out, n in ((small, 1), (big, 3)):
        cfg = write_config(tmp_path / f"c{n}.toml", subjects=n)
        proc = emobot("run", "--config", str(cfg), "--out", str(out), "-q")
        assert proc.returncode == 0, proc.stderr[-2000:]
    (s01,) = small.glob("S01-*.jsonl")
    (b01,) = big.glob("S01-*.jsonl")
    assert body(s01) == body(b01)
    rows_small = (small / "transitions.csv").read_text().splitlines()
    rows_big = (big / "transitions.csv").read_text().splitlines()
    assert rows_big[: len(rows_small)] == rows_small


@pytest.mark.slow
def test_sigint_stops_the_subjects_running_and_starts_no_more(tmp_path):
    # long sessions (a full game from the start, slow thinking) so that the signal lands mid-way
    cfg = write_config(tmp_path / "c.toml", subjects=4, plies=200, think=40.0, fen="")
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "emobot.cli", "run", "--config", str(cfg),
                             "--out", str(out), "-q", "--jobs", "2"], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and len(list(out.glob("S0[12]-*.jsonl"))) < 2:
            time.sleep(0.1)
        assert len(list(out.glob("S0[12]-*.jsonl"))) == 2, "the first two sessions never started"
        time.sleep(0.3)
        proc.send_signal(signal.SIGINT)  # to the parent only: it passes the stop on
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 0, err[-2000:]
    assert "Traceback" not in err
    sessions = sorted(out.glob("S*.jsonl"))
    assert [f.name[:3] for f in sessions] == ["S01", "S02"]  # S03, S04 never started
    for f in sessions:
        rec = read_recording(f)
        assert rec.problems == [] and rec.events()[-1].kind == "session_ended"
        assert rec.events()[-1].reason == "signal", f.name
    assert not (out / rs.PARTS).exists()  # what was recorded was joined


def test_jobs_without_a_split_run_is_refused_in_one_line(tmp_path):
    cfg = write_config(tmp_path / "c.toml", extra="[console]\nport = 0")
    proc = emobot("run", "--config", str(cfg), "--out", str(tmp_path / "o"), "--jobs", "2")
    assert proc.returncode == 2
    assert "--jobs needs the simulator" in proc.stderr and "Traceback" not in proc.stderr
    proc = emobot("run", "--jobs", "0")
    assert proc.returncode == 2 and "must be >= 1" in proc.stderr
    # an LSL outlet per worker at once would be N outlets of one name: one subject at a time
    cfg = write_config(tmp_path / "lsl.toml", extra="[lsl]")
    proc = emobot("run", "--config", str(cfg), "--out", str(tmp_path / "l"), "--jobs", "2")
    assert proc.returncode == 2 and "--jobs 2: the configuration also runs lsl" in proc.stderr
    assert "use --jobs 1" in proc.stderr and not (tmp_path / "l").exists()


def test_parts_a_killed_run_left_need_overwrite_and_go_with_it(tmp_path):
    cfg = write_config(tmp_path / "c.toml", subjects=1)
    out = tmp_path / "out"
    (out / rs.PARTS).mkdir(parents=True)
    (out / rs.PARTS / "001.csv").write_text("subject,episode\n")
    proc = emobot("run", "--config", str(cfg), "--out", str(out), "-q")
    assert proc.returncode == 2 and "already holds recordings" in proc.stderr
    assert (out / rs.PARTS / "001.csv").exists()
    proc = emobot("run", "--config", str(cfg), "--out", str(out), "-q", "--overwrite")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert not (out / rs.PARTS).exists() and (out / "transitions.csv").exists()


# -- the scheduler itself, with plain functions for the subjects' runs


def test_schedule_spaces_subjects_by_the_longest_session_and_their_games() -> None:
    slots = rs.schedule(3, max_session_s=100.0, between_subjects_s=20.0, games_per_session=4)
    assert [(s.index, s.start_ns, s.first_game_id) for s in slots] == [
        (0, 0, 0), (1, 120_000_000_000, 4), (2, 240_000_000_000, 8)]
    assert rs.schedule(2, max_session_s=1, between_subjects_s=0,
                       games_per_session=None)[1].first_game_id == 1000


def _write_part(out: Path, slot: rs.Slot, rows: str) -> None:
    path = rs.transitions_part(out, slot)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("subject,episode\n" + rows)


@pytest.mark.parametrize("jobs", [1, 2])
def test_a_failing_subject_stops_the_study_and_keeps_what_the_others_recorded(
        tmp_path: Path, jobs: int) -> None:
    slots = rs.schedule(4, max_session_s=1, between_subjects_s=0, games_per_session=1)

    def simulate(slot: rs.Slot, lane: int) -> rs.Outcome:
        assert 0 <= lane < jobs
        if slot.index == 1:
            raise UserInputError("policy model q.json: not a Q-table")
        if slot.index == 0 and jobs > 1:
            time.sleep(0.5)  # still running when subject 2 fails
        _write_part(tmp_path, slot, f"S0{slot.index + 1},{slot.first_game_id}\n")
        return rs.Outcome(slot.index)

    outcomes = rs.run_split(slots, simulate, jobs=jobs, out=tmp_path)
    assert [o.index for o in outcomes] == [0, 1]  # subjects 3 and 4 never started
    assert outcomes[1].error == ("user", "policy model q.json: not a Q-table")
    assert outcomes[1].code == 2 and outcomes[0].error is None
    assert (tmp_path / "transitions.csv").read_text() == "subject,episode\nS01,0\n"
    assert not (tmp_path / rs.PARTS).exists()


def test_a_worker_that_dies_is_reported_with_its_exit_code(tmp_path: Path) -> None:
    slots = rs.schedule(2, max_session_s=1, between_subjects_s=0, games_per_session=1)

    def simulate(slot: rs.Slot, lane: int) -> rs.Outcome:
        if slot.index == 1:
            os._exit(3)
        _write_part(tmp_path, slot, "S01,0\n")
        return rs.Outcome(slot.index)

    outcomes = rs.run_split(slots, simulate, jobs=2, out=tmp_path)
    assert outcomes[1].error == ("crash", "its worker process died (exit code 3)")
    assert (tmp_path / "transitions.csv").read_text() == "subject,episode\nS01,0\n"


def test_parts_with_other_columns_are_refused_and_kept(tmp_path: Path) -> None:
    slots = rs.schedule(2, max_session_s=1, between_subjects_s=0, games_per_session=1)
    _write_part(tmp_path, slots[0], "S01,0\n")
    part = rs.transitions_part(tmp_path, slots[1])
    part.write_text("subject,step\nS02,1\n")
    with pytest.raises(UserInputError, match="columns differ"):
        rs.run_split(slots, lambda s, lane: rs.Outcome(s.index), jobs=1, out=tmp_path)
    assert part.exists()
