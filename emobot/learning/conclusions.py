"""Do the paper's conclusions hold across seeds and simulator datasets? (issue 18)

The paper draws three conclusions from one dataset and one seed per run (§V-A/B):

1. **CQL closest to the ground truth** — "CQL produced the predictions that clustered closest to
   the ground truth line": here, CQL has the lowest mean |V̂(s0) − GT| over its configurations of
   every algorithm in the study;
2. **NFQ diverging** — "NFQ shows the highest variance … severe instability": NFQ has the
   highest standard deviation of V̂(s0) across the grid (Table II's STD) of every algorithm;
3. **DDQN and BCQ most robust** — "DDQN and BCQ show the lowest standard deviation": they are
   the two algorithms of lowest Table II STD.

A *unit* is one (dataset, seed repetition) pair: a study run with ``--seeds K`` gives K units,
each scored on its own repetition (every configuration's folds-averaged V̂ of that seed, as in
:mod:`emobot.learning.report`). :func:`run_grid` makes the datasets: ``emobot run`` of the
simulator under each given configuration (user-model setting) and simulator seed, then the
study on each. The report says, per conclusion, in how many units it holds, with the numbers
of every unit (a conclusion needing an algorithm the study lacks is "not testable" there).
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from emobot.errors import UserInputError
from emobot.learning.engines import SHORT_NAMES
from emobot.learning.report import config_scores
from emobot.learning.study import ResultsStore

_LOGGER = structlog.get_logger("emobot.learning.conclusions")

CONCLUSIONS: tuple[tuple[str, str], ...] = (
    ("cql_closest", "CQL closest to the ground truth (lowest mean |V̂(s0) − GT| over the grid)"),
    ("nfq_diverges", "NFQ diverging (highest STD of V̂(s0) over the grid)"),
    ("ddqn_bcq_robust", "DDQN and BCQ most robust (the two lowest STDs of V̂(s0) over the grid)"),
)


def unit_stats(store: ResultsStore) -> list[dict[str, Any]]:
    """Per seed repetition of a study: each algorithm's mean |V̂ − GT| and STD of V̂ over the
    configurations (configurations with every fold of that seed finished)."""
    manifest = store.manifest()
    scores, _ = config_scores(store.runs(), manifest["protocol"]["n_folds"])
    seeds = sorted({j for s in scores for j in s.seed_v_hat})
    units = []
    for j in seeds:
        per_algo: dict[str, dict[str, float]] = {}
        for algo in sorted({s.algo for s in scores}):
            mine = [s for s in scores if s.algo == algo and j in s.seed_v_hat]
            if not mine:
                continue
            v = np.array([s.seed_v_hat[j] for s in mine])
            err = np.array([abs(s.seed_v_hat[j] - s.truth) for s in mine])
            per_algo[SHORT_NAMES[algo]] = {
                "n_configs": int(v.size),
                "mean_abs_error": float(err.mean()),
                "std": float(v.std(ddof=1)) if v.size > 1 else 0.0,
            }
        units.append({"study": str(store.root), "seed_index": j, "algorithms": per_algo})
    return units


def evaluate_unit(per_algo: dict[str, dict[str, float]]) -> dict[str, dict[str, Any]]:
    """The three conclusions on one unit: ``holds`` True/False, or None (not testable)."""
    out: dict[str, dict[str, Any]] = {}
    names = sorted(per_algo)
    by_err = sorted(names, key=lambda a: per_algo[a]["mean_abs_error"])
    by_std = sorted(names, key=lambda a: per_algo[a]["std"])
    multi = all(per_algo[a]["n_configs"] > 1 for a in names)

    def result(
        needed: Sequence[str], holds: Callable[[], bool], numbers: dict[str, Any]
    ) -> dict[str, Any]:
        if not set(needed) <= set(names) or len(names) < len(needed) + 1:
            return {"holds": None, "why": f"needs {', '.join(needed)} and another algorithm"}
        return {"holds": bool(holds()), **numbers}

    out["cql_closest"] = result(
        ["CQL"], lambda: by_err[0] == "CQL",
        {"closest": by_err[0] if names else None,
         "mean_abs_error": {a: per_algo[a]["mean_abs_error"] for a in names}},
    )
    std_numbers = {"std": {a: per_algo[a]["std"] for a in names}}
    if not multi:
        why = "an STD over the grid needs at least 2 configurations per algorithm"
        out["nfq_diverges"] = {"holds": None, "why": why}
        out["ddqn_bcq_robust"] = {"holds": None, "why": why}
        return out
    out["nfq_diverges"] = result(
        ["NFQ"], lambda: by_std[-1] == "NFQ", {"highest_std": by_std[-1], **std_numbers}
    )
    out["ddqn_bcq_robust"] = result(
        ["DDQN", "BCQ"], lambda: set(by_std[:2]) == {"DDQN", "BCQ"},
        {"lowest_two_std": by_std[:2], **std_numbers},
    )
    return out


def conclusions(studies: Sequence[str | Path]) -> dict[str, Any]:
    """Every unit of the given studies and, per conclusion, in how many units it holds.

    Raises:
        UserInputError: a directory that is not a study, or no finished configuration at all.
    """
    units = []
    for d in studies:
        store = ResultsStore(d)
        if not store.exists():
            raise UserInputError(f"{d}: not a study (no manifest.json)")
        for u in unit_stats(store):
            u["conclusions"] = evaluate_unit(u["algorithms"])
            units.append(u)
    if not units:
        raise UserInputError("no finished configuration in the given studies")
    summary = []
    for key, text in CONCLUSIONS:
        verdicts = [u["conclusions"][key]["holds"] for u in units]
        tested = [v for v in verdicts if v is not None]
        summary.append({
            "conclusion": key, "text": text, "holds": sum(tested), "tested": len(tested),
            "units": len(units),
        })
    return {"summary": summary, "units": units, "studies": [str(d) for d in studies]}


def _cell(text: str) -> str:
    """A Markdown table cell (``|`` escaped: |V̂ − GT| would split the row)."""
    return text.replace("|", "\\|")


def _fmt_numbers(c: dict[str, Any]) -> str:
    if c["holds"] is None:
        return f"not testable ({c['why']})"
    nums = c.get("mean_abs_error") or c.get("std") or {}
    key = "|V̂−GT|" if "mean_abs_error" in c else "STD"
    ranked = sorted(nums.items(), key=lambda kv: kv[1])
    return ("holds" if c["holds"] else "fails") + f"; {key}: " + ", ".join(
        f"{a} {v:.3g}" for a, v in ranked)


def write_conclusions(result: dict[str, Any], out_dir: str | Path) -> list[Path]:
    """``conclusions.md`` (the section) and ``conclusions.json``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    md = ["## Conclusions across seeds and datasets", "",
          f"Each of the paper's conclusions, tested on {len(result['units'])} units (a simulator "
          "dataset × a seed repetition of the study):", "",
          "| Conclusion | Holds in |", "|:---|---:|"]
    for s in result["summary"]:
        md.append(
            f"| {_cell(s['text'])} | {s['holds']} of {s['tested']}"
            + (f" ({s['units'] - s['tested']} not testable)" if s["tested"] < s["units"] else "")
            + " |"
        )
    md += ["", "Per unit (algorithms ranked by the figure the conclusion uses):", ""]
    for u in result["units"]:
        md.append(f"- `{u['study']}` seed {u['seed_index']}:")
        for key, _text in CONCLUSIONS:
            md.append(f"  - {key}: {_fmt_numbers(u['conclusions'][key])}")
    paths = [out / "conclusions.md", out / "conclusions.json"]
    paths[0].write_text("\n".join(md) + "\n")
    paths[1].write_text(json.dumps(result, indent=2) + "\n")
    return paths


def run_grid(
    out_dir: str | Path,
    *,
    sim_seeds: Sequence[int],
    sim_configs: Sequence[Path | None] = (None,),
    subjects: int = 5,
    study_kwargs: dict[str, Any] | None = None,
) -> list[Path]:
    """Simulate a dataset per (config, seed), run the study on each; returns the study dirs.

    ``OUT/data/cK-seedS/`` holds ``emobot run``'s output (kept: a rerun reuses it) and
    ``OUT/studies/cK-seedS/`` the study (resumed by a rerun).
    """
    from emobot.learning import dataset, study

    root = Path(out_dir)
    dirs = []
    for k, cfg in enumerate(sim_configs):
        for seed in sim_seeds:
            name = f"c{k}-seed{seed}"
            data_dir = root / "data" / name
            csv_path = data_dir / "transitions.csv"
            if not csv_path.is_file():
                cmd = [sys.executable, "-m", "emobot.cli", "--log-level", "warning", "run",
                       *(["--config", str(cfg)] if cfg is not None else []),
                       "--subjects", str(subjects), "--seed", str(seed), "--out", str(data_dir),
                       "--overwrite", "-q"]
                _LOGGER.info("conclusions.simulate", dataset=name, config=str(cfg), seed=seed)
                proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
                if proc.returncode != 0:
                    tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["(no output)"]
                    raise UserInputError(f"simulating dataset {name} failed: {tail[0]}")
            data = dataset.load(csv_path)
            sdir = root / "studies" / name
            study.run_study(data, sdir, **(study_kwargs or {}))
            dirs.append(sdir)
    return dirs
