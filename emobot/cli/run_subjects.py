"""The simulated study as one run per subject, several at once (``emobot run --jobs N``).

Inside one subject's session every step is a causal chain on the virtual clock (frame →
reading → verdict → step → policy → engine → arm → next frame): nothing there can overlap
without changing what the session sees. Subjects are another matter once a subject's session
depends on nothing that came before it. So each subject gets a run of its own — a fresh
:class:`~emobot.runtime.App` (its own bus, counters, random streams and interpreter state)
on a virtual clock that starts at the subject's **slot** — and the runs are independent:

* subject ``k`` (0-based) starts at ``k × (max_session_s + between_subjects_s)`` of the
  simulator's config: no session can still be running when the next slot opens (the
  simulator aborts a session at ``max_session_s``), so the subjects' times never overlap, as
  in a lab's schedule, whatever each session's length;
* its first game id is ``k × games_per_session`` (a session never plays more), so game ids —
  the datasets' episode keys — stay unique over the study;
* its random streams derive from the run's seed, its index and its slot (the simulator's
  subject parameters from ``(seed, k)``, the handlers' from the session), never from how many
  draws the subjects before it made.

Each subject's run writes its recordings straight into the output directory (their names
differ: the subject's pseudonym, the daemon file's slot time) and its transitions into a part,
``.subjects/<index>.csv``; when all runs have ended the parts are joined into
``transitions.csv`` in subject order (a part is kept if the join fails). Hence
``--jobs 1`` (the subjects one after another, in this process) and ``--jobs N`` (N forked
worker processes, each subject a fresh fork) write byte-identical files, and subject k's
recording is the same whether the study has k+1 subjects or fifty (common random numbers
when two policies are compared on the same simulated subjects).

Stopping: SIGINT or SIGTERM stops the runs in flight (each closes its recording with a
``session_ended`` line, reason ``signal``, as a single run does), starts no further subject and
still moves and joins what was recorded. A subject whose run fails stops the study the same
way; the error names the subject.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import multiprocessing.connection
import os
import shutil
import signal
import sys
import traceback
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from emobot.errors import EmobotError, UserInputError
from emobot.recording.summary import Row

#: the transitions parts' directory, under the output directory (hidden: not a recording)
PARTS = ".subjects"
#: first game id stride when no session handler says how many games a session plays
_GAMES_FALLBACK = 1000


@dataclass(frozen=True)
class Slot:
    """One subject's run: its index, where its virtual clock starts, its first game id."""

    index: int
    start_ns: int
    first_game_id: int

    @property
    def part(self) -> str:
        return f"{self.index + 1:03d}"


@dataclass
class Outcome:
    """What one subject's run hands back: exit code, the summary's rows, why it stopped."""

    index: int
    code: int = 0
    rows: list[Row] = field(default_factory=list)
    durations_s: dict[str, float] = field(default_factory=dict)
    stop_reason: str = ""
    #: simulated seconds the subject's run covered (its clock at the end minus its slot's
    #: start) and the wall seconds it took
    simulated_s: float = 0.0
    wall_s: float = 0.0
    #: the error that ended the run: (kind, message); kind "user" is a user mistake
    error: tuple[str, str] | None = None

    @property
    def signalled(self) -> bool:
        return self.stop_reason in ("SIGINT", "SIGTERM")


def schedule(n_subjects: int, *, max_session_s: float, between_subjects_s: float,
             games_per_session: int | None) -> list[Slot]:
    """The slots of ``n_subjects`` subjects (see the module docstring)."""
    every_ns = round((max_session_s + between_subjects_s) * 1e9)
    stride = games_per_session or _GAMES_FALLBACK
    return [Slot(k, k * every_ns, k * stride) for k in range(n_subjects)]


def default_jobs(n_subjects: int) -> int:
    """One worker per core this process may use, at most one per subject."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, n_subjects))


def stale_parts(out: Path) -> list[Path]:
    """Files an earlier split run left in its parts directory (a run that was killed)."""
    root = out / PARTS
    return sorted(p for p in root.rglob("*") if p.is_file()) if root.is_dir() else []


def transitions_part(out: Path, slot: Slot) -> Path:
    """Where the subject's run writes its transitions (joined by :func:`run_split`)."""
    return out / PARTS / f"{slot.part}.csv"


def run_split(slots: Sequence[Slot], simulate: Callable[[Slot, int], Outcome], *, jobs: int,
              out: Path) -> list[Outcome]:
    """Run ``simulate(slot)`` for every slot, ``jobs`` at once; merge into ``out``.

    ``jobs == 1`` runs them here, one after another; otherwise each slot runs in a forked
    process (the configuration and plugins are already loaded: nothing is imported again).
    ``simulate`` also gets the slot's lane: which of the ``jobs`` places it runs in (0 when
    one at a time), for its progress bar's line.
    Returns the outcomes in slot order (a slot that never ran, after a stop, is left out).
    """
    out.mkdir(parents=True, exist_ok=True)
    if jobs <= 1:
        outcomes = []
        for slot in slots:
            res = _guarded(simulate, slot, 0)
            outcomes.append(res)
            if res.signalled or res.error is not None:
                break
    else:
        outcomes = _in_workers(slots, simulate, jobs=jobs)
    outcomes.sort(key=lambda o: o.index)
    ran = {o.index for o in outcomes}
    _join_transitions(out, [s for s in slots if s.index in ran])
    with contextlib.suppress(OSError):
        (out / PARTS).rmdir()  # only when empty: a part the join refused stays for the user
    return outcomes


def _guarded(simulate: Callable[[Slot, int], Outcome], slot: Slot, lane: int) -> Outcome:
    """``simulate``; a user mistake or an interrupt before its App was up as an outcome."""
    try:
        return simulate(slot, lane)
    except KeyboardInterrupt:  # before the subject's App was up to take the signal
        return Outcome(slot.index, code=130, stop_reason="SIGINT")
    except EmobotError as err:
        return Outcome(slot.index, code=err.exit_code, error=("user", str(err)))


def _child(simulate: Callable[[Slot, int], Outcome], slot: Slot, lane: int,
           conn: multiprocessing.connection.Connection) -> None:
    # The parent's handlers came with the fork; the subject's App installs its own.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        res = _guarded(simulate, slot, lane)
    except BaseException as err:  # a bug: its traceback, then the parent decides
        traceback.print_exc(file=sys.stderr)
        res = Outcome(slot.index, code=1, error=("crash", f"{type(err).__name__}: {err}"))
    conn.send(res)
    conn.close()


def _in_workers(slots: Sequence[Slot], simulate: Callable[[Slot, int], Outcome], *,
                jobs: int) -> list[Outcome]:
    ctx = multiprocessing.get_context("fork")
    _share_tqdm_lock(ctx)
    pending = list(slots)
    running: dict[int, tuple[Any, multiprocessing.connection.Connection, Slot, int]] = {}
    outcomes: list[Outcome] = []
    stop: list[int] = []

    def on_signal(signum: int, _frame: Any) -> None:
        if not stop:
            stop.append(signum)
        pending.clear()
        for proc, *_ in running.values():
            with contextlib.suppress(ProcessLookupError):
                os.kill(proc.pid, signal.SIGTERM if signum == signal.SIGTERM else signal.SIGINT)

    with _signals(on_signal):
        while pending or running:
            while pending and len(running) < jobs and not stop:
                slot = pending.pop(0)
                lane = min(set(range(jobs)) - {r[3] for r in running.values()})
                recv, send = ctx.Pipe(duplex=False)
                proc = ctx.Process(target=_child, args=(simulate, slot, lane, send),
                                   name=f"emobot-subject-{slot.part}")
                proc.start()
                send.close()
                running[proc.sentinel] = (proc, recv, slot, lane)
            ready = multiprocessing.connection.wait(list(running), timeout=1.0)
            for sentinel in ready:
                assert isinstance(sentinel, int)
                proc, recv, slot, _ = running.pop(sentinel)
                res: Outcome | None = None
                with contextlib.suppress(EOFError, OSError):
                    if recv.poll():
                        res = recv.recv()
                recv.close()
                proc.join()
                if res is None:
                    res = Outcome(slot.index, code=1, error=(
                        "crash", f"its worker process died (exit code {proc.exitcode})"))
                outcomes.append(res)
                if res.error is not None and not stop:
                    pending.clear()  # a failed subject stops the study; those running finish
    if stop:
        for o in outcomes:
            o.stop_reason = o.stop_reason or signal.Signals(stop[0]).name
    return outcomes


def _share_tqdm_lock(ctx: Any) -> None:
    """The workers' progress bars share one terminal: one lock across the forks (tqdm's
    recipe for bars in several processes)."""
    try:
        from tqdm import tqdm
    except ImportError:
        return
    tqdm.set_lock(ctx.RLock())


@contextlib.contextmanager
def _signals(handler: Callable[[int, Any], None]) -> Iterator[None]:
    before = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in before.items():
            signal.signal(s, h)


def _join_transitions(out: Path, slots: Sequence[Slot]) -> None:
    """``transitions.csv`` of every subject's run, in subject order, under one header."""
    parts = [transitions_part(out, s) for s in slots]
    parts = [p for p in parts if p.is_file()]
    if not parts:
        return
    header: str | None = None
    fd = os.open(out / "transitions.csv", os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8", newline="") as dst:
        for p in parts:
            with p.open(encoding="utf-8", newline="") as src:
                first = src.readline()
                if header is None:
                    header = first
                    dst.write(first)
                elif first != header:
                    raise UserInputError(f"{p}: its columns differ from the first subject's "
                                         "(the part is kept there)")
                shutil.copyfileobj(src, dst)
        dst.flush()
        os.fsync(dst.fileno())  # as the recorder leaves its files
    for p in parts:
        p.unlink()
