"""Fuzz: inbound MQTT command payloads (issue 12). Only ``CommandRejected`` may come out."""

from __future__ import annotations

import json

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.mqtt.protocol import COMMANDS, CommandRejected, parse_command
from emobot.testing import fuzz

ALLOWED = frozenset(COMMANDS)
KINDS = st.sampled_from([*COMMANDS, "arm_move", "x"])

_json_values = st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20)
_fields = st.sampled_from(["action", "subject", "reason", "scope", "kind", "t_ns", "source", "x"])
_objects = st.dictionaries(_fields, _json_values | st.sampled_from(
    ["pause", "resume", "set_subject", "session", "P01", "abort", "session_control"]), max_size=5)
_payloads = st.one_of(
    st.binary(max_size=300),
    _objects.map(lambda d: json.dumps(d).encode()),
    st.integers(0, 6000).map(lambda n: b"[" * n),
    st.integers(0, 3000).map(lambda n: b'{"action":' + b"{" * n),
)


def _one(kind: str, payload: bytes) -> None:
    try:
        cls, fields = parse_command(kind, payload, allowed=ALLOWED, max_bytes=4096)
    except CommandRejected as err:
        assert err.code in {"mqtt_bad_command", "mqtt_command_refused"}
        assert str(err)
        return
    # Accepted: the fields really build the command.
    cls.model_validate({**fields, "t_ns": 0, "source": "mqtt", "event_id": "mqtt#0"})


_cases = fuzz.batch(st.tuples(KINDS, _payloads))


@fuzz.target("mqtt_commands")
@fuzz.ci_settings()
@given(_cases)
def test_fuzz_mqtt_commands(cases: list[tuple[str, bytes]]) -> None:
    for kind, payload in fuzz.each(cases):
        _one(kind, payload)


@pytest.mark.fuzz
@fuzz.nightly_settings()
@given(_cases)
def test_fuzz_mqtt_commands_nightly(cases: list[tuple[str, bytes]]) -> None:
    for kind, payload in cases:
        _one(kind, payload)
