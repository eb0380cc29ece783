"""Lab Streaming Layer: outlets read back by real inlets, the inlet driver, loopback only.

Everything here runs the real liblsl (the pylsl wheel's) on 127.0.0.1, confined by the loopback
``lsl_api.cfg`` that tests/conftest.py installs.
"""

from __future__ import annotations

import asyncio
import os
import re
import shutil
import subprocess
import sys
import textwrap
import uuid
from pathlib import Path

import numpy as np
import pylsl
import pytest
from pydantic import ValidationError

from drivers.lsl.driver import LslInlet, LslInletConfig
from emobot import lsl
from emobot.events import (
    AccSamples,
    EdaSamples,
    ExternalMarker,
    FaceEmotion,
    RobotAction,
    ScrPeak,
    Transition,
)
from emobot.testing import WAIT_S, EventProbe, make_context
from emobot.testing import until as _until
from plugins.lsl_outlet.handler import LslConfig, LslOutlets


def _inlet(name: str, timeout: float = WAIT_S) -> pylsl.StreamInlet:
    found = pylsl.resolve_byprop("name", name, 1, timeout)
    assert found, f"no LSL stream named {name}"
    inlet = pylsl.StreamInlet(found[0])
    inlet.open_stream(timeout)
    return inlet


def _pull(inlet: pylsl.StreamInlet, n: int, timeout_s: float = WAIT_S) -> tuple[list, list]:
    samples: list = []
    stamps: list = []
    deadline = pylsl.local_clock() + timeout_s
    while len(samples) < n and pylsl.local_clock() < deadline:
        s, t = inlet.pull_chunk(timeout=0.2)
        samples += s
        stamps += t
    return samples, stamps


async def test_outlets_are_read_back_with_values_and_times_within_1ms() -> None:
    """EDA, ACC, SCR peaks and markers reach a real inlet as pushed, stamped on the LSL clock."""
    sid = f"emobot-test-{uuid.uuid4().hex[:8]}"
    ctx = make_context("lsl")
    out = LslOutlets(LslConfig(source_id=sid), ctx)
    out._open()
    cmap = out.clock_map
    eda_in = _inlet("emobot-E4-EDA")
    acc_in = _inlet("emobot-E4-ACC")
    scr_in = _inlet("emobot-SCR")
    mark_in = _inlet(lsl.MARKER_STREAM)
    # Let the inlets' feeds connect before the first push (an outlet keeps no history by default).
    read = {"emobot-E4-EDA", "emobot-E4-ACC", "emobot-SCR", lsl.MARKER_STREAM}
    outlets = [o for o in out._outlets.values() if o.get_info().name() in read]
    assert len(outlets) == 4
    await _until(lambda: all(o.have_consumers() for o in outlets),
                 what="each outlet read here has its inlet")
    t0 = ctx.clock.now_ns()
    eda = ctx.make(EdaSamples, t0_ns=t0, rate_hz=4.0, values_us=(0.51, 0.52, 0.6, 0.58))
    acc = ctx.make(
        AccSamples, t0_ns=t0, rate_hz=32.0, x_g=(0.0, 0.5), y_g=(1.0, -1.0), z_g=(0.25, 2.0)
    )
    peak = ctx.make(ScrPeak, peak_t_ns=t0 + 700_000_000, onset_t_ns=t0, amplitude_us=0.12)
    action = ctx.make(
        RobotAction, subject="S01", game_id=0, step=3, state=7, action=4, fd="happy",
        da="easier", behaviour_prob=1 / 9, policy="random",
    )
    for ev in (eda, acc, peak, action):
        await out.handle(ev)

    values, stamps = _pull(eda_in, 4)
    assert [round(v[0], 5) for v in values] == [0.51, 0.52, 0.6, 0.58]
    expected = [cmap.to_lsl(int(t)) for t in eda.sample_times_ns()]
    assert np.max(np.abs(np.array(stamps) - expected)) < 1e-3
    assert np.allclose(np.diff(stamps), 0.25, atol=1e-6)

    values, stamps = _pull(acc_in, 2)
    assert np.allclose(values, [[0.0, 1.0, 0.25], [0.5, -1.0, 2.0]])
    assert abs(stamps[1] - stamps[0] - 1 / 32) < 1e-6

    values, stamps = _pull(scr_in, 1)
    assert values[0][0] == pytest.approx(0.12, abs=1e-6)
    assert abs(stamps[0] - cmap.to_lsl(peak.peak_t_ns)) < 1e-3

    values, stamps = _pull(mark_in, 1)
    back = lsl.decode_marker(values[0][0])
    assert back == action
    assert abs(stamps[0] - cmap.to_lsl(action.t_ns)) < 1e-3
    # The stream metadata names the channels and their units, as LabRecorder stores them.
    info = eda_in.info(5.0)
    ch = info.desc().child("channels").child("channel")
    assert ch.child_value("label") == "eda" and ch.child_value("unit") == "microsiemens"
    assert info.nominal_srate() == 4.0
    for inlet in (eda_in, acc_in, scr_in, mark_in):
        inlet.close_stream()
    await out.safe_stop()


def _outlet(name: str, type_: str, channels: int, rate: float, fmt: str) -> pylsl.StreamOutlet:
    info = pylsl.StreamInfo(name, type_, channels, rate, fmt, f"{name}-src")
    return pylsl.StreamOutlet(info)


async def _run_inlet(cfg: LslInletConfig, outlet: pylsl.StreamOutlet, push, until) -> EventProbe:
    ctx = make_context("lsl_in")
    probe = EventProbe(ctx.bus)
    driver = LslInlet(cfg, ctx)
    task = asyncio.create_task(driver.run())
    try:
        await probe.wait_for(
            __import__("emobot.events", fromlist=["DriverStatus"]).DriverStatus,
            where=lambda e: e.status == "running",
        )
        # the driver's inlet is connected to our outlet (it keeps no history for a late inlet)
        await _until(outlet.have_consumers, what="the driver's inlet connected")
        push()
        await _until(lambda: until(probe), what="the pushed samples arrived")
    finally:
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
    return probe


async def test_inlet_driver_publishes_eda_packets_with_mapped_times() -> None:
    """An EDA stream from another tool becomes EdaSamples (scaled to µS, NaN for garbage)."""
    name = f"ext-eda-{uuid.uuid4().hex[:6]}"
    outlet = _outlet(name, "GSR", 2, 4.0, "float32")
    now = pylsl.local_clock()
    data = [[500.0, 9.0], [510.0, 9.0], [float("inf"), 9.0], [530.0, 9.0]]
    stamps = [now + i * 0.25 for i in range(4)]
    cfg = LslInletConfig(kind="eda", stream_name=name, channel=0, scale=0.001)
    probe = await _run_inlet(
        cfg, outlet,
        lambda: outlet.push_chunk(data, stamps),
        lambda p: sum(len(e) for e in p.of(EdaSamples)) >= 4,
    )
    packets = probe.of(EdaSamples)
    values = [v for p in packets for v in p.values_us]
    assert values[0] == pytest.approx(0.5) and values[1] == pytest.approx(0.51)
    assert np.isnan(values[2]) and values[3] == pytest.approx(0.53)
    assert all(p.rate_hz == 4.0 for p in packets)
    assert packets[0].device_t0_s == pytest.approx(stamps[0], abs=1e-3)


async def test_inlet_driver_face_and_markers() -> None:
    """Three probability channels become FaceEmotion; a marker stream becomes ExternalMarker."""
    fname = f"ext-face-{uuid.uuid4().hex[:6]}"
    face_out = _outlet(fname, "FacialEmotion", 3, 0.0, "float32")
    cfg = LslInletConfig(kind="face", stream_name=fname, face_labels=("happy", "neutral", "angry"))
    probe = await _run_inlet(
        cfg, face_out,
        lambda: face_out.push_sample([0.7, 0.2, 0.1]),
        lambda p: bool(p.of(FaceEmotion)),
    )
    face = probe.of(FaceEmotion)[0]
    assert face.label == "happy"
    assert face.probs == pytest.approx((0.1, 0.7, 0.2))

    mname = f"ext-markers-{uuid.uuid4().hex[:6]}"
    mark_out = _outlet(mname, "Markers", 1, 0.0, "string")
    probe = await _run_inlet(
        LslInletConfig(kind="markers", stream_name=mname), mark_out,
        lambda: mark_out.push_sample(["block 2 start"]),
        lambda p: bool(p.of(ExternalMarker)),
    )
    marker = probe.of(ExternalMarker)[0]
    assert marker.value == "block 2 start" and marker.stream == mname


def test_inlet_config_needs_a_stream_and_refuses_quotes() -> None:
    with pytest.raises(ValidationError, match="name the stream"):
        LslInletConfig(kind="eda")
    with pytest.raises(ValidationError, match="quote"):
        LslInletConfig(kind="eda", stream_name="a' or name='b")
    with pytest.raises(ValidationError, match="permutation"):
        LslInletConfig(kind="face", stream_type="X", face_labels=("happy", "happy", "angry"))
    assert LslInletConfig(kind="eda", stream_type="EDA", source_id="e4").predicate() == (
        "type='EDA' and source_id='e4'"
    )


def test_marker_codec_only_decodes_our_events() -> None:
    ctx = make_context("m")
    t = ctx.make(
        Transition, subject="S01", game_id=1, step=0, state=1, action=2, reward=0.5,
        next_state=3, terminal=False, behaviour_prob=1 / 9, level=3, game_score=0, fe_score=1,
        n_scr=2,
    )
    assert lsl.decode_marker(lsl.encode_marker(t)) == t
    assert lsl.decode_marker("button pressed") is None
    assert lsl.decode_marker('{"kind": "eda_samples"}') is None


_PROBE = textwrap.dedent(
    """
    import pylsl, time
    info = pylsl.StreamInfo("loopcheck", "EDA", 1, 4.0, "float32", "loopcheck-src")
    out = pylsl.StreamOutlet(info)
    found = pylsl.resolve_byprop("name", "loopcheck", 1, 30.0)  # generous: each returns early
    inlet = pylsl.StreamInlet(found[0]); inlet.open_stream(30.0)
    out.wait_for_consumers(30.0)
    out.push_chunk([[1.0], [2.0]])
    got, deadline = [], time.monotonic() + 30.0
    while len(got) < 2 and time.monotonic() < deadline:
        got += inlet.pull_chunk(timeout=1.0)[0]
    print(len(got))
    pylsl.resolve_streams(wait_time=1.0)
    """
)


@pytest.mark.skipif(sys.platform != "linux", reason="strace is Linux-only")
def test_loopback_config_sends_to_127_0_0_1_only(tmp_path: Path) -> None:
    """Under the loopback config every LSL socket send and connect goes to 127.0.0.1 (strace)."""
    strace = shutil.which("strace")
    assert strace, "strace is needed for this check (.ci/setup installs it)"
    script = tmp_path / "probe.py"
    script.write_text(_PROBE)
    trace = tmp_path / "trace.txt"
    env = dict(os.environ, LSLAPICFG=str(lsl.loopback_config(tmp_path)))
    proc = subprocess.run(
        [strace, "-f", "-qq", "-e", "trace=connect,sendto,sendmsg", "-o", str(trace),
         sys.executable, str(script)],
        env=env, capture_output=True, text=True, timeout=60, check=False,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip().splitlines()[-1] == "2"
    text = trace.read_text()
    v4 = re.findall(r'inet_addr\("([0-9.]+)"\)', text)
    v4 += re.findall(r'inet_pton\(AF_INET, "([0-9.]+)"', text)
    assert v4, "the trace shows no IPv4 traffic at all: the check would prove nothing"
    assert set(v4) == {"127.0.0.1"}, sorted(set(v4))
    assert "AF_INET6" not in text
