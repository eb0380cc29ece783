"""The README cannot drift: its set-up commands and its offline-RL loop, run in a fresh checkout.

The fresh checkout holds exactly the files a clone would (``git ls-files``: tracked and new,
unignored files; no ``.venv``, no recordings). The README's main-job command runs there verbatim,
installing into a new ``.venv``; to stay offline and fast, pip finds the dependencies in this
test's own environment (``PYTHONPATH``, ``--no-deps``, no build isolation, no index). The run
is reduced through the documented environment overrides (3 subjects, 1 short game each), the
study through extra options (one grid point, 60 steps). The loop then runs twice, as the README
promises it can: the second time the study must find every run done.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"

#: the reduction of the simulated study (DESIGN: any key can be overridden from the environment)
SMALL_RUN = {
    "EMOBOT__DRIVERS__SIM__SUBJECTS": "3",  # 3 folds need 3 subjects
    "EMOBOT__SESSION__GAMES_PER_SESSION": "1",
    "EMOBOT__GAME__MAX_PLIES": "8",
}
SMALL_STUDY = ["--steps", "60", "--eval-every", "30"]  # + --grid with one point


def sections(text: str) -> dict[str, str]:
    """``## heading`` → the text under it."""
    parts = re.split(r"^## (.+)$", text, flags=re.M)
    return {parts[i].strip(): parts[i + 1] for i in range(1, len(parts) - 1, 2)}


def sh_blocks(text: str) -> list[list[str]]:
    """The ```sh blocks of ``text``: their command lines, comments and blank lines removed."""
    blocks = re.findall(r"^```sh\n(.*?)^```", text, flags=re.M | re.S)
    out = []
    for b in blocks:
        lines = [re.sub(r"\s+#.*$", "", ln).strip() for ln in b.splitlines()]
        out.append([ln for ln in lines if ln and not ln.startswith("#")])
    return out


def readme_commands() -> tuple[str, str, list[str]]:
    """(main-job command, test command, the loop's commands) as the README states them."""
    sec = sections(README.read_text(encoding="utf-8"))
    setup = sh_blocks(sec["The two commands"])
    (loop,) = sh_blocks(sec["The offline-RL loop"])
    return setup[0][0], setup[1][0], loop


def test_readme_has_exactly_two_setup_commands() -> None:
    sec = sections(README.read_text(encoding="utf-8"))
    blocks = sh_blocks(sec["The two commands"])
    # the two set-up commands, then (optionally) the torch choice, which is not a set-up step
    assert [len(b) for b in blocks[:2]] == [1, 1]
    main, tests, loop = readme_commands()
    assert main.endswith("&& .venv/bin/emobot run")
    assert "pip install" in main and "-e ." in main
    # CI runs exactly the README's test command
    assert tests in (ROOT / ".ci" / "run").read_text()
    assert loop[0] == "emobot run" and loop[-1].startswith("emobot run ")
    # the README's loop commands name the directory the main job writes
    assert "recordings/sim-random-seed7/" in sec["The two commands"]


def _run(cmd: str, cwd: Path, env: dict[str, str], timeout: float = 900) -> str:
    proc = subprocess.run(cmd, shell=True, cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout)
    assert proc.returncode == 0, (
        f"{cmd}\nexit {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    )
    return proc.stdout + proc.stderr


def _checkout(dest: Path) -> None:
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT,
                           capture_output=True, check=True).stdout.split(b"\0")
    for f in filter(None, files):
        src = ROOT / os.fsdecode(f)
        if src.is_file():
            (dest / os.fsdecode(f)).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / os.fsdecode(f))


@pytest.mark.slow
@pytest.mark.readme
@pytest.mark.timeout(1800)
def test_readme_main_job_and_loop_in_a_fresh_checkout(tmp_path: Path) -> None:
    main, _tests, loop = readme_commands()
    repo = tmp_path / "emobot"
    repo.mkdir()
    _checkout(repo)

    # `python3` = this interpreter's base Python; the new venv sees this environment's packages
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "python3").symlink_to(getattr(sys, "_base_executable", sys.executable))
    env = {
        **{k: v for k, v in os.environ.items()
           if not k.startswith(("EMOBOT", "VIRTUAL_ENV", "PYTHON"))},
        # ahead of the new venv's own packages: the venv's bundled setuptools is too old for the
        # SPDX license string (a real install builds in isolation with setuptools>=77)
        "PYTHONPATH": sysconfig.get_path("purelib"),
        "PATH": f"{bin_dir}{os.pathsep}{os.environ.get('PATH', '')}",
        "PIP_NO_INDEX": "1", "PIP_NO_DEPS": "1", "PIP_NO_BUILD_ISOLATION": "0",
        "PIP_DISABLE_PIP_VERSION_CHECK": "1",
        **SMALL_RUN,
    }
    out = _run(main, repo, env)
    data = repo / "recordings" / "sim-random-seed7"
    assert (data / "transitions.csv").is_file()
    assert len(list(data.glob("*.jsonl.gz"))) >= 3
    assert "recordings and transitions.csv in recordings/sim-random-seed7/" in out
    # the run was quiet: no info logs, no progress bar (stderr is not a terminal here)
    assert '"level": "info"' not in out and "[info" not in out

    grid = tmp_path / "grid.json"
    grid.write_text(json.dumps([{"lr": 1e-3, "batch_size": 8, "layers": 1, "units": 8,
                                 "activation": "relu"}]))
    # "activate" the venv: what `source .venv/bin/activate` does for the commands
    loop_env = {**env, "PATH": f"{repo / '.venv' / 'bin'}{os.pathsep}{env['PATH']}",
                "VIRTUAL_ENV": str(repo / ".venv")}
    for round_ in (1, 2):
        for cmd in loop:
            words = shlex.split(cmd)
            if words[:2] == ["emobot", "study"]:
                cmd += " " + shlex.join([*SMALL_STUDY, "--grid", str(grid)])
            text = _run(cmd, repo, loop_env)
            if words[:2] == ["emobot", "study"]:
                m = re.search(r"(\d+) runs \((\d+) already done, (\d+) run now\)", text)
                assert m, text
                runs, done, now = map(int, m.groups())
                assert runs == 6 * 3  # 6 algorithms x 1 grid point x 3 folds
                assert (done, now) == ((0, runs) if round_ == 1 else (runs, 0)), text
    report = repo / "study" / "report"
    for name in ("table2.md", "table3.tex", "visitation.pdf", "loss_curves.svg",
                 "v_hat_distribution.png"):
        assert (report / name).is_file(), name
    assert (data / "figures" / "reward_by_subject.pdf").is_file()
    assert (repo / "policy.onnx").is_file()
    learned = repo / "recordings" / "sim-onnx-policy-seed7"
    assert (learned / "transitions.csv").is_file()
    assert (data / "transitions.csv").is_file()  # the dataset the study used is still there
