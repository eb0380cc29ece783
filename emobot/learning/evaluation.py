"""Table IV: how good is each algorithm's chosen greedy policy, by OPE and by the simulator's truth.

For each algorithm of a study, the run that ``emobot policy export`` would pick (Table III's
configuration, its fold of lowest error) is retrained exactly as export does, its greedy action
per state is read off the network, and

* the paper's V̂(s0) (the study's record of that run) is set beside
* FQE, PDWIS and WDR (:mod:`emobot.learning.ope`) on the run's *held-out* test games, with
  bootstrap confidence intervals and the importance weights' effective sample size, and
* on simulated data, the **true value** of the greedy policy: ``emobot run --policy onnx`` with
  ``N`` seeded subjects of the same simulator configuration as the dataset, the mean discounted
  return (γ of the study) of the games from their first decision, with a bootstrap CI over games.

The report then answers the reviewer's questions: the rank correlation (Spearman) of each
criterion with the true value across algorithms, the regret (best true value minus the true
value of the policy a criterion ranks first), and whether the paper's selection rule — lowest
|V̂(s0) − ground truth of the logged data| — picks a good policy.
"""

from __future__ import annotations

import csv
import io
import json
import subprocess
import sys
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from emobot import spaces
from emobot.errors import UserInputError
from emobot.learning import ope
from emobot.learning.dataset import discounted_return
from emobot.learning.dataset import load as load_dataset
from emobot.learning.study import ResultsStore

_LOGGER = structlog.get_logger("emobot.learning.evaluation")


@dataclass(frozen=True)
class TruthEstimate:
    value: float
    ci_low: float
    ci_high: float
    n_games: int
    #: the discounted return of every simulated game (for comparisons between policies)
    returns: tuple[float, ...] = ()
    #: the simulated run's directory (recordings with the simulator's ground truth)
    out_dir: Path | None = None

    def to_json(self) -> dict[str, Any]:
        return {"value": self.value, "ci_low": self.ci_low, "ci_high": self.ci_high,
                "n_games": self.n_games, "returns": list(self.returns)}


def bootstrap_mean(
    x: np.ndarray, *, n_boot: int = 1000, level: float = 0.95, seed: int = 0
) -> tuple[float, float, float]:
    rng = np.random.default_rng(seed)
    means = np.array([x[rng.integers(0, len(x), len(x))].mean() for _ in range(n_boot)])
    lo, hi = (1 - level) / 2 * 100, (1 + level) / 2 * 100
    return float(x.mean()), float(np.percentile(means, lo)), float(np.percentile(means, hi))


def simulate_policy(
    model: Path, *, subjects: int, seed: int, gamma: float, config: Path | None = None,
    workdir: Path, encoding: str = "onehot",
) -> TruthEstimate:
    """The true value of an exported policy: a seeded simulated study run with it.

    ``encoding`` is the run's ``state.encoding`` (the policy's observation), passed as
    ``EMOBOT__STATE__ENCODING``: a belief-trained policy acts on the session's belief.
    """
    import os

    out = workdir / f"truth-{model.stem}-seed{seed}"
    cmd = [
        sys.executable,
        "-m",
        "emobot.cli",
        "--log-level",
        "warning",
        "run",
        "--policy",
        "onnx",
        "--policy-model",
        str(model),
        "--subjects",
        str(subjects),
        "--seed",
        str(seed),
        "--out",
        str(out),
        "--overwrite",
        "-q",
    ]
    if config is not None:
        cmd[6:6] = ["--config", str(config)]
    env = {**os.environ, "EMOBOT__STATE__ENCODING": encoding}
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False, env=env)
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["(no output)"]
        raise UserInputError(f"the ground-truth simulation of {model.name} failed: {tail[0]}")
    ds = load_dataset(out / "transitions.csv")
    returns = np.array([discounted_return(ds.reward[e.rows], gamma) for e in ds.episodes()])
    if len(returns) == 0:
        raise UserInputError(f"the ground-truth simulation of {model.name} played no game")
    v, lo, hi = bootstrap_mean(returns, seed=seed)
    return TruthEstimate(v, lo, hi, len(returns), tuple(float(x) for x in returns), out)


def spearman(x: list[float], y: list[float]) -> float | None:
    """Spearman's rank correlation (average ranks for ties); None below 3 pairs or no spread."""
    if len(x) < 3:
        return None

    def ranks(v: list[float]) -> np.ndarray:
        a = np.asarray(v, dtype=float)
        order = a.argsort(kind="stable")
        r = np.empty(len(a))
        r[order] = np.arange(len(a), dtype=float)
        for val in np.unique(a):
            idx = a == val
            r[idx] = r[idx].mean()
        return r

    rx, ry = ranks(x), ranks(y)
    if rx.std() == 0 or ry.std() == 0:
        return None
    return float(np.corrcoef(rx, ry)[0, 1])


def evaluate_study(
    study_dir: str | Path,
    *,
    n_boot: int = 200,
    truth_subjects: int = 0,
    truth_seed: int = 1000,
    sim_config: Path | None = None,
    algos: list[str] | None = None,
    workdir: Path | None = None,
) -> dict[str, Any]:
    """Table IV rows and the criteria comparison (see the module docstring)."""
    from emobot.learning.export import export_policy

    store = ResultsStore(study_dir)
    if not store.exists():
        raise UserInputError(f"{study_dir}: not a study (run emobot study -o {study_dir} first)")
    manifest = store.manifest()
    data = store.dataset()
    folds = {f.index: f for f in store.folds()}
    present = sorted({r["algo"] for r in store.runs()})
    chosen = [a for a in present if algos is None or a in algos]
    if not chosen:
        raise UserInputError(f"{study_dir}: no runs of {', '.join(algos or [])}")
    tmp = workdir or Path(tempfile.mkdtemp(prefix="emobot-ope-"))
    tmp.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    obs = spaces.all_observations()
    excluded = ("operator_override", "operator_accept")
    tracking_paths: list[Path] = []
    for algo in chosen:
        model_path = tmp / f"{algo}.onnx"
        _path, sidecar, model = export_policy(study_dir, algo, model_path)
        gamma = float(sidecar["gamma"])
        fold = folds[int(sidecar["fold"])]
        test = data.subset(fold.test_subjects)
        episodes = ope.episodes_from_dataset(test, exclude_flags=excluded)
        if data.encoding == "belief":
            # the policy acts on each step's belief observation: per-step targets (ope docstring)
            acts = model.qnet.action(test.observations()[0])
            episodes = episodes.with_target(
                ope.step_targets(test, ope.episode_rows(test, exclude_flags=excluded), acts))
            pi = episodes.state_average()
            greedy = [int(a) for a in pi.argmax(axis=1)]  # the modal action per state
        else:
            greedy = [int(a) for a in model.qnet.action(obs)]
            pi = ope.greedy_matrix(greedy)
        res = ope.evaluate(episodes, pi, gamma, n_boot=n_boot, seed=truth_seed)
        row: dict[str, Any] = {
            "algorithm": sidecar["algorithm_short"],
            "config": sidecar["config_id"],
            "fold": fold.index,
            "v_hat": float(sidecar["check"]["recorded_v_hat"]),
            "logged_gt": float(fold.ground_truth),
            "fqe": res.fqe.to_json(),
            "pdwis": res.pdwis.to_json(),
            "wdr": res.wdr.to_json(),
            "ess": res.ess,
            "n_test_games": res.n_episodes,
            "greedy": greedy,
        }
        if truth_subjects > 0:
            truth = simulate_policy(
                model_path, subjects=truth_subjects, seed=truth_seed, gamma=gamma,
                config=sim_config, workdir=tmp, encoding=data.encoding,
            )
            row["true_value"] = truth.to_json()
            if truth.out_dir is not None:
                tracking_paths += recordings_in(truth.out_dir)
        rows.append(row)
        _LOGGER.info("ope.evaluated", algo=algo, fqe=res.fqe.value, wdr=res.wdr.value, ess=res.ess)
    summary: dict[str, Any] = {
        "rows": rows,
        "dataset_sha256": manifest["protocol"]["dataset_sha256"],
        "truth_subjects": truth_subjects,
        "encoding": data.encoding,
    }
    if tracking_paths:
        tracking = belief_tracking(tracking_paths, seed=truth_seed)
        if tracking is not None:
            summary["belief_tracking"] = tracking
    if truth_subjects > 0 and rows:
        summary["criteria"] = compare_criteria(rows)
    return summary


_CRITERIA: dict[str, Callable[[dict[str, Any]], float]] = {
    "v_hat": lambda r: r["v_hat"],
    "fqe": lambda r: r["fqe"]["value"],
    "pdwis": lambda r: r["pdwis"]["value"],
    "wdr": lambda r: r["wdr"]["value"],
    "paper (lowest |V̂ − GT|)": lambda r: -abs(r["v_hat"] - r["logged_gt"]),
}


def compare_criteria(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per criterion: Spearman with the true value, the policy it ranks first and its regret."""
    truth = [r["true_value"]["value"] for r in rows]
    best_truth = max(truth)
    out = []
    for name, score in _CRITERIA.items():
        scores = [float(score(r)) for r in rows]
        pick = int(np.argmax(scores))
        out.append({
            "criterion": name,
            "spearman": spearman(scores, truth),
            "selects": rows[pick]["algorithm"],
            "regret": best_truth - truth[pick],
        })
    return out


def _ci(e: dict[str, float]) -> str:
    return f"{e['value']:.3f} [{e['ci_low']:.3f}, {e['ci_high']:.3f}]"


def table4_rows(summary: dict[str, Any]) -> list[dict[str, str]]:
    """Table IV as text cells (one row per algorithm)."""
    best = max(
        (r["true_value"]["value"] for r in summary["rows"] if "true_value" in r), default=None
    )
    out = []
    for r in summary["rows"]:
        row = {
            "Algorithm": r["algorithm"],
            "Config": r["config"],
            "V̂(s0)": f"{r['v_hat']:.3f}",
            "FQE": _ci(r["fqe"]),
            "PDWIS": _ci(r["pdwis"]),
            "WDR": _ci(r["wdr"]),
            "ESS": f"{r['ess']:.1f} / {r['n_test_games']}",
        }
        if "true_value" in r:
            row["True value"] = _ci(r["true_value"])
            row["Regret"] = f"{best - r['true_value']['value']:.3f}" if best is not None else ""
        out.append(row)
    return out


def write_table4(summary: dict[str, Any], out_dir: str | Path) -> list[Path]:
    """``table4.md``/``.csv``/``.tex``, ``ope.json`` and the estimates-vs-truth figure."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = table4_rows(summary)
    cols = list(rows[0]) if rows else []
    caption = (
        "Table IV — the chosen greedy policy of each algorithm: the paper's V̂(s0), off-policy "
        "estimates on the held-out games (95% bootstrap CIs; ESS of the importance weights / "
        "games)"
        + (", and its true value in the simulator" if summary.get("truth_subjects") else "")
        + "."
    )
    md = [caption, "", "| " + " | ".join(cols) + " |", "|" + "|".join(":---" for _ in cols) + "|"]
    md += ["| " + " | ".join(r[c] for c in cols) + " |" for r in rows]
    if summary.get("belief_tracking"):
        md += ["", *tracking_markdown(summary["belief_tracking"])]
    if summary.get("criteria"):
        md += ["", "Selection criteria against the true value:", "",
               "| Criterion | Spearman | Selects | Regret |", "|:---|---:|:---|---:|"]
        for c in summary["criteria"]:
            rho = "—" if c["spearman"] is None else f"{c['spearman']:.2f}"
            md.append(f"| {c['criterion']} | {rho} | {c['selects']} | {c['regret']:.3f} |")
    paths = [out / "table4.md", out / "table4.csv", out / "table4.tex", out / "ope.json"]
    paths[0].write_text("\n".join(md) + "\n")
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols)
    w.writeheader()
    w.writerows(rows)
    paths[1].write_text(buf.getvalue())
    tex = ["\\begin{table}[t]", "\\centering", f"\\caption{{{_tex(caption)}}}",
           "\\begin{tabular}{" + "l" * len(cols) + "}", "\\hline",
           " & ".join(_tex(c) for c in cols) + " \\\\", "\\hline"]
    tex += [" & ".join(_tex(r[c]) for c in cols) + " \\\\" for r in rows]
    tex += ["\\hline", "\\end{tabular}", "\\end{table}"]
    paths[2].write_text("\n".join(tex) + "\n")
    paths[3].write_text(json.dumps(summary, indent=2) + "\n")
    paths += _figure(summary, out)
    return paths


def _tex(s: str) -> str:
    return (s.replace("\\", "\\textbackslash{}").replace("&", "\\&").replace("%", "\\%")
            .replace("_", "\\_").replace("#", "\\#").replace("V̂(s0)", "$\\hat V(s_0)$")
            .replace("—", "---").replace("−", "$-$"))


def _figure(summary: dict[str, Any], out: Path) -> list[Path]:
    rows = [r for r in summary["rows"] if "true_value" in r]
    if not rows:
        return []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.0, 4.5), constrained_layout=True)
    truth = np.array([r["true_value"]["value"] for r in rows])
    markers = {
        "v_hat": ("o", "V̂(s0)"),
        "fqe": ("s", "FQE"),
        "pdwis": ("^", "PDWIS"),
        "wdr": ("D", "WDR"),
    }
    for key, (m, label) in markers.items():
        if key == "v_hat":
            y = np.array([r["v_hat"] for r in rows])
            ax.scatter(truth, y, marker=m, label=label, zorder=3)
        else:
            y = np.array([r[key]["value"] for r in rows])
            err = np.array([[r[key]["value"] - r[key]["ci_low"] for r in rows],
                            [r[key]["ci_high"] - r[key]["value"] for r in rows]])
            ax.errorbar(truth, y, yerr=err, fmt=m, label=label, capsize=3, zorder=3)
    for r, t in zip(rows, truth, strict=True):
        ax.annotate(
            r["algorithm"], (t, r["v_hat"]), textcoords="offset points", xytext=(4, 4), fontsize=8
        )
    lo = min(ax.get_xlim()[0], ax.get_ylim()[0])
    hi = max(ax.get_xlim()[1], ax.get_ylim()[1])
    ax.plot([lo, hi], [lo, hi], color="grey", lw=0.8, ls="--", label="estimate = truth")
    ax.set_xlabel("true value in the simulator (discounted return)")
    ax.set_ylabel("estimate")
    ax.set_title("Estimates of each chosen policy against its true value")
    ax.legend(loc="best", fontsize=8)
    paths = []
    for ext in ("png", "pdf", "svg"):
        p = out / f"ope_vs_truth.{ext}"
        fig.savefig(p, dpi=150)
        paths.append(p)
    plt.close(fig)
    return paths


# --------------------------------------------------------------------------- the belief filter


def recordings_in(out_dir: Path) -> list[Path]:
    """The session recordings of an ``emobot run`` output directory."""
    return sorted(p for p in Path(out_dir).iterdir() if p.name.endswith((".jsonl", ".jsonl.gz")))


#: probability the one-hot label gives to the labels it does not name, for its log-loss (a
#: one-hot distribution that is wrong has infinite log-loss; this floor keeps it finite)
ONEHOT_EPS = 0.01


def belief_tracking(
    paths: list[Path], *, n_boot: int = 500, seed: int = 0
) -> dict[str, Any] | None:
    """How well the affect filter tracks the simulator's latent affect, against the one-hot label.

    At every decision point of the recordings (``StepStarted`` joined with the simulator's
    ``SimLatentAffect`` by subject, game and step): the accuracy of the belief's most probable
    emotion and of the FE label against the latent emotion, and their log-loss of the latent
    label (the FE label as a distribution puts ``1 − ε`` on itself and ``ε/2`` on each other
    label, ε = :data:`ONEHOT_EPS`); likewise P(aroused) against PA for the latent arousal
    (aroused = a ≥ 0.5). 95% bootstrap CIs over decision points. None without ground truth
    (recordings of real sessions never have it).
    """
    from emobot.events import SimLatentAffect, StepStarted, from_json
    from emobot.recording.io import open_read

    steps: dict[tuple[str, int, int], StepStarted] = {}
    truth: dict[tuple[str, int, int], SimLatentAffect] = {}
    for p in paths:
        with open_read(p) as f:
            for line in f:  # bytes; only the two kinds are parsed (recordings are mostly sensors)
                if b'"kind":"step_started"' in line or b'"kind":"sim_latent_affect"' in line:
                    ev = from_json(line)
                    if isinstance(ev, StepStarted) and ev.belief is not None:
                        steps[(ev.subject, ev.game_id, ev.step)] = ev
                    elif isinstance(ev, SimLatentAffect):
                        truth[(ev.subject, ev.game_id, ev.step)] = ev
    keys = sorted(steps.keys() & truth.keys())
    if not keys:
        return None
    from emobot import belief

    emo = {e: i for i, e in enumerate(belief.EMOTIONS)}
    cols: dict[str, list[float]] = {
        k: []
        for k in (
            "belief_emotion_acc",
            "label_emotion_acc",
            "belief_emotion_logloss",
            "label_emotion_logloss",
            "belief_arousal_acc",
            "label_arousal_acc",
            "belief_arousal_logloss",
            "label_arousal_logloss",
        )
    }
    for k in keys:
        st, gt = steps[k], truth[k]
        assert st.belief is not None  # only steps with a belief were kept
        pe, pa = belief.marginals(st.belief)
        e_true = emo[gt.emotion]
        cols["belief_emotion_acc"].append(float(int(np.argmax(pe)) == e_true))
        cols["label_emotion_acc"].append(float(emo[st.fe] == e_true))
        cols["belief_emotion_logloss"].append(-float(np.log(max(pe[e_true], 1e-12))))
        p_label = 1 - ONEHOT_EPS if emo[st.fe] == e_true else ONEHOT_EPS / 2
        cols["label_emotion_logloss"].append(-float(np.log(p_label)))
        aroused = bool(gt.aroused)
        cols["belief_arousal_acc"].append(float((pa[1] >= 0.5) == aroused))
        cols["label_arousal_acc"].append(float((st.pa == "present") == aroused))
        cols["belief_arousal_logloss"].append(-float(np.log(max(pa[int(aroused)], 1e-12))))
        hit = (st.pa == "present") == aroused
        cols["label_arousal_logloss"].append(-float(np.log(1 - ONEHOT_EPS if hit else ONEHOT_EPS)))
    out: dict[str, Any] = {"n_decisions": len(keys), "onehot_eps": ONEHOT_EPS}
    for name, xs in cols.items():
        v, lo, hi = bootstrap_mean(np.asarray(xs), n_boot=n_boot, seed=seed)
        out[name] = {"value": v, "ci_low": lo, "ci_high": hi}
    return out


def tracking_markdown(t: dict[str, Any]) -> list[str]:
    """The belief-tracking table (see :func:`belief_tracking`)."""
    def c(e: dict[str, float]) -> str:
        return _ci(e)

    return [
        f"How well the affect belief tracks the simulator's latent affect ({t['n_decisions']} "
        "decision points of the ground-truth runs; 95% bootstrap CIs; the one-hot label's "
        f"log-loss with ε = {t['onehot_eps']}):",
        "",
        "| Latent | Belief accuracy | One-hot label accuracy | Belief log-loss "
        "| One-hot label log-loss |",
        "|:---|---:|---:|---:|---:|",
        f"| emotion (angry/happy/neutral) | {c(t['belief_emotion_acc'])} | "
        f"{c(t['label_emotion_acc'])} "
        f"| {c(t['belief_emotion_logloss'])} | {c(t['label_emotion_logloss'])} |",
        f"| arousal (a ≥ 0.5) | {c(t['belief_arousal_acc'])} | {c(t['label_arousal_acc'])} "
        f"| {c(t['belief_arousal_logloss'])} | {c(t['label_arousal_logloss'])} |",
    ]


def bootstrap_diff(
    a: np.ndarray, b: np.ndarray, *, n_boot: int = 1000, seed: int = 0
) -> tuple[float, float, float]:
    """``mean(b) − mean(a)`` with a 95% percentile CI, the two samples resampled independently."""
    rng = np.random.default_rng(seed)
    d = np.array([
        b[rng.integers(0, len(b), len(b))].mean() - a[rng.integers(0, len(a), len(a))].mean()
        for _ in range(n_boot)
    ])
    return float(b.mean() - a.mean()), float(np.percentile(d, 2.5)), float(np.percentile(d, 97.5))


def compare_encodings(
    onehot: dict[str, Any], belief_: dict[str, Any], *, seed: int = 0
) -> dict[str, Any]:
    """Does the belief encoding help? Per algorithm: the true values of the one-hot and the belief
    study's chosen policy and their difference (belief − one-hot) with a bootstrap CI over games.

    Both summaries come from :func:`evaluate_study` with ground truth (``truth_subjects > 0``).

    Raises:
        UserInputError: a summary without true values, or the same encoding twice.
    """
    if onehot.get("encoding", "onehot") == belief_.get("encoding", "onehot"):
        raise UserInputError("--compare needs one one-hot and one belief study")
    if onehot.get("encoding") == "belief":
        onehot, belief_ = belief_, onehot
    rows = []
    by_algo = {r["algorithm"]: r for r in belief_["rows"]}
    for r in onehot["rows"]:
        other = by_algo.get(r["algorithm"])
        if other is None:
            continue
        if "true_value" not in r or "true_value" not in other:
            raise UserInputError("comparing encodings needs the true values (--truth-subjects N)")
        a = np.asarray(r["true_value"]["returns"])
        b = np.asarray(other["true_value"]["returns"])
        d, lo, hi = bootstrap_diff(a, b, seed=seed)
        if min(len(a), len(b)) < 2:  # a bootstrap of one game has no spread: no verdict
            verdict = "too few games for a CI"
        else:
            verdict = ("belief better" if lo > 0 else "one-hot better" if hi < 0
                       else "no significant difference")
        rows.append(
            {
                "algorithm": r["algorithm"],
                "onehot": r["true_value"],
                "belief": other["true_value"],
                "diff": {"value": d, "ci_low": lo, "ci_high": hi},
                "verdict": verdict,
            }
        )
    out: dict[str, Any] = {"rows": rows}
    if "belief_tracking" in belief_:
        out["belief_tracking"] = belief_["belief_tracking"]
    return out


def write_encoding_comparison(cmp: dict[str, Any], out_dir: str | Path) -> list[Path]:
    """``encodings.md`` and ``encodings.json``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    md = [
        "Belief encoding against the one-hot encoding — the true value in the simulator of each "
        "algorithm's chosen policy (discounted return; 95% bootstrap CIs over games):",
        "",
        "| Algorithm | One-hot | Belief | Belief − one-hot | Verdict |",
        "|:---|---:|---:|---:|:---|",
    ]
    for r in cmp["rows"]:
        md.append(
            f"| {r['algorithm']} | {_ci(r['onehot'])} | {_ci(r['belief'])} | {_ci(r['diff'])} "
            f"| {r['verdict']} |"
        )
    if cmp.get("belief_tracking"):
        md += ["", *tracking_markdown(cmp["belief_tracking"])]
    paths = [out / "encodings.md", out / "encodings.json"]
    paths[0].write_text("\n".join(md) + "\n")
    paths[1].write_text(json.dumps(cmp, indent=2) + "\n")
    return paths
