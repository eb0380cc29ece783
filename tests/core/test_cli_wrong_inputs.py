"""Every subcommand on wrong inputs (issue 12): exit 2, one line on stderr, no traceback.

Run in-process through ``emobot.cli.main`` (an exception escaping it fails the test, which is what
a traceback would be); one subprocess test checks the same from the outside.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import pytest

from emobot.cli import build_parser, main

ROOT = Path(__file__).parents[2]
SAMPLE = str(ROOT / "recordings" / "sample.jsonl")


@pytest.fixture(scope="module")
def junk(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    d = tmp_path_factory.mktemp("junk")
    (d / "dir").mkdir()
    (d / "text.txt").write_text("hello\n")
    (d / "binary.bin").write_bytes(bytes(range(256)) * 4)
    (d / "empty.jsonl").write_bytes(b"")
    (d / "not_toml.toml").write_text("this is = = not toml\n")
    (d / "bad.csv").write_text("a,b\n1,2\n")
    (d / "grid.json").write_text("{not json")
    return {k: str(d / k) for k in ("dir", "text.txt", "binary.bin", "empty.jsonl", "not_toml.toml",
                                     "bad.csv", "grid.json")} | {"root": str(d)}


def cases(j: dict[str, str]) -> list[tuple[str, list[str]]]:
    """(subcommand path, argv) pairs: each one user mistake."""
    return [
        ("", ["--log-level", "error", "no-such-command"]),
        ("", ["--log-format", "xml", "version"]),
        ("version", ["version", "--bogus"]),
        ("run", ["run", "--config", j["binary.bin"]]),
        ("run", ["run", "--config", j["dir"]]),
        ("run", ["run", "--config", j["not_toml.toml"]]),
        ("run", ["run", "--config", str(ROOT / "nope.toml")]),
        ("run", ["run", "--config", "/dev/zero"]),
        ("run", ["run", "--policy", "onnx"]),
        ("run", ["run", "--policy", "nope"]),
        ("run", ["run", "--subjects", "0"]),
        ("run", ["run", "--subjects", "many"]),
        ("run", ["run", "--seed", "-3"]),
        ("run", ["run", "--out", j["text.txt"]]),
        ("doctor", ["doctor", "--config", j["binary.bin"]]),
        ("doctor", ["doctor", "--timeout", "-1"]),
        ("doctor", ["doctor", "--timeout", "nan"]),
        ("replay", ["replay", SAMPLE, "--speed", "-1"]),
        ("replay", ["replay", SAMPLE, "--speed", "inf"]),
        ("replay", ["replay", j["dir"]]),
        ("replay", ["replay", j["binary.bin"]]),
        ("replay", ["replay", j["empty.jsonl"]]),
        ("replay", ["replay", "/dev/zero"]),
        ("replay", ["replay", str(ROOT / "nope.jsonl")]),
        ("report", ["report", SAMPLE]),
        ("report", ["report", str(ROOT / "no-study")]),
        ("conclusions", ["conclusions", "-o", j["root"] + "/c"]),
        ("conclusions", ["conclusions", "-o", j["root"] + "/c", "--studies", j["dir"]]),
        ("dataset build", ["dataset", "build", j["dir"], "-o", j["root"] + "/o.csv"]),
        ("dataset build", ["dataset", "build", SAMPLE, "-o", "/nonexistent/o.csv"]),
        ("dataset stats", ["dataset", "stats", j["dir"]]),
        ("dataset stats", ["dataset", "stats", j["bad.csv"]]),
        ("dataset stats", ["dataset", "stats", j["binary.bin"]]),
        ("dataset export", ["dataset", "export", SAMPLE, "--d3rlpy", "/nonexistent/x.h5"]),
        ("dataset export", ["dataset", "export", SAMPLE, "--d3rlpy", j["dir"]]),
        ("study", ["study", j["dir"], "-o", j["root"] + "/s"]),
        ("study", ["study", SAMPLE, "-o", j["text.txt"]]),
        ("study", ["study", SAMPLE, "-o", j["root"] + "/s", "--steps", "0"]),
        ("study", ["study", SAMPLE, "-o", j["root"] + "/s", "--gamma", "1.5"]),
        ("study", ["study", SAMPLE, "-o", j["root"] + "/s", "--grid", j["grid.json"]]),
        ("study", ["study", SAMPLE, "-o", j["root"] + "/s", "--algos", "NOPE"]),
        (
            "policy export",
            ["policy", "export", j["dir"], "--algo", "DQN", "-o", "/nonexistent/p.onnx"],
        ),
        (
            "policy export",
            ["policy", "export", SAMPLE, "--algo", "DQN", "-o", j["root"] + "/p.onnx"],
        ),
        ("checkers perft", ["checkers", "perft", "--depth", "-1"]),
        ("checkers perft", ["checkers", "perft", "--depth", "2", "--fen", "B:W99:B1"]),
        ("checkers perft", ["checkers", "perft", "--depth", "x"]),
        ("board markers", ["board", "markers", "-o", "/nonexistent/m.png"]),
        ("board markers", ["board", "markers", "-o", j["root"] + "/m.png", "--dpi", "0"]),
        ("board read", ["board", "read", j["text.txt"]]),
        ("board read", ["board", "read", j["dir"]]),
        ("board calibrate", ["board", "calibrate", j["binary.bin"]]),
        ("face classify", ["face", "classify", j["dir"], "--model", j["text.txt"]]),
        ("face classify", ["face", "classify", j["text.txt"], "--margin", "nan"]),
        ("models fetch", ["models", "fetch", "--from", str(ROOT / "nope.whl"), "--dir", j["root"]]),
        ("models fetch", ["models", "fetch", "--from", j["text.txt"], "--dir", j["root"]]),
        ("models path", ["models", "path", "--dir", j["text.txt"]]),
        ("e4 decode", ["e4", "decode", j["dir"]]),
        ("e4 decode", ["e4", "decode", str(ROOT / "nope.capture.jsonl")]),
        ("recording export", ["recording", "export", j["dir"], "--xdf", j["root"] + "/o.xdf"]),
        ("recording export", ["recording", "export", SAMPLE, "--xdf", "/nonexistent/o.xdf"]),
    ]


def _subcommands(parser: argparse.ArgumentParser, prefix: str = "") -> set[str]:
    out = set()
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                path = f"{prefix} {name}".strip()
                nested = _subcommands(sub, path)
                out |= nested or {path}
    return out


def test_the_table_covers_every_subcommand(junk: dict[str, str]) -> None:
    covered = {path for path, _ in cases(junk)}
    missing = _subcommands(build_parser()) - covered
    assert not missing, f"subcommands without a wrong-input case: {sorted(missing)}"


N_CASES = 60


@pytest.mark.parametrize("index", range(N_CASES))
def test_wrong_input_exits_2_with_one_line(index: int, junk: dict[str, str], capsys,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    table = cases(junk)
    assert len(table) == N_CASES, "keep N_CASES in step with the table"
    _, argv = table[index]
    monkeypatch.chdir(junk["root"])  # no config.toml here: nothing real is started
    monkeypatch.setenv("EMOBOT_CONFIG", str(ROOT / "config.toml"))
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's own exit
        code = exc.code
    err = capsys.readouterr().err
    errors = [ln for ln in err.splitlines() if "error:" in ln]  # progress lines may precede it
    assert code == 2, (argv, code, err)
    assert len(errors) == 1 and errors[0].startswith("emobot"), (argv, err)
    assert "Traceback" not in err, (argv, err)


def test_from_outside_a_traceback_never_reaches_the_user(junk: dict[str, str]) -> None:
    proc = subprocess.run([sys.executable, "-m", "emobot.cli", "report", SAMPLE],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().count("\n") == 0 and "not a study directory" in proc.stderr
