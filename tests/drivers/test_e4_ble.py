"""E4BleDriver's state machine through bleak's real facade, with a fake backend at its seam.

No adapter is needed: ``FakeBleAir`` supplies ``BaseBleakClient``/``BaseBleakScanner``
subclasses to ``BleakClient(..., backend=...)``/``BleakScanner(..., backend=...)``.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import threading
import time
from collections.abc import AsyncIterator
from typing import Any

import pytest

from drivers.e4 import protocol as p
from drivers.e4.ble import E4BleConfig, E4BleDriver
from emobot.errors import DeviceUnavailable
from emobot.events import AccSample, BvpSample, DriverStatus, EdaSample, TempSample
from emobot.testing import EventProbe, make_context
from emobot.testing.conformance import check_component
from emobot.testing.fake_e4 import FakeBleAir, FakeE4Peripheral

FAST = {
    "backoff_initial_s": 0.05,
    "backoff_max_s": 0.2,
    "scan_timeout_s": 0.3,
    "connect_timeout_s": 2.0,
}


def index_coded() -> dict[str, Any]:
    return {
        "gsr": lambda t: t * 4,
        "bvp": lambda t: t * 64,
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


def contiguous(values: list[float]) -> bool:
    ints = [round(v) for v in values]
    return ints == list(range(len(ints)))


@pytest.fixture
def wristband() -> FakeE4Peripheral:
    return FakeE4Peripheral(waveforms=index_coded(), battery_pct=64)


async def test_scan_by_name_connect_start_and_stream(wristband: FakeE4Peripheral) -> None:
    """Found by its advertised name; notifications enabled; start command carries wall time."""
    other = FakeE4Peripheral("00:07:80:00:00:99", name="SomeOtherBand")
    air = FakeBleAir([other, wristband])
    async with running(air) as (driver, probe, _):
        await probe.wait_for(BvpSample, 40, timeout_s=5)
        await probe.wait_for(EdaSample, 3, timeout_s=5)
        wall_s = driver.ctx.clock.wall_ns() / 1e9
    assert driver.address == wristband.address and other.connects == 0
    assert len(wristband.start_commands) == 1 and abs(wristband.start_commands[0] - wall_s) < 5
    t0 = float(wristband.start_commands[0])
    eda = probe.of(EdaSample)
    assert contiguous([e.value_us for e in eda])
    assert [e.device_t_s for e in eda[:3]] == pytest.approx([t0, t0 + 0.25, t0 + 0.5])
    assert contiguous([e.value for e in probe.of(BvpSample)])
    acc = probe.of(AccSample)[0]
    assert (acc.x_g, acc.y_g, acc.z_g) == (0.5, -1.0, 1.0)
    assert probe.of(TempSample)[0].value_c == 33.25
    assert any(e.battery == pytest.approx(0.64) for e in probe.of(DriverStatus))
    assert ("running", f"E4 {wristband.address} streaming gsr bvp acc tmp bat") in statuses(probe)


async def test_dropped_link_reconnects_with_backoff_and_restarts_streaming(
    wristband: FakeE4Peripheral,
) -> None:
    """An unsolicited disconnect → restarting → rescan, reconnect, notifications and start again."""
    air = FakeBleAir([wristband])
    async with running(air, streams=["bvp"]) as (driver, probe, _):
        await probe.wait_for(BvpSample, 8, timeout_s=5)
        wristband.drop_link()
        await probe.wait_for(DriverStatus, where=lambda e: e.status == "restarting", timeout_s=5)
        n = len(probe.of(BvpSample))
        await probe.wait_for(BvpSample, n + 8, timeout_s=5)
    assert wristband.connects == 2 and len(wristband.start_commands) == 2
    restarting = next(e for e in probe.of(DriverStatus) if e.status == "restarting")
    assert "BLE link to E4 00:07:80:E4:00:01 lost" in restarting.detail and restarting.attempt == 1
    assert statuses(probe)[-1][0] == "running"
    assert driver.stats["connects"] == 2


async def test_out_of_range_then_back(wristband: FakeE4Peripheral) -> None:
    """While the band is away every scan fails with a clear reason; when it returns, it streams."""
    air = FakeBleAir([wristband])
    async with running(air, address=wristband.address.lower(), streams=["gsr"]) as (_, probe, _):
        await probe.wait_for(EdaSample, 1, timeout_s=5)
        wristband.leave()
        await probe.wait_for(DriverStatus, 2, where=lambda e: e.status == "restarting", timeout_s=5)
        wristband.come_back()
        n = len(probe.of(EdaSample))
        await probe.wait_for(EdaSample, n + 1, timeout_s=5)
    details = [d for s, d in statuses(probe) if s == "restarting"]
    assert any(f"found no E4 at {wristband.address.lower()} within 0.3 s" in d for d in details)
    attempts = [e.attempt for e in probe.of(DriverStatus) if e.status == "restarting"]
    assert attempts[:2] == [1, 2]  # counted up while failing...
    assert statuses(probe)[-1][0] == "running"  # ...and reset by the successful setup


async def test_refused_connections_are_retried(wristband: FakeE4Peripheral) -> None:
    """A connect that fails in the stack is a DeviceUnavailable, retried until it works."""
    wristband.refuse_connects = 2
    air = FakeBleAir([wristband])
    async with running(air, streams=["gsr"]) as (_, probe, _):
        await probe.wait_for(EdaSample, 1, timeout_s=5)
    failures = [d for s, d in statuses(probe) if s == "restarting"]
    assert len(failures) == 2 and all(
        "setup failed" in d and "le-connection-abort" in d for d in failures
    )


async def test_gives_up_after_max_attempts_with_the_reason() -> None:
    """Nothing to find: 'failed' naming the target, and DeviceUnavailable for the runtime."""
    air = FakeBleAir([])
    async with running(air, name="Empatica E4", max_attempts=2) as (_, probe, task):
        with pytest.raises(DeviceUnavailable, match="gave up after 2 attempt"):
            await asyncio.wait_for(task, 5)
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


async def test_bad_packets_are_counted_not_fatal(wristband: FakeE4Peripheral) -> None:
    """A packet the parser cannot explain is counted and logged; streaming goes on."""
    air = FakeBleAir([wristband])
    async with running(air, streams=["gsr", "bvp"]) as (driver, probe, _):
        await probe.wait_for(EdaSample, 1, timeout_s=5)
        wristband._notify("gsr", b"\x01\x02\x03")  # 3 bytes: not a float32 run
        n = len(probe.of(BvpSample))
        await probe.wait_for(BvpSample, n + 4, timeout_s=5)
    assert driver.stats["bad_packets"] == 1


async def test_notifications_from_another_thread_and_overflow_drop_oldest(
    wristband: FakeE4Peripheral,
) -> None:
    """Callbacks on a foreign thread reach the loop; a flood beyond the queue drops the oldest."""
    air = FakeBleAir([wristband])
    async with running(air, streams=["gsr"], queue_size=16) as (driver, probe, _):
        await probe.wait_for(EdaSample, 1, timeout_s=5)
        callback = wristband._callbacks[p.GSR_CHAR_UUID]
        packets = [p.encode_float_packet([1000.0 + i]) for i in range(100)]

        def flood() -> None:
            for pkt in packets:
                callback(bytearray(pkt))

        thread = threading.Thread(target=flood)
        thread.start()
        thread.join()
        time.sleep(0.05)  # hold the loop so every posted callback lands before the consumer runs
        await probe.wait_for(EdaSample, where=lambda e: e.value_us == 1099.0, timeout_s=5)
    assert driver.stats["dropped"] >= 100 - 16
    flood_values = [e.value_us for e in probe.of(EdaSample) if e.value_us >= 1000]
    assert flood_values == sorted(flood_values) and flood_values[-1] == 1099.0


async def test_conformance(wristband: FakeE4Peripheral) -> None:
    """Starts, emits only declared kinds, stops on cancel, config round-trips."""
    air = FakeBleAir([wristband])

    def factory(config: Any, ctx: Any) -> E4BleDriver:
        return E4BleDriver(
            config, ctx, client_backend=air.client_backend, scanner_backend=air.scanner_backend
        )

    probe = await check_component(
        E4BleDriver, {"scan_timeout_s": 1.0}, factory=factory, run_for_s=0.4
    )
    assert probe.of(BvpSample)
    assert wristband.client is None  # disconnected on cancel


def test_config_refuses_streams_ble_cannot_give() -> None:
    """IBI and tags are computed by Empatica's software, not notified: refused at load time."""
    with pytest.raises(ValueError):
        E4BleConfig.model_validate({"streams": ["ibi"]})
    with pytest.raises(ValueError, match="listed twice"):
        E4BleConfig.model_validate({"streams": ["gsr", "gsr"]})


@pytest.mark.hardware
async def test_real_e4_streams_eda() -> None:
    """A real wristband (``--hardware``; EMOBOT_E4_ADDRESS or scan by name) gives plausible EDA."""
    ctx = make_context("e4")
    probe = EventProbe(ctx.bus)
    cfg = E4BleConfig.model_validate(
        {"address": os.environ.get("EMOBOT_E4_ADDRESS"), "log_raw_packets": True, "max_attempts": 3}
    )
    task = asyncio.create_task(E4BleDriver(cfg, ctx).run())
    try:
        eda = await probe.wait_for(EdaSample, 20, timeout_s=60)
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
    values = [e.value_us for e in eda]
    assert all(0 <= v < 100 for v in values), values
