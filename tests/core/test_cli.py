"""The CLI: version, run with an empty configuration, user mistakes exit 2 without a traceback."""

import subprocess
import sys


def emobot(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "emobot.cli", *args], capture_output=True,
                          text=True, timeout=120, cwd=cwd)


def test_version():
    proc = emobot("version")
    assert proc.returncode == 0 and proc.stdout.startswith("emobot ")


def test_no_command_prints_help_and_exits_2():
    proc = emobot()
    assert proc.returncode == 2 and "usage" in proc.stdout


def test_run_with_an_empty_set_of_components_exits_cleanly(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text(f"[recording]\ndir = '{tmp_path / 'rec'}'\n")
    proc = emobot("run", "--config", str(cfg))
    assert proc.returncode == 0, proc.stderr


def test_missing_config_is_a_clear_error(tmp_path):
    proc = emobot("run", "--config", str(tmp_path / "nope.toml"))
    assert proc.returncode == 2
    assert "config file not found" in proc.stderr and "Traceback" not in proc.stderr


def test_replay_of_a_missing_file_is_a_clear_error(tmp_path):
    proc = emobot("replay", str(tmp_path / "nope.jsonl"))
    assert proc.returncode == 2 and "no such recording" in proc.stderr
