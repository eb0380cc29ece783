"""E4TcpDriver against the fake E4 streaming server over real TCP on loopback."""

from __future__ import annotations

import asyncio
import contextlib
import math
import socket
from collections.abc import AsyncIterator
from typing import Any

import pytest

from drivers.e4.tcp import E4TcpConfig, E4TcpDriver
from emobot.errors import DeviceUnavailable
from emobot.events import AccSamples, BvpSamples, DriverStatus, EdaSamples, Fault, TempSamples
from emobot.testing import WAIT_S, EventProbe, make_context, until
from emobot.testing.conformance import check_component
from emobot.testing.fake_e4_server import FakeE4Device, FakeE4Server

START = 1_700_000_000.0
FAST = {
    "backoff_initial_s": 0.05, "backoff_max_s": 0.2, "response_timeout_s": WAIT_S, "group_s": 0.25,
}  # fmt: skip


def index_coded() -> dict[str, Any]:
    """Waveforms whose value is the sample index, so gaps and duplicates are visible."""
    return {
        "gsr": lambda t: 1 + t * 4,  # ≥ 1 µS: plausible
        "bvp": lambda t: t * 64,
        "acc": lambda t: (1, -2, 64),
        "tmp": lambda t: 30 + t,
    }


@pytest.fixture
async def server() -> AsyncIterator[FakeE4Server]:
    async with FakeE4Server(
        waveforms=index_coded(), start_unix_s=START, battery_period_s=0.5
    ) as srv:
        yield srv


@contextlib.asynccontextmanager
async def running(
    port: int, **cfg: Any
) -> AsyncIterator[tuple[E4TcpDriver, EventProbe, asyncio.Task[None]]]:
    ctx = make_context("e4")
    probe = EventProbe(ctx.bus)
    driver = E4TcpDriver(E4TcpConfig.model_validate({"port": port, **FAST, **cfg}), ctx)
    task = asyncio.create_task(driver.run())
    try:
        yield driver, probe, task
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)


def statuses(probe: EventProbe) -> list[str]:
    return [e.status for e in probe.of(DriverStatus)]


def flat(packets: list[Any], field: str = "values") -> list[float]:
    return [v for e in packets for v in getattr(e, field)]


async def wait_samples(probe: EventProbe, cls: type[Any], n: int, timeout_s: float = 5) -> None:
    await until(lambda: sum(len(e) for e in probe.of(cls)) >= n, timeout_s=timeout_s,
                what=f"{n} samples of {cls.__name__}")


def contiguous(values: list[float]) -> bool:
    ints = [round(v) for v in values]
    return ints == list(range(ints[0], ints[0] + len(ints)))


async def test_streams_every_subscribed_signal_with_device_time(server: FakeE4Server) -> None:
    """List, bind, subscribe; samples arrive as typed events with the server's timestamps."""
    async with running(server.port) as (driver, probe, _):
        await wait_samples(probe, EdaSamples, 3)
        await wait_samples(probe, BvpSamples, 40)
        await probe.wait_for(DriverStatus, where=lambda e: e.battery is not None)
    assert server.commands[:2] == ["device_list", "device_connect 9ff167"]
    assert server.commands[2:7] == [
        f"device_subscribe {s} ON" for s in ("gsr", "bvp", "acc", "tmp", "bat")
    ]
    eda = probe.of(EdaSamples)
    # value = index; device time = reference + index / 4 Hz, exactly as the server computes it
    for e in eda:
        assert e.device_t0_s == pytest.approx(START + (e.values_us[0] - 1) / 4, abs=1e-6)
        assert e.source == "test.e4" and e.t0_ns > 0 and e.rate_hz == 4.0
    assert contiguous(flat(eda, "values_us"))
    bvp = probe.of(BvpSamples)
    assert contiguous(flat(bvp))
    assert max(len(e) for e in bvp) > 1  # lines are grouped into packets, not one event each
    # packet start times follow the server's timestamps (one offset to the driver's clock)
    starts = [(e.t0_ns - bvp[0].t0_ns) / 1e9 for e in bvp]
    assert starts == pytest.approx([e.device_t0_s - bvp[0].device_t0_s for e in bvp], abs=1e-6)
    acc = probe.of(AccSamples)[0]
    assert (acc.x_g[0], acc.y_g[0], acc.z_g[0]) == pytest.approx((1 / 64, -2 / 64, 1.0))
    temp = probe.of(TempSamples)[0]
    assert temp.values_c[0] == pytest.approx(30 + (temp.device_t0_s - START), abs=1e-5)
    battery = next(e for e in probe.of(DriverStatus) if e.battery is not None)
    assert battery.battery == pytest.approx(0.87) and battery.driver == "e4"
    assert "running" in statuses(probe) and driver.device_id == "9ff167"


async def test_split_segments_garbage_and_comma_decimals_lose_no_sample(
    server: FakeE4Server,
) -> None:
    """Lines cut at random bytes, junk lines, a comma locale: every sample arrives exactly once."""
    server.split_lines = True
    server.garbage_every = 25
    server.decimal_comma = True
    async with running(server.port, streams=["gsr", "bvp"]) as (driver, probe, _):
        await wait_samples(probe, BvpSamples, 70, timeout_s=8)
        server.devices[0].streaming = False  # stop the source, let everything in flight land
        sent_bvp = server.lines_sent["E4_Bvp"]
        sent_gsr = server.lines_sent["E4_Gsr"]
        await until(lambda: len(flat(probe.of(BvpSamples))) >= sent_bvp
                    and len(flat(probe.of(EdaSamples), "values_us")) >= sent_gsr
                    and driver.stats["bad_input"] + driver.stats["late"]
                    + driver.stats["duplicates"] >= server.garbage_sent,
                    timeout_s=10, what="every line sent has been decoded")
    bvp = flat(probe.of(BvpSamples))
    gsr = flat(probe.of(EdaSamples), "values_us")
    assert len(bvp) == sent_bvp and contiguous(bvp)
    assert len(gsr) == sent_gsr and contiguous(gsr)
    assert server.garbage_sent > 0
    # junk lines are undecodable; the garbage EDA line "E4_Gsr ... 1.0" is not (it is a late line)
    assert driver.stats["bad_input"] + driver.stats["late"] + driver.stats["duplicates"] == (
        server.garbage_sent
    )


async def test_dropped_connection_reconnects_and_resubscribes(server: FakeE4Server) -> None:
    """The server vanishes mid-stream: restarting with a reason, then bound and subscribed again."""
    async with running(server.port, streams=["gsr", "bvp"]) as (driver, probe, _):
        await wait_samples(probe, BvpSamples, 10)
        server.drop_connections()
        await probe.wait_for(DriverStatus, where=lambda e: e.status == "restarting")
        n_before = len(probe.of(BvpSamples))
        await probe.wait_for(BvpSamples, n_before + 3)
    assert server.connections == 2 and driver.stats["connects"] == 2
    assert server.commands.count("device_subscribe bvp ON") == 2
    restarting = next(e for e in probe.of(DriverStatus) if e.status == "restarting")
    assert "closed the connection" in restarting.detail and restarting.attempt == 1
    assert statuses(probe)[-1] == "running"


async def test_btle_loss_that_comes_back_keeps_the_tcp_session(server: FakeE4Server) -> None:
    """'connection lost' → degraded; 're-established' → running again on the same connection."""
    async with running(server.port, streams=["gsr", "bvp"]) as (_, probe, _):
        await wait_samples(probe, BvpSamples, 5)
        server.lose_device(reestablish_after_s=0.3)
        await probe.wait_for(DriverStatus, where=lambda e: e.status == "degraded")
        await probe.wait_for(
            DriverStatus, where=lambda e: "re-established" in e.detail, timeout_s=5
        )
        n = len(probe.of(BvpSamples))
        await probe.wait_for(BvpSamples, n + 2)
    degraded = next(e for e in probe.of(DriverStatus) if e.status == "degraded")
    assert "lost its BTLE link" in degraded.detail
    assert server.connections == 1
    # the samples lost while the link was down show as a gap, not as a shifted timeline
    assert any(e.gap_before > 0 for e in probe.of(BvpSamples))


async def test_device_that_never_returns_is_given_up_with_a_clear_error(
    server: FakeE4Server,
) -> None:
    """Turned off and gone: reconnect attempts find no device, then failed + DeviceUnavailable."""
    async with running(server.port, btle_loss_timeout_s=0.3, max_attempts=3) as (_, probe, task):
        await probe.wait_for(EdaSamples, 1)
        server.turn_off()
        with pytest.raises(DeviceUnavailable, match="gave up after 3 attempt"):
            await asyncio.wait_for(task, WAIT_S)
    details = [(e.status, e.detail) for e in probe.of(DriverStatus)]
    assert any(s == "degraded" and "turned off via its button" in d for s, d in details)
    assert any(s == "restarting" and "did not come back" in d for s, d in details)
    assert details[-1][0] == "failed" and "no E4 is connected" in details[-1][1]


async def test_unknown_device_id_and_refused_subscription_name_the_problem(
    server: FakeE4Server,
) -> None:
    """A wrong device id lists what the server has; an ERR answer is retried, then streams."""
    async with running(server.port, device_id="abc123", max_attempts=1) as (_, probe, task):
        with pytest.raises(
            DeviceUnavailable, match=r"abc123 is not connected to the server \(it lists 9ff167"
        ):
            await asyncio.wait_for(task, WAIT_S)
    server.fail_next("device_subscribe", "simulated subscribe failure")
    async with running(server.port, streams=["gsr"]) as (_, probe, _):
        await probe.wait_for(EdaSamples, 1)
    first = next(e for e in probe.of(DriverStatus) if e.status == "restarting")
    assert "device_subscribe gsr refused: simulated subscribe failure" in first.detail


async def test_no_server_listening_backs_off_then_fails(unused_tcp_port: int) -> None:
    """Connection refused each time: growing backoff, then 'failed' naming host and port."""
    async with running(unused_tcp_port, max_attempts=3) as (_, probe, task):
        with pytest.raises(DeviceUnavailable, match=f"127.0.0.1:{unused_tcp_port}"):
            await asyncio.wait_for(task, WAIT_S)
    attempts = [e.attempt for e in probe.of(DriverStatus) if e.status == "restarting"]
    assert attempts == [1, 2]
    assert "cannot reach the E4 streaming server" in probe.of(DriverStatus)[-1].detail


async def test_silent_server_triggers_the_stale_watchdog(server: FakeE4Server) -> None:
    """Bound and subscribed but no data: after stale_after_s the driver reconnects."""
    async with running(server.port, streams=["gsr"], stale_after_s=0.4) as (_, probe, _):
        await probe.wait_for(EdaSamples, 1)
        server.devices[0].streaming = False
        restarting = await probe.wait_for(
            DriverStatus, where=lambda e: e.status == "restarting", timeout_s=5
        )
    assert "no data from E4 9ff167 for 0.4 s" in restarting[0].detail


async def test_manual_btle_discovers_and_connects_first() -> None:
    """With Manual BTLE the driver discovers and BTLE-connects the device before binding."""
    device = FakeE4Device("740163", btle_connected=False)
    async with (
        FakeE4Server([device]) as srv,
        running(srv.port, manual_btle=True, btle_timeout_min=10, streams=["gsr"]) as (_, probe, _),
    ):
        await probe.wait_for(EdaSamples, 1)
    assert srv.commands[:4] == [
        "device_discover_list",
        "device_connect_btle 740163 10",
        "device_list",
        "device_connect 740163",
    ]


async def test_shutdown_unbinds_from_the_device(server: FakeE4Server) -> None:
    """Cancelling run() sends device_disconnect so the server frees the wristband."""
    async with running(server.port, streams=["gsr"]) as (_, probe, _):
        await probe.wait_for(DriverStatus, where=lambda e: e.status == "running")
    await until(lambda: server.commands[-1] == "device_disconnect", what="device_disconnect")


async def test_fake_answers_unknown_commands_and_pause(server: FakeE4Server) -> None:
    """The fake server itself: unknown commands get ERR, pause needs a bound device."""
    reader, writer = await asyncio.open_connection("127.0.0.1", server.port)
    try:
        for cmd in (
            b"frobnicate\r\n",
            b"pause ON\r\n",
            b"device_connect 9ff167\r\n",
            b"pause ON\r\n",
        ):
            writer.write(cmd)
        lines = [(await reader.readline()).decode().strip() for _ in range(4)]
    finally:
        writer.close()
    assert lines == [
        "R frobnicate ERR unknown command",
        "R pause ERR You are not connected to any device",
        "R device_connect OK",
        "R pause ON",
    ]


async def test_conformance(server: FakeE4Server) -> None:
    """Starts, emits only declared kinds, stops on cancel, config round-trips."""
    probe = await check_component(
        E4TcpDriver, {"port": server.port, "group_s": 0.1},
        until=lambda p: p.of(EdaSamples) or p.of(BvpSamples),
    )
    assert probe.of(EdaSamples) or probe.of(BvpSamples)


def test_config_refuses_bad_values() -> None:
    """Duplicate or unknown streams and a port out of range are caught at load time."""
    with pytest.raises(ValueError, match="listed twice"):
        E4TcpConfig.model_validate({"streams": ["gsr", "gsr"]})
    with pytest.raises(ValueError):
        E4TcpConfig.model_validate({"streams": ["eda"]})
    with pytest.raises(ValueError):
        E4TcpConfig.model_validate({"port": 70000})


@pytest.fixture
def unused_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def test_implausible_and_hostile_lines_never_reach_the_bus(server: FakeE4Server) -> None:
    """NaN, 1e308 µS, 60 °C, huge timestamps, junk: refused or counted; streaming goes on."""
    async with running(server.port, streams=["gsr", "tmp"]) as (driver, probe, _):
        await wait_samples(probe, EdaSamples, 2)
        for line in (
            "E4_Gsr 1700000100.0 nan",
            "E4_Gsr 1700000100.25 1e308",
            "E4_Temperature 1700000100.0 60.0",
            "E4_Gsr 1e300 1.0",
            "E4_Acc 1700000100.0 1 2",
            "[" * 5000,
            "R " + "x " * 1500,
        ):
            server.send_raw(line)
        # one Fault per stream for a run of refusals (rate-limited), each refusal counted
        await probe.wait_for(Fault, 2, where=lambda f: f.code == "e4_implausible")
        n = len(probe.of(EdaSamples))
        await probe.wait_for(EdaSamples, n + 2)
    for e in probe.of(EdaSamples):
        assert all(math.isfinite(v) and 0.01 <= v <= 100 for v in e.values_us)
    assert all(20 <= v <= 45 for e in probe.of(TempSamples) for v in e.values_c)
    assert driver.stats["refused"] == 3 and driver.stats["bad_input"] >= 2
    nan_fault = next(f for f in probe.of(Fault) if "nan" in f.message)
    assert "E4_Gsr 1700000100.0 nan" in nan_fault.message  # the raw line is in the report


async def test_unsolicited_responses_are_not_queued(server: FakeE4Server) -> None:
    """5,000 unsolicited R lines: counted and dropped, memory flat; data keeps flowing."""
    async with running(server.port, streams=["bvp"]) as (driver, probe, _):
        await probe.wait_for(DriverStatus, where=lambda e: e.status == "running")
        for _ in range(5_000):
            server.send_raw("R device_subscribe acc OK")
        await until(lambda: driver.stats["unsolicited"] >= 5_000, timeout_s=30,  # shared machine
                    what="5,000 unsolicited lines counted")
        n = len(probe.of(BvpSamples))
        await probe.wait_for(BvpSamples, n + 2)
        assert len(driver.link._responses) == 0
    assert driver.link._responses.maxlen == 32


async def test_raw_capture_of_server_lines_decodes_offline(
    server: FakeE4Server, tmp_path: Any, capsys: pytest.CaptureFixture[str]
) -> None:
    """log_raw_packets on the TCP link captures every line; `emobot e4 decode` re-groups them."""
    from emobot.cli import main

    path = tmp_path / "server.capture.jsonl"
    async with running(server.port, streams=["gsr", "bvp"], log_raw_packets=True,
                       capture_path=str(path)) as (_, probe, _):  # fmt: skip
        await wait_samples(probe, BvpSamples, 64)
    live = len(flat(probe.of(BvpSamples)))
    capsys.readouterr()  # the driver's own log lines
    assert main(["e4", "decode", str(path), "--json"]) == 0
    import json

    summary = json.loads(capsys.readouterr().out)
    assert summary["plugin"] == "e4_tcp"
    assert summary["streams"]["bvp"]["samples"] >= live
    assert summary["streams"]["bvp"]["refused"] == 0
    assert main(["e4", "decode", str(path), "--eda-layout", "u24be"]) == 2  # BLE-only option
    assert "apply to BLE captures" in capsys.readouterr().err
