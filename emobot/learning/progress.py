"""The study's progress bar, up from the first second (issue 15).

A study's start-up takes seconds (the workers import torch, scikit-learn splits the folds, the
first stacks are built) before the first training step. So the bar comes in two stages:

* :class:`StudyProgress` is made as the CLI starts, before anything heavy is imported: a line
  ``study: <phase> [elapsed]`` that a ticker thread redraws every :data:`TICK_S` seconds, so
  the clock moves while torch loads, and whose phase text says what the study is waiting for;
* :meth:`StudyProgress.begin` (once the plan is known) turns it into the steps bar: training
  steps summed over all members, with an ETA. The ticker keeps redrawing it until the first
  step is reported (tqdm itself redraws only on an update).

Only tqdm and the standard library are imported here, so the CLI can show the bar first.
"""

from __future__ import annotations

import threading
import time
from typing import Any

#: Seconds between two redraws while nothing else moves the bar (start-up).
TICK_S = 0.2


class StudyProgress:
    """The study's progress bar on stderr (``enabled=False``: nothing shown, times still kept).

    Args:
        enabled: draw the bar (``--no-progress`` turns it off).
    """

    def __init__(self, enabled: bool = True) -> None:
        from tqdm import tqdm

        self._tqdm = tqdm
        self.enabled = enabled
        #: the first step's ``time.perf_counter()`` and wall-clock time (``time.time()``)
        self.first_step_perf: float | None = None
        self.first_step_at: float | None = None
        #: wall-clock time the bar was first drawn (None when disabled)
        self.shown_at: float | None = None
        #: (phase, wall-clock time it began), in order
        self.phases: list[tuple[str, float]] = []
        self.n_steps = 0
        self.runs = self.total_runs = 0
        self._by_unit: dict[int, int] = {}
        self._lock = threading.Lock()
        self._phase = "starting"
        self._stepping = False
        self._closed = False
        self.bar: Any = tqdm(
            total=None,
            desc=f"study: {self._phase}",
            bar_format="{desc} [{elapsed}]",
            disable=not enabled,
            dynamic_ncols=True,
            leave=False,
        )
        if enabled:
            self.shown_at = time.time()
        self.phase("starting")
        self._stop = threading.Event()
        self._ticker: threading.Thread | None = None
        if enabled:
            self._ticker = threading.Thread(target=self._tick, name="study-progress", daemon=True)
            self._ticker.start()

    # ------------------------------------------------------------------ start-up

    def phase(self, text: str) -> None:
        """What the study is doing now (shown until the first step)."""
        with self._lock:
            self._phase = text
            self.phases.append((text, time.time()))
            if self._closed or self._stepping:
                return
            if self.n_steps:  # the steps bar: the phase as its postfix
                self.bar.set_postfix_str(self._postfix_text(), refresh=True)
            else:
                self.bar.set_description_str(f"study: {text}", refresh=True)

    def begin(self, done_runs: int, total_runs: int, n_steps: int) -> None:
        """The plan is known: from now on the bar counts training steps (``done_runs`` done)."""
        with self._lock:
            if self._closed:
                return
            self.n_steps = n_steps
            self.runs, self.total_runs = done_runs, total_runs
            self.bar.close()  # leave=False: the steps bar takes its line
            self.bar = self._tqdm(
                total=total_runs * n_steps,
                initial=done_runs * n_steps,
                desc="study",
                unit="step",
                unit_scale=True,
                disable=not self.enabled,
                dynamic_ncols=True,
                mininterval=0.25,
                smoothing=0.05,
            )
            self.bar.set_postfix_str(self._postfix_text(), refresh=True)

    def _tick(self) -> None:
        while not self._stop.wait(TICK_S):
            with self._lock:
                if self._stepping or self._closed:
                    return
                self.bar.refresh()

    def _postfix_text(self) -> str:
        if self._stepping:
            return f"runs {self.runs}/{self.total_runs}"
        return self._phase

    # ------------------------------------------------------------------ training

    def steps(self, uid: int, n: int) -> None:
        """``n`` member-steps of work unit ``uid`` done."""
        with self._lock:
            if self.first_step_perf is None:
                self.first_step_perf = time.perf_counter()
                self.first_step_at = time.time()
                self._stepping = True
                self._stop.set()
                self.bar.set_postfix_str(self._postfix_text(), refresh=False)
            self._by_unit[uid] = self._by_unit.get(uid, 0) + n
            self.bar.update(n)

    def unit_done(self, uid: int, size: int) -> None:
        """Account for any steps of a finished unit that were not reported."""
        missing = size * self.n_steps - self._by_unit.get(uid, 0)
        if missing > 0:
            self.steps(uid, missing)

    def run_stored(self) -> None:
        with self._lock:
            self.runs += 1
            if self._stepping:
                self.bar.set_postfix_str(self._postfix_text(), refresh=False)

    def close(self) -> None:
        self._stop.set()
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self.bar.close()
        if self._ticker is not None and self._ticker is not threading.current_thread():
            self._ticker.join()
