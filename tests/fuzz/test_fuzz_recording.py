"""Fuzz: the recording reader and the replay's header handling (issue 12).

Reader: only ``RecordingError`` from opening (an unusable header); reading never raises, every
bad line becomes a ``LineProblem``. Replay: ``plan(header)`` on any header the reader accepts
raises only user-input errors (it used to raise ``TypeError``/``AttributeError``).
"""

from __future__ import annotations

import atexit
import functools
import json
import os
import shutil
import tempfile
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from emobot.errors import RecordingError, UserInputError
from emobot.recording import read_recording
from emobot.testing import fuzz

ROOT = Path(__file__).parents[2]
LINES = (ROOT / "recordings" / "sample.jsonl").read_bytes().splitlines(keepends=True)
HEADER, EVENTS = LINES[0], LINES[1:]

_scalars = st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=8))


def _mutate_line(line: bytes, how: int, at: int, junk: bytes) -> bytes:
    at %= max(1, len(line))
    if how == 0:
        return line[:at]  # truncated (torn)
    if how == 1:
        return line[:at] + junk + line[at:]
    if how == 2:
        return line[:at] + line[at + len(junk):]
    try:
        obj = json.loads(line)
    except ValueError:
        return junk + b"\n"
    keys = sorted(obj)
    key = keys[at % len(keys)]
    obj[key] = json.loads(json.dumps([None, True, -1, 10**18, 1e308, "x", [], {}, [[[]]]][how % 9]))
    return json.dumps(obj).encode() + b"\n"


_event_lines = st.one_of(
    st.builds(_mutate_line, st.sampled_from(EVENTS), st.integers(0, 12), st.integers(0, 10**6),
              st.binary(max_size=12)),
    st.sampled_from(EVENTS),
    st.binary(max_size=80).map(lambda b: b + b"\n"),
    st.integers(0, 3000).map(lambda n: b"[" * n + b"\n"),
)


def _header(mutate: int, value: object) -> bytes:
    header = dict(_HEADER_OBJ)
    keys = sorted(header)
    if mutate >= 0:
        header[keys[mutate % len(keys)]] = value
    return json.dumps(header).encode() + b"\n"


_headers = st.one_of(
    st.builds(_header, st.integers(-3, 30), _scalars | st.lists(_scalars, max_size=3)
              | st.dictionaries(st.text(max_size=5), _scalars, max_size=3)),
    st.binary(max_size=60),
)
_files = st.tuples(_headers, st.lists(_event_lines, max_size=6))

# A memory file system where there is one: creating a file on this machine's /tmp costs ~2.5 ms
# (most of a case), on /dev/shm a few microseconds. The reader reads a real file either way.
_SHM = Path("/dev/shm")
_DIR = Path(tempfile.mkdtemp(prefix="emobot-fuzz-",
                             dir=_SHM if _SHM.is_dir() and os.access(_SHM, os.W_OK) else None))
atexit.register(shutil.rmtree, _DIR, True)
_HEADER_OBJ = json.loads(HEADER)


# The same shapes decoded from one byte string per case (``fuzz.Decoder``): hypothesis draws
# nested strategies at ~10 ms a case here, a byte string at a few microseconds.

def _scalar(d: fuzz.Decoder) -> object:
    tag = d.byte() % 5
    if tag == 0:
        return None
    if tag == 1:
        return bool(d.byte() & 1)
    if tag == 2:
        return d.int(-(2**64), 2**64)
    return d.float() if tag == 3 else d.text(8)


def _value(d: fuzz.Decoder, depth: int = 0) -> object:
    tag = d.byte() % (3 if depth < 2 else 1)
    if tag == 1:
        return d.list(3, _scalar)
    if tag == 2:
        return {d.text(5): _scalar(d) for _ in range(d.int(0, 3))}
    return _scalar(d)


def _event_line(d: fuzz.Decoder) -> bytes:
    tag = d.byte() % 4
    if tag == 0:
        return _mutate_line(d.pick(EVENTS), d.int(0, 12), d.int(0, 10**6), d.raw(12))
    if tag == 1:
        return d.pick(EVENTS)  # type: ignore[no-any-return]
    if tag == 2:
        return d.raw(80) + b"\n"
    return b"[" * d.int(0, 3000) + b"\n"


def file_from(data: bytes) -> tuple[bytes, list[bytes]]:
    """(header line, event lines).

    A mutated real header (or junk), then real, mutated or junk lines.
    """
    d = fuzz.Decoder(data)
    header = _header(d.int(-3, 30), _value(d)) if d.byte() % 4 else d.raw(60)
    return header, d.list(6, _event_line)


def config_from(data: bytes) -> dict:
    """The recorded configuration with up to four sections replaced by decoded values."""
    d = fuzz.Decoder(data)
    sections = ["recording", "session", "policy", "game", "interpreters", "runtime", "clock",
                "seed", "drivers", "mqtt", "console", "nope"]
    keys = ["enabled", "raw_frames", "policy", "start_level", "camera", "eda_arousal",
            "board_state", "mode", "dir", "x"]
    inner = ["enabled", "camera", "mode", "x"]

    def section_value() -> object:
        tag = d.byte() % 3
        if tag == 0:
            return _scalar(d)
        if tag == 1:
            return d.list(2, _scalar)
        return {d.pick(keys): (_scalar(d) if d.byte() % 2 else
                               {d.pick(inner): _scalar(d) for _ in range(d.int(0, 2))})
                for _ in range(d.int(0, 3))}

    changes = {d.pick(sections): section_value() for _ in range(d.int(0, 4))}
    return {**_HEADER_OBJ["config"], **changes}


def _read(header: bytes, lines: list[bytes]) -> None:
    path = _DIR / f"r{os.getpid()}.jsonl"
    path.write_bytes(header + b"".join(lines))
    try:
        rec = read_recording(path)
    except RecordingError as err:
        assert str(err).startswith(str(path))
        return
    events = rec.events()
    assert len(events) + len(rec.problems) <= len(lines) + 1
    for p in rec.problems:
        assert p.line >= 2 and p.message


@fuzz.target("recording_reader")
@fuzz.ci_settings(per_example=fuzz.INPUTS)
@given(fuzz.inputs(200))
def test_fuzz_recording_reader(cases: list[bytes]) -> None:
    for data in fuzz.each(cases):
        _read(*file_from(data))


def test_the_decoders_build_real_recordings() -> None:
    header, lines = file_from(bytes([1, 0, 0, 0, 2, 1, 0, 1, 1]))
    assert json.loads(header)["schema"] == "emobot.recording"
    assert lines == [EVENTS[0], EVENTS[1]]
    assert config_from(b"") == json.loads(HEADER)["config"]


# ------------------------------------------------------------------ replay: the header's config

_sections = st.sampled_from(["recording", "session", "policy", "game", "interpreters", "runtime",
                             "clock", "seed", "drivers", "mqtt", "console", "nope"])
_config_values = st.one_of(
    _scalars, st.lists(_scalars, max_size=2),
    st.dictionaries(st.sampled_from(["enabled", "raw_frames", "policy", "start_level", "camera",
                                     "eda_arousal", "board_state", "mode", "dir", "x"]),
                    _scalars | st.dictionaries(st.sampled_from(["enabled", "camera", "mode", "x"]),
                                               _scalars, max_size=2), max_size=3),
)


@pytest.fixture(scope="module")
def fast_plugin_load():
    """prepare() looks every plugin up among the installed entry points (~50 ms each here);
    the same names resolve to the same classes, so look each up once."""
    from emobot import runtime

    original = runtime.load
    runtime.load = functools.cache(original)
    yield
    runtime.load = original


def _plan(config: object) -> None:
    from emobot.cli.replay import plan

    try:
        plan({**_HEADER_OBJ, "config": config})
    except UserInputError as err:
        assert str(err)


_configs = st.dictionaries(_sections, _config_values, max_size=4).map(
    lambda d: {**json.loads(HEADER)["config"], **d})


#: plan() validates every plugin of the recorded configuration; with the installed entry points
#: scanned once per process (``emobot.plugin``) that is ~2 ms a case here (it was ~30 ms).
@fuzz.target("replay_header_config")
@fuzz.ci_settings(per_example=fuzz.INPUTS)
@given(fuzz.inputs(120))
def test_fuzz_replay_header_config(fast_plugin_load, cases: list[bytes]) -> None:
    for data in fuzz.each(cases):
        _plan(config_from(data))


@pytest.mark.fuzz
@fuzz.nightly_settings()
@given(fuzz.batch(_files))
def test_fuzz_recording_reader_nightly(cases: list[tuple[bytes, list[bytes]]]) -> None:
    for header, lines in cases:
        _read(header, lines)


@pytest.mark.fuzz
@fuzz.nightly_settings()
@given(fuzz.batch(_configs))
def test_fuzz_replay_header_config_nightly(fast_plugin_load, cases: list[dict]) -> None:
    for config in cases:
        _plan(config)
