"""``emobot doctor``'s check for rosbridge peers (Baxter, the ROS camera): the websocket opens
and ``/robot/state`` arrives (rosbridge v2 JSON, spoken here without starting a driver)."""

from __future__ import annotations

import asyncio
import contextlib
import functools
import json
from collections.abc import Sequence
from typing import Protocol

from emobot.checks import Check, DoctorContext, Outcome, describe_error, fail, ok
from emobot.errors import EmobotError

_ESTOP = {0: "released", 1: "PRESSED", 2: "unknown", 3: "released"}


async def check_rosbridge(url: str, timeout_s: float) -> Outcome:
    """rosbridge accepts a websocket and publishes ``/robot/state`` (rosbridge v2 JSON)."""
    from websockets.asyncio.client import connect

    try:
        async with asyncio.timeout(timeout_s):
            ws = await connect(url, open_timeout=timeout_s, max_size=None)
    except (OSError, TimeoutError, EmobotError) as err:
        return fail(
            f"{url} unreachable: {describe_error(err)}",
            "on the robot PC: `roslaunch rosbridge_server rosbridge_websocket.launch`; check the "
            "url (default port 9090) and that both hosts share the network",
        )
    except Exception as err:  # websockets' handshake errors (InvalidStatus, InvalidURI, ...)
        return fail(
            f"{url} refused the websocket: {describe_error(err)}",
            "check the url; is it really rosbridge?",
        )
    try:
        sub_id = "emobot-doctor"
        await ws.send(
            json.dumps(
                {
                    "op": "subscribe",
                    "id": sub_id,
                    "topic": "/robot/state",
                    "type": "baxter_core_msgs/AssemblyState",
                }
            )
        )
        async with asyncio.timeout(timeout_s):
            while True:
                frame = json.loads(await ws.recv())
                if frame.get("op") == "publish" and frame.get("topic") == "/robot/state":
                    state = frame.get("msg") or {}
                    break
        with contextlib.suppress(Exception):
            await ws.send(json.dumps({"op": "unsubscribe", "id": sub_id, "topic": "/robot/state"}))
    except TimeoutError:
        return fail(
            f"{url} connected but no /robot/state within {timeout_s:g}s",
            "is the Baxter on and its ROS master up? "
            "try `rostopic echo /robot/state` on the robot PC",
        )
    except Exception as err:
        return fail(f"{url}: {describe_error(err)}", "restart rosbridge_websocket on the robot PC")
    finally:
        await ws.close()
    estop = _ESTOP.get(int(state.get("estop_button", 2)), "unknown")
    detail = (
        f"robot state: enabled={bool(state.get('enabled'))} stopped={bool(state.get('stopped'))} "
        f"error={bool(state.get('error'))} e-stop {estop}"
    )
    if estop == "PRESSED":
        return fail(
            detail, "release the e-stop; emobot re-enables the robot via /robot/set_super_enable"
        )
    if state.get("error"):
        return fail(
            detail, "clear the robot error (`rosrun baxter_tools enable_robot.py -r`), then retry"
        )
    return ok(detail)


class _HasUrl(Protocol):
    @property
    def url(self) -> str: ...


def rosbridge_checks(doctor: DoctorContext, config_type: type[_HasUrl]) -> Sequence[Check]:
    """The ``doctor_checks`` of a driver that talks to rosbridge (its config has ``url``)."""
    cfg = doctor.config
    if not isinstance(cfg, config_type):
        return [doctor.invalid("rosbridge")]
    url = cfg.url
    probe = functools.partial(check_rosbridge, url, doctor.timeout_s)
    return [doctor.check("rosbridge", url, probe, device=True)]
