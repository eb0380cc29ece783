"""``transitions.csv``: one row per logged Transition (the dataset columns of DESIGN §9)."""

from __future__ import annotations

import csv
import io
import os
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # rows are read off the events' fields; the study's workers import no pydantic
    from emobot.events import Transition

#: The columns before the belief filter existed (files with exactly these still load).
LEGACY_COLUMNS = (
    "subject", "episode", "step", "state", "action", "reward", "next_state", "terminal",
    "behaviour_prob", "level", "game_score", "fe_score", "n_scr", "flags",
)  # fmt: skip
#: ``belief`` / ``next_belief``: the affect beliefs of ``Transition`` (emobot.belief: 6
#: probabilities, emotion × arousal, ``|``-separated); empty where none was computed. With
#: them one dataset serves both ``state.encoding`` values (one-hot state or belief observation).
COLUMNS = (*LEGACY_COLUMNS, "belief", "next_belief")


def vector_cell(v: tuple[float, ...] | None) -> str:
    """A belief as one CSV cell (``repr`` floats: exact round trip), ``""`` for none."""
    return "" if v is None else "|".join(repr(float(x)) for x in v)


def row(t: Transition) -> list[str]:
    return [
        t.subject, str(t.game_id), str(t.step), str(t.state), str(t.action), repr(float(t.reward)),
        str(t.next_state), "1" if t.terminal else "0", repr(float(t.behaviour_prob)), str(t.level),
        str(t.game_score), str(t.fe_score), str(t.n_scr), "|".join(t.flags),
        vector_cell(t.belief), vector_cell(t.next_belief),
    ]


class TransitionsCsv:
    """Appends Transition rows to a CSV (header written once), flushed per row, mode 0600."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        new = not self.path.exists() or self.path.stat().st_size == 0
        fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
        self._file = os.fdopen(fd, "w", encoding="utf-8", newline="")
        self._csv = csv.writer(self._file, lineterminator="\n")
        if new:
            self._csv.writerow(COLUMNS)
            self._file.flush()

    def write(self, t: Transition) -> None:
        self._csv.writerow(row(t))
        self._file.flush()

    def close(self) -> None:
        if not self._file.closed:
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()


def to_csv_text(transitions: list[Transition]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    for t in transitions:
        w.writerow(row(t))
    return buf.getvalue()
