"""SCR counting cost per 60 s window of 4 Hz EDA; prints JSON.

* ``batch_ms_per_window``: :func:`emobot.perception.scr.analyse_window` on one 60 s window
  (240 samples) — median and p95 over the set.
* ``stream_ms_per_window``: the same samples pushed one by one through
  :class:`~emobot.perception.scr.ScrCounter` (what the plugin does), per 60 s of signal.
* ``stream_us_per_sample``: the streaming cost of one sample (the plugin's per-event work,
  without the bus).
* ``neurokit_ms_per_window``: NeuroKit2's ``eda_process`` on the same windows, for scale
  (skipped with ``--no-neurokit`` or when NeuroKit2 is not installed).

Windows come from :mod:`emobot.perception.eda_synth` (0-6 SCRs of 0.05-0.5 µS, noise, drift,
wander), seeded. The issue sets no target; one core of this machine is shared, so expect noise.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
import warnings
from typing import Any

import numpy as np

from emobot.perception.eda_synth import EdaSpec, SynthScr, synthesize
from emobot.perception.scr import ScrCounter, ScrParams, analyse_window

WINDOW_S = 60.0


def _windows(n: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        n_scr = int(rng.integers(0, 7))
        onsets = np.sort(rng.uniform(1, WINDOW_S - 5, size=n_scr))
        scrs = tuple(SynthScr(float(o), float(rng.uniform(0.05, 0.5))) for o in onsets)
        spec = EdaSpec(duration_s=WINDOW_S, scrs=scrs, noise_us=0.003, wander_us=0.05,
                       drift_us_per_s=float(rng.uniform(-0.003, 0.003)))  # fmt: skip
        out.append(synthesize(spec, seed=seed + k).values_us)
    return out


def _stats_ms(samples_s: list[float]) -> dict[str, float]:
    ms = sorted(s * 1e3 for s in samples_s)
    return {
        "median": round(statistics.median(ms), 4),
        "p95": round(ms[min(len(ms) - 1, int(0.95 * len(ms)))], 4),
        "n": len(ms),
    }


def run(
    n_windows: int = 50, repeats: int = 3, *, neurokit: bool = True, seed: int = 0
) -> dict[str, Any]:
    """Time the SCR counter; returns the JSON-able result."""
    params = ScrParams()
    windows = _windows(n_windows, seed)
    analyse_window(windows[0], params)  # warm caches (filter taps, imports)

    batch: list[float] = []
    stream: list[float] = []
    period_ns = params.period_ns
    for _ in range(repeats):
        for x in windows:
            t0 = time.perf_counter()
            analyse_window(x, params)
            batch.append(time.perf_counter() - t0)
            values = x.tolist()
            counter = ScrCounter(params, window_s=10.0)
            t0 = time.perf_counter()
            for i, v in enumerate(values):
                counter.push(i * period_ns, v)
            stream.append(time.perf_counter() - t0)

    result: dict[str, Any] = {
        "bench": "perception_scr",
        "window_s": WINDOW_S,
        "sampling_rate_hz": params.sampling_rate_hz,
        "samples_per_window": len(windows[0]),
        "batch_ms_per_window": _stats_ms(batch),
        "stream_ms_per_window": _stats_ms(stream),
        "stream_us_per_sample": round(statistics.median(stream) / len(windows[0]) * 1e6, 3),
    }
    if neurokit:
        try:
            import neurokit2 as nk
        except ImportError:
            result["neurokit_ms_per_window"] = None
        else:
            times: list[float] = []
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # "sampled at very low frequency" at 4 Hz
                nk.eda_process(windows[0], sampling_rate=4, amplitude_min=0.0)
                for x in windows:
                    t0 = time.perf_counter()
                    nk.eda_process(x, sampling_rate=4, amplitude_min=0.0)
                    times.append(time.perf_counter() - t0)
            result["neurokit_ms_per_window"] = _stats_ms(times)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--windows", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-neurokit", action="store_true")
    args = parser.parse_args()
    print(json.dumps(run(args.windows, args.repeats, neurokit=not args.no_neurokit), indent=2))


if __name__ == "__main__":
    main()
