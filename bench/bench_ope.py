"""Cost of the off-policy evaluation of one policy and of its ground truth in the simulator.

* ``ope_s``: FQE + PDWIS + WDR with a 200-resample bootstrap on a synthetic dataset of the
  paper's size (54 subjects' worth is not needed: 5 subjects × 3 games, as the default run);
* ``truth_s_per_subject``: ``emobot run --policy onnx`` of a random-weight greedy Q network,
  per simulated subject (the default simulator config), i.e. what ``--truth-subjects N`` costs
  per policy and subject.

Prints one JSON line. Wall and CPU times; the machine's load is reported beside them.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from emobot.learning import ope
from emobot.learning.synthetic import synthetic_dataset


def _child_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def main(truth_subjects: int) -> dict:
    ds = synthetic_dataset(n_subjects=5, games_per_subject=3, steps_per_game=(4, 7), seed=3)
    rng = np.random.default_rng(0)
    pi = ope.greedy_matrix(rng.integers(0, 9, 18))
    ep = ope.episodes_from_dataset(ds)
    t0, c0 = time.perf_counter(), time.process_time()
    res = ope.evaluate(ep, pi, 0.99, n_boot=200)
    ope_wall, ope_cpu = time.perf_counter() - t0, time.process_time() - c0
    out = {
        "bench": "ope",
        "episodes": ep.n,
        "ope_s": round(ope_wall, 3),
        "ope_cpu_s": round(ope_cpu, 3),
        "ess": round(res.ess, 2),
        "load_avg_1m": round(os.getloadavg()[0], 2),
    }
    if truth_subjects:
        import onnx

        from emobot.learning.evaluation import simulate_policy
        from emobot.learning.qnet import Mlp, QNet

        with tempfile.TemporaryDirectory() as tmp:
            w = rng.normal(size=(9, 8)).astype(np.float32)
            net = QNet([Mlp([w], [np.zeros(9, np.float32)], "relu")])
            model = Path(tmp) / "policy.onnx"
            onnx.save(net.to_onnx(), str(model))
            t0, c0 = time.perf_counter(), _child_cpu()
            truth = simulate_policy(
                model, subjects=truth_subjects, seed=1, gamma=0.99, workdir=Path(tmp)
            )
            wall, cpu = time.perf_counter() - t0, _child_cpu() - c0
        out.update(
            truth_subjects=truth_subjects,
            truth_s_per_subject=round(wall / truth_subjects, 2),
            truth_cpu_s_per_subject=round(cpu / truth_subjects, 2),
            truth_games=truth.n_games,
        )
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--truth-subjects", type=int, default=1)
    print(json.dumps(main(ap.parse_args().truth_subjects)))
