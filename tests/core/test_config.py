"""Config: defaults, env overrides, and errors that name file, line and key path."""

import subprocess
import sys
from pathlib import Path

import pytest

from emobot.config import apply_env_overrides, load, parse
from emobot.errors import ConfigError, PluginError
from emobot.runtime import prepare

REPO = Path(__file__).resolve().parents[2]


def test_default_config_file_is_valid():
    cfg = load(REPO / "config.toml", environ={})
    assert cfg.settings.clock.mode in ("virtual", "real")
    prepare(cfg)  # every configured plugin loads and validates


def test_lab_config_file_is_valid():
    cfg = load(REPO / "config.lab.toml", environ={})
    assert cfg.settings.clock.mode == "real"
    names = {p.spec.name for p in prepare(cfg)}
    assert {
        "e4",
        "baxter",
        "head_camera",
        "arm_camera",
        "mqtt",
        "session",
        "policy",
        "game",
    } <= names


def test_env_overrides_parse_toml_values():
    raw = apply_env_overrides({"clock": {"mode": "virtual"}},
                              {"EMOBOT__CLOCK__MODE": "real", "EMOBOT__DRIVERS__SIM__SUBJECTS": "3",
                               "EMOBOT__SEED": "11", "OTHER": "x"})
    assert raw["clock"]["mode"] == "real"
    assert raw["drivers"]["sim"]["subjects"] == 3
    assert raw["seed"] == 11


def test_env_override_applies_when_loading(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("seed = 1\n[clock]\nmode = 'virtual'\n")
    assert load(f, environ={"EMOBOT__SEED": "42"}).settings.seed == 42


def test_bad_value_names_file_line_and_key(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("seed = 1\n\n[clock]\nmode = 'sometimes'\n")
    with pytest.raises(ConfigError) as err:
        load(f, environ={})
    msg = str(err.value)
    assert f"{f}:4" in msg and "clock.mode" in msg and "sometimes" in msg


def test_unknown_key_is_refused(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[recording]\ndirr = 'x'\n")
    with pytest.raises(ConfigError, match=r"recording\.dirr: unknown key"):
        load(f, environ={})


def test_toml_syntax_error_names_the_file(tmp_path):
    f = tmp_path / "broken.toml"
    f.write_text("[clock\nmode = 1\n")
    with pytest.raises(ConfigError, match=r"broken\.toml: invalid TOML"):
        load(f, environ={})


def test_missing_file():
    with pytest.raises(ConfigError, match="config file not found"):
        load("/nonexistent/emobot.toml", environ={})


def test_unknown_plugin_and_bad_plugin_config_are_reported_before_start(tmp_path):
    from emobot.plugin import PluginConfig, register, unregister

    class NeedsPort(PluginConfig):
        port: int

    class Fake:
        Config = NeedsPort

    register("emobot.drivers", "fake_port", Fake)
    try:
        text = ("[drivers.nope]\nx = 1\n\n[drivers.fake_port]\nport = 'abc'\n\n"
                "[drivers.off]\nenabled = false\n")
        cfg = parse(text, file="lab.toml", environ={})
        with pytest.raises(PluginError) as err:
            prepare(cfg)
        msg = str(err.value)
        assert "lab.toml:1: drivers.nope: no plugin named 'nope'" in msg
        assert "lab.toml:5: drivers.fake_port.port:" in msg
        assert "drivers.off" not in msg  # disabled sections are skipped entirely
    finally:
        unregister("emobot.drivers", "fake_port")


def test_cli_bad_config_exits_2_without_traceback(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[clock]\nmode = 3\n")
    proc = subprocess.run([sys.executable, "-m", "emobot.cli", "run", "--config", str(f)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "clock.mode" in proc.stderr and "Traceback" not in proc.stderr
