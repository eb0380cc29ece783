"""The rosbridge client against the fake server over a real loopback websocket."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator, Callable
from typing import Any

import numpy as np
import pytest

from drivers.baxter import protocol as P
from drivers.ros.client import (
    ConnectionLost,
    NotConnected,
    RosbridgeClient,
    ServiceFailed,
    ServiceTimeout,
)
from emobot.clock import RealClock
from emobot.testing import WAIT_S
from emobot.testing import until as _until
from emobot.testing.fake_rosbridge import FakeRosbridge, FakeServiceError

pytestmark = pytest.mark.timeout(120)


@pytest.fixture
async def fake() -> AsyncIterator[FakeRosbridge]:
    async with FakeRosbridge() as server:
        yield server


@contextlib.asynccontextmanager
async def client_of(fake: FakeRosbridge, **kw: Any) -> AsyncIterator[RosbridgeClient]:
    client = RosbridgeClient(
        fake.url, clock=RealClock(), backoff_initial_s=0.05, backoff_max_s=0.2, **kw
    )
    task = asyncio.create_task(client.run())
    try:
        yield client
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


async def until(cond: Callable[[], bool], timeout_s: float = WAIT_S) -> None:
    await _until(cond, timeout_s=timeout_s)


async def barrier(c: RosbridgeClient) -> None:
    """A round trip: the fake handles frames one at a time in order and answers this (unknown)
    service after everything sent before; its answer comes after every frame it sent before."""
    with contextlib.suppress(ServiceFailed):
        await c.call_service("/emobot_test/barrier", timeout_s=WAIT_S)


async def test_publish_reaches_the_robot_and_subscription_delivers_state(
    fake: FakeRosbridge,
) -> None:
    """Advertise + publish enables the simulated robot; /robot/state shows it."""
    states: list[dict[str, Any]] = []
    async with client_of(fake) as c:
        await c.advertise("/robot/set_super_enable", P.BOOL)
        await c.subscribe("/robot/state", P.ASSEMBLY_STATE, states.append)
        assert await c.wait_connected(WAIT_S)
        await c.publish("/robot/set_super_enable", P.bool_msg(True))
        await until(lambda: bool(states) and states[-1]["enabled"])
    assert fake.robot.enabled
    # robot publishes carry no id
    assert all("id" not in f for f in fake.client_frames("publish"))


async def test_bad_publish_gets_no_answer_at_all(fake: FakeRosbridge) -> None:
    """A message not matching its type is dropped by the server with no error frame."""
    async with client_of(fake) as c:
        await c.advertise("/robot/set_super_enable", P.BOOL)
        assert await c.wait_connected(WAIT_S)
        await c.publish("/robot/set_super_enable", {"data": "yes"})
        await until(lambda: fake.dropped_publishes == 1)
        await barrier(c)  # an error frame, had the server sent one, has arrived by now
        assert c.bad_frames == 0 and not fake.robot.enabled


async def test_service_success_failure_unknown_and_timeout(fake: FakeRosbridge) -> None:
    """result:false carries the error string; a missing answer is a ServiceTimeout."""

    def boom(args: dict[str, Any]) -> dict[str, Any]:
        raise FakeServiceError("solver exploded")

    fake.services["/boom"] = boom
    fake.services["/echo"] = lambda args: {"got": args}
    async with client_of(fake) as c:
        assert await c.wait_connected(WAIT_S)
        assert await c.call_service("/echo", {"x": 1}, timeout_s=WAIT_S) == {"got": {"x": 1}}
        with pytest.raises(ServiceFailed, match="solver exploded"):
            await c.call_service("/boom", {}, timeout_s=WAIT_S)
        with pytest.raises(ServiceFailed, match="does not exist"):
            await c.call_service("/nope", {}, timeout_s=WAIT_S)
        fake.never_answer.add("/echo")
        with pytest.raises(ServiceTimeout, match=r"0\.2 s"):
            await c.call_service("/echo", {}, timeout_s=0.2)
        fake.never_answer.clear()
        fake.service_delay_s["/echo"] = 0.1
        assert await c.call_service("/echo", {}, timeout_s=WAIT_S) == {"got": {}}


async def test_large_messages_arrive_fragmented_and_are_reassembled(fake: FakeRosbridge) -> None:
    """A subscription with fragment_size receives an image as fragments, intact."""
    img = np.random.default_rng(1).integers(0, 256, (120, 160, 3), dtype=np.uint8)
    got: list[dict[str, Any]] = []
    fake.serve_topic("/cameras/head_camera/image", P.IMAGE)
    async with client_of(fake, fragment_size=4096) as c:
        await c.subscribe("/cameras/head_camera/image", P.IMAGE, got.append)
        assert await c.wait_connected(WAIT_S)
        await until(lambda: fake.subscribers("/cameras/head_camera/image") == 1)
        fake.publish("/cameras/head_camera/image", P.image_msg(img))
        await until(lambda: bool(got))
    back, _ = P.image_from_msg(got[0])
    assert np.array_equal(back, img)


async def test_drop_reconnects_and_restores_advertisements_subscriptions_and_latches(
    fake: FakeRosbridge,
) -> None:
    """After the socket is aborted: reconnect, re-advertise, re-subscribe, re-publish latched."""
    states: list[dict[str, Any]] = []
    links: list[str] = []
    async with client_of(fake, on_link=lambda what, detail, n: links.append(what)) as c:
        await c.advertise("/robot/xdisplay", P.IMAGE, latch=True)
        await c.subscribe("/robot/state", P.ASSEMBLY_STATE, states.append)
        assert await c.wait_connected(WAIT_S)
        await c.publish("/robot/xdisplay", P.image_msg(np.zeros((600, 1024, 3), np.uint8)))
        await until(lambda: len(fake.robot.display_images) == 1)
        fake.drop_connections()
        await until(lambda: c.connections == 2)
        n = len(states)
        await until(lambda: len(states) > n)
        await until(lambda: len(fake.robot.display_images) == 2)
    assert [f["topic"] for f in fake.client_frames("advertise", conn=2)] == ["/robot/xdisplay"]
    assert [f["topic"] for f in fake.client_frames("subscribe", conn=2)] == ["/robot/state"]
    assert len(fake.client_frames("publish", "/robot/xdisplay", conn=2)) == 1
    assert links == ["connected", "disconnected", "connected"]


async def test_pending_call_fails_with_connection_lost_and_publish_while_down_raises(
    fake: FakeRosbridge,
) -> None:
    """A call in flight when the link drops fails at once; publishing while down raises."""
    fake.never_answer.add("*")
    fake.services["/x"] = lambda a: {}
    async with client_of(fake) as c:
        await c.advertise("/t", P.BOOL)
        assert await c.wait_connected(WAIT_S)
        # the drop, not the call's own timeout, must end it
        call = asyncio.create_task(c.call_service("/x", {}, timeout_s=2 * WAIT_S))
        await until(lambda: bool(fake.client_frames("call_service")))
        fake.refuse = True
        fake.drop_connections()
        with pytest.raises(ConnectionLost):
            await asyncio.wait_for(call, WAIT_S)
        await until(lambda: not c.connected)
        with pytest.raises(NotConnected):
            await c.publish("/t", P.bool_msg(True))
        fake.refuse = False
        assert await c.wait_connected(WAIT_S)


async def test_unsubscribe_stops_delivery(fake: FakeRosbridge) -> None:
    """After unsubscribe the server stops sending the topic."""
    got: list[dict[str, Any]] = []
    async with client_of(fake) as c:
        sid = await c.subscribe("/robot/joint_states", P.JOINT_STATE, got.append)
        assert await c.wait_connected(WAIT_S)
        await until(lambda: len(got) > 2)
        await c.unsubscribe(sid)
        await until(lambda: fake.subscribers("/robot/joint_states") == 0)
        await barrier(c)  # whatever was sent before the unsubscribe has landed
        n = len(got)
        start = fake.robot.ticks
        await until(lambda: fake.robot.ticks >= start + 10)  # ten more joint_states published
        await barrier(c)
        assert len(got) == n
    assert fake.client_frames("unsubscribe", "/robot/joint_states")


async def test_a_failing_callback_does_not_break_the_link(fake: FakeRosbridge) -> None:
    """An exception in one subscriber's callback is contained; others keep receiving."""
    good: list[dict[str, Any]] = []

    def bad(msg: dict[str, Any]) -> None:
        raise RuntimeError("bug in a callback")

    async with client_of(fake) as c:
        await c.subscribe("/robot/state", P.ASSEMBLY_STATE, bad)
        await c.subscribe("/robot/state", P.ASSEMBLY_STATE, good.append)
        assert await c.wait_connected(WAIT_S)
        await until(lambda: len(good) > 3)
        assert c.connections == 1
        # counted, with the traceback logged once (not once per message)
        assert max(sub.errors for sub in c._subs.values()) >= 3


def test_url_must_be_a_websocket() -> None:
    """A config mistake is named at construction."""
    with pytest.raises(ValueError, match="ws://"):
        RosbridgeClient("http://x:9090", clock=RealClock())


async def test_every_publish_to_a_latched_topic_repeats_latch_true(fake: FakeRosbridge) -> None:
    """Also the re-publish after a reconnect; the server never logs the non-latched warning."""
    async with client_of(fake) as c:
        await c.advertise("/robot/limb/left/set_speed_ratio", P.FLOAT64, latch=True)
        await c.advertise("/robot/set_super_enable", P.BOOL)
        assert await c.wait_connected(WAIT_S)
        await c.publish("/robot/limb/left/set_speed_ratio", P.float64_msg(0.4))
        await c.publish("/robot/limb/left/set_speed_ratio", P.float64_msg(0.5))
        await c.publish("/robot/set_super_enable", P.bool_msg(True))
        await until(lambda: fake.robot.enabled and fake.robot.speed_ratio["left"] == 0.5)
        fake.drop_connections()
        await until(lambda: c.connections == 2)
        await until(lambda: len(fake.client_frames("publish", conn=2)) == 1)
    latched = fake.client_frames("publish", "/robot/limb/left/set_speed_ratio")
    assert len(latched) == 3 and all(f.get("latch") is True for f in latched)
    assert "latch" not in fake.client_frames("publish", "/robot/set_super_enable")[0]
    assert not any("non-latched" in line for line in fake.log)
    assert fake.robot.speed_ratio["left"] == 0.5


async def test_fragment_size_is_connection_wide_and_only_sent_when_asked(
    fake: FakeRosbridge,
) -> None:
    """Given, it rides on every subscription (again after a reconnect) and service responses
    come back fragmented and are reassembled; by default no frame carries it."""
    fake.services["/echo"] = lambda args: {"got": args}
    async with client_of(fake) as c:
        await c.subscribe("/robot/state", P.ASSEMBLY_STATE, lambda m: None)
        await c.advertise("/t", P.BOOL)
        assert await c.wait_connected(WAIT_S)
        assert await c.call_service("/echo", {"x": "y" * 500}, timeout_s=WAIT_S) == {
            "got": {"x": "y" * 500}
        }
    assert not any("fragment_size" in f for _, f in fake.frames)
    async with client_of(fake, fragment_size=64) as c:
        await c.subscribe("/robot/state", P.ASSEMBLY_STATE, lambda m: None)
        assert await c.wait_connected(WAIT_S)
        assert await c.call_service("/echo", {"x": "y" * 500}, timeout_s=WAIT_S) == {
            "got": {"x": "y" * 500}
        }
        fake.drop_connections()
        await until(lambda: c.connections == 2)
        assert await c.call_service("/echo", {"x": "z" * 300}, timeout_s=WAIT_S) == {
            "got": {"x": "z" * 300}
        }
    with_size = [f for _, f in fake.frames if "fragment_size" in f]
    assert with_size and all(f["op"] == "subscribe" for f in with_size)
    assert len(with_size) == 2  # once per connection
    assert all("fragment_size" not in f for f in fake.client_frames("call_service"))


async def test_a_large_publish_can_go_as_client_fragments_or_binary(fake: FakeRosbridge) -> None:
    """The face reaches the display intact either way; fragments are small frames in order."""
    img = np.random.default_rng(2).integers(0, 256, (600, 1024, 3), dtype=np.uint8)
    async with client_of(fake) as c:
        await c.advertise("/robot/xdisplay", P.IMAGE, latch=True)
        assert await c.wait_connected(WAIT_S)
        chars = await c.publish("/robot/xdisplay", P.image_msg(img), fragment_chars=65536)
        await until(lambda: len(fake.robot.display_images) == 1)
        await c.publish("/robot/xdisplay", P.image_msg(img[::-1].copy()), binary=True)
        await until(lambda: len(fake.robot.display_images) == 2)
    frags = fake.client_frames("fragment")
    assert len(frags) == -(-chars // 65536)
    assert [f["num"] for f in frags] == list(range(len(frags)))
    assert all(f["total"] == len(frags) for f in frags)
    assert np.array_equal(fake.robot.display_images[0][1], img)
    assert np.array_equal(fake.robot.display_images[1][1], img[::-1])
    assert max(s for _, s in fake.stalls) < 0.05  # no single frame held the server long


async def test_run_survives_every_hostile_frame_and_reconnects_after_an_oversized_one() -> None:
    """Deep nesting, junk, absurd fragments, bad messages: logged and counted; run() goes on."""
    from websockets.asyncio.server import ServerConnection, serve

    hostile = [
        "[" * 5000,
        "{" * 3000,
        "not json",
        b"\xff\xfe binary junk",
        '{"op": 5}',
        '{"op":"fragment","id":1,"data":"x","num":0,"total":1e9}',
        '{"op":"fragment","id":true,"data":"x","num":0,"total":2}',
        '{"op":"fragment","id":2,"data":"x","num":0,"total":Infinity}',
        '{"op":"fragment","id":3,"data":"[[[[","num":0,"total":1}',
        '{"op":"publish","topic":"/img","msg":{"height":Infinity,"width":1,"step":3,'
        '"encoding":"bgr8","data":""}}',
        '{"op":"publish","topic":"/img","msg":[1]}',
        '{"op":"service_response","id":"nobody","result":false}',
        '{"op":"status","level":"error","msg":"x"}',
    ]
    conns: list[int] = []

    async def handler(ws: ServerConnection) -> None:
        conns.append(1)
        await ws.recv()  # the subscribe
        for frame in hostile:
            await ws.send(frame)
        if len(conns) == 1:
            await ws.send("x" * 10_000)  # over the client's max frame size: it must reconnect
        await ws.send('{"op":"publish","topic":"/img","msg":{"height":1,"width":1,"step":3,'
                      '"encoding":"bgr8","data":"AAEC"}}')
        await ws.wait_closed()  # hold the connection until the client drops it

    got: list[Any] = []

    def on_image(msg: dict[str, Any]) -> None:
        got.append(P.image_from_msg(msg))  # raises ProtocolError on the hostile ones

    async with serve(handler, "127.0.0.1", 0) as server:
        port = server.sockets[0].getsockname()[1]
        client = RosbridgeClient(
            f"ws://127.0.0.1:{port}", clock=RealClock(), backoff_initial_s=0.05,
            backoff_max_s=0.1, max_frame_bytes=8192,
        )
        task = asyncio.create_task(client.run())
        await client.subscribe("/img", P.IMAGE, on_image)
        await until(lambda: len(got) == 1 and client.connections == 2)
        assert not task.done()
        assert client.bad_frames >= 2 * 9
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
    assert got[0][0].shape == (1, 1, 3)


async def test_an_unencodable_latched_message_is_refused_and_never_poisons_reconnects(
    fake: FakeRosbridge,
) -> None:
    """NaN raises ValueError at publish, is not remembered, and reconnects keep working."""
    async with client_of(fake) as c:
        await c.advertise("/robot/limb/left/set_speed_ratio", P.FLOAT64, latch=True)
        assert await c.wait_connected(WAIT_S)
        with pytest.raises(ValueError):
            await c.publish("/robot/limb/left/set_speed_ratio", {"data": float("nan")})
        fake.drop_connections()
        await until(lambda: c.connections == 2)
        assert await c.wait_connected(WAIT_S)
    assert not fake.client_frames("publish")
