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


def _sample_lines():
    from pathlib import Path

    return (Path(__file__).parents[2] / "recordings" / "sample.jsonl").read_text().splitlines()


def test_replay_check_counts_bad_lines_as_not_identical(tmp_path):
    lines = _sample_lines()
    torn = tmp_path / "torn.jsonl"
    torn.write_text("\n".join(lines[:100]) + "\n" + lines[100][:40])
    proc = emobot("--log-level", "error", "replay", str(torn), "--check")
    assert proc.returncode == 1, proc.stderr
    assert f"{torn}:101: torn last line" in proc.stderr and "not identical" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_replay_of_a_sample_from_the_far_future_does_not_hang(tmp_path):
    import json

    lines = _sample_lines()
    bad = {"kind": "eda_samples", "t_ns": 10**18, "source": "drivers.sim", "event_id": "x#1",
           "cause_id": None, "t0_ns": 10**18, "rate_hz": 4.0, "values_us": [1.0]}
    f = tmp_path / "future.jsonl"
    f.write_text("\n".join([*lines[:10], json.dumps(bad), *lines[10:]]) + "\n")
    proc = emobot("--log-level", "error", "replay", str(f), "--check")
    assert proc.returncode == 1, proc.stderr
    assert f"{f}:11: eda_samples t_ns=1000000000000000000 is outside the session" in proc.stderr


def test_replay_is_quiet_by_default_like_run_and_verbose_gives_info(tmp_path):
    """Warnings and errors only by default; ``-v`` (or ``--log-level info``) shows the info logs."""
    short = tmp_path / "short.jsonl"
    short.write_text("\n".join(_sample_lines()[:300]) + "\n")  # S02's first decisions
    quiet = emobot("--log-format", "json", "replay", str(short))
    assert quiet.returncode == 0, quiet.stderr
    assert quiet.stderr == "" and "decisions re-derived" in quiet.stdout
    for loud in (emobot("--log-format", "json", "replay", "-v", str(short)),
                 emobot("--log-format", "json", "--log-level", "info", "replay", str(short))):
        assert loud.returncode == 0, loud.stderr
        assert '"event": "runtime.started"' in loud.stderr and '"level": "info"' in loud.stderr
