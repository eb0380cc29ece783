"""The SCR method: detection, absolute threshold, guards, windows, pre-roll and staleness."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from emobot.perception.eda_synth import EdaSpec, SynthScr, peak_delay_s, synthesize
from emobot.perception.scr import (
    Scr,
    ScrCounter,
    ScrDetector,
    ScrParams,
    WindowResult,
    analyse_window,
    count_scrs,
    detect_scrs,
)

NS = 1_000_000_000
DELAY_S = peak_delay_s()


def _spec(duration_s: float = 60.0, scrs: tuple[SynthScr, ...] = (), **kw: object) -> EdaSpec:
    return EdaSpec(duration_s=duration_s, scrs=scrs, **kw)  # type: ignore[arg-type]


def _scrs(*pairs: tuple[float, float]) -> tuple[SynthScr, ...]:
    return tuple(SynthScr(onset, amp) for onset, amp in pairs)


# --------------------------------------------------------------------------- detection


def test_isolated_responses_are_found_with_their_time_and_amplitude() -> None:
    """Each response is found once, its peak within 0.5 s and its amplitude within 15%."""
    truth = _scrs((5, 0.1), (17, 0.3), (30, 0.06), (44, 1.0))
    eda = synthesize(_spec(scrs=truth, noise_us=0.002, wander_us=0.02), seed=1)
    found = detect_scrs(eda.values_us)
    assert len(found) == len(truth)
    for scr, true_peak_s, true_amp in zip(found, eda.peak_times_s, eda.amplitudes_us, strict=True):
        assert abs(scr.peak_t_ns / NS - true_peak_s) <= 0.5
        assert scr.amplitude_us == pytest.approx(true_amp, rel=0.15)
        assert scr.onset_t_ns < scr.peak_t_ns
        assert 0.5 <= scr.rise_s <= 5.0


def test_threshold_is_absolute_not_relative_to_the_largest_response() -> None:
    """A 0.06 µS response next to a 2 µS one still counts; a 0.03 µS one does not."""
    eda = synthesize(_spec(scrs=_scrs((5, 2.0), (25, 0.06), (45, 0.03)), noise_us=0.001), seed=2)
    amplitudes = [s.amplitude_us for s in detect_scrs(eda.values_us)]
    assert len(amplitudes) == 2
    assert amplitudes[1] == pytest.approx(0.06, rel=0.2)
    # The threshold is configurable: 0.02 µS admits the third.
    assert count_scrs(eda.values_us, ScrParams(amplitude_min_us=0.02)) == 3


def test_superimposed_response_on_a_decay_is_counted_from_its_trough() -> None:
    """A second response 3 s after the first is counted, measured from the trough between."""
    eda = synthesize(_spec(30, _scrs((5, 0.5), (8, 0.2)), noise_us=0.001), seed=3)
    found = detect_scrs(eda.values_us)
    assert len(found) == 2
    # Trough-to-peak: measured from the trough after the first peak, so the decay still under
    # way makes it smaller than the 0.2 µS that was added (the method's known bias).
    assert found[1].onset_t_ns > found[0].peak_t_ns
    assert 0.05 <= found[1].amplitude_us < 0.2


def test_noise_slow_drift_and_wander_alone_give_no_responses() -> None:
    """Sensor noise, a tonic drift of 0.005 µS/s and slow wander are not SCRs."""
    for seed in range(10):
        spec = _spec(noise_us=0.005, drift_us_per_s=0.005, wander_us=0.05, quantum_us=0.0009)
        assert detect_scrs(synthesize(spec, seed=seed).values_us) == []


def test_noise_dip_inside_a_rise_does_not_split_the_response() -> None:
    """A 0.02 µS dip halfway up a 0.08 µS rise still gives one response of the full size."""
    x = np.full(80, 2.0)
    x[20:24] = 2.0 + np.array([0.01, 0.02, 0.03, 0.04])
    x[24:26] = 2.02  # a dip of 0.02 (more than the hysteresis), then the rise goes on
    x[26:30] = 2.0 + np.array([0.05, 0.06, 0.07, 0.08])
    x[30:80] = 2.0 + 0.08 * np.exp(-np.arange(50) / 12)
    found = detect_scrs(x, ScrParams(filter_taps=1))
    assert len(found) == 1
    assert found[0].amplitude_us == pytest.approx(0.08, abs=0.005)


def test_refractory_and_minimum_rise_rules() -> None:
    """A one-sample step is too fast a rise; peaks closer than the refractory time merge."""
    step = np.r_[np.full(20, 2.0), np.full(20, 2.3), 2.3 - 0.3 * (1 - np.exp(-np.arange(40) / 4))]
    assert detect_scrs(step, ScrParams(filter_taps=1, min_rise_s=0.5)) == []
    assert len(detect_scrs(step, ScrParams(filter_taps=1, min_rise_s=0.0))) == 1
    eda = synthesize(_spec(30, _scrs((5, 0.3), (7.5, 0.3)), noise_us=0.0), seed=0)
    assert len(detect_scrs(eda.values_us)) == 2
    assert len(detect_scrs(eda.values_us, ScrParams(refractory_s=3.0))) == 1


# --------------------------------------------------------------------------- guards


@pytest.mark.parametrize("value", [0.0, 2.0, 0.01])
def test_flat_or_all_zero_window_is_no_signal(value: float) -> None:
    """A constant reading (stuck sensor) or ~0 µS (off the wrist) is 'no_signal', 0 SCRs."""
    result = analyse_window(np.full(40, value))
    assert result.signal == "no_signal"
    assert result.n_scr == 0
    assert not result.present()


def test_off_wrist_then_back_on_is_not_a_response() -> None:
    """Putting the wristband back (0 → 2 µS) is a break in the signal, not an SCR."""
    eda = synthesize(_spec(60, off_wrist=((0.0, 20.0),), noise_us=0.002), seed=4)
    assert detect_scrs(eda.values_us) == []
    first = analyse_window(eda.values_us[:80])
    assert first.signal == "no_signal"
    assert analyse_window(eda.values_us[80:160], t0_ns=20 * NS).signal == "ok"


def test_short_nan_runs_are_forward_filled() -> None:
    """NaN runs up to max_fill_s are filled: the response on them is still counted."""
    eda = synthesize(_spec(20, _scrs((5, 0.3)), noise_us=0.001), seed=5)
    x = eda.values_us.copy()
    x[22:25] = np.nan  # 0.75 s, inside the rise and peak
    x[60:64] = np.nan  # 1.0 s: the longest run filled by default
    result = analyse_window(x)
    assert result.signal == "ok"
    assert result.n_scr == 1
    assert result.n_filled == 7
    assert result.n_valid == 80


def test_long_dropout_breaks_the_signal_and_shortens_the_window() -> None:
    """A NaN run over max_fill_s is missing data: no response across it; the window is short."""
    x = synthesize(_spec(20, _scrs((5, 0.3)), noise_us=0.001), seed=6).values_us.copy()
    x[20:60] = np.nan  # 10 s gone, the whole response with it
    result = analyse_window(x)
    assert result.n_scr == 0
    assert result.signal == "short"
    assert result.n_valid == 44  # 40 real samples and the first 1 s of the run, filled
    assert result.n_filled == 4


def test_timestamp_gap_breaks_the_signal() -> None:
    """A level change across a 5 s timestamp jump is not a response; without the jump it is."""
    x = np.r_[np.full(40, 2.0), np.full(40, 2.3)] + 0.001 * np.sin(np.arange(80))
    nominal = [round(i * NS / 4) for i in range(80)]
    gapped = nominal[:40] + [t + 5 * NS for t in nominal[40:]]
    det = ScrDetector(ScrParams(min_rise_s=0.0))
    found = [s for i, t in enumerate(gapped) for s in det.push(t, float(x[i]))] + det.finish()
    assert found == []
    assert det.breaks == 2  # the gap, and the end of data
    assert len(detect_scrs(x, ScrParams(min_rise_s=0.0), times_ns=nominal)) == 1


def test_out_of_order_samples_are_dropped() -> None:
    """A sample whose timestamp does not advance is ignored, not fed to the filter."""
    det = ScrDetector()
    det.push(1 * NS, 2.0)
    det.push(1 * NS, 5.0)
    assert det.last_status == "dropped"


def test_too_short_window_is_short() -> None:
    """A 3 s window (below min_window_s) is 'short' and counts nothing."""
    eda = synthesize(_spec(3, _scrs((0.5, 0.5)), noise_us=0.001), seed=7)
    result = analyse_window(eda.values_us)
    assert result.signal == "short"
    assert result.n_scr == 0


def test_params_refuse_impossible_settings_with_a_clear_message() -> None:
    """Cut-off above Nyquist, an even filter length, a gap shorter than a sample: refused."""
    with pytest.raises(ValidationError, match="Nyquist"):
        ScrParams(lowpass_hz=2.5)
    with pytest.raises(ValidationError, match="odd"):
        ScrParams(filter_taps=8)
    with pytest.raises(ValidationError, match="sample period"):
        ScrParams(max_gap_s=0.1)
    with pytest.raises(ValidationError, match="amplitude_min_us"):
        ScrParams(amplitude_min_us=0)
    with pytest.raises(ValueError, match="times_ns"):
        detect_scrs([1.0, 2.0], times_ns=[0])


# --------------------------------------------------------------------------- streaming


def _stream(counter: ScrCounter, values: np.ndarray, t0_ns: int = 0) -> list[Scr | WindowResult]:
    out: list[Scr | WindowResult] = []
    for i, v in enumerate(values.tolist()):
        out += counter.push(t0_ns + round(i * NS / 4), v)
    return out


def test_streaming_finds_exactly_what_the_batch_path_finds() -> None:
    """The counter's SCRs equal detect_scrs on the same samples (same code, same filter)."""
    onsets = np.arange(3.0, 115.0, 7.3)
    eda = synthesize(_spec(120, _scrs(*[(o, 0.07 + 0.04 * (i % 5)) for i, o in enumerate(onsets)]),
                           noise_us=0.003, wander_us=0.05), seed=8)  # fmt: skip
    out = _stream(ScrCounter(window_s=10), eda.values_us)
    streamed = [o for o in out if isinstance(o, Scr)]
    assert streamed == detect_scrs(eda.values_us)
    assert len(streamed) == len(onsets)


def test_response_across_a_window_boundary_is_counted_once_by_its_peak() -> None:
    """Onset in one window, peak in the next: counted once, in the window of the peak."""
    # Onsets 0.9 s before each boundary: the peak lands ~0.3 s after it.
    truth = _scrs((9.1, 0.2), (19.1, 0.1), (29.5, 0.3), (38.0, 0.15))
    eda = synthesize(_spec(60, truth, noise_us=0.002), seed=9)
    windows = [
        o for o in _stream(ScrCounter(window_s=10), eda.values_us) if isinstance(o, WindowResult)
    ]
    counts = [w.n_scr for w in windows]
    expected = [int(np.sum((eda.peak_times_s >= w.start_ns / NS)
                           & (eda.peak_times_s < w.end_ns / NS)))
                for w in windows]  # fmt: skip
    assert counts == expected
    assert counts[:4] == [0, 1, 1, 2]
    assert sum(counts) == len(truth)
    for w in windows:
        assert all(w.start_ns <= p.peak_t_ns < w.end_ns for p in w.peaks)
    # Without the pre-roll the window alone sees only the top of the rise and loses it.
    assert analyse_window(eda.values_us[40:80], t0_ns=10 * NS).n_scr == 0


def test_window_closes_only_once_its_last_peak_is_settled() -> None:
    """A peak just before the boundary, confirmed after it, still belongs to the first window."""
    eda = synthesize(_spec(30, _scrs((9.7 - DELAY_S, 0.2)), noise_us=0.0), seed=10)
    counter = ScrCounter(window_s=10)
    confirmed_at: list[int] = []
    closed_at: list[int] = []
    windows: list[WindowResult] = []
    for t, v in zip(eda.t_ns, eda.values_us.tolist(), strict=True):
        for item in counter.push(t, v):
            if isinstance(item, Scr):
                confirmed_at.append(t)
            else:
                closed_at.append(t)
                windows.append(item)
    assert confirmed_at[0] >= 10 * NS  # the peak was confirmed after the window's end ...
    assert windows[0].n_scr == 1  # ... and still counted in it
    assert windows[0].peaks[0].peak_t_ns < 10 * NS
    # Settled confirm_s + the filter's half span after the end.
    assert counter.settle_ns == round((2.0 + 1.0) * NS)
    assert closed_at[0] == 13 * NS


def _poll_until(counter: ScrCounter, start_s: float, end_s: float) -> list[Scr | WindowResult]:
    out: list[Scr | WindowResult] = []
    t = start_s
    while t <= end_s:
        out += counter.poll(round(t * NS))
        t += 0.5
    return out


def test_stale_stream_is_flagged_by_the_clock_without_any_sample() -> None:
    """After the last sample, polls close the windows the silence overran as 'stale'."""
    counter = ScrCounter(window_s=10, stale_timeout_s=5)
    eda = synthesize(_spec(22, _scrs((3, 0.2), (17, 0.2)), noise_us=0.002), seed=11)
    out = _stream(counter, eda.values_us)  # samples 0 .. 21.75 s
    assert [o.signal for o in out if isinstance(o, WindowResult)] == ["ok"]
    assert not counter.stale(26 * NS)
    assert counter.poll(26 * NS) == []  # silent 4.25 s: not stale yet
    assert counter.stale(27 * NS)
    later = _poll_until(counter, 27, 45)
    windows = [o for o in later if isinstance(o, WindowResult)]
    # [10, 20) was fully covered by data: settled normally once the stream died.
    assert [(w.start_ns // NS, w.signal) for w in windows] == [
        (10, "ok"),
        (20, "stale"),
        (30, "stale"),
    ]
    assert windows[0].n_scr == 1
    assert windows[1].n_received == 8
    assert windows[2].n_received == 0
    assert windows[2].n_scr == 0


def test_stale_before_any_sample_and_recovery() -> None:
    """No sample at all: windows go stale from the first poll; samples bring 'ok' back."""
    counter = ScrCounter(window_s=10, stale_timeout_s=5)
    assert counter.poll(0) == []
    assert not counter.stale(4 * NS)
    out = _poll_until(counter, 0, 26)
    stale = [(o.start_ns // NS, o.signal) for o in out if isinstance(o, WindowResult)]
    assert stale == [(0, "stale"), (10, "stale")]
    eda = synthesize(_spec(40, noise_us=0.002, t0_s=26.0), seed=12)
    resumed = _stream(counter, eda.values_us, t0_ns=26 * NS)
    signals = [(o.start_ns // NS, o.signal) for o in resumed if isinstance(o, WindowResult)]
    # [20, 30) had only 4 s of data; the full windows after it are ok again.
    assert signals[0] == (20, "short")
    assert signals[1:] == [(30, "ok"), (40, "ok"), (50, "ok")]


def test_staleness_follows_arrival_time_not_sample_time() -> None:
    """A replayed stream whose sample times lag the clock by an hour is not stale."""
    counter = ScrCounter(window_s=10, stale_timeout_s=5)
    offset = 3600 * NS
    for i in range(80):
        t = round(i * NS / 4)
        counter.push(t, 2.0 + 0.001 * math.sin(i), arrival_ns=t + offset)
        assert counter.poll(t + offset) == []


def test_counter_refuses_bad_window_and_timeout() -> None:
    """Window and stale timeout must be positive."""
    with pytest.raises(ValueError, match="window_s"):
        ScrCounter(window_s=0)
    with pytest.raises(ValueError, match="stale_timeout_s"):
        ScrCounter(stale_timeout_s=-1)


# --------------------------------------------------------------------------- properties


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    window_s=st.sampled_from([4.0, 5.0, 7.5, 10.0, 13.0]),
    n_nan=st.integers(0, 6),
    gap=st.booleans(),
)
def test_every_response_is_counted_exactly_once_whatever_the_windows(
    seed: int, window_s: float, n_nan: int, gap: bool
) -> None:
    """Streaming finds what batch finds, and each SCR lands in exactly the window of its peak."""
    rng = np.random.default_rng(seed)
    onsets = np.sort(rng.uniform(0.5, 55, size=int(rng.integers(0, 9))))
    scrs = _scrs(*[(float(o), float(rng.uniform(0.06, 0.6))) for o in onsets])
    x = synthesize(_spec(60, scrs, noise_us=0.004, wander_us=0.05), seed=seed).values_us.copy()
    for start in rng.integers(0, 230, size=n_nan):
        x[start : start + int(rng.integers(1, 8))] = np.nan
    times = [round(i * NS / 4) for i in range(len(x))]
    if gap:
        cut = int(rng.integers(20, 220))
        times = times[:cut] + [t + 3 * NS for t in times[cut:]]
    counter = ScrCounter(window_s=window_s)
    out: list[Scr | WindowResult] = []
    for t, v in zip(times, x.tolist(), strict=True):
        out += counter.push(t, v)
    streamed = [o for o in out if isinstance(o, Scr)]
    batch = detect_scrs(x, times_ns=times)
    # The batch run ends with a flush; the stream may still hold the last few seconds.
    assert streamed == batch[: len(streamed)]
    windows = [o for o in out if isinstance(o, WindowResult)]
    counted = [p for w in windows for p in w.peaks]
    last_end = windows[-1].end_ns if windows else 0
    assert counted == [p for p in streamed if p.peak_t_ns < last_end]
    for w in windows:
        assert all(w.start_ns <= p.peak_t_ns < w.end_ns for p in w.peaks) or w.signal == "no_signal"


@pytest.mark.parametrize("taps", [3, 5, 9, 15, 31, 101, 255])
def test_lowpass_taps_are_scipy_firwin_bit_for_bit(taps):
    """The numpy window-method low-pass equals scipy.signal.firwin (Hamming), normalised,
    exactly: same filter, same SCRs, without importing scipy.signal at start."""
    from scipy.signal import firwin

    from emobot.perception.scr import ScrParams, lowpass_taps

    for fs in (4.0, 8.0, 32.0, 64.0, 100.0):
        for cutoff in np.linspace(0.05, 0.49, 9) * fs:
            params = ScrParams(sampling_rate_hz=fs, lowpass_hz=float(cutoff), filter_taps=taps)
            ref = firwin(taps, float(cutoff), fs=fs, window="hamming")
            ref = ref / ref.sum()
            assert lowpass_taps(params) == tuple(float(c) for c in ref), (taps, fs, cutoff)
