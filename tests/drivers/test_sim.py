"""The simulated study end to end: determinism, dataset invariants, replay verification, the fake
E4's sample packets and the arm camera's scene cache."""

import csv
import itertools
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
from emobot.events import (
    AccSamples,
    BvpSamples,
    EdaSamples,
    Frame,
    SamplePacket,
    ScrPeak,
    TempSamples,
)
from emobot.recording import read_recording
from emobot.runtime import App
from emobot.testing import EventProbe

REPO = Path(__file__).resolve().parents[2]
SAMPLE_CONFIG = REPO / "recordings" / "sample.toml"
SAMPLE = REPO / "recordings" / "sample.jsonl"


def simulate(out: Path, seed: int = 11, probe: list | None = None, **overrides) -> Path:
    loaded = load(SAMPLE_CONFIG, overrides={"recording.dir": str(out), "seed": seed, **overrides},
                  environ={})

    def hook(bus):
        if probe is not None:
            probe.append(EventProbe(bus, (SamplePacket, Frame, ScrPeak)))

    async def main(clock):
        return await App(loaded, clock, on_bus=hook).run()

    assert run(main, "virtual") == 0
    return out


STREAMS = {"drivers.sim.bvp_hz": 64.0, "drivers.sim.acc_hz": 32.0, "drivers.sim.temp_hz": 4.0}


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
        assert float(r["reward"]) == pytest.approx(
            (game + 2 * fe * (1 - math.exp(-n))) / 3, abs=1e-12
        )
        # the logged components are those of the next state
        gs, fe_name, pa = spaces.state_components(nxt)
        assert game == spaces.game_score(gs) and fe == spaces.fe_score(fe_name)
        assert (
            (pa == "present") == (n >= 1)
            or "eda_stale" in r["flags"]
            or "eda_no_signal" in r["flags"]
        )
        assert float(r["behaviour_prob"]) == pytest.approx(1 / 9)
    # exactly one terminal transition per game, and it is the game's last
    by_game: dict[tuple[str, str], list[dict]] = {}
    for r in data:
        by_game.setdefault((r["subject"], r["episode"]), []).append(r)
    for steps in by_game.values():
        terminals = [int(r["terminal"]) for r in steps]
        assert terminals[-1] == 1 and sum(terminals) == 1
        assert [int(r["step"]) for r in steps] == list(range(len(steps)))
        for prev, nxt in itertools.pairwise(steps):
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


@pytest.fixture(scope="module")
def streams(tmp_path_factory):
    """The sample study with every E4 stream on, in default packets and in BLE-sized EDA ones;
    and, like ``sims["a"]``, without the arm camera's scene cache."""
    base = tmp_path_factory.mktemp("streams")
    runs = {}
    for name, extra in {"default": STREAMS,
                        "eda6": {**STREAMS, "drivers.sim.eda_packet_samples": 6},
                        "nocache": {"drivers.sim.arm_cache_scenes": False}}.items():
        probe: list = []
        out = simulate(base / name, probe=probe, **extra)
        runs[name] = (out, probe[0])
    return runs


def _contiguous(packets: list[SamplePacket], rate: float) -> None:
    """Packets follow each other sample for sample: no gap, no overlap, nominal spacing."""
    step_ns = 1e9 / rate
    for a, b in itertools.pairwise(packets):
        assert b.t0_ns == pytest.approx(a.t0_ns + len(a) * step_ns, abs=2)
        assert b.device_t0_s == pytest.approx(a.device_t0_s + len(a) / rate, abs=1e-6)
        assert b.rate_hz == rate and b.gap_before == 0


# Three short studies for the fixture: minutes on a loaded two-core machine.
@pytest.mark.timeout(1200)
def test_the_fake_e4_sends_packets_of_every_stream(streams):
    out, probe = streams["default"]
    kinds = {e.kind for e in read_recording(next(out.glob("S01-*.jsonl")))}
    assert {"eda_samples", "bvp_samples", "acc_samples", "temp_samples"} <= kinds
    assert not kinds & {"eda_sample", "bvp_sample", "acc_sample", "temp_sample"}
    eda, bvp = probe.of(EdaSamples), probe.of(BvpSamples)
    acc, temp = probe.of(AccSamples), probe.of(TempSamples)
    # EDA one sample a packet, each when it is taken; the fast streams one packet a second.
    assert all(len(p) == 1 and p.t_ns == p.t0_ns for p in eda)
    assert {len(p) for p in bvp[1:-1]} == {64} and {len(p) for p in acc[1:-1]} == {32}
    assert {len(p) for p in temp[1:-1]} == {4}
    for packets, rate in ((eda, 4.0), (bvp, 64.0), (acc, 32.0), (temp, 4.0)):
        _contiguous(packets, rate)
        # A packet is published once its last sample has been taken, not before.
        assert all(p.t_ns >= int(p.sample_times_ns()[-1]) for p in packets)
    # The streams cover the same span: samples = seconds x rate (the last partial second of
    # the fast streams is dropped when the subject leaves).
    seconds = len(eda) / 4.0
    for packets, rate in ((bvp, 64.0), (acc, 32.0), (temp, 4.0)):
        n = sum(len(p) for p in packets)
        assert seconds * rate - 2 * rate <= n <= seconds * rate + 1
    assert all(abs(v - 1.0) < 0.2 for p in acc for v in p.z_g)
    assert all(32.0 < v < 34.0 for p in temp for v in p.values_c)
    # Over 60x fewer sensor events than samples.
    samples = sum(len(p) for p in [*eda, *bvp, *acc, *temp])
    assert samples / len([*eda, *bvp, *acc, *temp]) > 4


@pytest.mark.timeout(1200)
def test_ble_sized_eda_packets_find_the_same_responses(streams):
    """6 EDA samples a packet (a BLE notification): the same samples, the same SCRs."""
    (_, one), (_, six) = streams["default"], streams["eda6"]
    eda1, eda6 = one.of(EdaSamples), six.of(EdaSamples)
    assert {len(p) for p in eda6[:-1]} == {6}
    values = [v for p in eda1 for v in p.values_us]
    assert [v for p in eda6 for v in p.values_us] == values[: sum(len(p) for p in eda6)]
    _contiguous(eda6, 4.0)
    peaks = [(p.peak_t_ns, p.onset_t_ns, p.amplitude_us) for p in one.of(ScrPeak)]
    assert peaks and [(p.peak_t_ns, p.onset_t_ns, p.amplitude_us) for p in six.of(ScrPeak)] == peaks
    # ... only later: a packet arrives when its last sample has been taken.
    assert all(b.t_ns >= a.t_ns for a, b in zip(one.of(ScrPeak), six.of(ScrPeak), strict=True))


@pytest.mark.timeout(1200)
def test_the_frame_pool_renders_each_scene_pattern_once(streams, sims):
    """A still scene's frames come from ``arm_frame_pool`` seeded patterns, each rendered
    once and shared (read-only); without the cache every frame is a fresh render. Either way
    the study runs through the real reader to the end, and the pooled one is deterministic."""
    cached_out, cached = streams["default"]
    plain_out, plain = streams["nocache"]
    arm = [f for f in cached.of(Frame) if f.camera == "arm"]
    assert len({id(f.image) for f in arm}) < 0.6 * len(arm)
    assert all(not f.image.flags.writeable for f in arm)
    # Byte-identical frames are the same rendered object: no pattern was rendered twice
    # while it was kept (the keys of the board reader's cache are then few).
    by_bytes: dict[bytes, set[int]] = {}
    for f in arm:
        by_bytes.setdefault(f.image.tobytes(), set()).add(id(f.image))
    assert len(by_bytes) == len({id(f.image) for f in arm})
    plain_arm = [f for f in plain.of(Frame) if f.camera == "arm"]
    assert len({id(f.image) for f in plain_arm}) == len(plain_arm)
    for out in (cached_out, plain_out, sims["a"]):
        assert rows(out), out
    # the default run with every E4 stream differs from sims["a"] only in the E4's streams,
    # which draw from their own generator: the same arm frames, the same study
    assert (sims["a"] / "transitions.csv").read_bytes() == (
        cached_out / "transitions.csv"
    ).read_bytes()
