"""The console page in a real headless browser (Debian's chromium driven by playwright) against
a simulated session in Wizard-of-Oz mode: token, board after a move, an override that changes
the robot's action and the recorded flag. Screenshots land in the test's tmp dir."""

from __future__ import annotations

import asyncio
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from emobot.checkers import parse_fen

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
# Flags of a headless browser on a closed network (no background connections, no sandbox as root).
FLAGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]
ROOT = Path(__file__).parents[2]

# A real browser/socket/process on the other side: the real clock.
pytestmark = pytest.mark.real_clock


def _short_config(tmp_path: Path) -> Path:
    text = (ROOT / "config.toml").read_text()
    text = text.replace("games_per_session = 3", "games_per_session = 1").replace(
        "max_plies = 64", "max_plies = 24")
    path = tmp_path / "console.toml"
    path.write_text(text + '\n[console]\ntoken = "browser-test-token-0123456789"\n')
    return path


async def _console_url(proc: subprocess.Popen, timeout: float = 60) -> str:
    loop = asyncio.get_running_loop()
    async with asyncio.timeout(timeout):
        while True:
            line = await loop.run_in_executor(None, proc.stderr.readline)
            if not line:
                raise AssertionError("emobot run ended before the console started")
            m = re.search(r"emobot console: (\S+)", line)
            if m:
                return m.group(1)


@pytest.mark.skipif(
    not Path(CHROMIUM).exists(), reason="needs Debian's chromium (.ci/setup installs it)"
)
async def test_console_page_drives_a_wizard_session(tmp_path: Path) -> None:
    from playwright.async_api import async_playwright

    out = tmp_path / "out"
    env = dict(os.environ, EMOBOT__POLICY__WIZARD_TIMEOUT_S="60", PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "emobot.cli", "--log-level", "warning", "run", "--config",
         str(_short_config(tmp_path)), "--subjects", "1", "--out", str(out), "-q",
         "--console", "127.0.0.1:0", "--wizard"],
        stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=env, cwd=ROOT,
    )
    shots = tmp_path / "screenshots"
    shots.mkdir()
    try:
        url = await _console_url(proc)
        base = url.split("/?")[0]
        # Keep reading the daemon's stderr so that it can never block on a full pipe.
        drain = threading.Thread(target=proc.stderr.read, daemon=True)
        drain.start()
        async with async_playwright() as pw:
            browser = await pw.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
            page = await browser.new_page(viewport={"width": 1400, "height": 1000})
            resp = await page.goto(base + "/")
            assert resp is not None and resp.status == 401
            assert "token is required" in await page.content()
            await page.goto(url)
            await page.wait_for_function("document.getElementById('conn').textContent === 'live'")
            # Wait for a proposal after the user's first move (the game has moved on).
            await page.wait_for_selector("#proposal:not([hidden])", timeout=60_000)
            await page.wait_for_function(
                "() => { const m = document.getElementById('game-line').textContent"
                ".match(/ply (\\d+)/);"
                " return m && Number(m[1]) >= 1 && !document.getElementById('proposal').hidden; }",
                timeout=60_000,
            )
            game_line = await page.text_content("#game-line")
            shown_ply = int(re.search(r"ply (\d+)", game_line or "").group(1))
            dom_pieces = "".join(await page.eval_on_selector_all(
                "#board g[data-square]", "els => els.map(e => e.dataset.piece)"))
            await page.screenshot(path=str(shots / "proposal.png"), full_page=True)
            proposed = await page.eval_on_selector(
                "#alternatives button.proposed", "b => Number(b.dataset.override)"
            )
            choice = (proposed + 4) % 9
            await page.click(f"#override-{choice}")
            await page.wait_for_selector("#step-log tr.operator", timeout=30_000)
            row = await page.text_content("#step-log tr.operator")
            assert "operator_override" in (row or "")
            # Hand the rest of the session back to the policy; once the overridden step's
            # transition is in (its reward shows), end the session from the page.
            await page.uncheck("#wizard-toggle")
            await page.wait_for_function(
                "document.querySelector('#step-log tr.operator td:last-child').textContent !== ''",
                timeout=60_000,
            )
            await page.screenshot(path=str(shots / "after-override.png"), full_page=True)
            await page.click("button[data-control='end_session']")
            await page.wait_for_function(
                "document.getElementById('session-line').textContent.includes('ended')",
                timeout=60_000,
            )
            await page.screenshot(path=str(shots / "ended.png"), full_page=True)
            await browser.close()
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=30)
        proc.stderr.close()
    assert proc.returncode == 0
    for name in ("proposal.png", "after-override.png", "ended.png"):
        assert (shots / name).stat().st_size > 10_000
    # The recording: the board the page showed is the game's position at that ply, and the
    # override is the robot's action with its flag.
    from emobot.recording import read_recording

    events = [
        e.model_dump(mode="json") for f in sorted(out.glob("S*.jsonl*")) for e in read_recording(f)
    ]
    statuses = [e for e in events if e["kind"] == "game_status" and e["ply"] == shown_ply]
    assert statuses and parse_fen(statuses[-1]["fen"]).pieces() == dom_pieces
    acts = [
        e for e in events if e["kind"] == "robot_action" and e["chooser"] == "operator_override"
    ]
    assert [a["action"] for a in acts] == [choice] and acts[0]["behaviour_prob"] == 1.0
    flagged = [e for e in events if e["kind"] == "transition" and "operator_override" in e["flags"]]
    assert len(flagged) == 1 and flagged[0]["action"] == choice
    assert any(e["kind"] == "console_action" and e["action"] == "decide" for e in events)
