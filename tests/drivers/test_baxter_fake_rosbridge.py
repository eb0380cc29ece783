"""The fake rosbridge server acts like the real rosbridge_server 0.11 where the driver needs it.

Driven with a plain ``websockets`` client (not ``drivers.ros``), so these tests check the fake
against the real server's behaviour, not against our client's assumptions.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import math
from collections.abc import AsyncIterator, Callable
from typing import Any

import pytest
from websockets.asyncio.client import ClientConnection, connect

from emobot.testing import WAIT_S, ros_schema
from emobot.testing import until as _until
from emobot.testing.fake_rosbridge import FakeRosbridge

pytestmark = pytest.mark.timeout(120)


@pytest.fixture
async def fake() -> AsyncIterator[FakeRosbridge]:
    async with FakeRosbridge() as server:
        yield server


async def until(cond: Callable[[], bool], timeout_s: float = WAIT_S) -> None:
    await _until(cond, timeout_s=timeout_s)


_BARRIERS = itertools.count()


async def roundtrip(ws: ClientConnection) -> list[dict[str, Any]]:
    """Every frame the server sent before it handled a barrier call; the fake (like the real
    server's reactor) handles one client frame at a time, in order, and answers an unknown
    service with ``result: false``, so its answer comes after anything caused by earlier frames.
    The answer may arrive in fragments (a connection-wide ``fragment_size``)."""
    bid = f"barrier{next(_BARRIERS)}"
    await send(ws, {"op": "call_service", "id": bid, "service": "/emobot_test/barrier"})
    before: list[dict[str, Any]] = []
    while True:
        frame = await recv_json(ws)
        if frame.get("id") == bid and (
            frame["op"] == "service_response" or frame.get("num") == math.floor(frame["total"]) - 1
        ):
            return before
        if frame.get("id") != bid:
            before.append(frame)


async def recv_json(ws: ClientConnection, timeout_s: float = WAIT_S) -> dict[str, Any]:
    async with asyncio.timeout(timeout_s):
        return json.loads(await ws.recv())  # type: ignore[no-any-return]


async def send(ws: ClientConnection, frame: dict[str, Any]) -> None:
    await ws.send(json.dumps(frame))


async def test_fragments_carry_a_true_division_total_and_integer_id_zero(
    fake: FakeRosbridge,
) -> None:
    """((len - 1) / size) + 1 as a float; id 0; floor(total) fragments that join to the message."""
    fake.serve_topic("/big", "std_msgs/String")
    async with connect(fake.url) as ws:
        await send(ws, {"op": "subscribe", "topic": "/big", "fragment_size": 1000})
        await until(lambda: fake.subscribers("/big") == 1)
        msg = {"data": "x" * 1930}
        fake.publish("/big", msg)
        text = json.dumps({"op": "publish", "topic": "/big", "msg": msg})
        first = await recv_json(ws)
        assert first["op"] == "fragment" and first["id"] == 0 and isinstance(first["id"], int)
        assert isinstance(first["total"], float)
        assert first["total"] == ((len(text) - 1) / 1000) + 1
        parts = [first] + [await recv_json(ws) for _ in range(math.floor(first["total"]) - 1)]
        assert [p["num"] for p in parts] == list(range(len(parts)))
        assert "".join(p["data"] for p in parts) == text
        assert await roundtrip(ws) == []


async def test_fragment_size_in_any_frame_is_connection_wide_service_responses_included(
    fake: FakeRosbridge,
) -> None:
    """A subscribe with fragment_size makes a later service response arrive fragmented."""
    fake.services["/echo"] = lambda args: {"got": args}
    async with connect(fake.url) as ws:
        await send(ws, {"op": "subscribe", "topic": "/robot/state", "fragment_size": 50})
        await send(ws, {"op": "unsubscribe", "topic": "/robot/state"})
        await roundtrip(ws)  # drops the state messages sent before the unsubscribe
        await send(ws, {"op": "call_service", "id": "c7", "service": "/echo", "args": {}})
        frag = await recv_json(ws)
        assert frag["op"] == "fragment" and frag["id"] == "c7"
        parts = [frag] + [await recv_json(ws) for _ in range(math.floor(frag["total"]) - 1)]
        whole = json.loads("".join(p["data"] for p in parts))
        assert whole["op"] == "service_response" and whole["result"] is True


async def test_bad_publishes_get_no_frame_only_the_real_log_texts(fake: FakeRosbridge) -> None:
    """Wrong field type / extra field: dropped, logged with the real texts, nothing sent back."""
    async with connect(fake.url) as ws:
        await send(
            ws,
            {"op": "advertise", "topic": "/robot/limb/left/joint_command",
             "type": "baxter_core_msgs/JointCommand"},
        )
        await send(
            ws,
            {"op": "advertise", "topic": "/robot/limb/left/set_speed_ratio",
             "type": "std_msgs/Float64"},
        )
        await send(
            ws,
            {"op": "publish", "topic": "/robot/limb/left/joint_command",
             "msg": {"mode": 1, "command": ["0.1"], "names": ["left_s0"]}},
        )
        await send(
            ws,
            {"op": "publish", "topic": "/robot/limb/left/set_speed_ratio",
             "msg": {"data": 0.9, "speed": 1}},
        )
        await send(ws, {"op": "publish", "topic": "/nobody/knows", "msg": {}})
        await send(ws, {"op": "no_such_op"})
        await until(lambda: fake.dropped_publishes == 3)
        assert await roundtrip(ws) == []  # no status frame, ever
    log = "\n".join(fake.log)
    assert (
        "baxter_core_msgs/JointCommand message requires a float64 for field command, "
        "but got a <class 'str'>" in log
    )
    assert "Message type std_msgs/Float64 does not have a field speed" in log
    assert "Cannot infer topic type for topic /nobody/knows" in log
    assert "Unknown operation: no_such_op" in log
    assert fake.robot.joint_commands == 0 and fake.robot.speed_ratio["left"] == 0.3


async def test_failed_service_calls_answer_result_false_with_the_text(fake: FakeRosbridge) -> None:
    """Unknown service, bad request fields: service_response result false, text in values."""
    ik = "/ExternalTools/left/PositionKinematicsNode/IKService"
    async with connect(fake.url) as ws:
        await send(ws, {"op": "call_service", "id": "a", "service": "/nope", "args": {}})
        reply = await recv_json(ws)
        assert reply == {
            "op": "service_response", "service": "/nope", "id": "a", "result": False,
            "values": "Service /nope does not exist",
        }
        await send(ws, {"op": "call_service", "id": "b", "service": ik,
                        "args": {"pose_stamp": [], "seed_mode": 0, "tolerance": 1}})
        reply = await recv_json(ws)
        assert reply["result"] is False
        assert reply["values"] == (
            "Message type baxter_core_msgs/SolvePositionIKRequest does not have a field tolerance"
        )
        await send(ws, {"op": "call_service", "id": "c", "service": ik,
                        "args": {"pose_stamp": [], "seed_mode": 0.5}})
        reply = await recv_json(ws)
        assert reply["result"] is False
        assert "requires a uint8 for field seed_mode" in reply["values"]


async def test_publish_on_an_existing_topic_never_advertised_is_delivered(
    fake: FakeRosbridge,
) -> None:
    """The real server registers a publisher on the fly for a known topic."""
    async with connect(fake.url) as ws:
        await send(ws, {"op": "publish", "topic": "/robot/set_super_enable",
                        "msg": {"data": True}})
        await until(lambda: fake.robot.enabled)
    assert fake.dropped_publishes == 0


async def test_latched_value_outlives_a_disconnect_by_unregister_timeout() -> None:
    """A quick reconnect still finds the latched value; after the timeout it is gone.

    "Quick" is a generous timeout (a busy machine may take a while to reconnect); the expiry
    is checked on a second server with a short one."""
    topic = "/robot/limb/left/set_speed_ratio"

    async def publish_latched_and_leave(fake: FakeRosbridge) -> None:
        async with connect(fake.url) as ws:
            await send(ws, {"op": "advertise", "topic": topic, "type": "std_msgs/Float64",
                            "latch": True})
            await send(ws, {"op": "publish", "topic": topic, "msg": {"data": 0.5},
                            "latch": True})
            await until(lambda: fake.latched(topic) == {"data": 0.5})

    async with FakeRosbridge(unregister_timeout_s=WAIT_S) as fake:
        await publish_latched_and_leave(fake)
        async with connect(fake.url) as ws:  # within the timeout
            await send(ws, {"op": "subscribe", "topic": topic})
            got = await recv_json(ws)
            assert got["msg"] == {"data": 0.5}
    async with FakeRosbridge(unregister_timeout_s=0.2) as fake:
        await publish_latched_and_leave(fake)
        await until(lambda: fake.latched(topic) is None)  # gone once unregister_timeout passed
        async with connect(fake.url) as ws:
            await send(ws, {"op": "subscribe", "topic": topic})
            assert await roundtrip(ws) == []


async def test_a_publish_without_latch_on_a_latched_topic_logs_the_warning(
    fake: FakeRosbridge,
) -> None:
    """publish.py re-registers with the frame's latch flag (default false)."""
    async with connect(fake.url) as ws:
        await send(ws, {"op": "advertise", "topic": "/robot/xdisplay",
                        "type": "sensor_msgs/Image", "latch": True})
        await send(ws, {"op": "publish", "topic": "/robot/xdisplay", "msg": {}, "latch": True})
        await roundtrip(ws)
        assert not any("non-latched" in line for line in fake.log)
        await send(ws, {"op": "publish", "topic": "/robot/xdisplay", "msg": {}})
        await until(lambda: any("New non-latched publisher registration" in x for x in fake.log))


async def test_client_fragments_are_reassembled_in_arrival_order(fake: FakeRosbridge) -> None:
    """Defragment: integer total, num from 0, the whole frame handled once complete."""
    text = json.dumps({"op": "publish", "topic": "/robot/set_super_enable",
                       "msg": {"data": True}})
    parts = [text[i : i + 10] for i in range(0, len(text), 10)]
    async with connect(fake.url) as ws:
        for num, part in enumerate(parts):
            await send(ws, {"op": "fragment", "id": "f1", "data": part, "num": num,
                            "total": len(parts)})
        await until(lambda: fake.robot.enabled)


async def test_large_text_frames_stall_every_client_in_proportion_to_size() -> None:
    """≈ 0.25 s per MB of text frame; nothing from any client is handled meanwhile."""
    async with (
        FakeRosbridge() as fake,
        connect(fake.url, max_size=None) as a,
        connect(fake.url) as b,
    ):
        await send(b, {"op": "advertise", "topic": "/robot/set_super_enable",
                       "type": "std_msgs/Bool"})
        await roundtrip(b)
        big = json.dumps({"op": "publish", "topic": "/elsewhere",
                          "msg": {"data": "x" * 2_000_000}})
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        stalls = len(fake.stalls)
        await a.send(big)
        await until(lambda: len(fake.stalls) > stalls)  # the big frame is in first
        await send(b, {"op": "publish", "topic": "/robot/set_super_enable",
                       "msg": {"data": True}})
        await until(lambda: fake.robot.enabled)
        waited = loop.time() - t0
        text_stall = fake.stalls[-1][1]
        assert text_stall == pytest.approx(2.0 * (0.25 + 0.015), rel=0.05)
        assert waited >= text_stall * 0.95
        # the same frame as binary costs only the parse
        await a.send(big.encode())
        await until(lambda: fake.stalls[-1][1] < 0.1)
        assert fake.stalls[-1][1] == pytest.approx(2.0 * 0.015, rel=0.05)


def test_schema_comes_from_the_real_definitions_with_its_sources() -> None:
    """Every type the driver uses is in the shipped schema, which names where it came from."""
    data = json.loads(
        (ros_schema.resources.files("emobot.testing") / "data/ros_msgs.json").read_text()
    )
    for pkg in ("baxter_core_msgs", "sensor_msgs", "std_msgs", "geometry_msgs"):
        assert {"repo", "path", "version"} <= set(data["sources"][pkg])
    types = ros_schema.schema()
    for t in (
        "std_msgs/Bool", "std_msgs/Empty", "std_msgs/Float64", "std_msgs/Header",
        "sensor_msgs/Image", "sensor_msgs/JointState", "geometry_msgs/PoseStamped",
        "baxter_core_msgs/AssemblyState", "baxter_core_msgs/JointCommand",
        "baxter_core_msgs/EndEffectorCommand", "baxter_core_msgs/EndEffectorState",
        "baxter_core_msgs/SolvePositionIKRequest", "baxter_core_msgs/SolvePositionIKResponse",
    ):
        assert t in types
    assert ["uint8[]", "data"] in types["sensor_msgs/Image"]
    assert ["float64[]", "command"] in types["baxter_core_msgs/JointCommand"]
    assert ["uint8", "seed_mode"] in types["baxter_core_msgs/SolvePositionIKRequest"]


@pytest.mark.parametrize(
    ("msg", "typ", "error"),
    [
        ({"data": 1}, "std_msgs/Float64", None),  # a JSON int fits a float64
        ({"data": True}, "std_msgs/Float64", "requires a float64 for field data"),
        ({"mode": 1.0}, "baxter_core_msgs/JointCommand", "requires a int32 for field mode"),
        ({"mode": 1, "names": "left_s0"}, "baxter_core_msgs/JointCommand",
         "requires a string[] for field names"),
        ({"enabled": 1}, "baxter_core_msgs/AssemblyState", "requires a bool for field enabled"),
        ({"header": {"stamp": {"secs": 0, "nsecs": 0}, "frame_id": 3}}, "sensor_msgs/Image",
         "requires a string for field header.frame_id"),
        ({"data": "AAEC"}, "sensor_msgs/Image", None),
        ({"data": [0, 1, 2]}, "sensor_msgs/Image", None),
        ([1], "std_msgs/Bool", "Expected a JSON object for type std_msgs/Bool"),
        ({"pose_stamp": [{"pose": {"position": {"x": 1, "w": 2}}}]},
         "baxter_core_msgs/SolvePositionIKRequest",
         "does not have a field pose_stamp.pose.position.w"),
    ],
)
def test_field_types_are_checked_exactly(msg: Any, typ: str, error: str | None) -> None:
    """int/float/bool/string/array/nested rules of message_conversion.py."""
    if error is None:
        ros_schema.check(msg, typ)
    else:
        with pytest.raises(ros_schema.FieldError, match=error.replace("[", r"\[")):
            ros_schema.check(msg, typ)


def test_every_message_the_driver_builds_and_the_robot_sends_fits_the_real_types() -> None:
    """The driver's builders and the simulated robot's messages pass the real-type checks."""
    import numpy as np

    from drivers.baxter import protocol as B
    from emobot.testing.fake_rosbridge import SimulatedBaxter

    pose = B.pose_stamped((0.7, 0.1, 0.0), (0.0, 1.0, 0.0, 0.0))
    built = [
        (B.image_msg(np.zeros((600, 1024, 3), np.uint8)), "sensor_msgs/Image"),
        (B.bool_msg(True), "std_msgs/Bool"),
        ({}, "std_msgs/Empty"),
        (B.float64_msg(0.3), "std_msgs/Float64"),
        (B.joint_command(B.limb_joint_names("left"), [0.0] * 7), "baxter_core_msgs/JointCommand"),
        (B.end_effector_command(65538, "go", {"position": 50.0}, sequence=3),
         "baxter_core_msgs/EndEffectorCommand"),
        (B.ik_request([pose]), "baxter_core_msgs/SolvePositionIKRequest"),
    ]
    robot = SimulatedBaxter()
    sent = [
        (robot.assembly_state(), "baxter_core_msgs/AssemblyState"),
        (robot.gripper_state("left"), "baxter_core_msgs/EndEffectorState"),
        (robot._ik("left", B.ik_request([pose])), "baxter_core_msgs/SolvePositionIKResponse"),
    ]
    for msg, typ in built + sent:
        ros_schema.check(msg, typ)
