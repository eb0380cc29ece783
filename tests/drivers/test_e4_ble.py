"""The E4 over BLE through bleak's real facade, with a fake peripheral backend at its seam.

No adapter is needed: ``FakeBleAir`` supplies ``BaseBleakClient``/``BaseBleakScanner``
subclasses to ``BleakClient(..., backend=...)``/``BleakScanner(..., backend=...)``, and the fake
wristband notifies the 20-byte layouts of the public reverse-engineered decoders.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import stat
import threading
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest

from drivers.e4 import ble_packets as b
from drivers.e4.ble import E4BleConfig, E4BleDriver
from emobot.cli import main
from emobot.errors import DeviceUnavailable
from emobot.events import AccSamples, BvpSamples, DriverStatus, EdaSamples, Fault, TempSamples
from emobot.testing import WAIT_S, EventProbe, make_context
from emobot.testing.conformance import check_component
from emobot.testing.fake_e4_ble import FakeBleAir, FakeE4Peripheral, eda_packet, temp_packet

FAST = {
    "backoff_initial_s": 0.05,
    "backoff_max_s": 0.2,
    "scan_timeout_s": WAIT_S,  # generous: the tests of a scan that fails set it short
    "connect_timeout_s": WAIT_S,
}


def index_coded() -> dict[str, Any]:
    return {
        "gsr": lambda t: 1 + t * 4,  # µS, ≥ 1 so plausible; the sample index is value - 1
        "bvp": lambda t: t * 64,  # the sample index
        "acc": lambda t: (32, -64, 64),
        "tmp": lambda t: 33.25,
    }


@contextlib.asynccontextmanager
async def running(
    air: FakeBleAir, **cfg: Any
) -> AsyncIterator[tuple[E4BleDriver, EventProbe, asyncio.Task[None]]]:
    ctx = make_context("e4")
    probe = EventProbe(ctx.bus)
    driver = E4BleDriver(
        E4BleConfig.model_validate({**FAST, **cfg}),
        ctx,
        client_backend=air.client_backend,
        scanner_backend=air.scanner_backend,
    )
    task = asyncio.create_task(driver.run())
    try:
        yield driver, probe, task
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)


def statuses(probe: EventProbe) -> list[tuple[str, str]]:
    return [(e.status, e.detail) for e in probe.of(DriverStatus)]


def flat(packets: list[Any], field: str = "values") -> list[float]:
    return [v for e in packets for v in getattr(e, field)]


def contiguous(values: list[float], start: int = 0) -> bool:
    ints = [round(v) for v in values]
    return ints == list(range(start, start + len(ints)))


@pytest.fixture
def wristband() -> FakeE4Peripheral:
    return FakeE4Peripheral(waveforms=index_coded(), battery_counts=990)


async def test_scan_by_name_connect_start_and_stream(wristband: FakeE4Peripheral) -> None:
    """Found by name; MTU asked; notifications enabled; start command; 20-byte packets decoded."""
    other = FakeE4Peripheral("00:07:80:00:00:99", name="SomeOtherBand")
    air = FakeBleAir([other, wristband])
    async with running(air) as (driver, probe, _):
        await probe.wait_for(BvpSamples, 4)
        await probe.wait_for(EdaSamples, 1)
        await probe.wait_for(TempSamples, 1)
        wall_s = driver.ctx.clock.wall_ns() / 1e9
    assert driver.address == wristband.address and other.connects == 0
    assert wristband.mtu_requests == [247] and driver.link.mtu == 247
    assert len(wristband.start_commands) == 1 and abs(wristband.start_commands[0] - wall_s) < 5
    t0 = float(wristband.start_commands[0])
    eda = probe.of(EdaSamples)[0]
    assert len(eda) == 6 and eda.rate_hz == 4.0 and eda.seq == 0
    assert [v - 1 for v in eda.values_us] == pytest.approx([0, 1, 2, 3, 4, 5], abs=1e-3)
    assert eda.device_t0_s == pytest.approx(t0, abs=1.0)  # wall seconds are truncated
    bvp = probe.of(BvpSamples)
    assert all(len(e) == 11 for e in bvp) and contiguous(flat(bvp))
    assert [e.seq for e in bvp] == list(range(len(bvp)))
    # sample times from the counter: packet k starts exactly k * 11 / 64 s after packet 0
    assert [(e.t0_ns - bvp[0].t0_ns) / 1e9 for e in bvp] == pytest.approx(
        [k * 11 / 64 for k in range(len(bvp))], abs=1e-6
    )
    acc = probe.of(AccSamples)[0]
    assert (acc.x_g, acc.y_g, acc.z_g) == ((0.5,) * 6, (-1.0,) * 6, (1.0,) * 6)
    temp = probe.of(TempSamples)[0]
    assert temp.values_c == (33.25,) * 8
    battery = b.battery_fraction(990)
    assert any(e.battery == pytest.approx(battery) for e in probe.of(DriverStatus))
    assert ("running", f"E4 {wristband.address} streaming gsr bvp acc tmp bat") in statuses(probe)
    assert not probe.of(Fault)


async def test_lost_packets_leave_a_reported_gap(wristband: FakeE4Peripheral) -> None:
    """Three BVP notifications lost on the air: the next packet says so; times do not shift."""
    air = FakeBleAir([wristband])
    async with running(air, streams=["bvp"]) as (driver, probe, _):
        await probe.wait_for(BvpSamples, 2)
        wristband.skip_packets("bvp", 3)
        await probe.wait_for(BvpSamples, where=lambda e: e.gap_before > 0)
    bvp = probe.of(BvpSamples)
    gapped = next(e for e in bvp if e.gap_before)
    before = bvp[bvp.index(gapped) - 1]
    assert gapped.gap_before == 33 and gapped.seq == before.seq + 4
    assert (gapped.t0_ns - before.t0_ns) / 1e9 == pytest.approx(4 * 11 / 64, abs=1e-6)
    # under the delta reading the lost steps are lost too: the relative level resumes from where
    # it was (one step on), which is why the gap is reported rather than papered over
    assert round(gapped.values[0]) == round(before.values[-1]) + 1
    assert driver.stats["lost_samples"] == 33
    fault = next(f for f in probe.of(Fault) if f.code == "e4_gap")
    assert "33 sample(s) lost" in fault.message and fault.severity == "warning"


async def test_reordered_packet_is_refused_and_reported(wristband: FakeE4Peripheral) -> None:
    """Two notifications swapped: the late one is refused (its slot was published as a gap)."""
    air = FakeBleAir([wristband])
    async with running(air, streams=["bvp"]) as (driver, probe, _):
        await probe.wait_for(BvpSamples, 2)
        wristband.reorder_next("bvp")
        await probe.wait_for(Fault, where=lambda f: f.code == "e4_reordered")
        n = len(probe.of(BvpSamples))
        await probe.wait_for(BvpSamples, n + 1)
    seqs = [e.seq for e in probe.of(BvpSamples)]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert driver.stats["late"] == 1 and driver.stats["gaps"] == 1


async def test_implausible_packets_are_refused_with_a_fault(wristband: FakeE4Peripheral) -> None:
    """Zero EDA (→ +inf µS), 60 °C skin: refused, logged raw, never an event; data flows on."""
    air = FakeBleAir([wristband])
    async with running(air, streams=["gsr", "tmp"]) as (driver, probe, _):
        await probe.wait_for(EdaSamples, 1)
        wristband.inject("gsr", bytes(18) + bytes([0, 200]))
        wristband.inject("tmp", temp_packet([60.0] * 8, 999))
        await probe.wait_for(Fault, 2, where=lambda f: f.code == "e4_implausible")
        n = len(probe.of(EdaSamples))
        await probe.wait_for(EdaSamples, n + 1)
    messages = [f.message for f in probe.of(Fault) if f.code == "e4_implausible"]
    assert any("EDA sample 0 is inf" in m for m in messages)
    assert any("temperature sample 0 is 60" in m for m in messages)
    for e in probe.of(EdaSamples):
        assert all(math.isfinite(v) and 0.01 <= v <= 100 for v in e.values_us)
    assert all(e.values_c[0] < 45 for e in probe.of(TempSamples))
    assert driver.stats["refused"] == 2
    assert any(s == "degraded" and "refusing implausible" in d for s, d in statuses(probe))


async def test_undecodable_packets_are_counted_not_fatal(wristband: FakeE4Peripheral) -> None:
    """A 3-byte notification fits no layout: counted and logged; streaming goes on."""
    air = FakeBleAir([wristband])
    async with running(air, streams=["bvp"]) as (driver, probe, _):
        await probe.wait_for(BvpSamples, 1)
        wristband.inject("bvp", b"\x01\x02\x03")
        n = len(probe.of(BvpSamples))
        await probe.wait_for(BvpSamples, n + 2)
    assert driver.stats["bad_input"] == 1


async def test_dropped_link_reconnects_with_backoff_and_restarts_streaming(
    wristband: FakeE4Peripheral,
) -> None:
    """An unsolicited disconnect → restarting → rescan, reconnect, notifications and start again."""
    air = FakeBleAir([wristband])
    async with running(air, streams=["bvp"]) as (driver, probe, _):
        await probe.wait_for(BvpSamples, 3)
        wristband.drop_link()
        await probe.wait_for(DriverStatus, where=lambda e: e.status == "restarting")
        n = len(probe.of(BvpSamples))
        await probe.wait_for(BvpSamples, n + 3)
    assert wristband.connects == 2 and len(wristband.start_commands) == 2
    restarting = next(e for e in probe.of(DriverStatus) if e.status == "restarting")
    assert "BLE link to E4 00:07:80:E4:00:01 lost" in restarting.detail and restarting.attempt == 1
    assert statuses(probe)[-1][0] == "running"
    assert driver.stats["connects"] == 2
    # a fresh connection starts a fresh counter timeline, not a gap
    assert driver.stats["gaps"] == 0


async def test_out_of_range_then_back(wristband: FakeE4Peripheral) -> None:
    """While the band is away every scan fails with a clear reason; when it returns, it streams."""
    air = FakeBleAir([wristband])
    cfg = {"address": wristband.address.lower(), "streams": ["bvp"], "scan_timeout_s": 0.3}
    async with running(air, **cfg) as (_, probe, _):
        await probe.wait_for(BvpSamples, 1)
        wristband.leave()
        await probe.wait_for(DriverStatus, 2, where=lambda e: e.status == "restarting")
        wristband.come_back()
        n = len(probe.of(BvpSamples))
        await probe.wait_for(BvpSamples, n + 1)
    details = [d for s, d in statuses(probe) if s == "restarting"]
    assert any(f"found no E4 at {wristband.address.lower()} within 0.3 s" in d for d in details)
    attempts = [e.attempt for e in probe.of(DriverStatus) if e.status == "restarting"]
    assert attempts[:2] == [1, 2]  # counted up while failing...
    assert statuses(probe)[-1][0] == "running"  # ...and reset by the successful setup


async def test_refused_connections_are_retried(wristband: FakeE4Peripheral) -> None:
    """A connect that fails in the stack is a DeviceUnavailable, retried until it works."""
    wristband.refuse_connects = 2
    air = FakeBleAir([wristband])
    async with running(air, streams=["bvp"]) as (_, probe, _):
        await probe.wait_for(BvpSamples, 1)
    failures = [d for s, d in statuses(probe) if s == "restarting"]
    assert len(failures) == 2 and all(
        "setup failed" in d and "le-connection-abort" in d for d in failures
    )


async def test_gives_up_after_max_attempts_with_the_reason() -> None:
    """Nothing to find: 'failed' naming the target, and DeviceUnavailable for the runtime."""
    air = FakeBleAir([])
    async with running(air, name="Empatica E4", max_attempts=2, scan_timeout_s=0.3) as (
        _, probe, task
    ):
        with pytest.raises(DeviceUnavailable, match="gave up after 2 attempt"):
            await asyncio.wait_for(task, WAIT_S)
    last = probe.of(DriverStatus)[-1]
    assert last.status == "failed" and "an E4 advertising as 'Empatica E4'" in last.detail
    assert air.scans == 2


async def test_silent_link_is_reported(wristband: FakeE4Peripheral) -> None:
    """Connected but never started (no start command): the watchdog says so and reconnects."""
    air = FakeBleAir([wristband])
    async with running(air, send_start_command=False, stale_after_s=0.3, streams=["gsr"]) as (
        _,
        probe,
        _,
    ):
        found = await probe.wait_for(
            DriverStatus, where=lambda e: e.status == "restarting", timeout_s=5
        )
    assert "connected but no notification for 0.3 s" in found[0].detail
    assert wristband.start_commands == []


async def test_shutdown_sends_the_stop_command_then_disconnects(
    wristband: FakeE4Peripheral,
) -> None:
    """Cancelling run() writes 0x0A to the command characteristic before disconnecting."""
    air = FakeBleAir([wristband])
    async with running(air, streams=["bvp"]) as (_, probe, _):
        await probe.wait_for(BvpSamples, 1)
    assert wristband.stop_commands == 1 and wristband.writes[-1] == (b.COMMAND_CHAR_UUID, b"\x0a")
    assert wristband.client is None


async def test_notifications_from_another_thread_and_overflow_drop_oldest(
    wristband: FakeE4Peripheral,
) -> None:
    """Callbacks on a foreign thread reach the loop; a flood beyond the queue drops the oldest."""
    air = FakeBleAir([wristband])
    cfg = {"streams": ["gsr"], "queue_size": 16, "send_start_command": False, "stale_after_s": 30}
    async with running(air, **cfg) as (driver, probe, _):
        await probe.wait_for(DriverStatus, where=lambda e: e.status == "running")
        callback = wristband._callbacks[b.GSR_CHAR_UUID]
        packets = [eda_packet([1.0 + i / 100] * 6, i + 1) for i in range(100)]

        def flood() -> None:
            for pkt in packets:
                callback(bytearray(pkt))

        thread = threading.Thread(target=flood)
        thread.start()
        # every _put is now on the loop's ready queue, ahead of the consumer's wake-up
        thread.join()
        last = await probe.wait_for(
            EdaSamples, where=lambda e: abs(e.values_us[0] - 1.99) < 1e-4, timeout_s=5
        )
    assert driver.stats["dropped"] >= 100 - 16
    eda = probe.of(EdaSamples)
    assert len(eda) <= 16 and eda[-1] is last[0]  # the newest survive, in order
    assert [e.seq for e in eda] == list(range(len(eda)))


async def test_raw_capture_is_private_and_decodes_offline_with_either_layout(
    wristband: FakeE4Peripheral, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """log_raw_packets writes a 0600 capture; `emobot e4 decode` re-decodes it, any layout."""
    path = tmp_path / "e4.capture.jsonl"
    air = FakeBleAir([wristband])
    async with running(air, streams=["gsr", "bvp"], log_raw_packets=True,
                       capture_path=str(path)) as (_, probe, _):  # fmt: skip
        await probe.wait_for(EdaSamples, 2)
        live_eda = flat(probe.of(EdaSamples), "values_us")
        live_bvp = flat(probe.of(BvpSamples))
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    summary = E4BleDriver.decode_capture(path, {})
    assert summary["plugin"] == "e4_ble" and summary["options"]["eda_layout"] == "u24be"
    offline_eda = [v for pk in summary["packets"] if pk.stream == "gsr" for v in pk.channels[0]]
    assert offline_eda[: len(live_eda)] == pytest.approx(live_eda)
    assert summary["streams"]["bvp"]["samples"] >= len(live_bvp)
    assert summary["streams"]["bvp"]["seq_steps"] == {1: summary["streams"]["bvp"]["packets"] - 1}

    capsys.readouterr()  # the driver's own log lines
    assert main(["e4", "decode", str(path), "--eda-layout", "u16be_flag"]) == 0
    out = capsys.readouterr().out
    assert "eda_layout=u16be_flag" in out
    assert "not the flag 0xac" in out  # a u24be capture cannot be read as the other layout
    assert main(["e4", "decode", str(path), "--json"]) == 0
    assert '"eda_layout": "u24be"' in capsys.readouterr().out


def test_decode_refuses_what_is_not_a_capture(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A missing file, a non-capture and a folder: exit 2 with one line naming the file."""
    other = tmp_path / "x.jsonl"
    other.write_text('{"hello": 1}\n')
    for target in (tmp_path / "missing.jsonl", other, tmp_path):
        assert main(["e4", "decode", str(target)]) == 2
        err = capsys.readouterr().err
        assert str(target) in err and "Traceback" not in err and err.count("\n") == 1


async def test_a_cancel_that_lands_with_a_packet_still_stops_the_driver(
    wristband: FakeE4Peripheral,
) -> None:
    """A notification and the cancel in one loop pass: the driver stops (3.11's wait_for did not).

    Found by CI on a loaded machine: ``asyncio.wait_for(queue.get())`` returned the packet and
    dropped the cancel, so the driver streamed on and ``stop`` waited for ever.
    """
    air = FakeBleAir([wristband])
    async with running(air, streams=["gsr", "bvp"]) as (_, probe, task):
        await probe.wait_for(EdaSamples, 1)
        wristband.inject("bvp", bytes(20))  # queued now; the consumer wakes in the next pass
        task.cancel()
        done, _ = await asyncio.wait({task}, timeout=WAIT_S)
        assert done == {task} and task.cancelled()


async def test_conformance(wristband: FakeE4Peripheral) -> None:
    """Starts, emits only declared kinds, stops on cancel, config round-trips."""
    air = FakeBleAir([wristband])

    def factory(config: Any, ctx: Any) -> E4BleDriver:
        return E4BleDriver(
            config, ctx, client_backend=air.client_backend, scanner_backend=air.scanner_backend
        )

    probe = await check_component(
        E4BleDriver, {"scan_timeout_s": WAIT_S}, factory=factory,
        until=lambda p: p.of(BvpSamples),
    )
    assert probe.of(BvpSamples)
    assert wristband.client is None  # disconnected on cancel


def test_config_refuses_what_ble_cannot_give() -> None:
    """IBI is computed by Empatica's software; unknown layouts and bad curves are refused."""
    with pytest.raises(ValueError):
        E4BleConfig.model_validate({"streams": ["ibi"]})
    with pytest.raises(ValueError, match="listed twice"):
        E4BleConfig.model_validate({"streams": ["gsr", "gsr"]})
    with pytest.raises(ValueError):
        E4BleConfig.model_validate({"eda_layout": "float32"})
    with pytest.raises(ValueError, match="counts descending"):
        E4BleConfig.model_validate({"battery_curve": [[800, 0.0], [990, 1.0]]})
    with pytest.raises(ValueError):
        E4BleConfig.model_validate({"plausible": {"eda_min_us": 5, "eda_max_us": 1}})


@pytest.mark.hardware
async def test_real_e4_streams_plausible_eda(tmp_path: Path) -> None:
    """A real wristband (``--hardware``; EMOBOT_E4_ADDRESS or scan by name) gives plausible EDA."""
    ctx = make_context("e4", recording_dir=str(tmp_path))
    probe = EventProbe(ctx.bus)
    cfg = E4BleConfig.model_validate(
        {"address": os.environ.get("EMOBOT_E4_ADDRESS"), "log_raw_packets": True, "max_attempts": 3}
    )
    task = asyncio.create_task(E4BleDriver(cfg, ctx).run())
    try:
        eda = await probe.wait_for(EdaSamples, 5, timeout_s=60)
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
    values = flat(eda, "values_us")
    assert all(0.01 <= v <= 100 for v in values), values


async def test_capture_never_overwrites_and_a_failing_one_is_a_fault_not_a_crash(
    wristband: FakeE4Peripheral, tmp_path: Path
) -> None:
    """An existing capture file gets a sibling (-2); an unwritable path is a Fault, data flows."""
    taken = tmp_path / "e4.capture.jsonl"
    taken.write_text("keep me\n")
    air = FakeBleAir([wristband])
    async with running(air, streams=["bvp"], log_raw_packets=True, capture_path=str(taken)) as (
        driver, probe, _,
    ):  # fmt: skip
        await probe.wait_for(BvpSamples, 1)
    assert taken.read_text() == "keep me\n"
    assert (tmp_path / "e4.capture-2.jsonl").stat().st_size > 0
    bad = "/proc/emobot-no-such-dir/e4.capture.jsonl"
    async with running(air, streams=["bvp"], log_raw_packets=True, capture_path=bad) as (
        driver, probe, _,
    ):  # fmt: skip
        await probe.wait_for(BvpSamples, 2)
    fault = next(f for f in probe.of(Fault) if f.code == "e4_capture")
    assert bad in fault.message and driver.capture is None


def test_decode_reports_bad_capture_lines_with_file_and_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Torn or foreign lines inside a capture: `FILE:LINE: problem` on stderr, the rest decoded."""
    good = eda_packet([2.0] * 6, 1).hex()
    path = tmp_path / "c.jsonl"
    path.write_text(
        '{"format":"emobot.e4.capture","version":1,"plugin":"e4_ble","config":{}}\n'
        f'{{"t_ns":1,"event":"start","start_unix_s":1700000000}}\n'
        f'{{"t_ns":2,"stream":"gsr","hex":"{good}"}}\n'
        '{"t_ns":3,"stream":"gsr","hex":"zz"}\n'
        '{"t_ns":-4,"line":"x"}\n'
        '[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[\n'
        '{"t_ns":5,"stream":"gsr","hex":"0102"}\n'
        '{"t_ns":6,"stream":"gsr","he'
    )
    assert main(["e4", "decode", str(path), "--json"]) == 0
    captured = capsys.readouterr()
    for n in (4, 5, 6, 8):
        assert f"{path}:{n}:" in captured.err
    assert "Traceback" not in captured.err
    summary = json.loads(captured.out.strip().splitlines()[-1])
    gsr = summary["streams"]["gsr"]
    assert gsr["packets"] == 1 and gsr["undecodable"] == 1


def test_mtu_plan_per_bleak_backend() -> None:
    """The MTU decision for each of bleak 3.1's backends (drivers/e4/ble.py's docstring): ask
    only where a backend can be asked; never report BlueZ's placeholder 23 as the MTU."""
    from drivers.e4.ble import mtu_plan

    class Asks:
        async def request_mtu(self, n: int) -> None: ...

    class BleakClientBlueZDBus:
        _mtu_size = None

    class AcquiredBlueZDBus:  # after bleak's private _acquire_mtu()
        _mtu_size = 517

    names = {n: type(n, (), {})() for n in
             ("BleakClientCoreBluetooth", "BleakClientWinRT", "BleakClientP4Android",
              "BleakClientAndroid", "SomethingElse")}
    assert mtu_plan(Asks()).request and mtu_plan(Asks()).read
    bluez = mtu_plan(BleakClientBlueZDBus())
    assert (bluez.request, bluez.read) == (False, False) and "BlueZ" in bluez.how
    assert mtu_plan(AcquiredBlueZDBus()).read
    for name in ("BleakClientCoreBluetooth", "BleakClientWinRT", "BleakClientP4Android",
                 "BleakClientAndroid"):
        plan = mtu_plan(names[name])
        assert (plan.request, plan.read) == (False, True), name
    other = mtu_plan(names["SomethingElse"])
    assert (other.request, other.read) == (False, False)
    assert mtu_plan(None).request is False


def test_bleak_backends_still_offer_no_public_mtu_request() -> None:
    """If a bleak release adds one, mtu_plan should use it: this test says so."""
    import bleak
    from bleak.backends.client import BaseBleakClient

    assert not hasattr(BaseBleakClient, "request_mtu")
    assert not hasattr(bleak.BleakClient, "request_mtu")
