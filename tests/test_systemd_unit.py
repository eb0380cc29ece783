"""The shipped systemd unit: the keys the service contract needs, consistent with the runtime."""

from __future__ import annotations

import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import emobot
from emobot.cli import build_parser
from emobot.config import parse

UNIT = Path(emobot.__file__).parent / "data" / "emobot.service"


def parse_unit(text: str) -> dict[str, dict[str, list[str]]]:
    """systemd's syntax: [Section], Key=value, repeatable keys, '#'/';' comments, '\\' joins."""
    sections: dict[str, dict[str, list[str]]] = {}
    current: dict[str, list[str]] | None = None
    pending = ""
    for raw in text.splitlines():
        line = pending + raw.strip()
        pending = ""
        if line.endswith("\\"):
            pending = line[:-1] + " "
            continue
        if not line or line[0] in "#;":
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], {})
            continue
        assert current is not None, f"key outside a section: {line!r}"
        key, sep, value = line.partition("=")
        assert sep, f"not a Key=value line: {line!r}"
        current.setdefault(key.strip(), []).append(value.strip())
    return sections


@pytest.fixture(scope="module")
def unit() -> dict[str, dict[str, list[str]]]:
    return parse_unit(UNIT.read_text())


def one(unit: dict[str, dict[str, list[str]]], section: str, key: str) -> str:
    values = unit[section].get(key)
    assert values, f"[{section}] {key}= missing"
    return values[-1]


def environment(unit: dict[str, dict[str, list[str]]]) -> dict[str, str]:
    env: dict[str, str] = {}
    for line in unit["Service"].get("Environment", []):
        for item in shlex.split(line):
            name, _, value = item.partition("=")
            env[name] = value
    return env


def seconds(value: str) -> float:
    units = {"ms": 0.001, "s": 1, "sec": 1, "min": 60, "m": 60, "h": 3600}
    for suffix, factor in sorted(units.items(), key=lambda kv: -len(kv[0])):
        if value.endswith(suffix):
            return float(value[: -len(suffix)]) * factor
    return float(value)


def test_unit_is_packaged_with_emobot() -> None:
    """The unit ships as package data (pyproject: emobot = ['data/*'])."""
    assert UNIT.is_file()


def test_notify_watchdog_and_restart(unit: dict[str, dict[str, list[str]]]) -> None:
    """Type=notify from the main process, a watchdog, restart on failure only."""
    assert one(unit, "Service", "Type") == "notify"
    assert one(unit, "Service", "NotifyAccess") == "main"
    assert one(unit, "Service", "Restart") == "on-failure"
    assert seconds(one(unit, "Service", "WatchdogSec")) > 0
    assert one(unit, "Install", "WantedBy") == "multi-user.target"


def test_watchdog_matches_the_runtime_ping_interval(unit: dict[str, dict[str, list[str]]]) -> None:
    """The runtime pings every watchdog_s / 2: at least two pings per WatchdogSec."""
    env = environment(unit)
    watchdog_s = float(env["EMOBOT__RUNTIME__WATCHDOG_S"])
    assert watchdog_s <= seconds(one(unit, "Service", "WatchdogSec"))
    loaded = parse("", environ=env)
    assert loaded.settings.runtime.watchdog_s == watchdog_s
    assert loaded.settings.clock.mode == "real"


def test_runs_as_a_dedicated_user_with_a_state_directory(
    unit: dict[str, dict[str, list[str]]],
) -> None:
    """A non-root user (or DynamicUser) and recordings inside StateDirectory=emobot."""
    service = unit["Service"]
    assert service.get("DynamicUser", ["no"])[-1] == "yes" or one(unit, "Service", "User") not in (
        "",
        "root",
    )
    assert one(unit, "Service", "StateDirectory") == "emobot"
    env = environment(unit)
    loaded = parse("", environ=env)
    assert loaded.settings.recording.dir == Path("/var/lib/emobot/recordings")
    assert Path(env["EMOBOT_MODEL_DIR"]).is_relative_to("/var/lib/emobot")


def test_execstart_is_a_valid_emobot_command_line(unit: dict[str, dict[str, list[str]]]) -> None:
    """ExecStart runs `emobot --log-format json run --config /etc/emobot/config.toml`."""
    argv = shlex.split(one(unit, "Service", "ExecStart"))
    assert Path(argv[0]).name == "emobot" and Path(argv[0]).is_absolute()
    assert argv[1:] == ["--log-format", "json", "run", "--config", "/etc/emobot/config.toml"]
    args = build_parser().parse_args(argv[1:])
    assert args.log_format == "json" and args.command == "run" and callable(args.func)


def test_logs_to_the_journal_and_is_hardened(unit: dict[str, dict[str, list[str]]]) -> None:
    """JSON logs go to the journal; the usual sandboxing options are on."""
    assert one(unit, "Service", "StandardError") == "journal"
    expected = {
        "NoNewPrivileges": "yes",
        "ProtectSystem": "strict",
        "ProtectHome": "yes",
        "PrivateTmp": "yes",
        "ProtectKernelTunables": "yes",
        "ProtectKernelModules": "yes",
        "ProtectControlGroups": "yes",
        "RestrictSUIDSGID": "yes",
        "LockPersonality": "yes",
        "DevicePolicy": "closed",
    }
    for key, value in expected.items():
        assert one(unit, "Service", key) == value, key
    assert one(unit, "Service", "CapabilityBoundingSet") == ""
    families = one(unit, "Service", "RestrictAddressFamilies").split()
    assert {"AF_UNIX", "AF_INET", "AF_INET6", "AF_BLUETOOTH"} <= set(families)


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_accepts_the_unit(tmp_path: Path) -> None:
    """systemd's own parser finds no unknown key or bad value (ExecStart pointed at this venv)."""
    exe = Path(sys.executable).with_name("emobot")
    text = UNIT.read_text().replace("/opt/emobot/.venv/bin/emobot", str(exe))
    copy = tmp_path / "emobot.service"
    copy.write_text(text)
    proc = subprocess.run(
        ["systemd-analyze", "verify", str(copy)], capture_output=True, text=True, timeout=30
    )
    problems = [ln for ln in (proc.stdout + proc.stderr).splitlines() if str(copy) in ln]
    assert problems == [], problems
