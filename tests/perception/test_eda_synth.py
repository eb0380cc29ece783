"""The synthetic EDA generator: response shape, ground truth, faults, determinism, streaming."""

from __future__ import annotations

import math

import numpy as np
import pytest

from emobot.perception.eda_synth import (
    EdaSpec,
    EdaStream,
    SynthScr,
    peak_delay_s,
    scr_shape,
    synthesize,
)


def test_response_shape_has_unit_peak_at_the_analytic_delay() -> None:
    """The bi-exponential is 0 before onset, peaks at 1.0 at peak_delay_s, then decays."""
    t = np.linspace(-2, 20, 22001)
    s = scr_shape(t)
    assert np.all(s[t <= 0] == 0)
    assert s.max() == pytest.approx(1.0, abs=1e-6)
    assert t[np.argmax(s)] == pytest.approx(peak_delay_s(), abs=1e-3)
    assert peak_delay_s(0.75, 2.0) == pytest.approx(1.177, abs=1e-3)
    assert s[-1] < 0.001


def test_time_constants_are_checked() -> None:
    """tau_decay must exceed tau_rise, both positive."""
    with pytest.raises(ValueError, match="tau_rise_s < tau_decay_s"):
        peak_delay_s(2.0, 1.0)
    with pytest.raises(ValueError, match="tau"):
        EdaSpec(duration_s=10, tau_rise_s=0)
    with pytest.raises(ValueError, match="positive"):
        EdaSpec(duration_s=0)


def test_isolated_response_rises_by_its_amplitude_on_the_tonic_level() -> None:
    """Without noise, tonic + one SCR: baseline, then a rise of exactly the amplitude."""
    spec = EdaSpec(duration_s=30, tonic_us=3.0, noise_us=0, scrs=(SynthScr(10.0, 0.4),),
                   sampling_rate_hz=64)  # fmt: skip
    eda = synthesize(spec)
    assert len(eda.values_us) == 30 * 64
    assert eda.values_us[: 10 * 64].tolist() == [3.0] * 640
    assert eda.values_us.max() - 3.0 == pytest.approx(0.4, rel=1e-3)
    assert eda.peak_times_s.tolist() == pytest.approx([10.0 + peak_delay_s()])
    assert eda.amplitudes_us.tolist() == [0.4]


def test_drift_noise_and_quantisation() -> None:
    """Drift is linear, noise has the asked spread, values sit on the quantum grid."""
    spec = EdaSpec(duration_s=600, drift_us_per_s=0.001, noise_us=0.01, quantum_us=0.001)
    eda = synthesize(spec, seed=3)
    slope = np.polyfit(eda.t_s, eda.values_us, 1)[0]
    assert slope == pytest.approx(0.001, rel=0.05)
    residual = eda.values_us - np.polyval(np.polyfit(eda.t_s, eda.values_us, 1), eda.t_s)
    assert np.std(residual) == pytest.approx(0.01, rel=0.1)
    assert np.allclose(np.round(eda.values_us / 0.001) * 0.001, eda.values_us)


def test_faults_dropouts_flat_and_off_wrist() -> None:
    """Dropouts are NaN, flat ranges are constant, off-wrist ranges read about 0 µS."""
    spec = EdaSpec(duration_s=30, noise_us=0.01, wander_us=0.1,
                   dropouts=((2.0, 3.0),), flat=((10.0, 15.0),),
                   off_wrist=((20.0, 25.0),))  # fmt: skip
    eda = synthesize(spec, seed=1)
    t, x = eda.t_s, eda.values_us
    assert np.isnan(x[(t >= 2) & (t < 3)]).all()
    assert not np.isnan(x[(t < 2) | (t >= 3)]).any()
    flat = x[(t >= 10) & (t < 15)]
    assert np.ptp(flat) == 0
    off = x[(t >= 20) & (t < 25)]
    assert off.max() < 0.02
    assert x[(t >= 25)].min() > 1.0


def test_same_seed_same_signal_other_seed_other_noise() -> None:
    """Rendering is deterministic for a seed."""
    spec = EdaSpec(duration_s=20, noise_us=0.01, wander_us=0.05, scrs=(SynthScr(5, 0.2),))
    a, b, c = synthesize(spec, seed=4), synthesize(spec, seed=4), synthesize(spec, seed=5)
    assert np.array_equal(a.values_us, b.values_us)
    assert not np.array_equal(a.values_us, c.values_us)


def test_stream_matches_the_model_and_takes_responses_triggered_on_the_fly() -> None:
    """Noise-free stream: tonic, then the triggered SCR's rise; faults switch on and off."""
    stream = EdaStream(tonic_us=2.0, noise_us=0, wander_us=0)
    samples = [stream.next_sample() for _ in range(20)]
    assert [t for t, _ in samples[:3]] == [0.0, 0.25, 0.5]
    assert all(v == 2.0 for _, v in samples)
    stream.trigger(onset_s=stream.next_t_s, amplitude_us=0.3)
    later = [stream.next_sample()[1] for _ in range(40)]
    assert max(later) - 2.0 == pytest.approx(0.3, abs=0.01)
    stream.dropout = True
    assert math.isnan(stream.next_sample()[1])
    stream.dropout = False
    stream.off_wrist = True
    assert stream.next_sample()[1] < 0.02
    with pytest.raises(ValueError, match="amplitude_us"):
        stream.trigger(1.0, -0.1)


def test_stream_is_deterministic_for_a_seed() -> None:
    """Two streams with one seed and the same triggers give identical samples."""
    def run(seed: int) -> list[float]:
        s = EdaStream(seed=seed, noise_us=0.005, wander_us=0.05)
        s.trigger(3.0, 0.2)
        return [s.next_sample()[1] for _ in range(100)]

    assert run(1) == run(1)
    assert run(1) != run(2)


def _batched(batches: list[int], **kw: float) -> list[float]:
    """A stream read in ``batches``, with responses triggered just before the batch that
    holds their onset (as the simulator's E4 triggers them while taking its ticks)."""
    stream = EdaStream(sampling_rate_hz=4.0, tonic_us=2.0, drift_us_per_s=0.001, noise_us=0.003,
                       seed=5, t0_s=100.0, **kw)
    rng = np.random.default_rng(1)
    onsets = sorted((100 + float(rng.uniform(0, 600)), float(rng.uniform(0.05, 0.5)))
                    for _ in range(60))
    out: list[float] = []
    done = 0
    for n in batches:
        end = 100 + (done + n) / 4
        while onsets and onsets[0][0] < end:
            stream.trigger(*onsets.pop(0))
        drops = [(done + j) % 500 < 20 for j in range(n)]  # a dropout spell now and then
        out += stream.next_samples(n, drops)
        done += n
    return out


def test_batched_samples_do_not_depend_on_the_batches_and_match_one_at_a_time() -> None:
    one = _batched([1] * 2400)
    same = np.array(one).tobytes()  # bit for bit (NaN included)
    assert np.array(_batched([6] * 400)).tobytes() == same
    assert np.array(_batched([7, 13, 400, 1, 1979])).tobytes() == same
    assert sum(math.isnan(v) for v in one) == 5 * 20
    # the same signal as next_sample, up to the last bit of the responses' sum
    stream = EdaStream(sampling_rate_hz=4.0, tonic_us=2.0, drift_us_per_s=0.001, noise_us=0.003,
                       seed=5, t0_s=100.0)
    rng = np.random.default_rng(1)
    onsets = sorted((100 + float(rng.uniform(0, 600)), float(rng.uniform(0.05, 0.5)))
                    for _ in range(60))
    ref = []
    for i in range(2400):
        while onsets and onsets[0][0] < 100 + (i + 1) / 4:
            stream.trigger(*onsets.pop(0))
        stream.dropout = i % 500 < 20
        ref.append(stream.next_sample()[1])
    got = np.array(one)
    assert np.array_equal(np.isnan(got), np.isnan(ref))
    assert np.nanmax(np.abs(got - np.array(ref))) < 1e-12
    assert np.nanmax(got) > 2.3  # the responses are in it


def test_batched_samples_check_the_dropout_flags() -> None:
    stream = EdaStream()
    with pytest.raises(ValueError, match="need 3 flags"):
        stream.next_samples(3, [True])
    assert stream.next_samples(0) == []
