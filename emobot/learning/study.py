"""The paper's study (DESIGN §10): protocol, grid, results store and the runner.

Protocol, exactly:

* folds: ``StratifiedGroupKFold(n_splits=3, shuffle=True, random_state=seed)`` over the
  transitions, subjects as groups, stratified on the sign of the reward (-1/0/+1);
* six algorithms (:data:`~emobot.learning.engines.ALGOS`) × the 48-point grid
  (:func:`paper_grid`) × 3 folds = 864 runs, each with its own seed
  (:func:`~emobot.learning.engines.member_seed`), recorded in its result;
* 10,000 gradient steps; every 200 steps V̂(s0) = mean over the test fold's games of
  Q(s0, π(s0)) (greedy action) and the training loss (mean since the previous evaluation);
* ground truth of a fold = mean over its test games of sum_t γ^t r_t, γ = 0.99;
* a run is scored at its evaluation step of lowest squared error (V̂ - truth)²; ties go to the
  earliest step; non-finite V̂ never wins.

Results store (``-o DIR``)::

    DIR/manifest.json          protocol, dataset sha256, folds (subjects, truth), grid, algos
    DIR/dataset.csv            the dataset the study ran on (+ .meta.json)
    DIR/runs/ALGO/CONFIG_ID/foldK.json   one per finished run (written atomically)
    DIR/runs/ALGO/CONFIG_ID/foldK/seedJ.json   with ``--seeds K``: repetition J >= 1

With ``seeds`` K > 1 every member (algorithm, configuration, fold) is trained K times: repetition
0 under the member seed itself (so K = 1 is the study without repetitions, seed for seed), and
repetition J under :func:`repeat_seed` (a hash of the member seed and J). K is not part of the
protocol: rerunning a study with a larger K adds the missing repetitions.

``executor="ray"`` trains the work units as Ray tasks (on a local instance bound to loopback,
or on the cluster at ``address``); the parent stores every result exactly as with the pool.

A run's file exists only once the run finished, so an interrupted study (Ctrl-C, kill, power
cut) resumes by running again with the same ``-o DIR``: finished runs are skipped. Rerunning
with more algorithms or grid points adds them; a different dataset or protocol is refused.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import itertools
import json
import os
import queue
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from emobot import __version__, spaces
from emobot.errors import UserInputError
from emobot.learning import dataset as dsmod
from emobot.learning import foldsplit
from emobot.learning.dataset import TransitionsDataset
from emobot.learning.engines import (
    ALGOS,
    SHORT_NAMES,
    Engine,
    FoldData,
    HyperParams,
    Member,
    MemberResult,
    Schedule,
    get_engine,
    member_seed,
)
from emobot.learning.foldsplit import Splitter
from emobot.learning.progress import StudyProgress
from emobot.learning.records import BestPoint, RunRecord, StudyManifest, StudyProtocol


def _log() -> Any:
    """The study's logger. structlog is imported at the first log line (in the parent): the
    workers import this module for their functions and never log, and structlog's import (its
    dev renderer brings rich and pygments where they are installed) would precede their first
    step."""
    import structlog

    return structlog.get_logger("emobot.learning.study")


STORE_SCHEMA = "emobot.study"
STORE_VERSION = 1

PAPER_GRID_AXES: dict[str, list[Any]] = {
    "lr": [1e-2, 1e-3],
    "batch_size": [8, 16],
    "layers": [1, 2],
    "units": [8, 16, 32],
    "activation": ["relu", "tanh"],
}


# --------------------------------------------------------------------------- grid and algorithms


def grid_from_axes(axes: Mapping[str, Sequence[Any]]) -> list[HyperParams]:
    """The cartesian product of the axes (keys: lr, batch_size, layers, units, activation)."""
    keys = ("lr", "batch_size", "layers", "units", "activation")
    missing = [k for k in keys if k not in axes]
    if missing:
        raise UserInputError(f"grid: missing axes {missing} (need {', '.join(keys)})")
    return [
        HyperParams.from_json(dict(zip(keys, vals, strict=True)))
        for vals in itertools.product(*(axes[k] for k in keys))
    ]


def paper_grid() -> list[HyperParams]:
    """The 48 grid points of the paper's Table I."""
    return grid_from_axes(PAPER_GRID_AXES)


def load_grid(path: str | Path) -> list[HyperParams]:
    """A grid file: JSON, either a dict of axes (as :data:`PAPER_GRID_AXES`) or a list of points.

    Raises:
        UserInputError: unreadable file, bad JSON, or bad values (naming the file).
    """
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except FileNotFoundError:
        raise UserInputError(f"--grid: {p}: no such file") from None
    except ValueError as err:
        raise UserInputError(f"--grid: {p}: not JSON: {err}") from None
    try:
        grid = (
            grid_from_axes(data)
            if isinstance(data, dict)
            else [HyperParams.from_json(d) for d in data]
        )
    except (KeyError, TypeError, ValueError) as err:
        raise UserInputError(f"--grid: {p}: bad grid point: {err!r}") from None
    except UserInputError as err:
        raise UserInputError(f"--grid: {p}: {err}") from None
    if not grid:
        raise UserInputError(f"--grid: {p}: empty grid")
    ids = [g.id for g in grid]
    if len(set(ids)) != len(ids):
        raise UserInputError(f"--grid: {p}: duplicate grid points")
    return grid


def resolve_algo(name: str) -> str:
    """d3rlpy name of an algorithm given its d3rlpy or short name (case-insensitive)."""
    for algo in ALGOS:
        if name.lower() in (algo.lower(), SHORT_NAMES[algo].lower()):
            return algo
    names = ", ".join(f"{a} ({SHORT_NAMES[a]})" for a in ALGOS)
    raise UserInputError(f"unknown algorithm {name!r}: one of {names}")


# --------------------------------------------------------------------------- protocol


@dataclass(frozen=True)
class Fold:
    """One cross-validation fold."""

    index: int
    train_subjects: list[str]
    test_subjects: list[str]
    ground_truth: float
    n_test_episodes: int

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)


def make_folds(
    ds: TransitionsDataset,
    n_splits: int = 3,
    seed: int = 0,
    gamma: float = 0.99,
    splitter: Splitter | None = None,
) -> list[Fold]:
    """StratifiedGroupKFold over transitions: subjects as groups, stratified on the reward sign.

    ``splitter``: a :class:`~emobot.learning.foldsplit.Splitter` started earlier, to split in
    its process (scikit-learn already imported there) instead of importing it here; the
    folds are the same.

    Raises:
        UserInputError: fewer subjects than folds.
    """
    subjects = ds.subjects
    if n_splits < 2:
        raise UserInputError(f"--folds must be at least 2, got {n_splits}")
    if len(subjects) < n_splits:
        raise UserInputError(
            f"{len(subjects)} subjects cannot make {n_splits} subject-disjoint folds"
        )
    y = dsmod.reward_sign(ds.reward)
    groups = np.array([subjects.index(s) for s in ds.subject.tolist()])
    tests = (
        splitter.split(y.tolist(), groups.tolist(), n_splits, seed)
        if splitter is not None
        else foldsplit.split_indices(y.tolist(), groups.tolist(), n_splits, seed)
    )
    folds = []
    for k, test_rows in enumerate(tests):
        test_idx = np.asarray(test_rows, dtype=np.int64)
        train_idx = np.setdiff1d(np.arange(len(ds)), test_idx)
        train_s = sorted({subjects[g] for g in groups[train_idx]})
        test_s = sorted({subjects[g] for g in groups[test_idx]})
        test = ds.subset(test_s)
        folds.append(Fold(k, train_s, test_s, ground_truth(test, gamma), len(test.episodes())))
    return folds


def ground_truth(ds: TransitionsDataset, gamma: float = 0.99) -> float:
    """Mean over the games of their discounted return sum_t γ^t r_t."""
    eps = ds.episodes()
    if not eps:
        raise UserInputError("no episodes to compute a ground truth on")
    return float(np.mean([dsmod.discounted_return(ds.reward[e.rows], gamma) for e in eps]))


def initial_states(ds: TransitionsDataset) -> np.ndarray:
    """The first state of every game."""
    return np.array([ds.state[e.rows[0]] for e in ds.episodes()], dtype=np.int64)


def best_index(v_hat: Sequence[float], truth: float) -> int | None:
    """Index of the lowest squared error (earliest on ties); None when no V̂ is finite."""
    v = np.asarray(v_hat, dtype=np.float64)
    err = np.where(np.isfinite(v), (v - truth) ** 2, np.inf)
    if not np.isfinite(err).any():
        return None
    return int(np.argmin(err))


def primary_loss(losses: Mapping[str, Sequence[float]]) -> str | None:
    """The loss a report plots: ``loss`` (Q-learning family) or ``critic_loss`` (SAC)."""
    for k in ("loss", "critic_loss"):
        if k in losses:
            return k
    return next(iter(losses), None)


def fold_data(ds: TransitionsDataset, fold: Fold) -> FoldData:
    """The fold's training rows and test starts: state indices with the one-hot encoding, the
    (games, 8) belief observations with ``encoding = "belief"``."""
    test = ds.subset(fold.test_subjects)
    starts = test.initial_observations() if ds.encoding == "belief" else initial_states(test)
    return FoldData(fold.index, ds.subset(fold.train_subjects), starts, fold.ground_truth)


# --------------------------------------------------------------------------- results store


def _finite_or_none(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def run_record(result: MemberResult, fold: Fold, schedule: Schedule) -> RunRecord:
    """The JSON record of a finished run (non-finite numbers stored as null)."""
    m = result.member
    i = best_index(result.v_hat, fold.ground_truth)
    best: BestPoint | None = None
    if i is not None:
        v = result.v_hat[i]
        best = {
            "index": i,
            "step": result.steps[i],
            "v_hat": v,
            "sq_error": (v - fold.ground_truth) ** 2,
            "abs_error": abs(v - fold.ground_truth),
        }
    return {
        "schema": STORE_SCHEMA + ".run",
        "version": STORE_VERSION,
        "run_id": m.run_id,
        "algo": m.algo,
        "config_id": m.config.id,
        "config": m.config.to_json(),
        "fold": m.fold,
        "seed": m.seed,
        "seed_index": m.seed_index,
        "engine": result.engine,
        "schedule": schedule.__dict__,
        "ground_truth": fold.ground_truth,
        "n_test_episodes": fold.n_test_episodes,
        "steps": result.steps,
        "v_hat": [_finite_or_none(v) for v in result.v_hat],
        "losses": {k: [_finite_or_none(v) for v in vs] for k, vs in result.losses.items()},
        "primary_loss": primary_loss(result.losses),
        "best": best,
        "wall_s": result.wall_s,
        "extra": result.extra,
        "emobot_version": __version__,
    }


class ResultsStore:
    """The study directory (layout in the module docstring)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    @property
    def manifest_path(self) -> Path:
        return self.root / "manifest.json"

    @property
    def dataset_path(self) -> Path:
        return self.root / "dataset.csv"

    def run_path(self, algo: str, config_id: str, fold: int, seed_index: int = 0) -> Path:
        base = self.root / "runs" / algo / config_id
        if seed_index == 0:
            return base / f"fold{fold}.json"
        return base / f"fold{fold}" / f"seed{seed_index}.json"

    def member_path(self, m: Member) -> Path:
        return self.run_path(m.algo, m.config.id, m.fold, m.seed_index)

    def exists(self) -> bool:
        return self.manifest_path.exists()

    def manifest(self) -> StudyManifest:
        """The manifest.

        Raises:
            UserInputError: no study in this directory, or an unreadable manifest.
        """
        try:
            data: StudyManifest = json.loads(self.manifest_path.read_text())
        except FileNotFoundError:
            raise UserInputError(f"{self.root}: no study here (no manifest.json)") from None
        except ValueError as err:
            raise UserInputError(f"{self.manifest_path}: not JSON: {err}") from None
        if data.get("schema") != STORE_SCHEMA or data.get("version") != STORE_VERSION:
            raise UserInputError(
                f"{self.manifest_path}: not an emobot study (version {STORE_VERSION})"
            )
        return data

    def write_json(self, path: Path, data: Any) -> None:
        """Write atomically (temp file + rename): a killed study never leaves half a run."""
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(data, indent=1, allow_nan=False) + "\n")
        os.replace(tmp, path)

    def runs(self) -> list[RunRecord]:
        """Every finished run record."""
        out: list[RunRecord] = []
        runs = self.root / "runs"
        for p in sorted([*runs.glob("*/*/fold*.json"), *runs.glob("*/*/fold*/seed*.json")]):
            try:
                out.append(json.loads(p.read_text()))
            except ValueError as err:
                raise UserInputError(f"{p}: corrupt run record: {err}") from None
        return out

    def folds(self) -> list[Fold]:
        return [Fold(**f) for f in self.manifest()["folds"]]

    def dataset(self) -> TransitionsDataset:
        """The study's dataset, in the study's encoding (``protocol.encoding``, default one-hot)."""
        encoding = self.manifest()["protocol"].get("encoding", "onehot")
        return dsmod.load(self.dataset_path).with_encoding(encoding)


# --------------------------------------------------------------------------- runner


@dataclass
class StudyPlan:
    """What a call of :func:`run_study` will do."""

    members: list[Member]
    done: list[Member]
    todo: list[Member]
    #: seconds from the call to the first training step reported (start-up), and to the end
    startup_s: float | None = None
    wall_s: float | None = None
    #: CPU seconds of the pool's workers (None without a local pool)
    workers_cpu_s: float | None = None


def repeat_seed(base_seed: int, index: int) -> int:
    """Seed of repetition ``index`` of a member whose seed is ``base_seed`` (0: itself)."""
    if index == 0:
        return base_seed
    digest = hashlib.sha256(f"{base_seed}:seed{index}".encode()).digest()
    return int.from_bytes(digest[:4], "big") & 0x7FFF_FFFF


def plan_members(
    algos: Sequence[str],
    grid: Sequence[HyperParams],
    n_folds: int,
    seed: int,
    n_seeds: int = 1,
) -> list[Member]:
    return [
        Member(a, hp, k, repeat_seed(member_seed(seed, a, hp.id, k), j), j)
        for a in algos
        for hp in grid
        for k in range(n_folds)
        for j in range(n_seeds)
    ]


#: The progress channel of a worker process (set by :func:`_worker_init`).
_CHANNEL: Any = None


def _worker_init(channel: Any = None, engine: str | Engine | None = None) -> None:
    """One torch thread per worker process (two 1-thread processes beat one 2-thread one).

    Workers ignore SIGINT: Ctrl-C reaches the whole process group, and the parent alone
    decides (it stops the pool and keeps every finished run). The engine's module is imported
    here (an engine object's module is imported by unpickling it), so that the workers load
    torch while the parent prepares the folds.
    """
    _WORKER_T["init_at"] = time.time()
    started = _process_started_at()
    if started is not None:
        _WORKER_T["forked_at"] = started
    import signal

    import torch

    global _CHANNEL
    _CHANNEL = channel
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    torch.set_num_threads(1)
    torch.set_num_interop_threads(1)
    from emobot import log

    log.configure(fmt="json", level="warning")
    if isinstance(engine, str):
        get_engine(engine)
    _WORKER_T["ready_at"] = time.time()


#: A worker's start-up, as ``time.time()``: forked (where /proc says), in its initializer,
#: ready (initialised), its first unit received, its first training step. The parent logs them.
_WORKER_T: dict[str, float] = {}


def _process_started_at() -> float | None:
    """This process's start as ``time.time()`` (Linux: /proc, to 1/CLK_TCK s), else None."""
    try:
        stat = Path("/proc/self/stat").read_text()
        ticks = int(stat.rpartition(")")[2].split()[19])  # field 22: starttime, since boot
        since_boot = time.clock_gettime(time.CLOCK_BOOTTIME)
        return time.time() - since_boot + ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, AttributeError):
        return None


def _warm() -> None:
    """A no-op task: submitting one per worker makes the pool start every process now."""


def _work(
    engine_name: str | Engine,
    uid: int,
    unit: list[Member],
    folds: dict[int, FoldData],
    schedule: Schedule,
) -> tuple[int, int, float]:
    """Train one unit in a worker; steps and results go back through the channel.

    Returns the number of results sent (the parent waits for that many), the worker's pid and
    its CPU seconds so far: workers are children of the fork server, so their CPU time is not
    in the parent's ``RUSAGE_CHILDREN``, and the parent adds it up itself.
    """
    _WORKER_T.setdefault("unit_at", time.time())
    eng = get_engine(engine_name) if isinstance(engine_name, str) else engine_name
    ch = _CHANNEL
    sent: set[str] = set()

    def progress(n: int) -> None:
        if "first_step_at" not in _WORKER_T:
            _WORKER_T["first_step_at"] = time.time()
            ch.put((uid, "startup", {"pid": os.getpid(), **_WORKER_T}))
        ch.put((uid, "steps", n))

    def on_results(results: list[MemberResult]) -> None:
        ch.put((uid, "results", results))
        sent.update(r.member.run_id for r in results)

    results = eng.train(unit, folds, schedule, progress=progress, on_results=on_results)
    rest = [r for r in results if r.member.run_id not in sent]
    if rest:
        on_results(rest)
    import resource

    ru = resource.getrusage(resource.RUSAGE_SELF)
    return len(sent), os.getpid(), ru.ru_utime + ru.ru_stime


def run_study(
    data: TransitionsDataset,
    out_dir: str | Path,
    *,
    algos: Sequence[str] = ALGOS,
    grid: Sequence[HyperParams] | None = None,
    schedule: Schedule | None = None,
    n_folds: int = 3,
    seed: int = 0,
    engine: str | Engine = "batched",
    workers: int = 1,
    only: Iterable[str] | None = None,
    progress: bool | StudyProgress = True,
    on_result: Callable[[RunRecord], None] | None = None,
    seeds: int = 1,
    executor: str = "pool",
    address: str | None = None,
    splitter: Splitter | None = None,
) -> StudyPlan:
    """Run (or resume) the study into ``out_dir``.

    Args:
        data: the transitions.
        out_dir: the results store; an existing one is resumed.
        algos, grid, schedule, n_folds, seed: the protocol (defaults: the paper's).
        engine: training engine name (``d3rlpy``, ``batched``) or an engine object (pickled
            to the workers, e.g. ``BatchedEngine(match_d3rlpy=True)``).
        workers: worker processes (each with one torch thread); 1 runs in this process.
        only: run ids (``ALGO/CONFIG_ID/foldK``) to restrict to; finished ones are rerun.
        progress: show a progress bar on stderr (training steps over all members, ETA), or
            the bar to use (the CLI's, shown before this call; closed here).
        on_result: called with each run record as it is stored.
        seeds: repetitions K of every member, each under its own seed (:func:`repeat_seed`).
        executor: ``pool`` (local worker processes, the default) or ``ray`` (Ray tasks;
            ``workers`` is then the number of work units the plan makes).
        address: with ``executor="ray"``, the cluster to join (``ray.init(address=...)``);
            None starts a local Ray instance on 127.0.0.1 with ``workers`` CPUs.
        splitter: a fold split helper started earlier (:func:`make_folds`); used or closed.

    Raises:
        UserInputError: bad options, or ``out_dir`` holds a different study.
    """
    t_call = time.perf_counter()
    bar = progress if isinstance(progress, StudyProgress) else None
    with contextlib.ExitStack() as stack:
        if splitter is not None:
            stack.callback(splitter.close)
        if bar is not None:
            stack.callback(bar.close)
        return _run_study(
            data, out_dir, algos=algos, grid=grid, schedule=schedule, n_folds=n_folds,
            seed=seed, engine=engine, workers=workers, only=only, progress=progress,
            on_result=on_result, seeds=seeds, executor=executor, address=address,
            splitter=splitter, t_call=t_call,
        )  # fmt: skip


def _run_study(
    data: TransitionsDataset,
    out_dir: str | Path,
    *,
    algos: Sequence[str],
    grid: Sequence[HyperParams] | None,
    schedule: Schedule | None,
    n_folds: int,
    seed: int,
    engine: str | Engine,
    workers: int,
    only: Iterable[str] | None,
    progress: bool | StudyProgress,
    on_result: Callable[[RunRecord], None] | None,
    seeds: int,
    executor: str,
    address: str | None,
    splitter: Splitter | None,
    t_call: float,
) -> StudyPlan:
    """:func:`run_study` (which closes its bar and splitter, however this ends)."""
    phases: dict[str, float] = {"run_study": time.time()}
    grid = list(grid) if grid is not None else paper_grid()
    schedule = schedule or Schedule()
    if workers < 1:
        raise UserInputError(f"--workers must be >= 1, got {workers}")
    if seeds < 1:
        raise UserInputError(f"--seeds must be >= 1, got {seeds}")
    if executor not in ("pool", "ray"):
        raise UserInputError(f"--executor must be pool or ray, got {executor!r}")
    if address is not None and executor != "ray":
        raise UserInputError("--address needs --executor ray")
    # fail fast on an unknown engine
    eng = get_engine(engine) if isinstance(engine, str) else engine
    if data.encoding != "onehot" and eng.name != "d3rlpy":
        # the batched engine evaluates its networks on the 19 one-hot observations only
        raise UserInputError(
            f"--encoding {data.encoding} needs --engine d3rlpy (the {eng.name} engine trains on "
            "the 18 one-hot states only)"
        )
    store = ResultsStore(out_dir)
    dsmod.check_chained(data)
    if n_folds < 2 or len(data.subjects) < n_folds:
        make_folds(data, n_folds, seed, schedule.gamma)  # raises the user error
    sha = data.sha256()
    protocol: StudyProtocol = {
        "schedule": schedule.__dict__,
        "n_folds": n_folds,
        "seed": seed,
        "dataset_sha256": sha,
    }
    if data.encoding != "onehot":  # absent for one-hot: studies made before it stay resumable
        protocol["encoding"] = data.encoding
    members = plan_members(algos, grid, n_folds, seed, seeds)
    old = store.manifest() if store.exists() else None
    if old is not None and old["protocol"] != protocol:
        diff = ", ".join(
            f"{k}: {old['protocol'].get(k)} there, {v} here"
            for k, v in protocol.items()
            if old["protocol"].get(k) != v
        )
        raise UserInputError(f"{store.root} holds a different study ({diff}); use another -o DIR")
    done, todo = _split_todo(store, members, grid, algos, only)
    plan = StudyPlan(members if only is None else todo, done, todo)
    _log().info(
        "study.plan",
        out=str(store.root),
        runs=len(plan.members),
        done=len(done),
        todo=len(todo),
        engine=eng.name,
        workers=workers,
        seeds=seeds,
        executor=executor,
    )
    bar = progress if isinstance(progress, StudyProgress) else None
    if todo and bar is None:
        bar = StudyProgress(enabled=bool(progress))
    with contextlib.ExitStack() as stack:
        if bar is not None:
            stack.callback(bar.close)
            if todo:
                bar.begin(len(done), len(plan.members), schedule.n_steps)
        pool: _Pool | _RayPool | None = None
        if todo and executor == "ray":
            pool = stack.enter_context(_RayPool(engine, workers, address))
        elif todo and workers > 1:
            # the workers fork from the fork server as soon as it has imported torch
            pool = stack.enter_context(_Pool(engine, workers))
        phases["pool_started"] = time.time()
        if todo and pool is None and splitter is not None and "torch" not in sys.modules:
            # one process: torch here while the helper splits the folds (both take seconds)
            if bar is not None:
                bar.phase("importing torch")
            import torch  # noqa: F401
        if old is not None:
            # a resumed study: the same protocol (dataset, folds, seed, gamma) as its manifest,
            # whose folds its finished runs were trained on; no need for scikit-learn
            folds = [Fold(**f) for f in old["folds"]]
            if splitter is not None:
                splitter.close()
        else:
            # the folds (scikit-learn, in the splitter's process if there is one) meanwhile
            if bar is not None:
                bar.phase("splitting the folds (importing scikit-learn)")
            folds = make_folds(data, n_folds, seed, schedule.gamma, splitter=splitter)
        phases["folds"] = time.time()
        _write_manifest(store, data, protocol, folds, algos, grid, old, eng.name, seeds)
        if not todo:
            return plan
        assert bar is not None
        t0 = time.perf_counter()
        fold_by_index = {f.index: f for f in folds}
        fdata = {f.index: fold_data(data, f) for f in folds}
        phases["fold_data"] = time.time()
        stored: set[str] = set()

        def store_results(results: list[MemberResult]) -> None:
            for r in results:
                if r.member.run_id in stored:
                    continue
                rec = run_record(r, fold_by_index[r.member.fold], schedule)
                store.write_json(store.member_path(r.member), rec)
                stored.add(r.member.run_id)
                if on_result is not None:
                    on_result(rec)
                bar.run_stored()

        try:
            if pool is None:
                _run_here(eng, eng.plan(todo, 1), fdata, schedule, bar, store_results)
            else:
                pool.run(eng.plan(todo, workers), fdata, schedule, bar, store_results)
        finally:
            bar.close()
    if bar.first_step_perf is not None:
        plan.startup_s = bar.first_step_perf - t_call
    if isinstance(pool, _Pool):
        plan.workers_cpu_s = sum(pool.worker_cpu_s.values())
    plan.wall_s = time.perf_counter() - t_call
    _log().info(
        "study.done",
        out=str(store.root),
        runs=len(todo),
        wall_s=round(plan.wall_s, 1),
        startup_s=None if plan.startup_s is None else round(plan.startup_s, 2),
        first_step_at=bar.first_step_at,
        workers_cpu_s=None if plan.workers_cpu_s is None else round(plan.workers_cpu_s, 1),
        # each worker's own (the longest one bounds the wall time)
        workers_cpu_each_s=sorted(round(c, 2) for c in pool.worker_cpu_s.values())
        if isinstance(pool, _Pool)
        else None,
        train_s=round(time.perf_counter() - t0, 1),
        # where the start-up went, as time.time() (the bench subtracts its exec time)
        startup_at={
            **phases,
            "bar_shown": bar.shown_at,
            "bar_phases": bar.phases,
            "workers_up": pool.workers_up_at if isinstance(pool, _Pool) else None,
            "workers": pool.worker_startup if isinstance(pool, _Pool) else [],
        },
    )
    return plan


def _split_todo(
    store: ResultsStore,
    members: list[Member],
    grid: Sequence[HyperParams],
    algos: Sequence[str],
    only: Iterable[str] | None,
) -> tuple[list[Member], list[Member]]:
    """(finished members, members to run), the latter configuration-major.

    Configuration-major order (config, fold, algorithm): an interrupted study then holds
    complete configurations of every algorithm, which is what the report can use.
    """
    if only is not None:
        wanted = set(only)
        unknown = wanted - {m.run_id for m in members}
        if unknown:
            raise UserInputError(f"--only: not runs of this study: {sorted(unknown)}")
        members = [m for m in members if m.run_id in wanted]
        done: list[Member] = []
    else:
        done = [m for m in members if store.member_path(m).exists()]
    rank_hp = {hp.id: i for i, hp in enumerate(grid)}
    rank_algo = {a: i for i, a in enumerate(algos)}
    done_set = set(done)
    todo = sorted(
        (m for m in members if m not in done_set),
        key=lambda m: (m.seed_index, rank_hp[m.config.id], m.fold, rank_algo[m.algo]),
    )
    return done, todo


def _write_manifest(
    store: ResultsStore,
    data: TransitionsDataset,
    protocol: StudyProtocol,
    folds: list[Fold],
    algos: Sequence[str],
    grid: Sequence[HyperParams],
    old: StudyManifest | None,
    engine_name: str,
    seeds: int = 1,
) -> None:
    manifest: StudyManifest = {
        "schema": STORE_SCHEMA,
        "version": STORE_VERSION,
        "protocol": protocol,
        "folds": [f.to_json() for f in folds],
        "spaces_version": spaces.SPACES_VERSION,
        "dataset_sources": list(data.sources),
        "emobot_version": __version__,
    }
    if old is not None:
        algos_all = list(dict.fromkeys([*old["algos"], *algos]))
        grid_all = {c["id"]: c for c in old["grid"]}
    else:
        algos_all, grid_all = list(algos), {}
        dsmod.write_csv(data, store.dataset_path)
    grid_all.update({hp.id: {"id": hp.id, **hp.to_json()} for hp in grid})
    manifest["algos"] = algos_all
    manifest["grid"] = list(grid_all.values())
    manifest["engine_last"] = engine_name
    n_seeds = max(seeds, int(old.get("seeds", 1)) if old is not None else 1)
    if n_seeds > 1:
        manifest["seeds"] = n_seeds
    store.write_json(store.manifest_path, manifest)


def _run_here(
    eng: Engine,
    units: list[list[Member]],
    fdata: dict[int, FoldData],
    schedule: Schedule,
    bar: StudyProgress,
    store_results: Callable[[list[MemberResult]], None],
) -> None:
    """Train in this process, one torch thread."""
    if "torch" not in sys.modules:
        bar.phase("importing torch")
    import torch

    bar.phase("building the first stack")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for uid, unit in enumerate(units):
            results = eng.train(
                unit,
                {m.fold: fdata[m.fold] for m in unit},
                schedule,
                progress=functools.partial(bar.steps, uid),
                on_results=store_results,
            )
            store_results(results)
            bar.unit_done(uid, len(unit))
    finally:
        torch.set_num_threads(threads)


class _Pool:
    """The worker processes, started while the parent makes the folds.

    Workers are forks of the study's fork server (:mod:`emobot.learning.study_pool`), which
    imports torch and the engine once; the executor is built and its workers started in a
    background thread, because starting a worker waits until the server has done its imports,
    and the parent has its own work meanwhile (:meth:`run` waits for the thread). Each worker
    gets the progress channel at start-up; a unit's steps and results come back through it as
    they happen, and its future returns how many results it sent.
    """

    #: Seconds to wait for a finished unit's results still in the channel.
    DRAIN_TIMEOUT_S = 60.0

    def __init__(self, engine: str | Engine, workers: int) -> None:
        import threading

        from emobot.learning import study_pool

        study_pool.start_early(engine if isinstance(engine, str) else engine.name)
        # not fork: torch's thread pools do not survive a fork of a process that used them
        # (the fork server never runs torch code; spawn where there is no fork server)
        ctx = study_pool.context()
        self.channel = ctx.Queue()
        self.workers = workers
        self.pool = ProcessPoolExecutor(
            max_workers=workers,
            mp_context=ctx,
            initializer=_worker_init,
            initargs=(self.channel, engine),
        )
        self.engine = engine
        #: CPU seconds of each worker (by pid) at the end of its last unit
        self.worker_cpu_s: dict[int, float] = {}
        #: each worker's start-up timestamps (:data:`_WORKER_T`), as they arrive
        self.worker_startup: list[dict[str, float]] = []
        self._start_error: BaseException | None = None
        self.workers_up_at: float | None = None
        self._starter = threading.Thread(target=self._start, name="study-pool-start", daemon=True)
        self._starter.start()

    def _start(self) -> None:
        try:
            warm = [self.pool.submit(_warm) for _ in range(self.workers)]
            for f in warm:
                f.result()
            self.workers_up_at = time.time()
        except BaseException as err:  # re-raised in the parent's thread by run()
            self._start_error = err

    def __enter__(self) -> _Pool:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        self._starter.join()
        if exc_type is None:
            self.pool.shutdown(wait=True)
            return
        # The runs in flight are lost either way (a resume reruns them): stop the workers
        # now instead of waiting up to a run's length. ProcessPoolExecutor has no public
        # terminate(); _processes has been its worker table since Python 3.2.
        procs = list(getattr(self.pool, "_processes", {}).values())
        self.pool.shutdown(wait=False, cancel_futures=True)
        for proc in procs:
            proc.terminate()

    def run(
        self,
        units: list[list[Member]],
        fdata: dict[int, FoldData],
        schedule: Schedule,
        bar: StudyProgress,
        store_results: Callable[[list[MemberResult]], None],
    ) -> None:
        if self._starter.is_alive():
            bar.phase("starting the workers (importing torch)")
        self._starter.join()
        bar.phase("building the first stacks")
        if self._start_error is not None:
            raise self._start_error
        received: dict[int, int] = {}

        def handle(msg: tuple[int, str, Any]) -> None:
            uid, kind, payload = msg
            if kind == "steps":
                bar.steps(uid, payload)
            elif kind == "startup":
                self.worker_startup.append(payload)
            else:
                received[uid] = received.get(uid, 0) + len(payload)
                store_results(payload)

        def drain() -> None:
            while True:
                try:
                    handle(self.channel.get_nowait())
                except queue.Empty:
                    return

        futures: dict[Future[tuple[int, int, float]], int] = {}
        sizes = {uid: len(u) for uid, u in enumerate(units)}
        queue_ = list(reversed(list(enumerate(units))))
        # keep at most 2 units per worker in flight so an interrupt loses little queued work
        while queue_ or futures:
            while queue_ and len(futures) < 2 * self.workers:
                uid, unit = queue_.pop()
                fut = self.pool.submit(
                    _work, self.engine, uid, unit, {m.fold: fdata[m.fold] for m in unit}, schedule
                )
                futures[fut] = uid
            finished, _ = wait(list(futures), timeout=0.2, return_when=FIRST_COMPLETED)
            drain()
            for fut in finished:
                uid = futures.pop(fut)
                n_sent, pid, cpu_s = fut.result()
                self.worker_cpu_s[pid] = max(cpu_s, self.worker_cpu_s.get(pid, 0.0))
                deadline = time.monotonic() + self.DRAIN_TIMEOUT_S
                while received.get(uid, 0) < n_sent:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        raise RuntimeError(f"study: results of work unit {uid} never arrived")
                    try:
                        handle(self.channel.get(timeout=left))
                    except queue.Empty:
                        continue
                bar.unit_done(uid, sizes[uid])


def _ray_work(
    engine_name: str | Engine,
    unit: list[Member],
    folds: dict[int, FoldData],
    schedule: Schedule,
) -> list[MemberResult]:
    """Train one unit as a Ray task (one torch thread, as a pool worker); returns its results."""
    import torch

    torch.set_num_threads(1)
    eng = get_engine(engine_name) if isinstance(engine_name, str) else engine_name
    return eng.train(unit, folds, schedule)


class _RayPool:
    """The work units as Ray tasks, one CPU each; results come back as the tasks' return values.

    Without an address a local Ray instance is started, bound to 127.0.0.1 with no dashboard
    and usage statistics off (nothing leaves the machine), and shut down at the end; an
    already initialised Ray (e.g. a caller's ``ray.init``) is used as it is. On Linux Ray turns
    ``_node_ip_address="127.0.0.1"`` into the host's routable address unless
    ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` (read when ray is imported: its
    ``ray_constants.ENABLE_RAY_CLUSTER``), so the local path sets that too and checks the
    node. Progress moves a
    work unit at a time (tasks report no steps). The folds go to the object store once.
    """

    def __init__(self, engine: str | Engine, workers: int, address: str | None) -> None:
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        if address is None:
            os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
        try:
            import ray
        except ImportError:
            raise UserInputError(
                "--executor ray needs Ray: pip install 'emobot[cluster]'"
            ) from None
        self.ray = ray
        self.engine = engine
        self.workers = workers
        self.started = False
        if not ray.is_initialized():
            try:
                if address is None:
                    ray.init(
                        num_cpus=workers,
                        include_dashboard=False,
                        _node_ip_address="127.0.0.1",
                        log_to_driver=False,
                    )
                else:
                    ray.init(address=address, log_to_driver=False)
            except ConnectionError as err:
                raise UserInputError(f"--address {address}: cannot join Ray: {err}") from None
            self.started = True
            if address is None:
                nodes = [n["NodeManagerAddress"] for n in ray.nodes()]
                if nodes != ["127.0.0.1"]:
                    ray.shutdown()
                    raise RuntimeError(
                        f"local Ray came up on {nodes}, not 127.0.0.1 (ray imported before "
                        "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 was set?)"
                    )
        self.task = ray.remote(num_cpus=1)(_ray_work)
        self.pending: list[Any] = []

    def __enter__(self) -> _RayPool:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        for ref in self.pending:
            self.ray.cancel(ref, force=True)
        if self.started:
            self.ray.shutdown()

    def run(
        self,
        units: list[list[Member]],
        fdata: dict[int, FoldData],
        schedule: Schedule,
        bar: StudyProgress,
        store_results: Callable[[list[MemberResult]], None],
    ) -> None:
        ray = self.ray
        refs = {k: ray.put({k: f}) for k, f in fdata.items()}
        by_ref: dict[Any, tuple[int, int]] = {}
        for uid, unit in enumerate(units):
            needed = sorted({m.fold for m in unit})
            # a unit of one fold takes that fold's object ref as it is; else a merged dict
            folds_arg = refs[needed[0]] if len(needed) == 1 else {k: fdata[k] for k in needed}
            ref = self.task.remote(self.engine, unit, folds_arg, schedule)
            by_ref[ref] = (uid, len(unit))
        self.pending = list(by_ref)
        while self.pending:
            finished, self.pending = ray.wait(self.pending, num_returns=1, timeout=0.5)
            for ref in finished:
                store_results(ray.get(ref))
                uid, size = by_ref[ref]
                bar.unit_done(uid, size)
