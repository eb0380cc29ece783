"""The dataset summary the paper gives in §IV-B, computed from transitions (no pandas/torch)."""

from __future__ import annotations

import csv
import math
from collections import Counter, defaultdict
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

from emobot.errors import UserInputError
from emobot.recording.transitions import COLUMNS, LEGACY_COLUMNS
from emobot.spaces import N_ACTIONS, N_STATES


@dataclass(frozen=True)
class Row:
    subject: str
    episode: int
    step: int
    state: int
    action: int
    reward: float
    next_state: int
    terminal: bool


def read_transitions_csv(path: str | Path) -> list[Row]:
    """Rows of a ``transitions.csv``; a malformed row is an error naming file:line and column."""
    p = Path(path)
    try:
        f = p.open(newline="", encoding="utf-8")
    except FileNotFoundError:
        raise UserInputError(f"{p}: no such file") from None
    rows = []
    with f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None or tuple(header) not in (COLUMNS, LEGACY_COLUMNS):
            raise UserInputError(
                f"{p}:1: not a transitions file (expected columns {','.join(COLUMNS)})"
            )
        cols = tuple(header)
        for lineno, rec in enumerate(reader, start=2):
            if not rec:
                continue
            if len(rec) != len(cols):
                raise UserInputError(f"{p}:{lineno}: expected {len(cols)} columns, got {len(rec)}")
            d = dict(zip(cols, rec, strict=True))
            try:
                rows.append(Row(d["subject"], int(d["episode"]), int(d["step"]), int(d["state"]),
                                int(d["action"]), float(d["reward"]), int(d["next_state"]),
                                d["terminal"] == "1"))
            except ValueError as err:
                raise UserInputError(f"{p}:{lineno}: {err}") from None
    return rows


def _mean_sd(xs: list[float]) -> tuple[float, float]:
    if not xs:
        return (0.0, 0.0)
    m = sum(xs) / len(xs)
    sd = math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1)) if len(xs) > 1 else 0.0
    return (m, sd)


def summarize(
    rows: Iterable[Row], durations_s: Mapping[str, float] | None = None
) -> dict[str, object]:
    """Steps per subject, coverage of the 18x9 table, reward signs, session minutes."""
    rows = list(rows)
    per_subject: Counter[str] = Counter(r.subject for r in rows)
    episodes = {(r.subject, r.episode) for r in rows}
    pairs = {(r.state, r.action) for r in rows}
    pos = sum(r.reward > 0 for r in rows)
    neg = sum(r.reward < 0 for r in rows)
    zero = len(rows) - pos - neg
    n = max(len(rows), 1)
    steps_m, steps_sd = _mean_sd([float(v) for v in per_subject.values()])
    out: dict[str, object] = {
        "subjects": len(per_subject),
        "games": len(episodes),
        "transitions": len(rows),
        "steps_per_subject_mean": round(steps_m, 2),
        "steps_per_subject_sd": round(steps_sd, 2),
        "state_action_coverage_pct": round(100.0 * len(pairs) / (N_STATES * N_ACTIONS), 1),
        "states_visited": len({r.state for r in rows}),
        "reward_positive_pct": round(100.0 * pos / n, 1),
        "reward_negative_pct": round(100.0 * neg / n, 1),
        "reward_zero_pct": round(100.0 * zero / n, 1),
    }
    if durations_s:
        mins = [v / 60.0 for v in durations_s.values()]
        m, sd = _mean_sd(mins)
        out["session_minutes_mean"] = round(m, 1)
        out["session_minutes_sd"] = round(sd, 1)
    return out


def visitation(rows: Iterable[Row]) -> list[list[int]]:
    """The 18x9 count table of (state, action)."""
    table = [[0] * N_ACTIONS for _ in range(N_STATES)]
    for r in rows:
        table[r.state][r.action] += 1
    return table


def format_summary(s: Mapping[str, object]) -> str:
    lines = [
        f"subjects: {s['subjects']}   games: {s['games']}   transitions: {s['transitions']}",
        f"steps per subject: {s['steps_per_subject_mean']} ± {s['steps_per_subject_sd']}",
    ]
    if "session_minutes_mean" in s:
        lines.append(
            f"session duration: {s['session_minutes_mean']} ± {s['session_minutes_sd']} min "
            "(simulated)"
        )
    lines += [
        f"state-action coverage: {s['state_action_coverage_pct']}% of 162 pairs "
        f"({s['states_visited']}/18 states visited)",
        f"rewards: {s['reward_positive_pct']}% positive, {s['reward_negative_pct']}% negative, "
        f"{s['reward_zero_pct']}% zero",
    ]
    return "\n".join(lines)


def group_by_subject(rows: Iterable[Row]) -> dict[str, list[Row]]:
    out: dict[str, list[Row]] = defaultdict(list)
    for r in rows:
        out[r.subject].append(r)
    return dict(out)
