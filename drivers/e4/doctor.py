"""``emobot doctor``'s checks for the E4 drivers: a BLE scan finds the wristband (``e4_ble``),
the E4 streaming server answers ``device_list`` (``e4_tcp``).

Run from :meth:`E4BleDriver.doctor_checks` / :meth:`E4TcpDriver.doctor_checks` without starting
the driver; they speak to the device with the libraries the driver uses (bleak, asyncio TCP).
"""

from __future__ import annotations

import asyncio
import contextlib
from typing import Any

from emobot.checks import Outcome, describe_error, fail, ok


async def check_ble(
    *, address: str | None, name: str, adapter: str | None, scan_s: float, backend: Any = None
) -> Outcome:
    """A BLE scan works (adapter present) and finds the E4 by address or name prefix."""
    from bleak import BleakScanner

    kwargs: dict[str, Any] = {}
    if backend is not None:
        kwargs["backend"] = backend
    if adapter:
        kwargs["bluez"] = {"adapter": adapter}
    try:
        found = await BleakScanner.discover(timeout=scan_s, return_adv=True, **kwargs)
    except Exception as err:  # bleak raises BleakError, D-Bus and OS errors depending on the host
        return fail(
            f"no BLE adapter usable: {describe_error(err)}",
            "check `bluetoothctl show` (adapter powered?), that bluetoothd runs, and that the "
            "user is in group 'bluetooth' (the service unit adds it)",
        )
    want = address.lower() if address else None
    for device, adv in found.values():
        dev_name = adv.local_name or device.name or ""
        if (want and device.address.lower() == want) or (not want and dev_name.startswith(name)):
            return ok(f"found {dev_name or '?'} {device.address} (RSSI {adv.rssi} dBm)")
    wanted = f"address {address}" if address else f"a device named {name!r}*"
    return fail(
        f"adapter works ({len(found)} device(s) heard) but no {wanted} within {scan_s:g}s",
        "wake the E4 (hold its button until the LED blinks blue), keep it within a few metres, "
        "and disconnect it from E4 realtime / E4 streaming server on other hosts",
    )


async def check_e4_server(host: str, port: int, timeout_s: float) -> Outcome:
    """The E4 streaming server accepts TCP and answers ``device_list``."""
    try:
        async with asyncio.timeout(timeout_s):
            reader, writer = await asyncio.open_connection(host, port)
    except (OSError, TimeoutError) as err:
        return fail(
            f"{host}:{port} unreachable: {describe_error(err)}",
            "start the E4 streaming server on its Windows PC, check host/port (default 28000) "
            "and that its firewall lets this machine in",
        )
    try:
        writer.write(b"device_list\r\n")
        await writer.drain()
        while True:
            async with asyncio.timeout(timeout_s):
                raw = await reader.readline()
            line = raw.decode(errors="replace").strip()
            if not line:
                return fail("the server closed the connection", "restart the E4 streaming server")
            if line.startswith("R device_list"):
                rest = line[len("R device_list") :].strip()
                count = rest.split("|")[0].strip() or "0"
                if count == "0":
                    return fail(
                        "server answers but lists no E4",
                        "pair the E4 in the streaming server (BTLE dongle plugged in, E4 awake)",
                    )
                return ok(f"server answers; {count} E4 listed")
    except (OSError, TimeoutError) as err:
        return fail(
            f"no answer to device_list: {describe_error(err)}", "restart the E4 streaming server"
        )
    finally:
        writer.close()
        with contextlib.suppress(OSError):
            await writer.wait_closed()
