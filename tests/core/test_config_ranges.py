"""Configuration ranges (issue 12): every number in every config model is bounded, and the values
the issue found accepted are refused with a message naming the key (or the variable)."""

from __future__ import annotations

import types
import typing
from importlib.metadata import entry_points
from pathlib import Path

import annotated_types as at
import pytest
from pydantic import BaseModel

from emobot.config import Settings, load, parse
from emobot.errors import ConfigError, PluginError
from emobot.plugin import load as load_plugin
from emobot.runtime import prepare

ROOT = Path(__file__).parents[2]
CONFIG = ROOT / "config.toml"


def _numeric_leaves(ann, metadata, where):
    """(where, has_lower, has_upper) for every int/float a field annotation can hold."""
    origin = typing.get_origin(ann)
    if origin is typing.Annotated:
        base, *extra = typing.get_args(ann)
        more = [m for e in extra for m in (getattr(e, "metadata", None) or [e])]
        yield from _numeric_leaves(base, [*metadata, *more], where)
    elif origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(ann):
            yield from _numeric_leaves(arg, metadata, where)
    elif origin in (tuple, list):
        for i, arg in enumerate(a for a in typing.get_args(ann) if a is not Ellipsis):
            yield from _numeric_leaves(arg, [], f"{where}[{i}]")
    elif ann in (int, float):
        yield (where, any(isinstance(m, at.Ge | at.Gt) for m in metadata),
               any(isinstance(m, at.Le | at.Lt) for m in metadata))
    elif isinstance(ann, type) and issubclass(ann, BaseModel):
        yield from _model_leaves(ann, where)


def _model_leaves(model, where):
    for name, f in model.model_fields.items():
        yield from _numeric_leaves(f.annotation, list(f.metadata), f"{where}.{name}")


def _all_config_models():
    yield "settings", Settings
    for group in ("emobot.drivers", "emobot.handlers", "emobot.policies"):
        for ep in entry_points(group=group):
            yield f"{group}:{ep.name}", load_plugin(group, ep.name).Config


#: bounded by the model's own validator instead (with a message of its own, tested beside it)
CHECKED_BY_A_VALIDATOR = {
    "emobot.drivers:baxter.board.orientation_xyzw",  # a unit quaternion
    "emobot.handlers:board_state.calibration",  # BGR colours in 0..255
    "emobot.handlers:facial_emotion.confusion",  # rows of probabilities summing to 1
    "emobot.drivers:e4_ble.battery_curve",  # descending (counts, fraction in 0..1) pairs
    "emobot.handlers:session.belief.confusion",  # rows are distributions (AffectModel checks)
}


def _exempt(where: str) -> bool:
    return any(where == e or where.startswith((e + ".", e + "["))
               for e in CHECKED_BY_A_VALIDATOR)


def test_every_number_in_every_config_model_has_a_lower_and_an_upper_bound() -> None:
    unbounded = [f"{where} (lower={lo}, upper={hi})"
                 for name, model in _all_config_models()
                 for where, lo, hi in _model_leaves(model, name)
                 if not (lo and hi) and not _exempt(where)]
    assert not unbounded, "\n".join(unbounded)


# The values issue 12 found accepted, each set through the environment on the default config.
ISSUE_VALUES = [
    ("DRIVERS__SIM__BVP_HZ", "1e9"),
    ("DRIVERS__SIM__DEFAULTS__THINK_MEDIAN_S", "inf"),
    ("DRIVERS__SIM__ARM_FPS_ACTIVE", "inf"),
    ("DRIVERS__SIM__SKILL_LEVELS", "[99, -1]"),
    ("DRIVERS__SIM__SKILL_LEVELS", "[]"),
    ("SESSION__START_LEVEL", "99"),
    ("SESSION__GAMES_PER_SESSION", "99999999999999999999"),
    ("SESSION__SESSION_BUDGET_S", "true"),
    ("SESSION__ENABLED", '"no"'),
    ("DRIVERS__SIM__ENABLED", "1"),
    ("INTERPRETERS__EDA_ARousal__WINDOW_S".upper(), "nan"),
    ("GAME__KING_WEIGHT", "-inf"),
    ("RUNTIME__SHUTDOWN_TIMEOUT_S", "1e308"),
    ("SEED", "true"),
    ("INTERPRETERS__BOARD_STATE__CAMERA", '"nope"'),
]


@pytest.mark.parametrize(("var", "value"), ISSUE_VALUES)
def test_wrong_values_are_refused_naming_the_variable(var: str, value: str) -> None:
    name = f"EMOBOT__{var}"
    with pytest.raises((ConfigError, PluginError)) as info:
        prepare(load(CONFIG, environ={name: value}))
    message = str(info.value)
    assert f"environment {name}" in message, message
    assert "config.toml:" not in message.splitlines()[0]
    assert var.lower().replace("__", ".") in message


def test_enabled_false_still_switches_a_component_off() -> None:
    specs = load(CONFIG, environ={"EMOBOT__SESSION__ENABLED": "false"}).components()
    assert "session" not in {s.name for s in specs}


def test_bom_is_accepted_and_non_utf8_names_the_file_and_line(tmp_path: Path) -> None:
    bom = tmp_path / "bom.toml"
    bom.write_bytes(b"\xef\xbb\xbfseed = 3\n")
    assert load(bom).settings.seed == 3
    latin = tmp_path / "latin.toml"
    latin.write_bytes(b"seed = 3\n# caf\xe9\n")
    with pytest.raises(ConfigError, match=rf"{latin}:2: config file is not UTF-8"):
        load(latin)
    with pytest.raises(ConfigError, match="is a directory"):
        load(tmp_path)
    with pytest.raises(ConfigError, match="larger than"):
        load("/dev/zero")


def test_file_errors_still_name_the_line() -> None:
    text = CONFIG.read_text().replace("subjects = 5", "subjects = 5000")
    with pytest.raises(PluginError, match=r"^c\.toml:\d+: drivers\.sim\.subjects: "):
        prepare(parse(text, file="c.toml", environ={}))


def test_deeply_nested_toml_is_a_config_error_not_a_recursion_error() -> None:
    # found by bench/bench_faults.py
    with pytest.raises(ConfigError, match="nested too deeply"):
        parse("a = " + "[" * 3000, file="c.toml", environ={})
