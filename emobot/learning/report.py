"""``emobot report DIR``: the paper's Tables II and III and its figures, from a results store.

Aggregation (paper §V-A/B):

* each run contributes V̂(s0) at its step of lowest squared error (``best.v_hat``);
* a configuration's V̂ is the mean of its folds' V̂, its ground truth the mean of the folds'
  truths, its error |V̂ - truth| (the paper compares the fold-averaged V̂ with the
  fold-averaged truth, -1.36 there);
* **Table II**: per algorithm, mean / std (sample, ddof 1) / min / max of the configurations' V̂;
* **Table III**: per algorithm, the configuration of lowest error, with its hyper-parameters.

Seeds (``emobot study --seeds K``): a configuration's V̂ above is computed per seed repetition
(folds averaged) and then averaged over its seeds with every fold finished; with K > 1 Table II
gains ``seed_std`` (sample std over seeds of the algorithm's mean V̂, each seed's mean taken over
the configurations) and Table III ``v_hat_seed_std`` / ``error_seed_std`` (std over seeds of the
best configuration's V̂ and error) and ``n_seeds``. With K = 1 the tables are unchanged.

Only configurations with every fold finished enter the tables; runs whose V̂ never was finite
are counted and reported, not averaged. Outputs, in ``DIR/report/`` unless told otherwise:
``table2.{md,csv,tex}``, ``table3.{md,csv,tex}``, ``summary.json`` and the figures
``visitation``, ``reward_by_subject``, ``v_hat_distribution``, ``loss_curves``, each as PNG (for
screens) and PDF and SVG (vector, for papers). ``emobot dataset stats`` writes the first two
(:func:`dataset_figures`).
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from emobot import spaces
from emobot.errors import UserInputError
from emobot.learning import dataset as dsmod
from emobot.learning.engines import ALGOS, SHORT_NAMES
from emobot.learning.records import RunRecord
from emobot.learning.study import ResultsStore


@dataclass
class ConfigScore:
    """One (algorithm, configuration), folds averaged."""

    algo: str
    config_id: str
    config: dict[str, Any]
    v_hat: float
    truth: float
    error: float
    runs: list[RunRecord]
    #: per seed repetition with every fold finished: seed index -> folds-averaged V̂
    seed_v_hat: dict[int, float] = field(default_factory=dict)

    @property
    def seed_errors(self) -> list[float]:
        return [abs(v - self.truth) for v in self.seed_v_hat.values()]


def config_scores(
    runs: Sequence[RunRecord], n_folds: int
) -> tuple[list[ConfigScore], list[str]]:
    """Fold-averaged scores of every complete configuration, and the ids of diverged runs."""
    groups: dict[tuple[str, str], dict[int, list[RunRecord]]] = defaultdict(
        lambda: defaultdict(list)
    )
    for r in runs:
        groups[(r["algo"], r["config_id"])][r.get("seed_index", 0)].append(r)
    scores, diverged = [], []
    for (algo, cid), by_seed in sorted(groups.items()):
        seed_v: dict[int, float] = {}
        truths, all_runs = [], []
        for j, rs in sorted(by_seed.items()):
            if len({r["fold"] for r in rs}) < n_folds:
                continue
            good = [r for r in rs if r["best"] is not None]
            diverged += [r["run_id"] for r in rs if r["best"] is None]
            all_runs += sorted(rs, key=lambda r: r["fold"])
            if not good:
                continue
            seed_v[j] = float(np.mean([b["v_hat"] for r in good if (b := r["best"]) is not None]))
            truths.append(float(np.mean([r["ground_truth"] for r in good])))
        if not seed_v:
            continue
        # one seed: its value as it is (a mean of one float could round differently)
        vs = list(seed_v.values())
        v = float(np.mean(vs)) if len(vs) > 1 else vs[0]
        t = float(np.mean(truths)) if len(truths) > 1 else truths[0]
        cfg = all_runs[0]["config"]
        scores.append(ConfigScore(algo, cid, cfg, v, t, abs(v - t), all_runs, seed_v))
    return scores, diverged


def _n_seeds(scores: list[ConfigScore]) -> int:
    return max((len(s.seed_v_hat) for s in scores), default=1)


def _seed_std(values: Sequence[float]) -> float:
    return float(np.std(values, ddof=1)) if len(values) > 1 else 0.0


def _algos_in(scores: list[ConfigScore]) -> list[str]:
    present = {s.algo for s in scores}
    # the paper lists algorithms alphabetically by short name
    return sorted((a for a in ALGOS if a in present), key=lambda a: SHORT_NAMES[a])


def table2(scores: list[ConfigScore]) -> list[dict[str, Any]]:
    """Rows: algorithm, n configs, mean, std, min, max of V̂(s0)."""
    rows = []
    seeded = _n_seeds(scores) > 1
    for algo in _algos_in(scores):
        mine = [s for s in scores if s.algo == algo]
        v = np.array([s.v_hat for s in mine])
        row = {
            "algorithm": SHORT_NAMES[algo],
            "n_configs": int(v.size),
            "mean": float(v.mean()),
            "std": float(v.std(ddof=1)) if v.size > 1 else 0.0,
            "min": float(v.min()),
            "max": float(v.max()),
        }
        if seeded:
            per_seed: dict[int, list[float]] = defaultdict(list)
            for s in mine:
                for j, sv in s.seed_v_hat.items():
                    per_seed[j].append(sv)
            row["n_seeds"] = len(per_seed)
            row["seed_std"] = _seed_std([float(np.mean(vs)) for vs in per_seed.values()])
        rows.append(row)
    return rows


def table3(scores: list[ConfigScore]) -> list[dict[str, Any]]:
    """Rows: algorithm, best configuration's hyper-parameters, V̂, truth and error."""
    rows = []
    for algo in _algos_in(scores):
        best = min((s for s in scores if s.algo == algo), key=lambda s: (s.error, s.config_id))
        c = best.config
        rows.append(
            {
                "algorithm": SHORT_NAMES[algo],
                "lr": c["lr"],
                "batch_size": c["batch_size"],
                "layers": c["layers"],
                "units": c["units"],
                "activation": c["activation"],
                "v_hat": best.v_hat,
                "truth": best.truth,
                "error": best.error,
                "config_id": best.config_id,
            }
        )
        if _n_seeds(scores) > 1:
            rows[-1].update(
                n_seeds=len(best.seed_v_hat),
                v_hat_seed_std=_seed_std(list(best.seed_v_hat.values())),
                error_seed_std=_seed_std(best.seed_errors),
            )
    return rows


def best_config(scores: list[ConfigScore], algo: str) -> ConfigScore:
    """Table III's configuration of ``algo``.

    Raises:
        UserInputError: the algorithm has no complete configuration in the store.
    """
    cand = [s for s in scores if s.algo == algo]
    if not cand:
        raise UserInputError(f"no complete configuration of {algo} in this study")
    return min(cand, key=lambda s: (s.error, s.config_id))


# --------------------------------------------------------------------------- rendering

_T2 = [("algorithm", "Algorithm"), ("mean", "Mean"), ("std", "STD"), ("min", "Min"), ("max", "Max")]
_T3 = [
    ("algorithm", "Algorithm"),
    ("lr", "Learning rate"),
    ("batch_size", "Batch size"),
    ("layers", "Hidden layers"),
    ("units", "Hidden units"),
    ("activation", "Activation"),
    ("error", "Error"),
]


def _fmt(key: str, v: Any) -> str:
    if key == "activation":
        return {"relu": "ReLU", "tanh": "Tanh"}.get(v, str(v))
    if key == "lr":
        return f"{v:g}"
    if isinstance(v, float):
        return f"{v:.2f}" if math.isfinite(v) else str(v)
    return str(v)


_TEXT_COLUMNS = frozenset({"algorithm", "activation", "config_id"})


def to_markdown(
    rows: list[dict[str, Any]], cols: list[tuple[str, str]], caption: str | None = None
) -> str:
    """A Markdown table: text columns left-aligned, numbers right-aligned, caption above."""
    out = [f"{caption}", ""] if caption else []
    out += [
        "| " + " | ".join(h for _, h in cols) + " |",
        "|" + "|".join(":---" if k in _TEXT_COLUMNS else "---:" for k, _ in cols) + "|",
    ]
    out += ["| " + " | ".join(_fmt(k, r[k]) for k, _ in cols) + " |" for r in rows]
    return "\n".join(out) + "\n"


def to_latex(
    rows: list[dict[str, Any]], cols: list[tuple[str, str]], caption: str, label: str
) -> str:
    spec = "".join("l" if k in _TEXT_COLUMNS else "r" for k, _ in cols)
    body = "\n".join(
        " & ".join(_fmt(k, r[k]).replace("_", r"\_") for k, _ in cols) + r" \\" for r in rows
    )
    head = " & ".join(rf"\multicolumn{{1}}{{c}}{{{h}}}" for _, h in cols) + r" \\ \hline"
    return (
        "\\begin{table}[htbp]\n\\centering\n"
        f"\\caption{{{caption}}}\n\\label{{{label}}}\n\\begin{{tabular}}{{{spec}}}\n\\hline\n"
        f"{head}\n{body} \\\\ \\hline\n\\end{{tabular}}\n\\end{{table}}\n"
    ).replace("\\\\ \\\\ \\hline", "\\\\ \\hline")


def to_csv(rows: list[dict[str, Any]]) -> str:
    buf = io.StringIO()
    if rows:
        w = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    return buf.getvalue()


# --------------------------------------------------------------------------- figures


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")  # headless, whatever the user's backend
    import matplotlib.pyplot as plt

    plt.rcParams["svg.fonttype"] = "none"  # SVG text stays text (editable, searchable)
    plt.rcParams["pdf.fonttype"] = 42  # TrueType in PDFs (journals reject Type 3 fonts)
    return plt


def dataset_figures(out: str | Path, ds: dsmod.TransitionsDataset) -> list[Path]:
    """The two figures of the paper's §IV-B: state-action visitation and reward per subject.

    Written to ``out`` as ``visitation.{png,pdf,svg}`` and ``reward_by_subject.{png,pdf,svg}``.
    """
    plt = _pyplot()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    # state-action visitation heatmap
    table = dsmod.visitation(ds)
    fig, ax = plt.subplots(figsize=(7.5, 7))
    im = ax.imshow(table, cmap="viridis", aspect="auto")
    for s in range(spaces.N_STATES):
        for a in range(spaces.N_ACTIONS):
            ax.text(
                a,
                s,
                str(table[s, a]),
                ha="center",
                va="center",
                fontsize=7,
                color="white" if table[s, a] < table.max() / 2 else "black",
            )
    ax.set_xticks(
        range(spaces.N_ACTIONS),
        [dsmod.action_label(a) for a in range(spaces.N_ACTIONS)],
        rotation=45,
    )
    ax.set_yticks(range(spaces.N_STATES), [dsmod.state_label(s) for s in range(spaces.N_STATES)])
    ax.set_xlabel("action (face, difficulty + harder / - easier / = constant)")
    ax.set_ylabel("state (game situation / face / SCR present)")
    st = dsmod.stats(ds)
    ax.set_title(f"State-action visitation ({st.coverage_pct:.0f}% coverage, {len(ds)} steps)")
    from matplotlib.ticker import MaxNLocator

    fig.colorbar(im, ax=ax, label="visits", ticks=MaxNLocator(integer=True))
    fig.tight_layout()
    paths += _save(fig, out / "visitation.png")

    # reward distribution per subject
    subjects = ds.subjects
    fig, ax = plt.subplots(figsize=(max(5, 1.1 * len(subjects) + 2), 4))
    bottom = np.zeros(len(subjects))
    for key, color in (("negative", "tab:red"), ("zero", "tab:gray"), ("positive", "tab:green")):
        vals = np.array([st.reward_counts_by_subject[s][key] for s in subjects], dtype=float)
        ax.bar(
            subjects, vals, bottom=bottom, color=color, label=f"{key} ({st.reward_pct[key]:.0f}%)"
        )
        bottom += vals
    ax.set_ylabel("steps")
    ax.set_xlabel("subject")
    ax.set_title("Reward distribution per subject")
    # beside the bars, never over one
    ax.legend(title="reward", loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    fig.tight_layout()
    paths += _save(fig, out / "reward_by_subject.png")
    return paths


def _plain_number(v: float, _pos: Any = None) -> str:
    """Tick label ``-100``, ``-1``, ``0``, ``10`` (not ``-10^2``, ``-10^0``) on symlog axes."""
    text = f"{v:,.0f}" if abs(v) >= 1 or v == 0 else f"{v:g}"
    return text.replace("-", "\u2212")  # a typographic minus, as matplotlib's own labels


def _figures(
    out: Path, ds: dsmod.TransitionsDataset, scores: list[ConfigScore], runs_truth: float
) -> list[Path]:
    from matplotlib.ticker import FuncFormatter

    paths = dataset_figures(out, ds)
    plt = _pyplot()
    algos = _algos_in(scores)
    # V̂(s0) distribution per algorithm, with the ground truth
    fig, ax = plt.subplots(figsize=(7, 4.5))
    data = [[s.v_hat for s in scores if s.algo == a] for a in algos]
    if algos:
        ax.boxplot(data, showfliers=False)
        rng = np.random.default_rng(0)
        for i, d in enumerate(data, start=1):
            ax.scatter(i + rng.uniform(-0.15, 0.15, len(d)), d, s=10, alpha=0.6)
        ax.set_xticks(range(1, len(algos) + 1), [SHORT_NAMES[a] for a in algos])
    ax.axhline(runs_truth, color="black", linestyle="--", label=f"ground truth {runs_truth:.2f}")
    if data and max(abs(v) for d in data for v in d) > 20 * max(1.0, abs(runs_truth)):
        ax.set_yscale("symlog")  # NFQ diverges by orders of magnitude (paper: max 323)
        ax.yaxis.set_major_formatter(FuncFormatter(_plain_number))
    ax.set_ylabel("V̂(s0), folds averaged")
    ax.set_title("V̂(s0) per algorithm across the grid")
    ax.legend()
    fig.tight_layout()
    paths += _save(fig, out / "v_hat_distribution.png")

    # loss curves of each algorithm's best configuration: mean over folds, min-max shaded
    n = max(1, len(algos))
    cols = min(3, n)
    rows_ = math.ceil(n / cols)
    fig, axes = plt.subplots(rows_, cols, figsize=(4.2 * cols, 3.2 * rows_), squeeze=False)
    for ax, algo in zip(axes.flat, algos, strict=False):
        best = best_config(scores, algo)
        key = best.runs[0]["primary_loss"]
        curves = [
            np.array([np.nan if v is None else v for v in r["losses"].get(key or "", [])],
                     dtype=np.float64)
            for r in best.runs
        ]
        length = min(len(c) for c in curves)
        if key is None or length == 0:
            continue
        c = np.stack([c[:length] for c in curves])
        steps = np.array(best.runs[0]["steps"][:length])
        ax.plot(steps, np.nanmean(c, axis=0), label=f"mean of {len(curves)} folds")
        ax.fill_between(
            steps, np.nanmin(c, axis=0), np.nanmax(c, axis=0), alpha=0.3, label="fold range"
        )
        ax.set_title(f"{SHORT_NAMES[algo]}: {best.config_id}", fontsize=9)
        ax.set_xlabel("gradient step")
        # SAC has no single loss: its critic's is the one comparable to the others' TD loss
        ax.set_ylabel("loss" if key == "loss" else f"loss ({key.removesuffix('_loss')})")
        if np.nanmax(c) > 100 * max(np.nanmin(np.abs(c)), 1e-6):
            ax.set_yscale("log")
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(algos) :]:
        ax.axis("off")
    fig.suptitle("Training loss of each algorithm's best configuration")
    fig.tight_layout()
    paths += _save(fig, out / "loss_curves.png")
    return paths


FIGURE_FORMATS = ("png", "pdf", "svg")


def _save(fig: Any, path: Path) -> list[Path]:
    """``path`` as PNG (150 dpi) and beside it the same figure as PDF and SVG."""
    import matplotlib.pyplot as plt

    paths = []
    for ext in FIGURE_FORMATS:
        p = path.with_suffix("." + ext)
        # fixed metadata: the same figure gives the same bytes
        meta = {"png": {"Software": None}, "pdf": {"CreationDate": None}, "svg": {"Date": None}}[
            ext
        ]
        fig.savefig(p, dpi=150, metadata=meta)
        paths.append(p)
    plt.close(fig)
    return paths


# --------------------------------------------------------------------------- entry point


def _md_caption(name: str, caption: str) -> str:
    number = {"table2": "II", "table3": "III"}[name]
    return f"**Table {number}.** " + caption.replace(r"$\hat{V}(s_0)$", "V̂(s0)") + "."


def write_report(study_dir: str | Path, out_dir: str | Path | None = None) -> dict[str, Any]:
    """Write the tables and figures of the study in ``study_dir``; returns the summary.

    Raises:
        UserInputError: no study, or no configuration with all folds finished.
    """
    store = ResultsStore(study_dir)
    manifest = store.manifest()
    n_folds = manifest["protocol"]["n_folds"]
    runs = store.runs()
    scores, diverged = config_scores(runs, n_folds)
    if not scores:
        raise UserInputError(
            f"{store.root}: no configuration has all {n_folds} folds finished yet ({len(runs)} "
            "runs)"
        )
    out = Path(out_dir) if out_dir is not None else store.root / "report"
    out.mkdir(parents=True, exist_ok=True)
    t2, t3 = table2(scores), table3(scores)
    seeded = _n_seeds(scores) > 1
    t2_cols = [*_T2, ("seed_std", "Seed STD")] if seeded else _T2
    t3_cols = [*_T3, ("error_seed_std", "Error seed STD")] if seeded else _T3
    files = []
    for name, rows, cols, caption in (
        (
            "table2",
            t2,
            t2_cols,
            r"Summary statistics of the average $\hat{V}(s_0)$ for each algorithm",
        ),
        (
            "table3",
            t3,
            t3_cols,
            "Best performance (lowest absolute error) for each algorithm with its hyper-parameters",
        ),
    ):
        for ext, text in (
            ("md", to_markdown(rows, cols, caption=_md_caption(name, caption))),
            ("csv", to_csv(rows)),
            ("tex", to_latex(rows, cols, caption, f"tab:{name}")),
        ):
            p = out / f"{name}.{ext}"
            p.write_text(text)
            files.append(p)
    truth = float(np.mean([f["ground_truth"] for f in manifest["folds"]]))
    files += _figures(out, store.dataset(), scores, truth)
    summary = {
        "study": str(store.root),
        "runs": len(runs),
        "complete_configs": len(scores),
        "diverged_runs": diverged,
        "ground_truth_mean": truth,
        "protocol": manifest["protocol"],
        "table2": t2,
        "table3": t3,
        "files": [str(p) for p in files],
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary
