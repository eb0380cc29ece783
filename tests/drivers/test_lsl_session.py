"""The LSL inlet driver feeding the SCR counter in a simulated session (issue 20).

A lab whose E4 already streams to the Lab Streaming Layer: the simulator plays the user and the
robot, but its fake E4 is off (``[drivers.sim] e4 = false``) and the EDA comes from a real
pylsl outlet on loopback (``LSLAPICFG`` set by tests/conftest.py) through ``drivers/lsl``. The
run is on the real clock: the inlet pulls in a worker thread, and a virtual clock stands still
while thread work is pending.
"""

from __future__ import annotations

import itertools
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pylsl

from emobot.events import EdaSamples, GameStatus, ScrPeak, StepStarted
from emobot.perception.eda_synth import EdaStream
from emobot.recording.reader import read_recording

SCR_EVERY_S = 4.0  # one response every 4 s, 0.3 µS: all above the 0.05 µS threshold


class _EdaOutlet(threading.Thread):
    """A 4 Hz EDA outlet with an SCR every ``SCR_EVERY_S``, pushed in real time."""

    def __init__(self, name: str) -> None:
        super().__init__(daemon=True)
        info = pylsl.StreamInfo(name, "EDA", 1, 4.0, "float32", f"{name}-src")
        self.outlet = pylsl.StreamOutlet(info)
        self.stop = threading.Event()
        self.onsets: list[float] = []  # LSL clock
        self.samples = 0

    def run(self) -> None:
        t0 = pylsl.local_clock()
        eda = EdaStream(sampling_rate_hz=4.0, tonic_us=2.0, noise_us=0.002, seed=1, t0_s=t0)
        next_scr = t0 + 2.0
        while not self.stop.is_set():
            while next_scr < eda.next_t_s + 1.0:
                eda.trigger(next_scr, 0.3)
                self.onsets.append(next_scr)
                next_scr += SCR_EVERY_S
            t, v = eda.next_sample()
            delay = t - pylsl.local_clock()
            if delay > 0:
                time.sleep(delay)
            self.outlet.push_sample([v], t)
            self.samples += 1


def _config(tmp_path: Path, stream: str) -> Path:
    text = (Path(__file__).parents[2] / "config.toml").read_text()
    for old, new in (
        ('mode = "virtual"', 'mode = "real"'),
        ('compress = "gzip"', 'compress = "none"'),
        ("subjects = 5", "subjects = 1\ne4 = false\nboard_reset_s = 0.5\ndisplay_latency_s = 0.05"),
        ("baxter_step_s = 2.5", "baxter_step_s = 0.2"),
        ("grasp_failure_rate = 0.02", "grasp_failure_rate = 0.0"),
        ("think_median_s = 28.0", "think_median_s = 2.0\nthink_sigma = 0.1\nmove_s = 0.5"),
        ("games_per_session = 3", "games_per_session = 1"),
        ("between_games_s = 20", "between_games_s = 1"),
        ("max_plies = 64", "max_plies = 10"),
    ):
        assert old in text, old
        text = text.replace(old, new)
    text += f"""
[drivers.lsl_eda]
plugin = "lsl_inlet"
kind = "eda"
stream_name = "{stream}"
resolve_timeout_s = 20
"""
    path = tmp_path / "lsl-session.toml"
    path.write_text(text)
    return path


def test_lsl_eda_feeds_the_scr_counter_and_the_decisions(tmp_path: Path) -> None:
    stream = f"emobot-test-e4-{uuid.uuid4().hex[:8]}"
    source = _EdaOutlet(stream)
    source.start()
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "emobot.cli", "--log-level", "warning", "run", "--config",
         str(_config(tmp_path, stream)), "--out", str(out), "-q"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        # the inlet never ends by itself: stop the run once the session is over
        deadline = time.monotonic() + 420
        while time.monotonic() < deadline and proc.poll() is None:
            recs = list(out.glob("S01-*.jsonl"))
            if recs and b'"kind":"session_ended"' in recs[0].read_bytes():
                break
            time.sleep(1.0)
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        assert time.monotonic() < deadline, "the simulated session did not end in time"
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
        source.stop.set()
        source.join(5)
    assert proc.returncode == 0, err[-2000:]
    events = read_recording(next(out.glob("S01-*.jsonl"))).events()

    eda = [e for e in events if isinstance(e, EdaSamples)]
    assert eda and {e.source for e in eda} == {"drivers.lsl_eda"}  # no fake E4 in the run
    assert sum(len(e.values_us) for e in eda) >= 40
    peaks = [e for e in events if isinstance(e, ScrPeak)]
    span_s = (eda[-1].t0_ns - eda[0].t0_ns) / 1e9
    # every pushed response inside the streamed span is counted once (± the ends)
    expected = span_s / SCR_EVERY_S
    assert expected - 2 <= len(peaks) <= expected + 1, (len(peaks), span_s)
    gaps = [(b.peak_t_ns - a.peak_t_ns) / 1e9 for a, b in itertools.pairwise(peaks)]
    assert gaps and all(abs(g - SCR_EVERY_S) < 0.6 for g in gaps), gaps
    # the responses sit where the outlet put them: each detected onset, mapped back from
    # emobot's clock to the LSL clock, lies at a pushed onset
    onsets_lsl = [eda[0].device_t0_s + (p.onset_t_ns - eda[0].t0_ns) / 1e9 for p in peaks]
    near = [min(abs(o - s) for s in source.onsets) for o in onsets_lsl]
    assert max(near) < 0.6, near

    # each decision's n_scr is exactly the peaks that reached the session since the previous
    # one (counted in the order the session consumed them: up to each step's GameStatus)
    steps = [e for e in events if isinstance(e, StepStarted)]
    assert len(steps) >= 2
    index = {e.event_id: i for i, e in enumerate(events)}
    status_at = [index[s.cause_id] for s in steps]
    assert all(isinstance(events[i], GameStatus) for i in status_at)
    for k in range(1, len(steps)):
        if set(steps[k].flags) & {"eda_stale", "eda_no_signal"}:
            continue
        between = sum(isinstance(e, ScrPeak) for e in events[status_at[k - 1] + 1 : status_at[k]])
        assert steps[k].n_scr == between, (k, steps[k].n_scr, between)
    assert any(s.pa == "present" and s.n_scr >= 1 for s in steps)
