"""Bad input and broken links, counted; prints one JSON line (issue 12).

* ``targets``: per fuzz target, ``cases`` fed, ``crashes`` (an exception other than the target's
  own protocol/user error), ``hangs`` (a case over ``--hang-s``) and the first crash's text.
  Inputs are random bytes and mutations of real inputs (a seeded ``random.Random``), through
  the fuzz entry points ``fuzz_<target>(data: bytes)`` (``emobot.testing.fuzz``); another area's
  entry point that is not present reports ``null`` counts with ``"missing"``.
* ``mqtt_restarts``: QoS 1 transitions published through the bridge while a real mosquitto is
  restarted ``--restarts`` times: sent, lost, duplicated, and the bridge's reconnect times.

* ``suite_cases`` (with ``--suite-counts FILE``): the hypothesis cases per target that the test
  suite ran, as counted by ``emobot.testing.fuzzcount`` (run the fuzz tests with
  ``EMOBOT_FUZZ_COUNTS=FILE``).

Run: ``.venv/bin/python bench/bench_faults.py [--cases N] [--restarts N] [--suite-counts F]``.
On the shared 2-core machine the timings are noisy.
"""

from __future__ import annotations

import argparse
import asyncio
import atexit
import contextlib
import importlib
import io
import json
import random
import shutil
import signal
import statistics
import tempfile
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).parents[1]
SAMPLE = (ROOT / "recordings" / "sample.jsonl").read_bytes().splitlines(keepends=True)
CONFIG = (ROOT / "config.toml").read_bytes()


# ------------------------------------------------------------------ this area's entry points

def fuzz_mqtt_command(data: bytes) -> None:
    from drivers.mqtt.protocol import COMMANDS, CommandRejected, parse_command

    kinds = [*COMMANDS, "arm_move"]
    with contextlib.suppress(CommandRejected):
        parse_command(kinds[data[0] % len(kinds)] if data else "abort", data[1:],
                      allowed=frozenset(COMMANDS), max_bytes=4096)


def fuzz_fen(data: bytes) -> None:
    from emobot.checkers.notation import NotationError, parse_fen

    with contextlib.suppress(NotationError):
        parse_fen(data.decode("utf-8", "replace"))


def fuzz_pdn(data: bytes) -> None:
    from emobot.checkers.notation import NotationError, parse_pdn

    with contextlib.suppress(NotationError):
        parse_pdn(data.decode("utf-8", "replace"))


# a memory file system where there is one (creating a file on /tmp here costs ~2.5 ms)
_SHM = Path("/dev/shm")
_TMP = Path(tempfile.mkdtemp(prefix="bench-faults-", dir=_SHM if _SHM.is_dir() else None))
atexit.register(shutil.rmtree, _TMP, True)


def fuzz_recording(data: bytes) -> None:
    from emobot.errors import RecordingError
    from emobot.recording import read_recording

    path = _TMP / "r.jsonl"
    path.write_bytes(data)
    with contextlib.suppress(RecordingError):
        read_recording(path).events()


def fuzz_config(data: bytes) -> None:
    """The loader's whole path in memory: bytes -> text (BOM, encoding) -> TOML -> models."""
    from emobot.config import parse
    from emobot.errors import UserInputError

    with contextlib.suppress(UserInputError):
        try:
            text = data.decode("utf-8-sig")
        except UnicodeDecodeError:
            return  # the file loader reports it as an encoding error (tests/core/test_config.py)
        parse(text, file="c.toml", environ={}).components()


_PARSER: Any = None


def fuzz_cli_args(data: bytes) -> None:
    global _PARSER
    if _PARSER is None:
        from emobot.cli import build_parser

        _PARSER = build_parser()
    argv = data.decode("utf-8", "replace").split(" ")
    with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
        try:
            _PARSER.parse_args(argv)
        except SystemExit as exc:
            if exc.code not in (0, 2):
                raise


# ------------------------------------------------------------------ inputs

def _mutate(seed: bytes, rng: random.Random) -> bytes:
    data = bytearray(seed)
    for _ in range(rng.randint(1, 4)):
        op = rng.randrange(5)
        at = rng.randrange(len(data) + 1)
        if op == 0 and data:
            del data[at : at + rng.randint(1, 16)]
        elif op == 1:
            data[at:at] = rng.randbytes(rng.randint(1, 8))
        elif op == 2:
            data[at:at] = rng.choice([b"[" * 3000, b"NaN", b"1e999", b'"', b"\xff", b"\n", b"{}",
                                      b"10000000000000000000", b"-1", b"true", b'"no"'])
        elif op == 3:
            data = data[:at]
        else:
            data[at:at] = data[: rng.randint(0, 64)]
    return bytes(data)


def _seeds(name: str) -> list[bytes]:
    if name == "recording_reader":
        return [b"".join(SAMPLE[:40]), b"".join(SAMPLE[:1] + SAMPLE[200:260])]
    if name == "config_loader":
        return [CONFIG]
    if name == "mqtt_commands":
        return [
            b"\x00" + b'{"action": "set_subject", "subject": "P01"}',
            b"\x01" + b'{"reason": "x"}',
        ]
    if name == "fen":
        return [b"B:W21,22,23:B1,2,K3", b"W:W18,22,26,27,31:B3,6,9,10,13"]
    if name == "pdn":
        return [b'[FEN "B:W21,22:B1,5"]\n1. 11-15 23-19 2. 8-11 22-17 *']
    if name == "cli_args":
        return [b"replay x --speed -1", b"checkers perft --depth 2", b"run --subjects 0",
                b"study a -o b --gamma 2"]
    return [
        b"",
        b"{}",
        b'{"op": "publish", "topic": "/robot/state", "msg": {}}',
        b"E4_Gsr 1.0 0.5\n",
    ]


def _other(module: str, func: str) -> Callable[[bytes], None] | None:
    try:
        return getattr(importlib.import_module(module), func)  # type: ignore[no-any-return]
    except (ImportError, AttributeError):
        return None


TARGETS: dict[str, Callable[[], Callable[[bytes], None] | None]] = {
    "mqtt_commands": lambda: fuzz_mqtt_command,
    "recording_reader": lambda: fuzz_recording,
    "config_loader": lambda: fuzz_config,
    "cli_args": lambda: fuzz_cli_args,
    "fen": lambda: fuzz_fen,
    "pdn": lambda: fuzz_pdn,
    # other areas' entry points (issue 12's E4 / rosbridge / Baxter parts)
    "e4_tcp": lambda: _other("drivers.e4.fuzz", "fuzz_e4_tcp"),
    "e4_ble": lambda: _other("drivers.e4.fuzz", "fuzz_e4_ble"),
    "rosbridge_frames": lambda: _other("drivers.ros.protocol", "fuzz_rosbridge_frame"),
    "baxter_messages": lambda: _other("drivers.baxter.protocol", "fuzz_baxter_messages"),
}


class _Hang(Exception):
    pass


def _alarm(signum: int, frame: Any) -> None:
    raise _Hang


def fuzz_target(name: str, fn: Callable[[bytes], None], cases: int, hang_s: float,
                rng: random.Random) -> dict[str, Any]:
    seeds = _seeds(name)
    crashes = hangs = 0
    first: str | None = None
    slowest = 0.0
    signal.signal(signal.SIGALRM, _alarm)
    start = time.perf_counter()
    for i in range(cases):
        data = rng.randbytes(rng.randint(0, 64)) if i % 4 == 0 else _mutate(rng.choice(seeds), rng)
        t0 = time.perf_counter()
        signal.setitimer(signal.ITIMER_REAL, hang_s)
        try:
            fn(data)
        except _Hang:
            hangs += 1
        except Exception:
            crashes += 1
            if first is None:
                first = traceback.format_exc(limit=3)[-400:]
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
        slowest = max(slowest, time.perf_counter() - t0)
    return {
        "cases": cases,
        "crashes": crashes,
        "hangs": hangs,
        "wall_s": round(time.perf_counter() - start, 2),
        "slowest_case_ms": round(slowest * 1e3, 1),
        **({"first_crash": first} if first else {}),
    }


# ------------------------------------------------------------------ MQTT through broker restarts

async def _mqtt_restarts(restarts: int, per_round: int) -> dict[str, Any]:
    import aiomqtt

    from drivers.mqtt.bridge import MqttBridge, MqttConfig
    from emobot.bus import Bus, dispatch
    from emobot.events import Transition, from_json
    from emobot.testing import make_context
    from emobot.testing.mosquitto import MqttUser, running_mosquitto

    users = (MqttUser("bridge", "bridge-pw", ("readwrite emobot/#",)),
             MqttUser("viewer", "viewer-pw", ("read emobot/#",)))
    got: list[str] = []
    reconnect_ms: list[float] = []
    with running_mosquitto(users) as broker:
        bus = Bus()
        bridge = MqttBridge(MqttConfig.model_validate({
            "host": "127.0.0.1", "port": broker.port, "station": "bench", "username": "bridge",
            "password": "bridge-pw", "reconnect_initial_s": 0.02, "reconnect_max_s": 0.2,
            "connect_timeout_s": 2.0, "ack_timeout_s": 2.0}), make_context("mqtt", bus=bus,
                                                                           source="drivers.mqtt"))
        sub = bus.subscribe(MqttBridge.consumes, maxsize=MqttBridge.queue_size, overflow="never")
        feeder = asyncio.create_task(dispatch(sub, bridge.handle, component="mqtt"))
        runner = asyncio.create_task(bridge.run())

        async def check() -> None:
            client = aiomqtt.Client("127.0.0.1", broker.port, username="viewer",
                                    password="viewer-pw", timeout=2, identifier="bench-checker",
                                    clean_session=False)
            subscribed = False
            while True:
                try:
                    async with client:
                        if not subscribed:
                            await client.subscribe("emobot/bench/transition", qos=1)
                            subscribed = True
                        async for m in client.messages:
                            got.append(from_json(m.payload).event_id)  # type: ignore[arg-type]
                except aiomqtt.MqttError:
                    await asyncio.sleep(0.02)

        checker = asyncio.create_task(check())
        ctx = make_context("game", bus=bus, source="plugins.game")
        sent: list[str] = []
        while not bridge.connected:
            await asyncio.sleep(0.01)
        await asyncio.sleep(0.2)
        for r in range(restarts + 1):
            for step in range(per_round):
                ev = ctx.emit(Transition, subject="P01", game_id=0, step=len(sent), state=0,
                              action=4, reward=0.0, next_state=1, terminal=False,
                              behaviour_prob=1 / 9, level=3, game_score=0, fe_score=0, n_scr=0)
                sent.append(ev.event_id)
                if step % 10 == 0:
                    await asyncio.sleep(0)
            if r < restarts:
                before = bridge.connections
                await asyncio.to_thread(broker.restart, 0.2)
                t0 = time.perf_counter()
                while bridge.connections == before:
                    await asyncio.sleep(0.005)
                reconnect_ms.append((time.perf_counter() - t0) * 1e3)
        await bridge.wait_idle(10.0)
        deadline = time.perf_counter() + 5
        while set(sent) - set(got) and time.perf_counter() < deadline:
            await asyncio.sleep(0.02)
        for t in (checker, runner):
            t.cancel()
        await asyncio.gather(checker, runner, return_exceptions=True)
        sub.close()
        await feeder
    return {
        "restarts": restarts,
        "qos1_sent": len(sent),
        "qos1_lost": len(set(sent) - set(got)),
        "qos1_duplicates": len(got) - len(set(got)),
        "reconnect_ms_median": round(statistics.median(reconnect_ms), 1) if reconnect_ms else None,
        "reconnect_ms_max": round(max(reconnect_ms), 1) if reconnect_ms else None,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=10_000, help="cases per target (default 10000)")
    ap.add_argument("--suite-counts", type=Path, default=None,
                    help="JSON written by the test suite with EMOBOT_FUZZ_COUNTS=FILE: its "
                         "hypothesis cases per target are added to the line as suite_cases")
    ap.add_argument("--hang-s", type=float, default=5.0, help="a case over this is a hang")
    ap.add_argument("--restarts", type=int, default=5, help="mosquitto restarts (0: skip)")
    ap.add_argument("--per-round", type=int, default=100, help="QoS 1 messages between restarts")
    ap.add_argument("--seed", type=int, default=12)
    args = ap.parse_args()
    import structlog

    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(50))
    rng = random.Random(args.seed)
    targets: dict[str, Any] = {}
    for name, get in TARGETS.items():
        fn = get()
        targets[name] = (fuzz_target(name, fn, args.cases, args.hang_s, rng) if fn is not None
                         else {"cases": None, "crashes": None, "hangs": None, "missing": True})
    counted = [t["cases"] for t in targets.values() if t["cases"] is not None]
    out: dict[str, Any] = {"bench": "faults", "targets": targets,
                           "cases_per_target_min": min(counted) if counted else None,
                           "total_crashes": sum(t["crashes"] or 0 for t in targets.values()),
                           "total_hangs": sum(t["hangs"] or 0 for t in targets.values())}
    if args.suite_counts is not None:
        suite = json.loads(args.suite_counts.read_text())
        out["suite_cases"] = suite["cases"]
        out["suite_cases_min"] = min(suite["cases"].values()) if suite["cases"] else None
        out["suite_targets_complete"] = suite["complete"]
    if args.restarts > 0:
        try:
            out["mqtt_restarts"] = asyncio.run(_mqtt_restarts(args.restarts, args.per_round))
        except Exception as err:  # e.g. no mosquitto installed: say so in the line
            out["mqtt_restarts"] = {"error": f"{type(err).__name__}: {err}"[:200]}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
