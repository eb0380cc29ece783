"""The operator console over real sockets: token, live sections, controls, read-only views."""

from __future__ import annotations

import asyncio
import json

import aiohttp
import pytest

from emobot.checkers import START_FEN
from emobot.events import (
    Abort,
    ActionProposed,
    ConsoleAction,
    EdaSamples,
    GameStatus,
    OperatorDecision,
    SessionControl,
    SessionStarted,
    SetWizardMode,
)
from emobot.testing import WAIT_S, EventProbe, make_context
from plugins.console.handler import Console, ConsoleConfig

TOKEN = "test-token-0123456789abcdef"

# A real browser/socket/process on the other side: the real clock.
pytestmark = pytest.mark.real_clock


async def _start(**kw) -> tuple[Console, asyncio.Task, EventProbe, str]:
    ctx = make_context("console")
    console = Console(ConsoleConfig(port=0, token=TOKEN, **kw), ctx)
    task = asyncio.create_task(console.run())
    url = await asyncio.wait_for(console.started(), WAIT_S)
    return console, task, EventProbe(ctx.bus), url.split("/?")[0]


async def _stop(task: asyncio.Task) -> None:
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task


async def _recv_until(ws, pred, timeout=WAIT_S) -> list[dict]:
    seen: list[dict] = []
    async with asyncio.timeout(timeout):
        while True:
            batch = json.loads((await ws.receive()).data)
            seen += batch
            if any(pred(m) for m in batch):
                return seen


async def test_everything_needs_the_token() -> None:
    _console, task, _probe, base = await _start()
    try:
        # unsafe: keep cookies of an IP-address host (127.0.0.1), as browsers do
        async with aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True)) as http:
            for path in ("/", "/api/state", "/static/console.js"):
                async with http.get(base + path) as r:
                    assert r.status == 401, path
            async with http.get(base + "/?token=wrong") as r:
                assert r.status == 401
            with pytest.raises(aiohttp.WSServerHandshakeError):
                await http.ws_connect(base + "/ws")
            async with http.get(base + f"/?token={TOKEN}") as r:
                assert r.status == 200 and "emobot console" in await r.text()
            # The page's cookie now authorises the static files and the websocket.
            async with http.get(base + "/static/console.js") as r:
                assert r.status == 200
            async with http.get(
                base + "/api/state", headers={"Authorization": f"Bearer {TOKEN}"}
            ) as r:
                assert r.status == 200 and "state" in await r.json()
    finally:
        await _stop(task)


async def test_live_sections_and_controls() -> None:
    console, task, probe, base = await _start()
    ctx = console.ctx
    try:
        async with aiohttp.ClientSession() as http:
            ws = await http.ws_connect(base + f"/ws?token={TOKEN}")
            hello = (await _recv_until(ws, lambda m: m["type"] == "hello"))[0]
            assert hello["role"] == "control"
            await console.handle(ctx.make(SessionStarted, subject="S03", session_id="abc"))
            await console.handle(ctx.make(
                GameStatus, game_id=0, fen=START_FEN, turn="user", user_color="black",
                user_pieces=12, robot_pieces=12, score=0, situation="drawing", level=3, ply=0,
            ))
            await console.handle(ctx.make(EdaSamples, t0_ns=0, rate_hz=4.0, values_us=(0.5, 0.6)))
            msgs = await _recv_until(ws, lambda m: m["type"] == "eda")
            game = [m for m in msgs if m.get("section") == "game"][-1]["value"]
            assert game["pieces"] == "b" * 12 + "." * 8 + "w" * 12
            # A second page is a read-only view: its controls are refused and recorded.
            ws2 = await http.ws_connect(base + f"/ws?token={TOKEN}")
            assert (await _recv_until(ws2, lambda m: m["type"] == "hello"))[0]["role"] == "view"
            await ws2.send_str(json.dumps({"type": "control", "action": "pause"}))
            ack = (await _recv_until(ws2, lambda m: m["type"] == "ack"))[-1]
            assert not ack["ok"] and "read-only" in ack["detail"]
            assert not probe.of(SessionControl)
            # The controller's pause goes on the bus as a command.
            for ctl in (
                {"action": "pause"},
                {"action": "end_game"},
                {"action": "start", "subject": "Bob Smith"},
            ):
                await ws.send_str(json.dumps({"type": "control", **ctl}))
            acks = [
                m
                for m in await _recv_until(ws, lambda m: m.get("action") == "start")
                if m["type"] == "ack"
            ]
            assert [a["ok"] for a in acks][-3:] == [True, True, False]
            assert probe.of(SessionControl)[0].action == "pause"
            assert probe.of(Abort)[0].scope == "game"
            recorded = probe.of(ConsoleAction)
            assert [(c.action, c.accepted) for c in recorded] == [
                ("pause", False), ("pause", True), ("end_game", True), ("start", False)
            ]
            await ws2.close()
            await ws.close()
    finally:
        await _stop(task)


async def test_wizard_decisions_name_the_proposal() -> None:
    console, task, probe, base = await _start()
    ctx = console.ctx
    try:
        async with aiohttp.ClientSession() as http:
            ws = await http.ws_connect(base + f"/ws?token={TOKEN}")
            await _recv_until(ws, lambda m: m["type"] == "hello")
            await ws.send_str(
                json.dumps({"type": "control", "action": "decide", "decision": "accept"})
            )
            ack = (await _recv_until(ws, lambda m: m["type"] == "ack"))[-1]
            assert not ack["ok"] and "no proposal" in ack["detail"]
            await ws.send_str(json.dumps({"type": "control", "action": "wizard", "enabled": True}))
            await console.handle(ctx.make(
                ActionProposed, subject="S01", game_id=2, step=5, state=4, action=1,
                behaviour_prob=1 / 9, policy="random", timeout_s=10,
            ))
            await _recv_until(ws, lambda m: m.get("section") == "proposal")
            await ws.send_str(
                json.dumps(
                    {"type": "control", "action": "decide", "decision": "override", "override": 9}
                )
            )
            await ws.send_str(
                json.dumps(
                    {"type": "control", "action": "decide", "decision": "override", "override": 7}
                )
            )
            acks = [
                m
                for m in await _recv_until(ws, lambda m: m.get("detail") == "override 7")
                if m["type"] == "ack"
            ]
            assert acks[-2]["ok"] is False
            assert probe.of(SetWizardMode)[0].enabled is True
            d = probe.of(OperatorDecision)[0]
            assert (d.subject, d.game_id, d.step, d.decision, d.action) == (
                "S01",
                2,
                5,
                "override",
                7,
            )
            await ws.close()
    finally:
        await _stop(task)


async def test_replay_shows_a_recorded_session_on_the_console(tmp_path) -> None:
    """`emobot replay FILE --console 127.0.0.1:0 --speed 20`: the page gets the recorded game."""
    import re
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).parents[2]
    proc = subprocess.Popen(
        [sys.executable, "-m", "emobot.cli", "--log-level", "warning", "replay",
         str(root / "recordings" / "sample.jsonl"), "--console", "127.0.0.1:0", "--speed", "20"],
        stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, cwd=tmp_path,
    )
    try:
        loop = asyncio.get_running_loop()
        async with asyncio.timeout(60):
            while True:
                line = await loop.run_in_executor(None, proc.stderr.readline)
                assert line, "replay ended before the console started"
                m = re.search(r"emobot console: http://([^/]+)/\?token=(\S+)", line)
                if m:
                    break
        async with aiohttp.ClientSession() as http:
            ws = await http.ws_connect(f"http://{m.group(1)}/ws?token={m.group(2)}")
            msgs = await _recv_until(
                ws,
                lambda x: x.get("section") == "game" and (x.get("value") or {}).get("ply", 0) > 0,
                timeout=60,
            )
            sessions = [
                x["value"] for x in msgs if x.get("section") == "session" and x.get("value")
            ]
            sessions += [
                x["state"]["session"]
                for x in msgs
                if x["type"] == "hello" and x["state"]["session"]
            ]
            assert (
                sessions and sessions[-1]["subject"] == "S02"
            )  # recordings/sample.jsonl is the second subject
            await ws.close()
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        proc.stderr.close()
