"""Skin-conductance responses (SCRs) in 4 Hz EDA: detection, window counting and streaming.

The arousal interpreter of the paper counts SCRs ("#SCRPeaks") per window of the Empatica E4's
4 Hz skin-conductance signal. This module is the pure algorithm; ``plugins.eda_arousal`` adapts
it to the bus.

Method (every constant is a field of :class:`ScrParams`):

1. **Sample guards.** A non-finite value (NaN, inf) is forward-filled with the last valid
   value for at most ``max_fill_s``; a longer run is missing data. A value at or below
   ``off_wrist_us`` (the E4 reads ~0 µS with no skin contact) is invalid and never filled. A
   timestamp jump larger than ``max_gap_s``, a missing run or an invalid sample *breaks* the
   detector: it flushes its filter, drops a rise in progress and starts afresh, so no response
   is ever measured across missing data. A sample whose timestamp does not advance is dropped.
2. **Low-pass.** A linear-phase (symmetric) FIR low-pass (``scipy.signal.firwin``, Hamming
   window, ``filter_taps`` taps, cutoff ``lowpass_hz``), applied centred, i.e. zero-phase: the
   filtered value of sample *i* is known once sample *i + D* has arrived (``D = (taps-1)/2``).
   The streaming and the batch paths run the very same code, so they agree exactly; the ends of
   a run are padded with the edge value.
3. **Onset→peak.** On the filtered signal a peak is where the derivative turns from positive to
   non-positive, confirmed once the signal has fallen ``hysteresis_us`` below the running
   maximum or has not exceeded it for ``confirm_s`` (a plateau). A rise starts once the signal
   climbs ``hysteresis_us`` above the running minimum, so noise dips smaller than that do not
   split a response. The onset level is the minimum of the filtered signal between the
   previous *accepted* peak and this one, looking back at most ``max_rise_s`` (so a slow tonic
   drift cannot accumulate into a response, and a sub-threshold bump never resets the onset: a
   rise interrupted by a small dip is measured from its true start); the onset time is the
   last sample within ``hysteresis_us`` of that minimum, where the rise leaves the baseline.
4. **Acceptance.** An SCR is accepted when its amplitude (filtered peak minus filtered onset)
   is at least ``amplitude_min_us`` — an **absolute** threshold, never relative to the window's
   largest response — its rise time is at least ``min_rise_s`` and its peak is at least
   ``refractory_s`` after the previous accepted peak.
5. **Windows.** An SCR belongs to the window that contains its *peak* time. The streaming
   :class:`ScrCounter` keeps running across window boundaries (its filter and look-back buffer
   are the pre-roll), so a response whose onset falls in one window and its peak in the next
   is counted exactly once, in the second. A window is closed once every peak inside it is
   settled, i.e. ``confirm_s + D / fs`` after its end. Its ``signal`` is ``no_signal`` when
   most samples were off-wrist or the valid samples are flat (range below
   ``flat_tolerance_us``), ``short`` when fewer than ``min_coverage`` of the expected samples
   are valid, ``stale`` when the stream stopped before the window ended, else ``ok``.

Known bias: like every trough-to-peak method, a small response riding on the decay of a large
one is measured by the rise that is visible, which the decay shrinks; it may fall below the
threshold. Validation (``tests/perception/test_scr_validation.py``): exact counts on 100% of
NeuroKit2-simulated 60 s windows and 97% of the varied synthetic ones, presence on 100%.
"""

from __future__ import annotations

import math
import operator
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Literal, TypeAlias, TypedDict

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

SignalQuality: TypeAlias = Literal["ok", "no_signal", "stale", "short"]
SampleStatus: TypeAlias = Literal["valid", "filled", "missing", "off_wrist", "dropped"]

_NS = 1_000_000_000


class ScrParams(BaseModel):
    """Tunable constants of the SCR method (see the module docstring for their role)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    sampling_rate_hz: float = Field(
        default=4.0, gt=0, le=1000, description="nominal EDA rate (E4: 4 Hz)"
    )
    amplitude_min_us: float = Field(
        default=0.05, gt=0, le=10, description="absolute onset-to-peak amplitude threshold, µS"
    )
    lowpass_hz: float = Field(default=1.0, gt=0, le=500, description="FIR low-pass cutoff, Hz")
    filter_taps: int = Field(
        default=9, ge=1, le=255, description="odd FIR length; 1 disables the filter"
    )
    hysteresis_us: float = Field(
        default=0.01,
        gt=0,
        le=10,
        description="rise/fall needed to start a rise or confirm a peak, µS",
    )
    confirm_s: float = Field(
        default=2.0, gt=0, le=60, description="a plateau this long confirms a peak"
    )
    min_rise_s: float = Field(
        default=0.5, ge=0, le=60, description="shortest accepted onset-to-peak time"
    )
    max_rise_s: float = Field(
        default=5.0, gt=0, le=60, description="longest onset look-back before a peak"
    )
    refractory_s: float = Field(
        default=1.0, ge=0, le=60, description="minimum time between two peaks"
    )
    max_fill_s: float = Field(
        default=1.0, ge=0, le=3600, description="longest NaN run forward-filled"
    )
    max_gap_s: float = Field(
        default=1.0, gt=0, le=3600, description="timestamp jump that breaks the signal"
    )
    off_wrist_us: float = Field(
        default=0.02, ge=0, le=100, description="values at or below this mean no skin contact, µS"
    )
    flat_tolerance_us: float = Field(
        default=0.0005,
        ge=0,
        le=10,
        description="a window whose valid range is below this is flat, µS",
    )
    min_coverage: float = Field(
        default=0.8, gt=0, le=1, description="fraction of expected samples a window needs to be ok"
    )
    min_window_s: float = Field(
        default=4.0, gt=0, le=3600, description="shorter batch windows are 'short'"
    )

    @model_validator(mode="after")
    def _check(self) -> ScrParams:
        nyquist = self.sampling_rate_hz / 2
        if self.filter_taps > 1 and not self.lowpass_hz < nyquist:
            raise ValueError(
                f"lowpass_hz ({self.lowpass_hz}) must be below the Nyquist frequency "
                f"({nyquist} Hz at sampling_rate_hz={self.sampling_rate_hz})"
            )
        if self.filter_taps % 2 == 0:
            raise ValueError(f"filter_taps must be odd (a centred filter), got {self.filter_taps}")
        if self.max_gap_s * self.sampling_rate_hz < 1:
            raise ValueError(
                f"max_gap_s ({self.max_gap_s}) is shorter than one sample period "
                f"({1 / self.sampling_rate_hz} s): every sample would be a gap"
            )
        if self.min_rise_s > self.max_rise_s:
            raise ValueError(
                f"min_rise_s ({self.min_rise_s}) exceeds max_rise_s ({self.max_rise_s})"
            )
        return self

    @property
    def period_ns(self) -> int:
        """Nominal time between samples."""
        return round(_NS / self.sampling_rate_hz)

    @property
    def filter_delay_s(self) -> float:
        """How long after a sample its filtered value is known (half the FIR span)."""
        return (self.filter_taps - 1) / 2 / self.sampling_rate_hz


@dataclass(frozen=True, slots=True)
class Scr:
    """One accepted skin-conductance response."""

    onset_t_ns: int
    peak_t_ns: int
    amplitude_us: float

    @property
    def rise_s(self) -> float:
        """Onset-to-peak time in seconds."""
        return (self.peak_t_ns - self.onset_t_ns) / _NS


@dataclass(frozen=True, slots=True)
class WindowResult:
    """The SCRs whose peak fell in ``[start_ns, end_ns)`` and how good the signal was."""

    start_ns: int
    end_ns: int
    peaks: tuple[Scr, ...]
    signal: SignalQuality
    n_received: int = 0
    n_valid: int = 0
    n_filled: int = 0

    @property
    def n_scr(self) -> int:
        """Number of SCRs counted in the window (0 when there is no signal)."""
        return len(self.peaks)

    def present(self, min_peaks: int = 1) -> bool:
        """Arousal present: at least ``min_peaks`` SCRs in the window."""
        return self.n_scr >= min_peaks


@lru_cache(maxsize=32)
def lowpass_taps(params: ScrParams) -> tuple[float, ...]:
    """The FIR coefficients of the low-pass (unit DC gain, symmetric).

    The window method of ``scipy.signal.firwin(numtaps, cutoff, fs=fs, window="hamming")``
    (an ideal low-pass's sinc, times a symmetric Hamming window, scaled to unit DC gain), then
    normalised once more. Written out in numpy with the same operations in the same order, so
    the coefficients are bit for bit scipy's (tests/perception compares them over a grid of
    lengths, rates and cutoffs): importing ``scipy.signal`` for nine numbers costs about a
    second of CPU at every start.
    """
    if params.filter_taps == 1:
        return (1.0,)
    n = params.filter_taps
    cutoff = params.lowpass_hz / (0.5 * params.sampling_rate_hz)  # of the Nyquist frequency
    m = np.arange(0, n, dtype=np.float64) - 0.5 * (n - 1)
    taps = cutoff * np.sinc(cutoff * m)
    # the symmetric Hamming window as a two-term cosine sum: 0.54 + (1 - 0.54) cos(x)
    x = np.linspace(-np.pi, np.pi, n)
    window = np.zeros(n)
    window += 0.54 * np.cos(0 * x)
    window += (1.0 - 0.54) * np.cos(1 * x)
    taps *= window
    taps /= taps.sum()
    taps = taps / taps.sum()
    return tuple(float(c) for c in taps)


class _CentredFir:
    """Streaming centred FIR: each pushed (t, x) yields the filtered value of an earlier sample.

    The first sample is replicated ``D`` times before the run and :meth:`flush` replicates the
    last one after it, so every sample of a run gets exactly one filtered value.
    """

    __slots__ = ("_delay", "_taps", "_times", "_xs")

    def __init__(self, taps: Sequence[float]) -> None:
        self._taps = tuple(taps)
        self._delay = (len(self._taps) - 1) // 2
        self._xs: deque[float] = deque(maxlen=len(self._taps))
        self._times: deque[int] = deque()

    def push(self, t_ns: int, x: float) -> list[tuple[int, float]]:
        if not self._xs:
            self._xs.extend([x] * self._delay)
        self._xs.append(x)
        self._times.append(t_ns)
        return self._emit()

    def _emit(self) -> list[tuple[int, float]]:
        if len(self._xs) < len(self._taps) or not self._times:
            return []
        # map(mul): the same products summed in the same order as a generator, at half the cost
        y = sum(map(operator.mul, self._taps, self._xs))
        return [(self._times.popleft(), y)]

    def flush(self) -> list[tuple[int, float]]:
        """Filtered values of the samples still waiting for their right-hand neighbours."""
        out: list[tuple[int, float]] = []
        if self._xs:
            last = self._xs[-1]
            while self._times:
                self._xs.append(last)
                out += self._emit()
        self._xs.clear()
        self._times.clear()
        return out


class _PeakTracker:
    """Onset→peak state machine on the filtered signal (steps 3 and 4 of the method)."""

    __slots__ = (
        "_amp_min",
        "_confirm_ns",
        "_h",
        "_hi",
        "_hist",
        "_last_peak_ns",
        "_lo",
        "_max_rise_ns",
        "_min_rise_ns",
        "_refractory_ns",
        "_rising",
    )

    def __init__(self, params: ScrParams) -> None:
        self._amp_min = params.amplitude_min_us
        self._h = params.hysteresis_us
        self._confirm_ns = round(params.confirm_s * _NS)
        self._min_rise_ns = round(params.min_rise_s * _NS)
        self._max_rise_ns = round(params.max_rise_s * _NS)
        self._refractory_ns = round(params.refractory_s * _NS)
        # Look-back buffer: every filtered sample of the last max_rise_s + confirm_s (the pre-roll).
        self._hist: deque[tuple[int, float]] = deque()
        self._last_peak_ns: int | None = None
        self._rising = False
        self._lo: tuple[int, float] | None = None
        self._hi: tuple[int, float] | None = None

    def reset(self) -> None:
        self._hist.clear()
        self._last_peak_ns = None
        self._rising = False
        self._lo = None
        self._hi = None

    def step(self, t_ns: int, y: float) -> Scr | None:
        hist = self._hist
        hist.append((t_ns, y))
        horizon = t_ns - self._max_rise_ns - self._confirm_ns - _NS
        while hist[0][0] < horizon:
            hist.popleft()
        if not self._rising:
            lo = self._lo
            if lo is None or y < lo[1]:
                self._lo = (t_ns, y)
            elif y - lo[1] >= self._h:
                self._rising = True
                self._hi = (t_ns, y)
            return None
        hi = self._hi
        assert hi is not None
        if y > hi[1]:
            self._hi = (t_ns, y)
            return None
        if hi[1] - y >= self._h or t_ns - hi[0] >= self._confirm_ns:
            self._rising = False
            self._lo = (t_ns, y)
            return self._accept(hi)
        return None

    def _accept(self, peak: tuple[int, float]) -> Scr | None:
        peak_t, peak_y = peak
        start = peak_t - self._max_rise_ns
        if self._last_peak_ns is not None:
            start = max(start, self._last_peak_ns)
        low_t, low_y = peak
        for t, v in self._hist:
            if t > peak_t:
                break
            if t >= start and v < low_y:
                low_t, low_y = t, v
        # The onset *time* is where the rise leaves the minimum's band (the last sample within
        # hysteresis of it), so a flat stretch before the rise does not lengthen the rise time.
        onset_t = low_t
        for t, v in self._hist:
            if t > peak_t:
                break
            if t >= low_t and v <= low_y + self._h:
                onset_t = t
        amplitude = peak_y - low_y
        if amplitude < self._amp_min or peak_t - onset_t < self._min_rise_ns:
            return None
        if self._last_peak_ns is not None and peak_t - self._last_peak_ns < self._refractory_ns:
            return None
        self._last_peak_ns = peak_t
        return Scr(onset_t_ns=onset_t, peak_t_ns=peak_t, amplitude_us=amplitude)


class ScrDetector:
    """Sample-by-sample SCR detection with the sample guards (steps 1-4 of the method).

    Args:
        params: the method's constants.
    """

    def __init__(self, params: ScrParams | None = None) -> None:
        self.params = params or ScrParams()
        self._fir = _CentredFir(lowpass_taps(self.params))
        self._tracker = _PeakTracker(self.params)
        self._max_fill = math.floor(self.params.max_fill_s * self.params.sampling_rate_hz + 1e-9)
        self._max_gap_ns = round(self.params.max_gap_s * _NS)
        self._last_t_ns: int | None = None
        self._last_valid: float | None = None
        self._nan_run = 0
        self._live = False  # the filter holds samples of an unbroken run
        #: how the last pushed sample was treated
        self.last_status: SampleStatus = "valid"
        #: times the signal was broken (gap, missing run, off-wrist)
        self.breaks = 0

    def push(self, t_ns: int, value_us: float) -> list[Scr]:
        """Feed one sample; returns the SCRs this sample confirmed (usually none)."""
        out: list[Scr] = []
        last_t = self._last_t_ns
        if last_t is not None and t_ns <= last_t:
            self.last_status = "dropped"
            return out
        if last_t is not None and t_ns - last_t > self._max_gap_ns:
            out += self.brk()
        self._last_t_ns = t_ns
        if not math.isfinite(value_us):
            self._nan_run += 1
            if self._last_valid is not None and self._nan_run <= self._max_fill:
                self.last_status = "filled"
                return out + self._feed(t_ns, self._last_valid)
            self.last_status = "missing"
            return out + self.brk()
        self._nan_run = 0
        if value_us <= self.params.off_wrist_us:
            self.last_status = "off_wrist"
            return out + self.brk()
        self.last_status = "valid"
        self._last_valid = value_us
        return out + self._feed(t_ns, value_us)

    def _feed(self, t_ns: int, x: float) -> list[Scr]:
        self._live = True
        out = []
        for t, y in self._fir.push(t_ns, x):
            scr = self._tracker.step(t, y)
            if scr is not None:
                out.append(scr)
        return out

    def brk(self) -> list[Scr]:
        """Break the signal: run the filter out, drop any rise in progress, start afresh.

        Returns the SCRs confirmed by the last filtered samples (the flush can confirm a peak
        whose fall was already in the raw data).
        """
        out: list[Scr] = []
        if self._live:
            self.breaks += 1
            for t, y in self._fir.flush():
                scr = self._tracker.step(t, y)
                if scr is not None:
                    out.append(scr)
        self._tracker.reset()
        self._last_valid = None
        self._live = False
        return out

    def finish(self) -> list[Scr]:
        """End of data: same as a break (a rise still in progress is not a response)."""
        return self.brk()


def _times(n: int, params: ScrParams, t0_ns: int, times_ns: Sequence[int] | None) -> list[int]:
    if times_ns is None:
        return [t0_ns + round(i * _NS / params.sampling_rate_hz) for i in range(n)]
    if len(times_ns) != n:
        raise ValueError(f"times_ns has {len(times_ns)} entries for {n} values")
    return [int(t) for t in times_ns]


def detect_scrs(
    values_us: Sequence[float] | np.ndarray,
    params: ScrParams | None = None,
    *,
    t0_ns: int = 0,
    times_ns: Sequence[int] | None = None,
) -> list[Scr]:
    """All SCRs in a run of samples (same code as the streaming path).

    Args:
        values_us: skin conductance in µS; NaN where invalid.
        params: the method's constants (defaults: 4 Hz, 0.05 µS).
        t0_ns: time of the first sample when ``times_ns`` is not given (nominal spacing).
        times_ns: per-sample timestamps; jumps larger than ``max_gap_s`` break the signal.

    Raises:
        ValueError: ``times_ns`` does not match ``values_us`` in length.
    """
    params = params or ScrParams()
    values = np.asarray(values_us, dtype=float).ravel()
    det = ScrDetector(params)
    out: list[Scr] = []
    for t, v in zip(_times(len(values), params, t0_ns, times_ns), values.tolist(), strict=True):
        out += det.push(t, v)
    return out + det.finish()


class _QualityCounts(TypedDict):
    """The keyword arguments of :func:`_quality` that a window's statistics supply."""

    n_received: int
    n_valid: int
    n_off_wrist: int
    lo: float
    hi: float


def _quality(
    params: ScrParams,
    *,
    expected: float,
    n_received: int,
    n_valid: int,
    n_off_wrist: int,
    lo: float,
    hi: float,
) -> SignalQuality:
    if n_received and n_off_wrist * 2 >= n_received:
        return "no_signal"
    if n_valid >= 2 and hi - lo < params.flat_tolerance_us:
        return "no_signal"
    if n_valid < params.min_coverage * expected:
        return "short"
    return "ok"


def analyse_window(
    values_us: Sequence[float] | np.ndarray,
    params: ScrParams | None = None,
    *,
    t0_ns: int = 0,
    times_ns: Sequence[int] | None = None,
    duration_s: float | None = None,
) -> WindowResult:
    """Count the SCRs of one self-contained window, with the window guards.

    Unlike :class:`ScrCounter`, there is no pre-roll: a response whose onset lies before the
    first sample is measured from the first sample.

    Args:
        values_us: skin conductance in µS; NaN where invalid.
        params: the method's constants.
        t0_ns: window start (and time of the first sample when ``times_ns`` is not given).
        times_ns: per-sample timestamps.
        duration_s: the window's nominal length (default: number of samples / rate). A
            window shorter than ``min_window_s`` is ``short`` and counts nothing.

    Raises:
        ValueError: ``times_ns`` does not match ``values_us`` in length.
    """
    params = params or ScrParams()
    values = np.asarray(values_us, dtype=float).ravel()
    n = len(values)
    if duration_s is None:
        duration_s = n / params.sampling_rate_hz
    end_ns = t0_ns + round(duration_s * _NS)
    times = _times(n, params, t0_ns, times_ns)
    if duration_s < params.min_window_s:
        return WindowResult(t0_ns, end_ns, (), "short", n_received=n)
    det = ScrDetector(params)
    peaks: list[Scr] = []
    stats = _WindowStats()
    for t, v in zip(times, values.tolist(), strict=True):
        peaks += det.push(t, v)
        stats.add(det.last_status, v)
    peaks += det.finish()
    signal = _quality(params, expected=duration_s * params.sampling_rate_hz, **stats.as_kwargs())
    kept = () if signal == "no_signal" else tuple(p for p in peaks if t0_ns <= p.peak_t_ns < end_ns)
    return WindowResult(
        t0_ns, end_ns, kept, signal, n_received=n, n_valid=stats.n_valid, n_filled=stats.n_filled
    )


def count_scrs(values_us: Sequence[float] | np.ndarray, params: ScrParams | None = None) -> int:
    """Number of SCRs in one window of nominally spaced samples (see :func:`analyse_window`)."""
    return analyse_window(values_us, params).n_scr


@dataclass(slots=True)
class _WindowStats:
    n_received: int = 0
    n_valid: int = 0
    n_filled: int = 0
    n_off_wrist: int = 0
    lo: float = math.inf
    hi: float = -math.inf
    peaks: list[Scr] = field(default_factory=list)

    def add(self, status: SampleStatus, value: float) -> None:
        if status == "dropped":
            return
        self.n_received += 1
        if status == "valid":
            self.n_valid += 1
            self.lo = min(self.lo, value)
            self.hi = max(self.hi, value)
        elif status == "filled":
            self.n_valid += 1
            self.n_filled += 1
        elif status == "off_wrist":
            self.n_off_wrist += 1

    def as_kwargs(self) -> _QualityCounts:
        return {
            "n_received": self.n_received,
            "n_valid": self.n_valid,
            "n_off_wrist": self.n_off_wrist,
            "lo": self.lo,
            "hi": self.hi,
        }


class ScrCounter:
    """Streaming SCR counts over consecutive fixed windows, with pre-roll and stale detection.

    Windows are ``[anchor + k·window_s, anchor + (k+1)·window_s)`` in sample time, the anchor
    being the first sample's time (or the first :meth:`poll`'s). :meth:`push` returns, in
    order, every :class:`Scr` as soon as it is confirmed and every :class:`WindowResult` as
    soon as its window is settled (``settle_s`` after its end). :meth:`poll` is the clock's
    side: once no sample has *arrived* for ``stale_timeout_s`` of clock time it closes the
    windows the silence has overrun, those the data did not cover with ``signal="stale"``.

    Arrival (clock) time and sample time are kept apart, so a replayed stream whose sample
    times are offset from the clock is judged by when its samples arrive.

    Args:
        params: the method's constants.
        window_s: window length in seconds.
        stale_timeout_s: silence (clock time) after which the stream is stale.

    Raises:
        ValueError: ``window_s`` or ``stale_timeout_s`` is not positive.
    """

    def __init__(
        self,
        params: ScrParams | None = None,
        *,
        window_s: float = 10.0,
        stale_timeout_s: float = 5.0,
    ) -> None:
        if window_s <= 0:
            raise ValueError(f"window_s must be positive, got {window_s}")
        if stale_timeout_s <= 0:
            raise ValueError(f"stale_timeout_s must be positive, got {stale_timeout_s}")
        self.params = params or ScrParams()
        self.window_ns = round(window_s * _NS)
        self.stale_timeout_ns = round(stale_timeout_s * _NS)
        #: how long after a window's end its peaks are all settled
        self.settle_ns = round((self.params.confirm_s + self.params.filter_delay_s) * _NS)
        self._det = ScrDetector(self.params)
        self._anchor_ns: int | None = None
        self._next_k = 0  # index of the oldest window not yet closed
        self._stats: dict[int, _WindowStats] = {}
        self._last_sample_ns: int | None = None
        self._last_arrival_ns: int | None = None
        self._started_ns: int | None = None  # clock time of the first poll or push
        #: confirmed SCRs whose window had already been closed (only after a stale close)
        self.late_peaks = 0

    @property
    def anchor_ns(self) -> int | None:
        """Start of window 0, once known."""
        return self._anchor_ns

    def _window(self, k: int) -> tuple[int, int]:
        assert self._anchor_ns is not None
        start = self._anchor_ns + k * self.window_ns
        return start, start + self.window_ns

    def _index(self, t_ns: int) -> int:
        assert self._anchor_ns is not None
        return (t_ns - self._anchor_ns) // self.window_ns

    def _stats_for(self, k: int) -> _WindowStats | None:
        if k < self._next_k:
            return None
        stats = self._stats.get(k)
        if stats is None:
            stats = self._stats[k] = _WindowStats()
        return stats

    def _take(self, scrs: Iterable[Scr]) -> list[Scr | WindowResult]:
        out: list[Scr | WindowResult] = []
        for scr in scrs:
            stats = self._stats_for(self._index(scr.peak_t_ns))
            if stats is None:
                self.late_peaks += 1
            else:
                stats.peaks.append(scr)
            out.append(scr)
        return out

    def _close(self, k: int, *, stale: bool) -> WindowResult:
        start, end = self._window(k)
        stats = self._stats.pop(k, None) or _WindowStats()
        self._next_k = k + 1
        if stale:
            signal: SignalQuality = "stale"
        else:
            signal = _quality(
                self.params,
                expected=self.window_ns / _NS * self.params.sampling_rate_hz,
                **stats.as_kwargs(),
            )
        peaks = () if signal == "no_signal" else tuple(stats.peaks)
        return WindowResult(
            start,
            end,
            peaks,
            signal,
            n_received=stats.n_received,
            n_valid=stats.n_valid,
            n_filled=stats.n_filled,
        )

    def push(
        self, t_ns: int, value_us: float, *, arrival_ns: int | None = None
    ) -> list[Scr | WindowResult]:
        """Feed one sample (sample time ``t_ns``; ``arrival_ns``: clock time, default ``t_ns``).

        Returns the SCRs it confirmed and the windows it settled, in time order.
        """
        anchor = self._anchor_ns
        if anchor is None:
            anchor = self._anchor_ns = t_ns
        self._last_arrival_ns = t_ns if arrival_ns is None else arrival_ns
        if self._started_ns is None:
            self._started_ns = self._last_arrival_ns
        det = self._det
        scrs = det.push(t_ns, value_us)
        out = self._take(scrs) if scrs else []
        status = det.last_status
        window = self.window_ns
        if status != "dropped":
            self._last_sample_ns = t_ns
            # _stats_for(_index(t_ns)), inline: this runs once per sample
            k = (t_ns - anchor) // window
            if k >= self._next_k:
                stats = self._stats.get(k)
                if stats is None:
                    stats = self._stats[k] = _WindowStats()
                stats.add(status, value_us)
        # the end of window _next_k (see _window) plus the settling time
        while anchor + (self._next_k + 1) * window + self.settle_ns <= t_ns:
            out.append(self._close(self._next_k, stale=False))
        return out

    def push_packet(
        self,
        times_ns: Sequence[int],
        values_us: Sequence[float],
        *,
        arrival_ns: int | None = None,
        gap_before: int = 0,
    ) -> list[Scr | WindowResult]:
        """Feed one packet of consecutive samples that arrived together (clock ``arrival_ns``).

        Exactly :meth:`push` per sample, in order. ``gap_before`` > 0 (samples known lost just
        before the packet, from the device's packet counter) breaks the detector first, as a
        timestamp gap does: no response is measured across lost data, however short.

        Raises:
            ValueError: ``times_ns`` and ``values_us`` differ in length.
        """
        if len(times_ns) != len(values_us):
            raise ValueError(f"times_ns has {len(times_ns)} entries for {len(values_us)} values")
        out: list[Scr | WindowResult] = []
        if gap_before and self._anchor_ns is not None:
            out += self._take(self._det.brk())
        for t_ns, value in zip(times_ns, values_us, strict=True):
            out += self.push(int(t_ns), value, arrival_ns=arrival_ns)
        return out

    def stale(self, now_ns: int) -> bool:
        """True when no sample has arrived for more than ``stale_timeout_s`` before ``now_ns``.

        Before the first sample the silence is counted from the first :meth:`poll`.
        """
        last = self._last_arrival_ns if self._last_arrival_ns is not None else self._started_ns
        return last is not None and now_ns - last > self.stale_timeout_ns

    def poll(self, now_ns: int) -> list[Scr | WindowResult]:
        """The clock's check: close the windows a stale stream has left open.

        Call it periodically (the plugin does, from its ``run()``). While samples keep
        arriving it does nothing; once the stream is stale it breaks the detector and closes
        every window whose end plus ``settle_s`` has passed in (estimated) sample time — as
        ``stale`` unless the data covered the whole window.
        """
        if self._anchor_ns is None:
            self._anchor_ns = now_ns
        if self._started_ns is None:
            self._started_ns = now_ns
        if not self.stale(now_ns):
            return []
        out = self._take(self._det.brk())
        # Sample time "now": the last sample's time plus the clock time since it arrived.
        if self._last_sample_ns is not None and self._last_arrival_ns is not None:
            sample_now = self._last_sample_ns + (now_ns - self._last_arrival_ns)
        else:
            sample_now = now_ns
        covered_to = self._last_sample_ns
        while self._window(self._next_k)[1] + self.settle_ns <= sample_now:
            _, end = self._window(self._next_k)
            # Covered up to its last sample slot: the window's data is whole, only late.
            complete = covered_to is not None and covered_to + self.params.period_ns >= end
            out.append(self._close(self._next_k, stale=not complete))
        return out
