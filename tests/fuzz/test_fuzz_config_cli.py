"""Fuzz: the config loader and the command line (issue 12).

Config: any TOML text (and any environment override) gives a ``LoadedConfig`` whose plugin sections
validate, or a ``ConfigError``/``PluginError`` — never another exception. CLI: any argv either
parses or makes argparse exit 2 with one line; a smaller share runs through ``main`` in full
(every command refusing junk paths with exit 2, never a traceback).
"""

from __future__ import annotations

import contextlib
import functools
import io
import math
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given
from hypothesis import strategies as st

from emobot import config as cfgmod
from emobot.cli import build_parser, main
from emobot.errors import UserInputError
from emobot.plugin import load as load_plugin
from emobot.plugin import validate_config
from emobot.testing import fuzz

ROOT = Path(__file__).parents[2]
CONFIG_LINES = (ROOT / "config.toml").read_text().splitlines()

_toml_values = st.one_of(
    st.sampled_from(["true", "false", '"no"', "1", "0", "-1", "inf", "nan", "-inf", "1e9", "1e308",
                     "99999999999999999999", "[]", "[99, -1]", "[1, 2]", '"nope"', '""', "{}",
                     '"arm"', "2.5", "[[1]]", '{a = 1}']),
    st.integers().map(str), st.floats(allow_nan=False, allow_infinity=False).map(repr),
)
_keys = st.sampled_from(["enabled", "subjects", "skill_levels", "bvp_hz", "think_median_s",
                         "arm_fps_active", "start_level", "games_per_session", "session_budget_s",
                         "camera", "policy", "model", "window_s", "king_weight", "max_plies",
                         "mode", "seed", "plugin", "dir", "shutdown_timeout_s", "x"])


def _sections(lines: list[str]) -> list[list[str]]:
    """config.toml cut at its table headers: the preamble, then one chunk per table."""
    chunks: list[list[str]] = [[]]
    for line in lines:
        if line.startswith("["):
            chunks.append([])
        chunks[-1].append(line)
    return [c for c in chunks if c]


SECTIONS = _sections(CONFIG_LINES)


def _mutate(lines: list[str], line: int, key: str, value: str, how: int) -> str:
    lines = list(lines)
    i = line % len(lines)
    if how == 0:
        lines[i] = f"{key} = {value}"
    elif how == 1:
        lines.insert(i, f"{key} = {value}")
    elif how == 2:
        del lines[i]
    else:
        lines[i] = lines[i][: len(lines[i]) // 2]
    return "\n".join(lines) + "\n"


def _mutated_config(line: int, key: str, value: str, how: int) -> str:
    return _mutate(CONFIG_LINES, line, key, value, how)


def _mutated_section(section: int, line: int, key: str, value: str, how: int) -> str:
    """One table of config.toml, mutated: the loader and that table's plugin model see the
    same hostile values as in a whole file, at a fraction of the parse (issue 12's budget)."""
    return _mutate(SECTIONS[section % len(SECTIONS)], line, key, value, how)


_hows = st.integers(0, 3)
_texts = st.one_of(
    st.builds(_mutated_section, st.integers(0, 99), st.integers(0, 99), _keys, _toml_values, _hows),
    st.builds(_mutated_section, st.integers(0, 99), st.integers(0, 99), _keys,
              st.integers(1, 3000).map(lambda n: "[" * n), st.just(0)),
    st.text(max_size=80),
)
#: whole files: every table at once, cross-references between tables (a camera named by an
#: interpreter) and the full plugin set (~9 ms a case here, hence the smaller share)
_whole_texts = st.one_of(
    st.builds(_mutated_config, st.integers(0, 10**4), _keys, _toml_values, _hows),
    st.builds(_mutated_config, st.integers(0, 10**4), _keys,
              st.integers(1, 3000).map(lambda n: "[" * n), st.just(0)),
)
ENV_NAMES = ["EMOBOT__DRIVERS__SIM__SUBJECTS", "EMOBOT__SESSION__START_LEVEL",
             "EMOBOT__SESSION__ENABLED", "EMOBOT__SEED", "EMOBOT__CLOCK", "EMOBOT__",
             "EMOBOT__DRIVERS__SIM__DEFAULTS__THINK_MEDIAN_S", "EMOBOT__X__Y__Z"]
_envs = st.dictionaries(st.sampled_from(ENV_NAMES), _toml_values | st.text(max_size=6), max_size=2)

# The same shapes decoded from one byte string per case (``fuzz.Decoder``): hypothesis draws
# nested strategies at ~10 ms a case here, a byte string at a few microseconds.
VALUES = ["true", "false", '"no"', "1", "0", "-1", "inf", "nan", "-inf", "1e9", "1e308",
          "99999999999999999999", "[]", "[99, -1]", "[1, 2]", '"nope"', '""', "{}", '"arm"', "2.5",
          "[[1]]", "{a = 1}"]
KEYS = ["enabled", "subjects", "skill_levels", "bvp_hz", "think_median_s", "arm_fps_active",
        "start_level", "games_per_session", "session_budget_s", "camera", "policy", "model",
        "window_s", "king_weight", "max_plies", "mode", "seed", "plugin", "dir",
        "shutdown_timeout_s", "x"]


def _toml_value(d: fuzz.Decoder) -> str:
    tag = d.byte() % 4
    if tag == 0:
        return str(d.int(-(2**70), 2**70))
    if tag == 1:
        x = d.float()
        return repr(x) if math.isfinite(x) else "1.5"
    return str(d.pick(VALUES))


def config_case_from(data: bytes) -> tuple[str, dict[str, str]]:
    """(TOML text, environment): a table of config.toml mutated, deep nesting, or any text."""
    d = fuzz.Decoder(data)
    tag = d.byte() % 5
    section, line, key = d.int(0, 99), d.int(0, 99), d.pick(KEYS)
    if tag <= 2:
        text = _mutated_section(section, line, key, _toml_value(d), d.int(0, 3))
    elif tag == 3:
        text = _mutated_section(section, line, key, "[" * d.int(1, 3000), 0)
    else:
        text = d.text(80)
    env = {d.pick(ENV_NAMES): (_toml_value(d) if d.byte() % 2 else d.text(6))
           for _ in range(d.int(0, 2))}
    return text, env


@functools.cache
def _plugin(group: str, name: str):
    return load_plugin(group, name)  # type: ignore[arg-type]


def _config(text: str, env: dict[str, str]) -> None:
    try:
        loaded = cfgmod.parse(text, file="c.toml", environ=env)
        for spec in loaded.components():
            try:
                cls = _plugin(spec.group, spec.plugin)
            except UserInputError:
                continue
            validate_config(cls, spec.raw, where=spec.where, file="c.toml", text=loaded.text,
                            sources=loaded.sources)
    except UserInputError as err:
        assert str(err)


#: one table per case (~0.5 ms): 95 % of the loader's 10,000 cases; whole files the other 5 %.
#: (Each case used to parse the whole file and scan the installed entry points for the policy
#: plugin: ~40 ms; ``emobot.plugin`` now scans them once per process.)
@fuzz.target("config_loader")
@fuzz.ci_settings(0.95, per_example=fuzz.INPUTS, suppress_health_check=[HealthCheck.too_slow])
@given(fuzz.inputs(160))
def test_fuzz_config_loader(cases: list[bytes]) -> None:
    for data in fuzz.each(cases):
        _config(*config_case_from(data))


def test_the_config_decoder_reaches_the_models() -> None:
    """Decoded cases are real tables with real keys, so the plugin models see them."""
    text, env = config_case_from(bytes([0, 9, 1, KEYS.index("x"), 2, 3, 0, 0]))
    assert text.startswith("[session]\nx = 1\n") and env == {}
    assert cfgmod.parse(text, file="c.toml", environ=env).components()[0].plugin == "session"


@fuzz.target("config_loader")
@fuzz.ci_settings(0.05, suppress_health_check=[HealthCheck.too_slow])
@given(fuzz.batch(st.tuples(_whole_texts, _envs)))
def test_fuzz_config_loader_whole_files(cases: list[tuple[str, dict[str, str]]]) -> None:
    for text, env in fuzz.each(cases):
        _config(text, env)


# ------------------------------------------------------------------ command line

_WORDS = ["run", "doctor", "replay", "report", "dataset", "build", "stats", "export", "study",
          "policy", "checkers", "perft", "board", "markers", "read", "calibrate", "face",
          "classify", "models", "path", "version", "e4", "decode", "recording", "--config", "-c",
          "--speed", "--check", "--depth", "--fen", "-o", "--output", "--subjects", "--seed",
          "--policy", "--policy-model", "--timeout", "--steps", "--gamma", "--folds", "--algo",
          "--d3rlpy", "--xdf", "--json", "--dpi", "--margin", "--min-face", "--log-level",
          "--log-format", "--turn", "--dir", "-1", "0", "1", "x", "nan", "inf", "1e999", "-",
          "", "/nonexistent/x", "/dev/null", "B:W99:B1", "onnx", "DQN"]
_argvs = st.lists(st.sampled_from(_WORDS) | st.text(max_size=6), max_size=6)


def argv_from(data: bytes) -> list[str]:
    """Up to six words of the CLI's vocabulary or any short text."""
    d = fuzz.Decoder(data)
    return [d.pick(_WORDS) if d.byte() % 3 else d.text(6) for _ in range(d.int(0, 6))]


@functools.cache
def _parser():
    return build_parser()


def _parse(argv: list[str]) -> None:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            _parser().parse_args(argv)
        except SystemExit as exc:
            assert exc.code in (0, 2), (argv, exc.code)
    assert "Traceback" not in err.getvalue()


@fuzz.target("cli_args")
@fuzz.ci_settings(0.97, per_example=fuzz.INPUTS)
@given(fuzz.inputs(60))
def test_fuzz_cli_arguments(cases: list[bytes]) -> None:
    for data in fuzz.each(cases):
        _parse(argv_from(data))


@pytest.fixture
def no_real_work(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """No config here and none in the environment: run/doctor stop at loading it; no path in
    the vocabulary is a real input, so no command gets to do real work."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("EMOBOT_CONFIG", str(tmp_path / "absent.toml"))


_full_argvs = st.tuples(
    st.sampled_from([["run"], ["doctor"], ["replay"], ["report"], ["dataset", "stats"],
                     ["dataset", "build"], ["study"], ["policy", "export"], ["checkers", "perft"],
                     ["board", "read"], ["face", "classify"], ["e4", "decode"],
                     ["recording", "export"], ["models", "path"], ["version"]]),
    st.lists(st.sampled_from([w for w in _WORDS if w not in ("perft", "fetch")])
             | st.text(max_size=4), max_size=4),
).map(lambda t: ["--log-level", "critical", *t[0], *t[1]])


def _main(argv: list[str]) -> None:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = main(argv)
        except SystemExit as exc:
            code = exc.code
    assert code in (0, 1, 2), (argv, code, err.getvalue())
    assert "Traceback" not in err.getvalue()


#: a full main() costs ~80 ms here (parser build + the command): 3 % of the CLI target's cases
@fuzz.target("cli_args")
@fuzz.ci_settings(0.03, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(fuzz.batch(_full_argvs))
def test_fuzz_cli_main(no_real_work: None, cases: list[list[str]]) -> None:
    for argv in fuzz.each(cases):
        if argv[2:4] == ["checkers", "perft"] and "--depth" in argv:
            i = argv.index("--depth")
            if i + 1 < len(argv) and argv[i + 1].isdigit() and int(argv[i + 1]) > 3:
                continue  # a deep perft is real work, not a wrong input
        _main(argv)


@pytest.mark.fuzz
@fuzz.nightly_settings()
@given(fuzz.batch(st.tuples(_texts | _whole_texts, _envs)))
def test_fuzz_config_loader_nightly(cases: list[tuple[str, dict[str, str]]]) -> None:
    for text, env in cases:
        _config(text, env)


@pytest.mark.fuzz
@fuzz.nightly_settings()
@given(fuzz.batch(_argvs))
def test_fuzz_cli_arguments_nightly(cases: list[list[str]]) -> None:
    for argv in cases:
        _parse(argv)
