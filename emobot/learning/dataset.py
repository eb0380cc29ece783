"""The transitions dataset (DESIGN §9): load, validate, describe, export to d3rlpy.

A dataset is the rows of ``transitions.csv`` (the file ``emobot run`` writes, columns exactly
:data:`emobot.recording.transitions.COLUMNS`) or the ``Transition`` events of recordings
(JSONL). Every command that takes a dataset accepts either, and several files at once.

Each row also carries the affect beliefs ``belief`` / ``next_belief`` (:mod:`emobot.belief`;
NaN where the source predates the filter), so one dataset serves both observation encodings:
``encoding = "onehot"`` (the paper's 8-slot one-hot of the state) and ``"belief"``
(:meth:`TransitionsDataset.with_encoding`, :meth:`TransitionsDataset.observations`).

Episodes are games: ``(subject, episode)`` is unique, rows are ordered by ``step``. Inside an
episode the transitions must chain (``next_state`` of step t is ``state`` of step t+1) because
the d3rlpy layout stores one observation per step; only the last row may be terminal.

The d3rlpy export (:func:`export_d3rlpy`) writes ``d3rlpy.dataset.dump``'s HDF5 layout, one
episode per game. A terminated game stores its T observations (d3rlpy gives the terminal
transition a zero next observation, it is never bootstrapped from). A game that ended without a
terminal row (aborted, recording cut) stores T + 1 observations, the last one with a dummy
action 0 and reward 0, ``terminated=False``: d3rlpy then yields exactly the T logged transitions
and bootstraps the last from its logged ``next_state``. d3rlpy infers ``action_size`` as the
largest logged action + 1, so load with ``action_size=9`` (:func:`load_d3rlpy`).
"""

from __future__ import annotations

import csv
import hashlib
import json
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from emobot import spaces
from emobot.errors import RecordingError, UserInputError
from emobot.recording.transitions import COLUMNS, LEGACY_COLUMNS, row

if TYPE_CHECKING:
    # pydantic's events (and structlog, below) are imported where rows are read or made: the
    # study's workers import this module for the arrays alone, before their first step
    from emobot.events import Transition

#: Sidecar written next to a built dataset: sources, session durations, sha256.
META_SUFFIX = ".meta.json"

_INT_COLUMNS = (
    "episode",
    "step",
    "state",
    "action",
    "next_state",
    "terminal",
    "level",
    "game_score",
    "fe_score",
    "n_scr",
)


@dataclass(frozen=True)
class Episode:
    """One game: its subject, its id within the subject, and its row indices in step order."""

    subject: str
    episode: int
    rows: np.ndarray

    @property
    def key(self) -> tuple[str, int]:
        return (self.subject, self.episode)


@dataclass(frozen=True)
class TransitionsDataset:
    """The transitions, column-wise, sorted by (subject, episode, step)."""

    subject: np.ndarray  # object (str)
    episode: np.ndarray  # int64
    step: np.ndarray
    state: np.ndarray
    action: np.ndarray
    reward: np.ndarray  # float64
    next_state: np.ndarray
    terminal: np.ndarray  # bool
    behaviour_prob: np.ndarray  # float64
    level: np.ndarray
    game_score: np.ndarray
    fe_score: np.ndarray
    n_scr: np.ndarray
    #: (n, 6) float64 affect beliefs at ``state`` / ``next_state`` (emobot.belief); NaN rows
    #: where the source has none (recorded before the belief filter existed)
    belief: np.ndarray
    next_belief: np.ndarray
    flags: tuple[tuple[str, ...], ...]
    #: Session duration in seconds per subject, when the source says (recordings do, CSV does not).
    durations_s: dict[str, float] = field(default_factory=dict)
    sources: tuple[str, ...] = ()
    #: the observation the learners see (``state.encoding``): ``onehot`` (the paper's 8-slot
    #: one-hot of the state) or ``belief`` (:func:`emobot.belief.observation`)
    encoding: str = "onehot"

    def __len__(self) -> int:
        return int(self.state.shape[0])

    @property
    def subjects(self) -> list[str]:
        """Subjects in sorted order."""
        return sorted(set(self.subject.tolist()))

    def episodes(self) -> list[Episode]:
        """The games, in (subject, episode) order."""
        out: list[Episode] = []
        if len(self) == 0:
            return out
        keys = list(zip(self.subject.tolist(), self.episode.tolist(), strict=True))
        start = 0
        for i in range(1, len(keys) + 1):
            if i == len(keys) or keys[i] != keys[start]:
                subj, ep = keys[start]
                out.append(Episode(subj, int(ep), np.arange(start, i)))
                start = i
        return out

    def subset(self, subjects: Iterable[str]) -> TransitionsDataset:
        """The rows of the given subjects (order kept)."""
        wanted = set(subjects)
        mask = np.array([s in wanted for s in self.subject.tolist()], dtype=bool)
        return self._take(np.flatnonzero(mask))

    def _take(self, idx: np.ndarray) -> TransitionsDataset:
        arrays = {name: getattr(self, name)[idx] for name in _ARRAY_FIELDS}
        return TransitionsDataset(
            **arrays,
            flags=tuple(self.flags[i] for i in idx.tolist()),
            durations_s={
                s: d for s, d in self.durations_s.items() if s in set(arrays["subject"].tolist())
            },
            sources=self.sources,
            encoding=self.encoding,
        )

    def with_encoding(self, encoding: str) -> TransitionsDataset:
        """The same rows, observed with ``encoding`` (``onehot`` or ``belief``).

        Raises:
            UserInputError: an unknown encoding, or ``belief`` on rows without beliefs.
        """
        if encoding not in ENCODINGS:
            raise UserInputError(
                f"encoding must be one of {', '.join(ENCODINGS)}, got {encoding!r}"
            )
        if encoding == "belief" and not self.has_belief:
            missing = int((~np.isfinite(self.belief).all(axis=1)).sum()) if len(self) else 0
            raise UserInputError(
                f"encoding belief: {missing or 'some'} of {len(self)} transitions carry no belief "
                "(recorded before the belief filter existed?); use encoding onehot"
            )
        return replace(self, encoding=encoding)

    def observations(self) -> tuple[np.ndarray, np.ndarray]:
        """``(obs, next_obs)``, float32 (n, 8), in this dataset's encoding."""
        if self.encoding == "belief":
            from emobot import belief

            return (
                belief.observations(self.state, self.belief),
                belief.observations(self.next_state, self.next_belief),
            )
        table = spaces.all_observations().astype(np.float32)
        return table[self.state], table[self.next_state]

    def initial_observations(self) -> np.ndarray:
        """The first observation of every game (float32 (games, 8))."""
        obs, _ = self.observations()
        return obs[[e.rows[0] for e in self.episodes()]]

    @property
    def has_belief(self) -> bool:
        """Every row carries both beliefs (the ``belief`` encoding can be used)."""
        return bool(len(self)) and bool(
            np.isfinite(self.belief).all() and np.isfinite(self.next_belief).all()
        )

    def transitions(self) -> list[Transition]:
        """The rows as ``Transition`` events (``t_ns`` 0, source ``emobot.learning``)."""
        from emobot.events import Transition

        return [
            Transition(
                t_ns=0,
                source="emobot.learning",
                event_id=f"dataset#{i}",
                subject=str(self.subject[i]),
                game_id=int(self.episode[i]),
                step=int(self.step[i]),
                state=int(self.state[i]),
                action=int(self.action[i]),
                reward=float(self.reward[i]),
                next_state=int(self.next_state[i]),
                terminal=bool(self.terminal[i]),
                behaviour_prob=float(self.behaviour_prob[i]),
                level=int(self.level[i]),
                game_score=int(self.game_score[i]),
                fe_score=int(self.fe_score[i]),
                n_scr=int(self.n_scr[i]),
                flags=self.flags[i],
                belief=_vec(self.belief[i]),
                next_belief=_vec(self.next_belief[i]),
            )
            for i in range(len(self))
        ]

    def sha256(self) -> str:
        """Content hash of the rows (the canonical CSV text), independent of the source format.

        Rows without any belief hash as the columns before the belief filter existed did, so a
        study made from such a dataset before then still resumes (its manifest's sha256).
        """
        legacy = not np.isfinite(self.belief).any() and not np.isfinite(self.next_belief).any()
        cols = LEGACY_COLUMNS if legacy else COLUMNS
        h = hashlib.sha256()
        h.update((",".join(cols) + "\n").encode())
        for t in self.transitions():
            h.update((",".join(row(t)[: len(cols)]) + "\n").encode())
        return h.hexdigest()


def _vec(v: np.ndarray) -> tuple[float, ...] | None:
    return None if not np.isfinite(v).all() else tuple(float(x) for x in v)


def _beliefs(vs: Sequence[tuple[float, ...] | None]) -> np.ndarray:
    out = np.full((len(vs), 6), np.nan, dtype=np.float64)
    for i, v in enumerate(vs):
        if v is not None:
            out[i] = v
    return out


#: ``state.encoding`` values
ENCODINGS = ("onehot", "belief")

_ARRAY_FIELDS = (
    "subject",
    "episode",
    "step",
    "state",
    "action",
    "reward",
    "next_state",
    "terminal",
    "behaviour_prob",
    "level",
    "game_score",
    "fe_score",
    "n_scr",
    "belief",
    "next_belief",
)


# --------------------------------------------------------------------------- building


def from_transitions(
    transitions: Sequence[Transition],
    *,
    durations_s: dict[str, float] | None = None,
    sources: Sequence[str] = (),
) -> TransitionsDataset:
    """Build (sort and validate) a dataset from ``Transition`` events.

    Raises:
        UserInputError: duplicate (subject, episode, step), a terminal row that is not its
            game's last, or an empty input.
    """
    if not transitions:
        raise UserInputError(f"no transitions in {', '.join(sources) or 'the input'}")
    ts = sorted(transitions, key=lambda t: (t.subject, t.game_id, t.step))
    ds = TransitionsDataset(
        subject=np.array([t.subject for t in ts], dtype=object),
        episode=np.array([t.game_id for t in ts], dtype=np.int64),
        step=np.array([t.step for t in ts], dtype=np.int64),
        state=np.array([t.state for t in ts], dtype=np.int64),
        action=np.array([t.action for t in ts], dtype=np.int64),
        reward=np.array([t.reward for t in ts], dtype=np.float64),
        next_state=np.array([t.next_state for t in ts], dtype=np.int64),
        terminal=np.array([t.terminal for t in ts], dtype=bool),
        behaviour_prob=np.array([t.behaviour_prob for t in ts], dtype=np.float64),
        level=np.array([t.level for t in ts], dtype=np.int64),
        game_score=np.array([t.game_score for t in ts], dtype=np.int64),
        fe_score=np.array([t.fe_score for t in ts], dtype=np.int64),
        n_scr=np.array([t.n_scr for t in ts], dtype=np.int64),
        belief=_beliefs([t.belief for t in ts]),
        next_belief=_beliefs([t.next_belief for t in ts]),
        flags=tuple(tuple(t.flags) for t in ts),
        durations_s=dict(durations_s or {}),
        sources=tuple(sources),
    )
    _validate(ds)
    return ds


def _validate(ds: TransitionsDataset) -> None:
    for ep in ds.episodes():
        steps = ds.step[ep.rows]
        dup = steps[1:][steps[1:] == steps[:-1]]
        if dup.size:
            raise UserInputError(
                f"subject {ep.subject!r} game {ep.episode}: step {int(dup[0])} appears twice "
                "(the same game in two files?)"
            )
        term = np.flatnonzero(ds.terminal[ep.rows])
        if term.size and term[0] != ep.rows.size - 1:
            raise UserInputError(
                f"subject {ep.subject!r} game {ep.episode}: terminal at step "
                f"{int(steps[term[0]])} but the game goes on to step {int(steps[-1])}"
            )


def check_chained(ds: TransitionsDataset) -> None:
    """Require ``next_state[t] == state[t+1]`` inside every game (the d3rlpy layout needs it).

    Raises:
        UserInputError: naming the subject, game and step that break the chain.
    """
    for ep in ds.episodes():
        r = ep.rows
        bad = np.flatnonzero(ds.next_state[r[:-1]] != ds.state[r[1:]])
        if bad.size:
            i = r[bad[0]]
            raise UserInputError(
                f"subject {ep.subject!r} game {ep.episode} step {int(ds.step[i])}: next_state "
                f"{int(ds.next_state[i])} but the next step starts in state {int(ds.state[i + 1])}"
            )
        if ds.encoding == "belief":
            off = ~np.isclose(ds.next_belief[r[:-1]], ds.belief[r[1:]], rtol=0, atol=1e-9).all(
                axis=1
            )
            if off.any():
                i = r[np.flatnonzero(off)[0]]
                raise UserInputError(
                    f"subject {ep.subject!r} game {ep.episode} step {int(ds.step[i])}: next_belief "
                    "differs from the belief the next step starts with"
                )


def load(paths: str | Path | Sequence[str | Path]) -> TransitionsDataset:
    """Load a dataset from CSV files (``transitions.csv``), recordings (``*.jsonl``) and/or XDF
    files holding emobot's marker stream (``*.xdf``, e.g. recorded by LabRecorder).

    A CSV's sidecar ``FILE.meta.json`` (written by ``emobot dataset build``) supplies session
    durations when present.

    Raises:
        UserInputError: a missing file, a wrong header, or a bad value (message names file:line).
        RecordingError: a recording that cannot be opened.
    """
    if isinstance(paths, str | Path):
        paths = [paths]
    if not paths:
        raise UserInputError("no dataset files given")
    transitions: list[Transition] = []
    durations: dict[str, float] = {}
    for p in map(Path, paths):
        if not p.exists():
            raise UserInputError(f"{p}: no such file")
        if p.name.endswith((".jsonl", ".jsonl.gz")):
            ts, dur = _read_recording(p)
        elif p.suffix.lower() == ".xdf":
            ts, dur = _read_xdf(p)
        else:
            ts, dur = _read_csv(p), _read_meta_durations(p)
        transitions.extend(ts)
        for s, d in dur.items():
            durations[s] = durations.get(s, 0.0) + d
    return from_transitions(transitions, durations_s=durations, sources=[str(p) for p in paths])


def _read_csv(path: Path) -> list[Transition]:
    from emobot.events import Transition

    out: list[Transition] = []
    with path.open(newline="", encoding="utf-8") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None or tuple(header) not in (COLUMNS, LEGACY_COLUMNS):
            raise UserInputError(
                f"{path}:1: not a transitions CSV: the header must be exactly {','.join(COLUMNS)}"
                f" (or, without the beliefs, {','.join(LEGACY_COLUMNS)})"
            )
        cols = tuple(header)
        for lineno, cells in enumerate(reader, start=2):
            if not cells:
                continue
            if len(cells) != len(cols):
                raise UserInputError(
                    f"{path}:{lineno}: {len(cells)} columns, expected {len(cols)}"
                )
            rec: dict[str, Any] = dict(zip(cols, cells, strict=True))
            try:
                for c in _INT_COLUMNS:
                    rec[c] = int(rec[c])
                rec["reward"] = float(rec["reward"])
                rec["behaviour_prob"] = float(rec["behaviour_prob"])
            except ValueError as err:
                raise UserInputError(f"{path}:{lineno}: {err}") from None
            if rec["terminal"] not in (0, 1):
                raise UserInputError(
                    f"{path}:{lineno}: terminal must be 0 or 1, got {rec['terminal']}"
                )
            flags = tuple(x for x in rec.pop("flags").split("|") if x)
            for c in ("belief", "next_belief"):
                rec[c] = _parse_belief(rec.get(c, ""), f"{path}:{lineno}: {c}")
            try:
                out.append(
                    Transition(
                        t_ns=0,
                        source="transitions.csv",
                        event_id=f"{path.name}:{lineno}",
                        game_id=rec.pop("episode"),
                        terminal=bool(rec.pop("terminal")),
                        flags=flags,
                        **rec,
                    )
                )
            except Exception as err:  # pydantic.ValidationError: ranges (state < 18, ...)
                raise UserInputError(f"{path}:{lineno}: {_first_error(err)}") from None
    return out


def _parse_belief(cell: str, where: str) -> tuple[float, ...] | None:
    """A belief cell: empty, or 6 ``|``-separated probabilities summing to 1."""
    if not cell:
        return None
    try:
        v = tuple(float(x) for x in cell.split("|"))
    except ValueError:
        raise UserInputError(f"{where}: not numbers: {cell[:60]!r}") from None
    if len(v) != 6 or not all(np.isfinite(v)) or min(v) < 0 or abs(sum(v) - 1.0) > 1e-4:
        raise UserInputError(f"{where}: must be 6 probabilities summing to 1, got {cell[:80]!r}")
    return v


def _first_error(err: Exception) -> str:
    errors = getattr(err, "errors", None)
    if callable(errors):
        first = errors()[0]
        return f"{'.'.join(str(p) for p in first['loc'])}: {first['msg']}"
    return str(err)


def _read_meta_durations(path: Path) -> dict[str, float]:
    meta = path.with_name(path.name + META_SUFFIX)
    if not meta.exists():
        return {}
    try:
        data = json.loads(meta.read_text())
        return {str(k): float(v) for k, v in data.get("durations_s", {}).items()}
    except (ValueError, AttributeError, TypeError) as err:
        raise UserInputError(f"{meta}: not a dataset sidecar: {err}") from None


def _read_recording(path: Path) -> tuple[list[Transition], dict[str, float]]:
    import structlog

    from emobot.events import Transition
    from emobot.recording.reader import read_recording

    rec = read_recording(path)
    transitions: list[Transition] = []
    first_ns: int | None = None
    last_ns: int | None = None
    for ev in rec:
        first_ns = ev.t_ns if first_ns is None else min(first_ns, ev.t_ns)
        last_ns = ev.t_ns if last_ns is None else max(last_ns, ev.t_ns)
        if isinstance(ev, Transition):
            transitions.append(ev)
    log = structlog.get_logger("emobot.learning.dataset")
    for p in rec.problems:
        log.warning(
            "dataset.recording_line_skipped", file=str(path), line=p.line, problem=p.message
        )
    subjects = {t.subject for t in transitions}
    header_subject = rec.header.get("subject")
    if len(subjects) > 1:
        raise RecordingError(
            f"{path}: transitions of several subjects {sorted(subjects)} in one recording"
        )
    durations: dict[str, float] = {}
    subject = next(iter(subjects), header_subject)
    if subject is not None and first_ns is not None and last_ns is not None:
        durations[str(subject)] = (last_ns - first_ns) / 1e9
    return transitions, durations


OPERATOR_FLAGS = ("operator_accept", "operator_override", "operator_veto")


def drop_flagged(
    ds: TransitionsDataset, flags: Sequence[str] = OPERATOR_FLAGS
) -> TransitionsDataset:
    """The dataset without the steps carrying any of ``flags`` (e.g. the operator's choices).

    Dropping a step from the middle of a game breaks its chain (``next_state`` of the step
    before no longer leads to the step after), so each game is split there into segments; the
    segments get new consecutive episode numbers per subject and end without ``terminal`` where
    a dropped step followed (a truncated segment, as d3rlpy's timeouts are).
    """
    banned = set(flags)
    keep: list[int] = []
    episode = ds.episode.copy()
    for subject in ds.subjects:
        next_id = 0
        for ep in (e for e in ds.episodes() if e.subject == subject):
            segment: list[int] = []
            for i in ep.rows.tolist():
                if banned & set(ds.flags[i]):
                    if segment:
                        episode[segment] = next_id
                        keep += segment
                        next_id += 1
                    segment = []
                else:
                    segment.append(i)
            if segment:
                episode[segment] = next_id
                keep += segment
                next_id += 1
    idx = np.asarray(sorted(keep), dtype=np.int64)
    out = ds._take(idx)  # the same module's helper
    return TransitionsDataset(
        **{name: getattr(out, name) for name in _ARRAY_FIELDS if name != "episode"},
        episode=episode[idx], flags=out.flags, durations_s=out.durations_s, sources=out.sources,
        encoding=out.encoding,
    )


def _read_xdf(path: Path) -> tuple[list[Transition], dict[str, float]]:
    """Transitions from the ``emobot-markers`` stream of an XDF file (LabRecorder's format)."""
    from emobot.events import SessionEnded, SessionStarted, Transition
    from emobot.recording.xdf import read_marker_events

    transitions: list[Transition] = []
    started: dict[str, int] = {}
    durations: dict[str, float] = {}
    for ev in read_marker_events(path):
        if isinstance(ev, Transition):
            transitions.append(ev)
        elif isinstance(ev, SessionStarted):
            started[ev.subject] = ev.t_ns
        elif isinstance(ev, SessionEnded) and ev.subject in started:
            t0 = started.pop(ev.subject)
            durations[ev.subject] = durations.get(ev.subject, 0.0) + (ev.t_ns - t0) / 1e9
    if not transitions:
        raise UserInputError(f"{path}: its emobot-markers stream holds no transitions")
    return transitions, durations


def write_csv(ds: TransitionsDataset, path: str | Path) -> Path:
    """Write the dataset as ``transitions.csv`` plus its ``.meta.json`` sidecar."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    with p.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(COLUMNS)
        for t in ds.transitions():
            w.writerow(row(t))
    meta = {
        "sha256": ds.sha256(),
        "sources": list(ds.sources),
        "durations_s": ds.durations_s,
        "n_transitions": len(ds),
        "spaces_version": spaces.SPACES_VERSION,
    }
    p.with_name(p.name + META_SUFFIX).write_text(json.dumps(meta, indent=2) + "\n")
    return p


# --------------------------------------------------------------------------- statistics


def discounted_return(rewards: np.ndarray, gamma: float) -> float:
    """sum_t gamma^t r_t."""
    r = np.asarray(rewards, dtype=np.float64)
    return float(np.sum(r * gamma ** np.arange(r.size)))


def visitation(ds: TransitionsDataset) -> np.ndarray:
    """The 18x9 state-action visit counts."""
    table = np.zeros((spaces.N_STATES, spaces.N_ACTIONS), dtype=np.int64)
    np.add.at(table, (ds.state, ds.action), 1)
    return table


def reward_sign(reward: np.ndarray) -> np.ndarray:
    """-1, 0, +1 per reward; |r| < 1e-9 counts as zero (rewards are thirds, never that small)."""
    r = np.asarray(reward, dtype=np.float64)
    return np.where(np.abs(r) < 1e-9, 0, np.sign(r)).astype(np.int64)


@dataclass(frozen=True)
class DatasetStats:
    """The paper's §IV-B numbers, plus the visitation table."""

    n_transitions: int
    n_subjects: int
    n_episodes: int
    steps_per_subject: dict[str, int]
    steps_mean: float
    steps_sd: float  # sample sd (ddof=1), as "46.4 ± 11.6" in the paper
    coverage_pct: float
    visited_pairs: int
    reward_pct: dict[str, float]  # positive / negative / zero
    reward_counts_by_subject: dict[str, dict[str, int]]
    duration_mean_min: float | None
    duration_sd_min: float | None
    visitation: np.ndarray

    def to_json(self) -> dict[str, Any]:
        d = {k: v for k, v in self.__dict__.items() if k != "visitation"}
        d["visitation"] = self.visitation.tolist()
        return d


def stats(ds: TransitionsDataset) -> DatasetStats:
    """Describe a dataset the way the paper's §IV-B does."""
    per_subject = Counter(ds.subject.tolist())
    counts = np.array([per_subject[s] for s in ds.subjects], dtype=np.float64)
    table = visitation(ds)
    sign = reward_sign(ds.reward)
    n = max(len(ds), 1)
    by_subject: dict[str, dict[str, int]] = {}
    for s in ds.subjects:
        sg = sign[ds.subject == s]
        by_subject[s] = {
            "positive": int((sg > 0).sum()),
            "negative": int((sg < 0).sum()),
            "zero": int((sg == 0).sum()),
        }
    durs = np.array([ds.durations_s[s] / 60 for s in ds.subjects if s in ds.durations_s])
    return DatasetStats(
        n_transitions=len(ds),
        n_subjects=len(per_subject),
        n_episodes=len(ds.episodes()),
        steps_per_subject={s: per_subject[s] for s in ds.subjects},
        steps_mean=float(counts.mean()) if counts.size else 0.0,
        steps_sd=float(counts.std(ddof=1)) if counts.size > 1 else 0.0,
        coverage_pct=100.0 * float((table > 0).sum()) / table.size,
        visited_pairs=int((table > 0).sum()),
        reward_pct={
            "positive": 100.0 * float((sign > 0).sum()) / n,
            "negative": 100.0 * float((sign < 0).sum()) / n,
            "zero": 100.0 * float((sign == 0).sum()) / n,
        },
        reward_counts_by_subject=by_subject,
        duration_mean_min=float(durs.mean()) if durs.size else None,
        duration_sd_min=float(durs.std(ddof=1)) if durs.size > 1 else (0.0 if durs.size else None),
        visitation=table,
    )


_GS_SHORT = {"winning": "win", "losing": "los", "drawing": "drw"}
_FE_SHORT = {"angry": "ang", "happy": "hap", "neutral": "neu"}
_DA_SHORT = {"harder": "+", "easier": "-", "constant": "="}


def state_label(s: int) -> str:
    """Short label of a state, e.g. ``win/hap/1`` (PA 1 = present)."""
    gs, fe, pa = spaces.state_components(s)
    return f"{_GS_SHORT[gs]}/{_FE_SHORT[fe]}/{int(pa == 'present')}"


def action_label(a: int) -> str:
    """Short label of an action, e.g. ``hap+`` (happy face, harder)."""
    fd, da = spaces.action_components(a)
    return f"{_FE_SHORT[fd]}{_DA_SHORT[da]}"


def format_stats(st: DatasetStats) -> str:
    """Human-readable stats with the 18x9 visitation table."""
    lines = [
        f"transitions        {st.n_transitions} ({st.n_subjects} subjects, {st.n_episodes} games)",
        f"steps per subject  {st.steps_mean:.1f} ± {st.steps_sd:.1f}  "
        + " ".join(f"{s}={n}" for s, n in st.steps_per_subject.items()),
        f"coverage           {st.coverage_pct:.0f}% of the 18×9 state-action pairs "
        f"({st.visited_pairs}/{spaces.N_STATES * spaces.N_ACTIONS})",
        "rewards            "
        + ", ".join(f"{st.reward_pct[k]:.0f}% {k}" for k in ("positive", "negative", "zero")),
    ]
    if st.duration_mean_min is None:
        lines.append("session duration   n/a (not in the source; recordings carry it)")
    else:
        lines.append(
            f"session duration   {st.duration_mean_min:.1f} ± {st.duration_sd_min or 0:.1f} min"
        )
    lines += [
        "",
        "visitation: rows state GS/FE/PA (PA 1 = SCR present), columns action FD with DA "
        "(+ harder, - easier, = constant)",
    ]
    w0 = max(len(state_label(s)) for s in range(spaces.N_STATES))
    lines.append(
        " " * w0 + "".join(action_label(a).rjust(6) for a in range(spaces.N_ACTIONS)) + "  total"
    )
    for s in range(spaces.N_STATES):
        cells = "".join(str(int(v)).rjust(6) for v in st.visitation[s])
        lines.append(f"{state_label(s).ljust(w0)}{cells}  {int(st.visitation[s].sum()):5d}")
    totals = "".join(str(int(v)).rjust(6) for v in st.visitation.sum(axis=0))
    lines.append(f"{'total'.ljust(w0)}{totals}  {int(st.visitation.sum()):5d}")
    return "\n".join(lines)


# --------------------------------------------------------------------------- d3rlpy


def d3rlpy_episodes(ds: TransitionsDataset) -> list[Any]:
    """The games as ``d3rlpy.dataset.Episode`` objects (layout in the module docstring).

    Raises:
        UserInputError: when the transitions of a game do not chain (see :func:`check_chained`).
    """
    from emobot.learning._d3rlpy import import_d3rlpy

    d3rlpy = import_d3rlpy()
    check_chained(ds)
    obs_all, next_all = ds.observations()
    episodes = []
    for ep in ds.episodes():
        r = ep.rows
        terminated = bool(ds.terminal[r[-1]])
        obs = obs_all[r]
        actions = ds.action[r]
        rewards = ds.reward[r]
        if not terminated:
            obs = np.concatenate([obs, next_all[r[-1:]]])
            actions = np.append(actions, 0)
            rewards = np.append(rewards, 0.0)
        episodes.append(
            d3rlpy.dataset.Episode(
                observations=obs.astype(np.float32),
                actions=actions.astype(np.int32).reshape(-1, 1),
                rewards=rewards.astype(np.float32).reshape(-1, 1),
                terminated=terminated,
            )
        )
    return episodes


def replay_buffer(episodes: Sequence[Any]) -> Any:
    """A d3rlpy ``ReplayBuffer`` over ``episodes``: ``action_size=9``, explicit signatures."""
    from emobot.learning._d3rlpy import import_d3rlpy

    d3rlpy = import_d3rlpy()
    sig = d3rlpy.dataset.Signature
    return d3rlpy.dataset.ReplayBuffer(
        d3rlpy.dataset.InfiniteBuffer(),
        episodes=list(episodes),
        observation_signature=sig(dtype=[np.dtype(np.float32)], shape=[(spaces.OBS_SIZE,)]),
        action_signature=sig(dtype=[np.dtype(np.int32)], shape=[(1,)]),
        reward_signature=sig(dtype=[np.dtype(np.float32)], shape=[(1,)]),
        action_space=d3rlpy.constants.ActionSpace.DISCRETE,
        action_size=spaces.N_ACTIONS,
    )


def export_d3rlpy(ds: TransitionsDataset, path: str | Path) -> Path:
    """Write the dataset in ``d3rlpy.dataset.dump``'s HDF5 layout, one episode per game."""
    from emobot.learning._d3rlpy import import_d3rlpy

    d3rlpy = import_d3rlpy()
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    # h5py's file-object driver reads back what it writes: "wb" alone fails.
    with p.open("w+b") as f:
        d3rlpy.dataset.dump(d3rlpy_episodes(ds), f)
    return p


def load_d3rlpy(path: str | Path) -> Any:
    """Load an exported file as a d3rlpy ``ReplayBuffer`` with ``action_size=9``.

    (``ReplayBuffer.load`` takes no ``action_size`` and would infer max(action)+1.)
    """
    from emobot.learning._d3rlpy import import_d3rlpy

    d3rlpy = import_d3rlpy()
    with Path(path).open("rb") as f:
        episodes = d3rlpy.dataset.load(d3rlpy.dataset.Episode, f)
    return replay_buffer(episodes)
