"""The transitions dataset: CSV and recordings in, stats out, d3rlpy HDF5 round trip."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from emobot import spaces
from emobot.cli import main
from emobot.errors import UserInputError
from emobot.events import EdaSamples, Transition
from emobot.learning import dataset
from emobot.learning.synthetic import synthetic_dataset
from emobot.recording.transitions import COLUMNS
from emobot.recording.writer import RecordingWriter


def _t(
    subject: str,
    game: int,
    step: int,
    state: int,
    action: int,
    reward: float,
    next_state: int,
    terminal: bool,
    t_ns: int = 0,
) -> Transition:
    return Transition(
        t_ns=t_ns,
        source="test",
        event_id=f"{subject}{game}{step}",
        subject=subject,
        game_id=game,
        step=step,
        state=state,
        action=action,
        reward=reward,
        next_state=next_state,
        terminal=terminal,
        behaviour_prob=1 / 9,
        level=3,
        game_score=0,
        fe_score=0,
        n_scr=0,
    )


def test_csv_round_trip_keeps_every_row(tmp_path: Path) -> None:
    """Writing and re-reading transitions.csv gives the same rows and the same content hash."""
    ds = synthetic_dataset(seed=1)
    p = dataset.write_csv(ds, tmp_path / "t.csv")
    assert p.read_text().splitlines()[0] == ",".join(COLUMNS)
    back = dataset.load(p)
    assert back.sha256() == ds.sha256()
    assert back.transitions() == ds.transitions()


def test_bad_csv_is_a_user_error_naming_file_and_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A wrong header or a bad cell is reported as FILE:LINE, exit code 2, no traceback."""
    bad = tmp_path / "bad.csv"
    bad.write_text("subject,episode\nS1,0\n")
    assert main(["dataset", "stats", str(bad)]) == 2
    assert f"{bad}:1" in capsys.readouterr().err
    rows = dataset.write_csv(
        synthetic_dataset(n_subjects=2, games_per_subject=1), tmp_path / "ok.csv"
    )
    lines = rows.read_text().splitlines()
    cells = lines[2].split(",")
    cells[COLUMNS.index("state")] = "18"  # out of range
    lines[2] = ",".join(cells)
    rows.write_text("\n".join(lines) + "\n")
    with pytest.raises(UserInputError, match=r"ok\.csv:3: state"):
        dataset.load(rows)


def test_build_from_recordings_reads_transitions_and_duration(tmp_path: Path) -> None:
    """`dataset build` collects recordings' Transition events; stats show the session length."""
    rec = tmp_path / "s1.jsonl"
    with RecordingWriter(rec, {"subject": "S1"}) as w:
        w.write(EdaSamples(t_ns=0, t0_ns=0, rate_hz=4.0, source="e4", event_id="e#0",
                           values_us=(0.3,)))
        w.write(_t("S1", 0, 0, 0, 4, 0.5, 3, False, t_ns=10**9))
        w.write(_t("S1", 0, 1, 3, 2, -1 / 3, 7, True, t_ns=2 * 10**9))
        w.write(EdaSamples(t_ns=120 * 10**9, t0_ns=120 * 10**9, rate_hz=4.0, source="e4",
                           event_id="e#1", values_us=(0.3,)))
    with rec.open("a") as f:
        f.write('{"kind": "transition", "t_ns"')  # torn last line: skipped, not fatal
    out = tmp_path / "ds.csv"
    assert main(["dataset", "build", str(rec), "-o", str(out)]) == 0
    ds = dataset.load(out)
    assert len(ds) == 2 and ds.subjects == ["S1"]
    assert ds.durations_s == {"S1": 120.0}
    assert dataset.stats(ds).duration_mean_min == pytest.approx(2.0)


def test_stats_match_hand_counts(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    """Steps per subject (mean ± sample sd), coverage of the 18×9 table and reward signs."""
    ts = [
        _t("A", 0, 0, 0, 0, 1.0, 1, False),
        _t("A", 0, 1, 1, 1, -1.0, 2, True),
        _t("B", 0, 0, 0, 0, 0.0, 5, False),
        _t("B", 0, 1, 5, 8, 1 / 3, 5, False),
        _t("B", 0, 2, 5, 8, 0.0, 5, False),
        _t("B", 0, 3, 5, 8, -1 / 3, 0, True),
    ]
    ds = dataset.from_transitions(ts)
    st = dataset.stats(ds)
    assert (st.steps_mean, st.steps_sd) == (3.0, pytest.approx(np.std([2, 4], ddof=1)))
    assert st.visited_pairs == 3 and st.coverage_pct == pytest.approx(100 * 3 / 162)
    assert st.reward_pct == pytest.approx(
        {"positive": 100 / 3, "negative": 100 / 3, "zero": 100 / 3}
    )
    assert st.visitation[5, 8] == 3 and st.visitation.sum() == 6
    p = dataset.write_csv(ds, tmp_path / "h.csv")
    assert main(["dataset", "stats", str(p)]) == 0
    text = capsys.readouterr().out
    assert "3.0 ± 1.4" in text and "2% of the 18×9" in text and "drw/neu/1" in text


def test_unchained_game_is_refused_with_its_location() -> None:
    """d3rlpy stores one observation per step, so next_state must be the next step's state."""
    ds = dataset.from_transitions(
        [_t("A", 2, 0, 0, 0, 0.0, 1, False), _t("A", 2, 1, 4, 1, 0.0, 2, True)]
    )
    with pytest.raises(UserInputError, match="subject 'A' game 2 step 0"):
        dataset.check_chained(ds)


def test_d3rlpy_hdf5_round_trip_gives_every_transition_back(tmp_path: Path) -> None:
    """Loaded with d3rlpy itself (action_size=9), the export yields exactly the logged steps."""
    from emobot.learning._d3rlpy import import_d3rlpy

    d3rlpy = import_d3rlpy()
    ds = synthetic_dataset(n_subjects=3, games_per_subject=2, seed=5)
    # plus one game that ended without a terminal row (an aborted session)
    extra = [_t("Z", 0, 0, 2, 7, 1 / 3, 9, False), _t("Z", 0, 1, 9, 3, -2 / 3, 11, False)]
    ds = dataset.from_transitions(ds.transitions() + extra)
    h5 = tmp_path / "d.h5"
    assert main(["dataset", "export", "--d3rlpy", str(h5), *_csv(ds, tmp_path)]) == 0

    with h5.open("rb") as f:
        episodes = d3rlpy.dataset.load(d3rlpy.dataset.Episode, f)
    buf = d3rlpy.dataset.ReplayBuffer(
        d3rlpy.dataset.InfiniteBuffer(), episodes=episodes, action_size=9
    )
    assert buf.dataset_info.action_size == 9
    assert len(episodes) == len(ds.episodes()) and buf.transition_count == len(ds)
    obs = spaces.all_observations()
    picker = d3rlpy.dataset.BasicTransitionPicker()
    for episode, ours in zip(episodes, ds.episodes(), strict=True):
        assert episode.terminated == bool(ds.terminal[ours.rows[-1]])
        for j, i in enumerate(ours.rows):
            tr = picker(episode, j)
            assert np.array_equal(tr.observation, obs[ds.state[i]])
            assert int(tr.action[0]) == ds.action[i]
            assert float(tr.reward[0]) == pytest.approx(ds.reward[i], abs=1e-7)
            assert bool(tr.terminal) == bool(ds.terminal[i])
            if not ds.terminal[i]:  # d3rlpy zeroes the terminal transition's next observation
                assert np.array_equal(tr.next_observation, obs[ds.next_state[i]])
    assert dataset.load_d3rlpy(h5).transition_count == len(ds)


def _csv(ds: dataset.TransitionsDataset, tmp_path: Path) -> list[str]:
    return [str(dataset.write_csv(ds, tmp_path / "in.csv"))]


def test_stats_json_output(synthetic_csv: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`--json` gives the numbers and the 18×9 table machine-readably."""
    assert main(["dataset", "stats", "--json", str(synthetic_csv)]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["n_subjects"] == 5 and np.array(data["visitation"]).shape == (18, 9)


def test_importing_d3rlpy_keeps_emobot_logging() -> None:
    """`import d3rlpy` reconfigures structlog; our import puts the CLI's configuration back."""
    import subprocess
    import sys

    code = (
        "import structlog\n"
        "from emobot import log\n"
        "log.configure(fmt='json', level='warning')\n"
        "before = structlog.get_config()\n"
        "from emobot.learning._d3rlpy import import_d3rlpy\n"
        "import_d3rlpy()\n"
        "after = structlog.get_config()\n"
        "assert type(after['processors'][-1]).__name__ == 'JSONRenderer', after['processors']\n"
        "assert after == before\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )
    assert done.returncode == 0, done.stderr[-1500:]
    assert "Gym has been unmaintained" not in done.stderr


def test_drop_flagged_splits_games_at_operator_steps() -> None:
    """Operator-chosen steps go; each game is split there so every segment still chains."""
    from emobot.events import Transition
    from emobot.learning.dataset import check_chained, drop_flagged, from_transitions

    def t(game: int, step: int, s: int, s2: int, flags=(), terminal=False) -> Transition:
        return Transition(t_ns=0, source="t", event_id=f"t#{game}.{step}", subject="S01",
                          game_id=game, step=step, state=s, action=1, reward=0.0, next_state=s2,
                          terminal=terminal, behaviour_prob=1 / 9 if not flags else 1.0, level=3,
                          game_score=0, fe_score=0, n_scr=0, flags=tuple(flags))

    ds = from_transitions(
        [
            t(0, 0, 1, 2),
            t(0, 1, 2, 3, ["operator_override"]),
            t(0, 2, 3, 4),
            t(0, 3, 4, 5, terminal=True),
            t(1, 0, 7, 8, ["operator_veto"]),
            t(1, 1, 8, 9, terminal=True),
        ]
    )
    out = drop_flagged(ds)
    assert len(out) == 4
    assert [(int(e.episode), len(e.rows)) for e in out.episodes()] == [(0, 1), (1, 2), (2, 1)]
    check_chained(out)
    assert not any("operator_override" in f or "operator_veto" in f for f in out.flags)
