"""Every recording replays exactly: every subject of seeded multi-subject runs, a policy run
(replayed from another directory, the model found by its hash), and a run stopped by SIGTERM.

Real parts throughout: the simulator, the real interpreters, the CLI (``emobot run`` /
``emobot replay --check`` as subprocesses). Slow on a loaded machine: the runs are kept tiny
(games from a late position, no BVP/ACC/TEMP streams).
"""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from emobot.recording import read_recording
from emobot.testing.sim_config import short_study

REPO = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.slow


def emobot(*args, cwd=REPO, timeout=600):
    return subprocess.run([sys.executable, "-m", "emobot.cli", "--log-format", "json", *args],
                          capture_output=True, text=True, timeout=timeout, cwd=cwd)


def write_config(path: Path, *, seed=3, subjects=2, games=2, policy='policy = "random"') -> Path:
    path.write_text(short_study(seed=seed, subjects=subjects, games=games, policy=policy))
    return path


def check_all(out: Path, cwd=REPO) -> list[str]:
    files = sorted(out.glob("S*.jsonl"))
    assert files, f"no recordings in {out}"
    results = []
    for f in files:
        proc = emobot("replay", str(f), "--check", cwd=cwd)
        assert proc.returncode == 0, f"{f.name}: {proc.stderr[-1500:]}"
        assert "re-derived identically" in proc.stdout
        results.append(proc.stdout.strip())
    return results


# Seed 3 once failed on the first subject's first decision (a head-camera frame at t = 0 read
# before the decision live, after it in replay): replay now interleaves recorded inputs with the
# re-derived events as recorded, and the face reading of a frame no longer depends on when it
# is read.
@pytest.mark.parametrize("seed", [3, 8])
def test_every_subject_of_a_seeded_multi_subject_run_replays_identically(tmp_path, seed):
    cfg = write_config(tmp_path / "c.toml", seed=seed)
    out = tmp_path / "out"
    proc = emobot("run", "--config", str(cfg), "--out", str(out), "-q")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "Task was destroyed" not in proc.stderr and "never retrieved" not in proc.stderr
    files = sorted(out.glob("S*.jsonl"))
    assert [f.name[:3] for f in files] == ["S01", "S02"]
    headers = [read_recording(f).header for f in files]
    # the later subject starts mid-run: its own clock origin and first game id are in the header
    assert headers[0]["ids"] == {"first_game_id": 0}
    assert headers[1]["ids"]["first_game_id"] == 2
    assert headers[0]["clock_origin_ns"] < headers[1]["clock_origin_ns"]
    check_all(out)


def test_a_policy_run_replays_from_another_directory_finding_the_model_by_hash(tmp_path):
    work = tmp_path / "work"
    work.mkdir()
    q = [[(s * 7 + a * 3) % 11 / 10 for a in range(9)] for s in range(18)]
    (work / "q.json").write_text(json.dumps({"q": q}))
    cfg = write_config(work / "c.toml", seed=5, subjects=2, games=1,
                       policy='policy = "table"\nmodel = "q.json"')
    out = work / "out"
    proc = emobot("run", "--config", str(cfg), "--out", str(out), "-q", cwd=work)
    assert proc.returncode == 0, proc.stderr[-2000:]
    header = read_recording(next(out.glob("S01-*.jsonl"))).header
    (model,) = header["models"]
    assert (
        model["key"] == "policy.model" and model["path"] == "q.json" and len(model["sha256"]) == 64
    )
    # move the recordings and the model away from where they were made: found next to the file
    moved = tmp_path / "elsewhere"
    shutil.copytree(out, moved)
    shutil.copy(work / "q.json", moved / "q.json")
    shutil.rmtree(work)
    check_all(moved, cwd=tmp_path)
    # without the model anywhere, replay names the file and the hash it needs (exit 2)
    (moved / "q.json").unlink()
    proc = emobot("replay", str(next(moved.glob("S01-*.jsonl"))), "--check", cwd=tmp_path)
    assert proc.returncode == 2
    assert (
        "q.json" in proc.stderr
        and model["sha256"] in proc.stderr
        and "Traceback" not in proc.stderr
    )


def test_a_run_stopped_by_sigterm_mid_session_replays_and_says_how_it_ended(tmp_path):
    cfg = write_config(tmp_path / "c.toml", seed=4, subjects=3, games=1)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "emobot.cli", "run", "--config", str(cfg),
                             "--out", str(out), "-q"], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 300
        # wait until the second subject's session is being recorded, then stop the daemon
        while time.monotonic() < deadline and not list(out.glob("S02-*.jsonl")):
            time.sleep(0.2)
        assert list(out.glob("S02-*.jsonl")), "the second session never started"
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 0, err[-2000:]
    assert "Task was destroyed" not in err and "Task exception was never retrieved" not in err
    last = read_recording(sorted(out.glob("S*.jsonl"))[-1])
    assert last.problems == [] and last.events()[-1].kind == "session_ended"
    assert last.events()[-1].reason == "signal"
    check_all(out)
