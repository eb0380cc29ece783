"""Validation of the SCR counter on simulated EDA with known counts (issue 4, point 1).

Signals come from NeuroKit2's ``eda_simulate`` at 64 Hz (it adds no noise when sampled below
50 Hz), block-averaged to the E4's 4 Hz, one 60 s window each, with ``scr_number`` known.
Two sets of 54 windows (0-8 SCRs each):

* ``simulated``: ``eda_simulate`` as is (noise 0.01-0.03, drift -0.01 µS/s; SCRs ~0.8 µS);
* ``scaled``: the simulated responses scaled to 0.1-0.6 of their size (peaks ~0.08-0.5 µS
  after averaging) with Laplace noise of 0.01-0.04 µS added by NeuroKit2's
  ``signal_distort`` at 64 Hz — closer to the threshold.

Both our count and NeuroKit2's are compared with the truth. NeuroKit2's ``amplitude_min`` is
*relative* to the window's largest response, so it is set to 0 and its ``SCR_Amplitude`` is
filtered by the same absolute 0.05 µS threshold here.

Run with ``-s`` to see the agreement figures (they are also attached as test properties).
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest

from emobot.perception.scr import ScrParams, analyse_window

nk = pytest.importorskip("neurokit2")

SIM_HZ = 64
E4_HZ = 4
DURATION_S = 60
COUNTS = range(9)
SEEDS = range(6)
THRESHOLD_US = 0.05


@dataclass(frozen=True)
class Agreement:
    n_windows: int
    ours_exact: float
    ours_presence: float
    nk_exact: float
    nk_presence: float


def _downsample(x: np.ndarray) -> np.ndarray:
    # The E4 reports 4 Hz; averaging blocks of 16 is the anti-aliasing a sensor's ADC does.
    factor = SIM_HZ // E4_HZ
    n = DURATION_S * SIM_HZ
    return x[:n].reshape(-1, factor).mean(axis=1)


def _simulated(n_scr: int, seed: int) -> np.ndarray:
    noise = (0.01, 0.02, 0.03)[seed % 3]
    x = nk.eda_simulate(
        duration=DURATION_S, sampling_rate=SIM_HZ, scr_number=n_scr, noise=noise,
        drift=-0.01, random_state=1000 + 10 * n_scr + seed,
    )  # fmt: skip
    return _downsample(np.asarray(x))


def _scaled(n_scr: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(5000 + 10 * n_scr + seed)
    scale = rng.uniform(0.1, 0.6)
    noise = rng.uniform(0.01, 0.04)
    x = np.asarray(
        nk.eda_simulate(
            duration=DURATION_S, sampling_rate=SIM_HZ, scr_number=n_scr, noise=0,
            drift=-0.01, random_state=2000 + 10 * n_scr + seed,
        )
    )  # fmt: skip
    baseline = 1.0 - 0.01 * np.linspace(0, DURATION_S, len(x))
    x = baseline + scale * (x - baseline)
    x = nk.signal_distort(
        x, sampling_rate=SIM_HZ, noise_amplitude=noise, noise_frequency=[5, 10, 100],
        noise_shape="laplace", silent=True, random_state=3000 + 10 * n_scr + seed,
    )  # fmt: skip
    return _downsample(np.asarray(x))


def _nk_count(x: np.ndarray) -> int:
    with warnings.catch_warnings():
        # "sampled at very low frequency. Skipping filtering." — expected at 4 Hz.
        warnings.simplefilter("ignore")
        _, info = nk.eda_process(x, sampling_rate=E4_HZ, amplitude_min=0.0)
    amplitudes = np.asarray(info["SCR_Amplitude"], dtype=float)
    return int(np.sum(amplitudes >= THRESHOLD_US))


def _agreement(make: Callable[[int, int], np.ndarray]) -> Agreement:
    params = ScrParams(amplitude_min_us=THRESHOLD_US)
    truth, ours, theirs = [], [], []
    for n_scr in COUNTS:
        for seed in SEEDS:
            x = make(n_scr, seed)
            result = analyse_window(x, params)
            assert result.signal == "ok"
            truth.append(n_scr)
            ours.append(result.n_scr)
            theirs.append(_nk_count(x))
    t, o, k = np.array(truth), np.array(ours), np.array(theirs)
    return Agreement(
        n_windows=len(t),
        ours_exact=float(np.mean(o == t)),
        ours_presence=float(np.mean((o > 0) == (t > 0))),
        nk_exact=float(np.mean(k == t)),
        nk_presence=float(np.mean((k > 0) == (t > 0))),
    )


@pytest.mark.parametrize("name", ["simulated", "scaled"])
def test_counts_agree_with_known_scr_numbers(
    name: str, record_property: Callable[[str, object], None]
) -> None:
    """≥ 80% exact count agreement and ≥ 95% present/absent agreement over ≥ 50 windows."""
    agreement = _agreement(_simulated if name == "simulated" else _scaled)
    figures = {"set": name, **agreement.__dict__}
    print("\nSCR validation:", json.dumps(figures))
    for key, value in figures.items():
        record_property(key, value)
    assert agreement.n_windows >= 50
    assert agreement.ours_exact >= 0.80
    assert agreement.ours_presence >= 0.95
    # NeuroKit2 is the reference, not the bar; its figures are reported, only sanity-checked.
    assert 0.0 <= agreement.nk_exact <= 1.0


def test_realistic_shapes_from_our_generator(
    record_property: Callable[[str, object], None],
) -> None:
    """Slower, varied responses (τ_rise 0.5-1.5 s, τ_decay 2-6 s, 0.08-1 µS, ≥ 6 s apart) on a
    wandering, drifting, quantised tonic level: ≥ 90% exact, ≥ 95% present/absent.

    The misses are small responses riding on the decay of a large one: trough-to-peak measures
    the rise that is visible, which the decay shrinks below 0.05 µS (the method's known bias).
    """
    from emobot.perception.eda_synth import EdaSpec, SynthScr, synthesize

    truth, ours = [], []
    for k in range(100):
        rng = np.random.default_rng(k)
        n_scr = int(rng.integers(0, 7))
        onsets: list[float] = []
        while len(onsets) < n_scr:
            onset = float(rng.uniform(1, 52))
            if all(abs(onset - other) >= 6 for other in onsets):
                onsets.append(onset)
        tau_rise = float(rng.uniform(0.5, 1.5))
        tau_decay = float(rng.uniform(max(2.0, 1.5 * tau_rise), 6.0))
        spec = EdaSpec(
            duration_s=DURATION_S, tonic_us=float(rng.uniform(0.5, 10)),
            scrs=tuple(SynthScr(o, float(rng.uniform(0.08, 1.0))) for o in sorted(onsets)),
            tau_rise_s=tau_rise, tau_decay_s=tau_decay, noise_us=float(rng.uniform(0.002, 0.01)),
            wander_us=0.05, drift_us_per_s=float(rng.uniform(-0.003, 0.003)), quantum_us=0.0009,
        )  # fmt: skip
        result = analyse_window(synthesize(spec, seed=k).values_us)
        assert result.signal == "ok"
        truth.append(n_scr)
        ours.append(result.n_scr)
    t, o = np.array(truth), np.array(ours)
    figures = {"set": "realistic", "n_windows": len(t), "ours_exact": float(np.mean(o == t)),
               "ours_presence": float(np.mean((o > 0) == (t > 0)))}  # fmt: skip
    print("\nSCR validation:", json.dumps(figures))
    for key, value in figures.items():
        record_property(key, value)
    assert figures["ours_exact"] >= 0.90
    assert figures["ours_presence"] >= 0.95
    # Never more responses than there were: noise, drift and wander add none.
    assert np.all(o <= t)
