"""The simulated study end to end: determinism, dataset invariants, replay verification."""

import csv
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from emobot import spaces
from emobot.clock import run
from emobot.config import load
from emobot.recording import read_recording
from emobot.runtime import App

REPO = Path(__file__).resolve().parents[2]
SAMPLE_CONFIG = REPO / "recordings" / "sample.toml"
SAMPLE = REPO / "recordings" / "sample.jsonl"


def simulate(out: Path, seed: int = 11, **overrides) -> Path:
    loaded = load(SAMPLE_CONFIG, overrides={"recording.dir": str(out), "seed": seed, **overrides},
                  environ={})

    async def main(clock):
        return await App(loaded, clock).run()

    assert run(main, "virtual") == 0
    return out


@pytest.fixture(scope="module")
def sims(tmp_path_factory):
    base = tmp_path_factory.mktemp("sim")
    return {
        "a": simulate(base / "a"),
        "b": simulate(base / "b"),
        "c": simulate(base / "c", seed=12),
        "full": simulate(base / "full", seed=5, **{"game.start_fen": None,
                                                     "drivers.sim.skill_levels": [1],
                                                     "game.start_level": 4}),
    }


def rows(out: Path) -> list[dict]:
    with (out / "transitions.csv").open() as f:
        return list(csv.DictReader(f))


def test_same_seed_gives_identical_dataset_and_recording_bytes(sims):
    a, b, c = sims["a"], sims["b"], sims["c"]
    assert (a / "transitions.csv").read_bytes() == (b / "transitions.csv").read_bytes()
    ra, rb = next(a.glob("S01-*.jsonl")), next(b.glob("S01-*.jsonl"))
    assert ra.read_bytes() == rb.read_bytes()
    assert (a / "transitions.csv").read_bytes() != (c / "transitions.csv").read_bytes()


@pytest.mark.parametrize("which", ["a", "full"])
def test_every_transition_obeys_the_mdp(sims, which):
    data = rows(sims[which])
    assert data
    for r in data:
        state, action, nxt = int(r["state"]), int(r["action"]), int(r["next_state"])
        assert 0 <= state < 18 and 0 <= nxt < 18 and 0 <= action < 9
        game, fe, n = int(r["game_score"]), int(r["fe_score"]), int(r["n_scr"])
        assert float(r["reward"]) == pytest.approx((game + 2 * fe * (1 - math.exp(-n))) / 3, abs=1e-12)
        # the logged components are those of the next state
        gs, fe_name, pa = spaces.state_components(nxt)
        assert game == spaces.game_score(gs) and fe == spaces.fe_score(fe_name)
        assert (pa == "present") == (n >= 1) or "eda_stale" in r["flags"] or "eda_no_signal" in r["flags"]
        assert float(r["behaviour_prob"]) == pytest.approx(1 / 9)
    # exactly one terminal transition per game, and it is the game's last
    by_game: dict[tuple[str, str], list[dict]] = {}
    for r in data:
        by_game.setdefault((r["subject"], r["episode"]), []).append(r)
    for steps in by_game.values():
        terminals = [int(r["terminal"]) for r in steps]
        assert terminals[-1] == 1 and sum(terminals) == 1
        assert [int(r["step"]) for r in steps] == list(range(len(steps)))
        for prev, nxt in zip(steps, steps[1:], strict=False):
            assert prev["next_state"] == nxt["state"]


def test_the_robot_only_moves_after_a_recognised_user_move(sims):
    events = read_recording(next(sims["full"].glob("S01-*.jsonl"))).events()
    statuses = [e for e in events if e.kind == "game_status"]
    assert statuses[-1].over
    turn_owner = None
    for e in events:
        if e.kind == "game_status":
            turn_owner = e.turn
        if e.kind == "arm_move":
            assert turn_owner == "robot"
    n_user = sum(e.kind == "user_moved" for e in events)
    n_robot = sum(e.kind == "arm_move" for e in events)
    assert abs(n_user - n_robot) <= 1 and n_user > 5


def test_recording_header_and_privacy(sims):
    path = next(sims["a"].glob("S01-*.jsonl"))
    assert path.stat().st_mode & 0o777 == 0o600
    header = json.loads(path.read_text().splitlines()[0])
    assert header["subject"] == "S01" and header["config"]["seed"] == 11
    assert "dir" not in header["config"]["recording"]
    assert '"image"' not in path.read_text()  # no pixels without raw_frames


def emobot(*args):
    return subprocess.run([sys.executable, "-m", "emobot.cli", "--log-format", "json", *args],
                          capture_output=True, text=True, timeout=300, cwd=REPO)


def test_sample_recording_replays_identically():
    proc = emobot("replay", str(SAMPLE), "--check")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "re-derived identically" in proc.stdout


def test_a_tampered_recording_fails_the_check_naming_the_first_difference(tmp_path):
    lines = SAMPLE.read_text().splitlines(keepends=True)
    # alter one recorded decision: the replay re-derives the original one
    idx = next(i for i, ln in enumerate(lines) if '"kind":"robot_action"' in ln)
    event = json.loads(lines[idx])
    event["action"] = (event["action"] + 1) % 9
    lines[idx] = json.dumps(event, separators=(",", ":")) + "\n"
    bad = tmp_path / "tampered.jsonl"
    bad.write_text("".join(lines))
    proc = emobot("replay", str(bad), "--check")
    assert proc.returncode == 1
    assert f"{bad}:{idx + 1}: robot_action" in proc.stderr and "action: recorded" in proc.stderr


def test_cli_run_writes_recordings_and_prints_the_summary(tmp_path):
    out = tmp_path / "out"
    proc = emobot("run", "--config", str(SAMPLE_CONFIG), "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "steps per subject" in proc.stdout and "state-action coverage" in proc.stdout
    assert (out / "transitions.csv").exists()
    again = emobot("run", "--config", str(SAMPLE_CONFIG), "--out", str(out))
    assert again.returncode == 2 and "--overwrite" in again.stderr
    shutil.rmtree(out)
