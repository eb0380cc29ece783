"""`emobot study --seeds K` and `--executor ray` (issue 18, items 3 and 4).

Reduced grid: 1 configuration, 2 algorithms, 3 folds, ``--steps 200``, on the synthetic dataset
of the learning conftest (5 subjects × 3 games). The Ray test runs a local Ray instance kept on
loopback (no dashboard, usage statistics off).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from emobot.cli import main
from emobot.learning import dataset
from emobot.learning.engines import HyperParams, Schedule, member_seed
from emobot.learning.report import write_report
from emobot.learning.study import ResultsStore, repeat_seed, resolve_algo, run_study

# Subprocess studies that take minutes on a loaded 2-core machine (the coordinator's runs beside
# stress-ng): the hang guard is generous here; the tests wait on the work itself.
pytestmark = pytest.mark.timeout(1800)

GRID = [{"lr": 0.01, "batch_size": 8, "layers": 1, "units": 8, "activation": "relu"}]
ALGOS = "DQN,CQL"
ALGO_NAMES = [resolve_algo(a) for a in ALGOS.split(",")]


def _study(csv_path: Path, out: Path, grid: Path, *extra: str) -> int:
    return main(
        [
            "--log-level",
            "warning",
            "study",
            str(csv_path),
            "-o",
            str(out),
            "--grid",
            str(grid),
            "--algos",
            ALGOS,
            "--steps",
            "200",
            "--eval-every",
            "100",
            "--no-progress",
            *extra,
        ]
    )


def _by_run(out: Path) -> dict[str, dict]:
    return {r["run_id"]: r for r in ResultsStore(out).runs()}


@pytest.fixture(scope="module")
def grid_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    p = tmp_path_factory.mktemp("grid") / "grid.json"
    p.write_text(json.dumps(GRID))
    return p


@pytest.fixture(scope="module")
def one_seed(
    synthetic_csv: Path, grid_file: Path, tmp_path_factory: pytest.TempPathFactory
) -> Path:
    out = tmp_path_factory.mktemp("k1") / "out"
    assert _study(synthetic_csv, out, grid_file) == 0
    return out


def test_one_seed_keeps_the_layout_and_the_member_seeds(one_seed: Path) -> None:
    files = sorted(str(p.relative_to(one_seed)) for p in (one_seed / "runs").rglob("*.json"))
    assert len(files) == 6
    assert all(f.endswith(("fold0.json", "fold1.json", "fold2.json")) for f in files)
    for r in _by_run(one_seed).values():
        assert r["seed_index"] == 0
        assert r["seed"] == member_seed(0, r["algo"], r["config_id"], r["fold"])
        assert r["run_id"] == f"{r['algo']}/{r['config_id']}/fold{r['fold']}"
    assert "seeds" not in json.loads((one_seed / "manifest.json").read_text())
    t2 = write_report(one_seed)["table2"]
    assert "seed_std" not in t2[0]


def test_three_seeds_keep_seed_zero_and_add_two_repetitions(
    one_seed: Path, synthetic_csv: Path, grid_file: Path, tmp_path: Path
) -> None:
    out = tmp_path / "k3"
    assert _study(synthetic_csv, out, grid_file, "--seeds", "3") == 0
    runs, base = _by_run(out), _by_run(one_seed)
    assert len(runs) == 18
    for rid, r0 in base.items():
        # repetition 0 is the K=1 run (to float32 rounding: the batched engine stacks the
        # repetitions with it, and a stack's matmuls round differently from a smaller one's)
        assert runs[rid]["seed"] == r0["seed"]
        assert runs[rid]["v_hat"] == pytest.approx(r0["v_hat"], rel=1e-5, abs=1e-6)
        seeds = {runs[rid]["seed"]}
        for j in (1, 2):
            rj = runs[f"{rid}/seed{j}"]
            assert rj["seed_index"] == j and rj["seed"] == repeat_seed(r0["seed"], j)
            run_dir = out / "runs" / rj["algo"] / rj["config_id"] / f"fold{rj['fold']}"
            assert (run_dir / f"seed{j}.json").exists()
            seeds.add(rj["seed"])
        assert len(seeds) == 3
    # other seeds train other networks: V̂ curves differ somewhere
    assert any(runs[f"{rid}/seed1"]["v_hat"] != r["v_hat"] for rid, r in base.items())
    assert json.loads((out / "manifest.json").read_text())["seeds"] == 3

    summary = write_report(out)
    for row in summary["table2"]:
        assert row["n_seeds"] == 3 and row["seed_std"] > 0.0
    for row in summary["table3"]:
        assert row["n_seeds"] == 3 and row["v_hat_seed_std"] >= 0.0 and "error_seed_std" in row
    assert "Seed STD" in (out / "report" / "table2.md").read_text()


def test_more_seeds_resume_a_one_seed_study_adding_only_the_repetitions(
    one_seed: Path, synthetic_csv: Path, grid_file: Path, tmp_path: Path
) -> None:
    import shutil

    out = tmp_path / "grow"
    shutil.copytree(one_seed, out)
    before = {p: p.stat().st_mtime_ns for p in (out / "runs").rglob("*.json")}
    data = dataset.load([synthetic_csv])
    plan = run_study(
        data, out, algos=ALGO_NAMES, grid=[_hp()], schedule=_schedule(), seeds=2, progress=False
    )
    assert len(plan.done) == 6 and len(plan.todo) == 6
    assert all(m.seed_index == 1 for m in plan.todo)
    assert {p: p.stat().st_mtime_ns for p in before} == before  # untouched
    again = run_study(
        data, out, algos=ALGO_NAMES, grid=[_hp()], schedule=_schedule(), seeds=2, progress=False
    )
    assert again.todo == [] and len(again.done) == 12


def _hp() -> HyperParams:
    return HyperParams.from_json(GRID[0])


def _schedule() -> Schedule:
    return Schedule(n_steps=200, eval_every=100)


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--seeds", "0"], "--seeds must be >= 1"),
        (["--address", "127.0.0.1:6379"], "--address needs --executor ray"),
    ],
)
def test_bad_seed_and_executor_options_exit_2(
    synthetic_csv: Path, grid_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
    extra: list[str], needle: str,
) -> None:
    assert _study(synthetic_csv, tmp_path / "bad", grid_file, *extra) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err


def test_ray_executor_gives_the_pool_results(
    one_seed: Path, synthetic_csv: Path, grid_file: Path, tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    # read at import: without it Ray on Linux replaces 127.0.0.1 by the routable address
    monkeypatch.setenv("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    import ray  # the dev extra installs it

    pool_out, ray_out = tmp_path / "pool", tmp_path / "ray"
    assert _study(synthetic_csv, pool_out, grid_file, "--workers", "2", "--seeds", "2") == 0
    ray.init(num_cpus=2, include_dashboard=False, _node_ip_address="127.0.0.1")
    try:
        assert [n["NodeManagerAddress"] for n in ray.nodes()] == ["127.0.0.1"]
        assert _study(synthetic_csv, ray_out, grid_file, "--executor", "ray", "--workers", "2",
                      "--seeds", "2") == 0
    finally:
        ray.shutdown()
    pool_runs, ray_runs = _by_run(pool_out), _by_run(ray_out)
    assert sorted(pool_runs) == sorted(ray_runs) and len(ray_runs) == 12
    keys = ("seed", "seed_index", "steps", "v_hat", "losses", "best", "ground_truth", "engine")
    for rid, r in pool_runs.items():
        assert {k: ray_runs[rid][k] for k in keys} == {k: r[k] for k in keys}, rid
    # repetition 0 equals the in-process K=1 study as well
    for rid, r in _by_run(one_seed).items():
        assert ray_runs[rid]["v_hat"] == pytest.approx(r["v_hat"], rel=1e-5, abs=1e-6)
    assert write_report(ray_out)["table2"] == write_report(pool_out)["table2"]
    # resume with the Ray executor: nothing left to run, nothing rewritten
    before = {p: p.stat().st_mtime_ns for p in (ray_out / "runs").rglob("*.json")}
    assert _study(synthetic_csv, ray_out, grid_file, "--executor", "ray", "--seeds", "2") == 0
    assert {p: p.stat().st_mtime_ns for p in before} == before


def test_ray_executor_starts_and_stops_its_own_loopback_instance(
    one_seed: Path, synthetic_csv: Path, grid_file: Path, tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    out = tmp_path / "own"
    assert _study(synthetic_csv, out, grid_file, "--executor", "ray", "--workers", "2") == 0
    import ray

    assert not ray.is_initialized()  # the study shut down the instance it started
    runs = _by_run(out)
    assert sorted(runs) == sorted(_by_run(one_seed))
    for rid, r in _by_run(one_seed).items():
        assert runs[rid]["v_hat"] == pytest.approx(r["v_hat"], rel=1e-5, abs=1e-6)


def _free_ports(n: int) -> list[int]:
    import socket

    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _tree(pid: int) -> set[int]:
    """``pid`` and its descendants (from /proc)."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    out, todo = set(), [pid]
    while todo:
        p = todo.pop()
        out.add(p)
        todo += children.get(p, [])
    return out


def _listening(pids: set[int]) -> list[str]:
    """Local addresses of the TCP/UDP sockets those processes listen on (``ss -lntup``)."""
    import re
    import subprocess

    text = subprocess.run(["ss", "-H", "-lntup"], capture_output=True, text=True, check=True).stdout
    out = []
    for line in text.splitlines():
        found = {int(p) for p in re.findall(r"pid=(\d+)", line)}
        if found & pids:
            # an IPv4-mapped dual-stack socket ([::ffff:127.0.0.1]:P) is still IPv4 loopback
            out.append(line.split()[4].replace("[::ffff:", "").replace("]", ""))
    return out


def test_ray_address_joins_a_running_loopback_head(
    one_seed: Path, synthetic_csv: Path, grid_file: Path, tmp_path: Path
) -> None:
    """``--executor ray --address 127.0.0.1:PORT`` against a head started with ``ray start`` on
    loopback: the pool's records exactly; every socket of the cluster listens on 127.0.0.1.

    The head runs under ``ray start --block`` as this test's child and is stopped by its pid
    (``ray stop`` would stop every Ray instance of the machine, other users' included).
    """
    import os
    import shutil
    import signal
    import subprocess
    import sys
    import tempfile
    import time

    ray_bin = Path(sys.executable).with_name("ray")
    port, agent, agent_grpc, metrics, env_agent = _free_ports(5)
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
    temp = tempfile.mkdtemp(prefix="rayg-", dir="/tmp")  # short: Ray's unix sockets live there
    head = subprocess.Popen(
        [
            str(ray_bin),
            "start",
            "--head",
            "--block",
            "--node-ip-address",
            "127.0.0.1",
            "--port",
            str(port),
            "--num-cpus",
            "1",
            "--include-dashboard=false",
            "--disable-usage-stats",
            "--temp-dir",
            temp,
            "--dashboard-agent-listen-port",
            str(agent),
            "--dashboard-agent-grpc-port",
            str(agent_grpc),
            "--metrics-export-port",
            str(metrics),
            "--runtime-env-agent-port",
            str(env_agent),
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    out = tmp_path / "joined"
    try:
        deadline = time.monotonic() + 600  # generous: ends when it listens
        while time.monotonic() < deadline:
            assert head.poll() is None, head.stdout.read() if head.stdout else ""
            if f"127.0.0.1:{port}" in " ".join(_listening(_tree(head.pid))):
                break
            time.sleep(1.0)
        else:
            raise AssertionError("the Ray head did not come up")
        proc = subprocess.run(
            [sys.executable, "-m", "emobot.cli", "--log-level", "warning", "study",
             str(synthetic_csv), "-o", str(out), "--grid", str(grid_file), "--algos", ALGOS,
             "--steps", "200", "--eval-every", "100", "--no-progress", "--executor", "ray",
             "--address", f"127.0.0.1:{port}"],
            env=env, capture_output=True, text=True, timeout=600, check=False,
        )
        assert proc.returncode == 0, proc.stderr[-3000:]
        addresses = _listening(_tree(head.pid))
        assert addresses and all(a.startswith("127.0.0.1:") for a in addresses), addresses
    finally:
        pids = _tree(head.pid)
        if head.poll() is None:
            os.killpg(head.pid, signal.SIGTERM)  # the head's own session: only what it started
            try:
                head.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(head.pid, signal.SIGKILL)
                head.wait(timeout=30)
        if head.stdout is not None:
            head.stdout.close()
        for p in pids - {head.pid}:
            try:
                os.kill(p, signal.SIGKILL)  # stragglers of the tree, by pid
            except ProcessLookupError:
                pass
        shutil.rmtree(temp, ignore_errors=True)
    joined, pool = _by_run(out), _by_run(one_seed)
    assert sorted(joined) == sorted(pool) and len(joined) == 6
    keys = ("seed", "seed_index", "steps", "v_hat", "losses", "best", "ground_truth", "engine")
    for rid, r in pool.items():
        assert {k: joined[rid][k] for k in keys} == {k: r[k] for k in keys}, rid
