"""The inbound-JSON policy: limits checked before parsing, one error type for any input."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from emobot.wirejson import WireFormatError, loads, loads_object, nesting_depth


def test_deep_nesting_is_refused_before_parsing() -> None:
    with pytest.raises(WireFormatError, match="nests 5000 deep"):
        loads("[" * 5000, what="rosbridge frame")


def test_brackets_inside_strings_do_not_count() -> None:
    assert nesting_depth(b'{"a": "[[[[[[[[[[\\"]]]]"}') == 1
    assert loads('{"a": "[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[["}', max_depth=2) == {
        "a": "[" * 40
    }


def test_size_limit() -> None:
    with pytest.raises(WireFormatError, match="exceeds the limit of 10"):
        loads(b'"' + b"x" * 20 + b'"', max_bytes=10)


@pytest.mark.parametrize("text", ["NaN", "[Infinity]", '{"h": -Infinity}', "1e999"])
def test_non_finite_numbers_refused_by_default(text: str) -> None:
    with pytest.raises(WireFormatError):
        loads(text)


def test_non_finite_allowed_when_asked() -> None:
    value = loads('{"effort": [NaN, 1.5]}', allow_nonfinite=True)
    assert value["effort"][1] == 1.5


@pytest.mark.parametrize("data", [b"\xff\xfe", b'{"a": ', b"", "9" * 5000, b"[1,]"])
def test_malformed_input_is_one_error_type(data: str | bytes) -> None:
    with pytest.raises(WireFormatError):
        loads(data)


def test_loads_object_requires_an_object() -> None:
    with pytest.raises(WireFormatError, match="must be a JSON object, not list"):
        loads_object("[1]", what="MQTT command")


@settings(max_examples=2000, deadline=None)
@given(st.one_of(st.binary(max_size=300), st.text(max_size=300)))
def test_any_input_raises_only_wire_format_error(data: str | bytes) -> None:
    try:
        loads(data)
    except WireFormatError:
        pass
