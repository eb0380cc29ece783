"""Fuzz: inbound MQTT command payloads (issue 12). Only ``CommandRejected`` may come out."""

from __future__ import annotations

import json

import pytest
from hypothesis import given

from drivers.mqtt.protocol import COMMANDS, CommandRejected, parse_command
from emobot.testing import fuzz

ALLOWED = frozenset(COMMANDS)
KINDS = [*COMMANDS, "arm_move", "x"]
FIELDS = ["action", "subject", "reason", "scope", "kind", "t_ns", "source", "x"]
WORDS = ["pause", "resume", "set_subject", "session", "P01", "abort", "session_control"]


def _json_value(d: fuzz.Decoder) -> object:
    tag = d.byte() % 6
    if tag == 0:
        return None
    if tag == 1:
        return bool(d.byte() & 1)
    if tag == 2:
        return d.int(-(2**63), 2**63)
    if tag == 3:
        return d.float()
    if tag == 4:
        return d.text(20)
    return d.pick(WORDS)


def case_from(data: bytes) -> tuple[str, bytes]:
    """(command kind, payload): raw bytes, a JSON object of command fields, or deep nesting."""
    d = fuzz.Decoder(data)
    kind = d.pick(KINDS)
    tag = d.byte() % 4
    if tag == 0:
        return kind, d.raw(300)
    if tag == 1:
        obj = {d.pick(FIELDS): _json_value(d) for _ in range(d.int(0, 5))}
        return kind, json.dumps(obj).encode()
    if tag == 2:
        return kind, b"[" * d.int(0, 6000)
    return kind, b'{"action":' + b"{" * d.int(0, 3000)


def _one(kind: str, payload: bytes) -> None:
    try:
        cls, fields = parse_command(kind, payload, allowed=ALLOWED, max_bytes=4096)
    except CommandRejected as err:
        assert err.code in {"mqtt_bad_command", "mqtt_command_refused"}
        assert str(err)
        return
    # Accepted: the fields really build the command.
    cls.model_validate({**fields, "t_ns": 0, "source": "mqtt", "event_id": "mqtt#0"})


@fuzz.target("mqtt_commands")
@fuzz.ci_settings(per_example=fuzz.INPUTS)
@given(fuzz.inputs(320))
def test_fuzz_mqtt_commands(cases: list[bytes]) -> None:
    for data in fuzz.each(cases):
        _one(*case_from(data))


@pytest.mark.fuzz
@fuzz.nightly_settings(per_example=fuzz.INPUTS)
@given(fuzz.inputs(320))
def test_fuzz_mqtt_commands_nightly(cases: list[bytes]) -> None:
    for data in cases:
        _one(*case_from(data))


def test_the_decoder_builds_accepted_commands() -> None:
    kind, payload = case_from(bytes([KINDS.index("session_control"), 1, 1, 0, 5, 0]))
    assert (kind, json.loads(payload)) == ("session_control", {"action": "pause"})
    parse_command(kind, payload, allowed=ALLOWED, max_bytes=4096)
