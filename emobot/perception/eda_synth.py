"""Synthetic electrodermal activity (EDA) with known skin-conductance responses.

The model, in µS, sampled at ``sampling_rate_hz`` (the E4's 4 Hz by default)::

    x(t) = tonic + drift·t + wander(t) + Σ_k A_k · s(t − onset_k) + noise

* ``s`` is the bi-exponential (Bateman) response ``exp(−t/τ_decay) − exp(−t/τ_rise)`` for
  ``t ≥ 0``, scaled to a unit peak, so an isolated response rises by exactly ``A_k`` from its
  onset to its peak, reached ``peak_delay_s(τ_rise, τ_decay)`` after the onset (1.18 s with
  the defaults τ_rise = 0.75 s, τ_decay = 2 s, the values of Alexander et al. 2005).
* ``wander`` is a slow random walk of the tonic level: three sinusoids below 0.02 Hz with
  random phases, total amplitude ``wander_us``.
* ``noise`` is white Gaussian sensor noise (``noise_us`` standard deviation), optionally
  quantised to ``quantum_us`` (the E4's resolution is about 0.0009 µS).

Faults can be injected over time ranges: ``dropouts`` (NaN), ``flat`` (the value stuck at the
start of the range, a frozen sensor) and ``off_wrist`` (≈ 0 µS: no skin contact).

:func:`synthesize` renders a whole recording with known responses; :class:`EdaStream` is the
online twin for the simulator, whose responses are triggered while it runs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

TimeRange = tuple[float, float]

#: below this conductance a reading means "no skin contact"
OFF_WRIST_US = 0.005


def peak_delay_s(tau_rise_s: float = 0.75, tau_decay_s: float = 2.0) -> float:
    """Time from onset to peak of the bi-exponential response.

    Raises:
        ValueError: the time constants are not positive or ``tau_decay_s <= tau_rise_s``.
    """
    _check_taus(tau_rise_s, tau_decay_s)
    return (
        tau_rise_s * tau_decay_s / (tau_decay_s - tau_rise_s) * math.log(tau_decay_s / tau_rise_s)
    )


def _check_taus(tau_rise_s: float, tau_decay_s: float) -> None:
    if tau_rise_s <= 0 or tau_decay_s <= tau_rise_s:
        raise ValueError(
            f"need 0 < tau_rise_s < tau_decay_s, got tau_rise_s={tau_rise_s}, "
            f"tau_decay_s={tau_decay_s}"
        )


def scr_shape(t_s: np.ndarray, tau_rise_s: float = 0.75, tau_decay_s: float = 2.0) -> np.ndarray:
    """The unit-peak bi-exponential response at times ``t_s`` after its onset (0 before it)."""
    t = np.asarray(t_s, dtype=float)
    tp = peak_delay_s(tau_rise_s, tau_decay_s)
    norm = math.exp(-tp / tau_decay_s) - math.exp(-tp / tau_rise_s)
    pos = np.clip(t, 0.0, None)
    s = (np.exp(-pos / tau_decay_s) - np.exp(-pos / tau_rise_s)) / norm
    return np.where(t > 0, s, 0.0)


@dataclass(frozen=True, slots=True)
class SynthScr:
    """One response to synthesise: its onset time and onset-to-peak amplitude."""

    onset_s: float
    amplitude_us: float


@dataclass(frozen=True)
class EdaSpec:
    """What to synthesise (see the module docstring for the model)."""

    duration_s: float
    sampling_rate_hz: float = 4.0
    tonic_us: float = 2.0
    drift_us_per_s: float = 0.0
    wander_us: float = 0.0
    noise_us: float = 0.002
    quantum_us: float | None = None
    tau_rise_s: float = 0.75
    tau_decay_s: float = 2.0
    scrs: tuple[SynthScr, ...] = ()
    dropouts: tuple[TimeRange, ...] = ()
    flat: tuple[TimeRange, ...] = ()
    off_wrist: tuple[TimeRange, ...] = ()
    t0_s: float = 0.0

    def __post_init__(self) -> None:
        if self.duration_s <= 0 or self.sampling_rate_hz <= 0:
            raise ValueError(
                f"duration_s and sampling_rate_hz must be positive, got {self.duration_s}, "
                f"{self.sampling_rate_hz}"
            )
        if self.noise_us < 0 or self.wander_us < 0:
            raise ValueError("noise_us and wander_us must not be negative")
        _check_taus(self.tau_rise_s, self.tau_decay_s)


@dataclass(frozen=True)
class SynthEda:
    """A synthesised recording and its ground truth."""

    t_s: np.ndarray
    values_us: np.ndarray
    #: true peak time of every response (onset + peak delay)
    peak_times_s: np.ndarray
    amplitudes_us: np.ndarray

    @property
    def t_ns(self) -> list[int]:
        """Sample times in integer nanoseconds."""
        return [round(t * 1e9) for t in self.t_s.tolist()]


class _Wander:
    """Three slow sinusoids with random phases (a smooth tonic wander)."""

    def __init__(self, amplitude_us: float, rng: np.random.Generator) -> None:
        self.amplitude_us = amplitude_us
        self.freqs_hz = rng.uniform(0.003, 0.02, size=3)
        self.phases = rng.uniform(0, 2 * np.pi, size=3)

    def __call__(self, t_s: np.ndarray) -> np.ndarray:
        if self.amplitude_us == 0:
            return np.zeros_like(t_s)
        waves = np.sin(2 * np.pi * self.freqs_hz[:, None] * t_s[None, :] + self.phases[:, None])
        out: np.ndarray = self.amplitude_us / 3 * waves.sum(axis=0)
        return out


def _in_ranges(t_s: np.ndarray, ranges: Sequence[TimeRange]) -> np.ndarray:
    mask = np.zeros(t_s.shape, dtype=bool)
    for start, end in ranges:
        mask |= (t_s >= start) & (t_s < end)
    return mask


def synthesize(spec: EdaSpec, seed: int = 0) -> SynthEda:
    """Render ``spec`` deterministically for ``seed``."""
    rng = np.random.default_rng(seed)
    n = round(spec.duration_s * spec.sampling_rate_hz)
    t = spec.t0_s + np.arange(n) / spec.sampling_rate_hz
    rel = t - spec.t0_s
    x = spec.tonic_us + spec.drift_us_per_s * rel + _Wander(spec.wander_us, rng)(rel)
    for scr in spec.scrs:
        x += scr.amplitude_us * scr_shape(t - scr.onset_s, spec.tau_rise_s, spec.tau_decay_s)
    x += rng.normal(0.0, spec.noise_us, size=n) if spec.noise_us else 0.0
    if spec.quantum_us:
        x = np.round(x / spec.quantum_us) * spec.quantum_us
    for start, end in spec.flat:
        mask = _in_ranges(t, [(start, end)])
        if mask.any():
            x[mask] = x[np.argmax(mask)]
    off = _in_ranges(t, spec.off_wrist)
    x[off] = np.abs(rng.normal(0.0, OFF_WRIST_US / 4, size=int(off.sum())))
    x[_in_ranges(t, spec.dropouts)] = np.nan
    delay = peak_delay_s(spec.tau_rise_s, spec.tau_decay_s)
    return SynthEda(
        t_s=t,
        values_us=x,
        peak_times_s=np.array([s.onset_s + delay for s in spec.scrs]),
        amplitudes_us=np.array([s.amplitude_us for s in spec.scrs]),
    )


_WANDER_BLOCK = 256


@dataclass
class EdaStream:
    """Online synthetic EDA: call :meth:`next_sample` at the sensor rate, :meth:`trigger` SCRs.

    Deterministic for a seed and a call sequence. Responses can be triggered at any time,
    including the future (an onset later than the next sample).
    """

    sampling_rate_hz: float = 4.0
    tonic_us: float = 2.0
    drift_us_per_s: float = 0.0
    wander_us: float = 0.02
    noise_us: float = 0.002
    quantum_us: float | None = None
    tau_rise_s: float = 0.75
    tau_decay_s: float = 2.0
    seed: int = 0
    t0_s: float = 0.0
    #: when True, samples read ≈ 0 µS (no skin contact); while ``dropout``, NaN
    off_wrist: bool = False
    dropout: bool = False
    _rng: np.random.Generator = field(init=False, repr=False)
    _wander: _Wander = field(init=False, repr=False)
    _scrs: list[SynthScr] = field(init=False, default_factory=list, repr=False)
    _i: int = field(init=False, default=0)
    #: the wander of samples ``_block_start ..``, computed ahead a block at a time
    _block: list[float] = field(init=False, default_factory=list, repr=False)
    _block_start: int = field(init=False, default=0, repr=False)

    def __post_init__(self) -> None:
        _check_taus(self.tau_rise_s, self.tau_decay_s)
        self._rng = np.random.default_rng(self.seed)
        self._wander = _Wander(self.wander_us, self._rng)

    def trigger(self, onset_s: float, amplitude_us: float) -> None:
        """Add a response with this onset (stream time, seconds) and amplitude."""
        if amplitude_us < 0:
            raise ValueError(f"amplitude_us must not be negative, got {amplitude_us}")
        self._scrs.append(SynthScr(onset_s, amplitude_us))

    @property
    def next_t_s(self) -> float:
        """Stream time of the next sample."""
        return self.t0_s + self._i / self.sampling_rate_hz

    def _wander_at(self, i: int) -> float:
        """The wander of sample ``i``. Computed :data:`_WANDER_BLOCK` samples ahead in one
        vectorised call (a sample-by-sample numpy call costs more than the sample): element for
        element the same float as computing it alone, so the stream does not depend on it."""
        k = i - self._block_start
        if not 0 <= k < len(self._block):
            t0, rate = self.t0_s, self.sampling_rate_hz
            rel = [(t0 + j / rate) - t0 for j in range(i, i + _WANDER_BLOCK)]
            self._block = self._wander(np.array(rel)).tolist()
            self._block_start, k = i, 0
        return self._block[k]

    def next_samples(self, n: int, dropout: Sequence[bool] | None = None) -> list[float]:
        """The values (µS) of the next ``n`` samples in one go, for a simulator that takes its
        ticks in batches: the samples ``n`` calls of :meth:`next_sample` give, with the same
        times, wander and noise draws and the same responses, up to the last bits of the
        responses' sum (computed here sample by sample with :func:`math.exp` and added one by
        one in trigger order; :meth:`next_sample` uses numpy's ``exp`` and a dot product).
        Responses triggered before the call count from their onsets, also those whose onset
        falls inside the batch. ``dropout``: per sample, NaN instead of the value (default:
        the :attr:`dropout` flag for every sample).

        Hand-written in plain Python rather than numpy because a batch is a few samples (the
        simulator's E4 packet, 6) with a few live responses: numpy's per-call overhead was
        most of the simulator's EDA cost. A sample's value does not depend on how the samples
        are batched: each is computed alone, and the noise draws come in stream order.
        """
        if n <= 0:
            return []
        drops = list(dropout) if dropout is not None else [self.dropout] * n
        if len(drops) != n:
            raise ValueError(f"dropout: need {n} flags, got {len(drops)}")
        i0 = self._i
        self._i += n
        t0, rate = self.t0_s, self.sampling_rate_hz
        tonic, drift = self.tonic_us, self.drift_us_per_s
        tau_r, tau_d, window = self.tau_rise_s, self.tau_decay_s, 10 * self.tau_decay_s
        tp = peak_delay_s(tau_r, tau_d)
        norm = math.exp(-tp / tau_d) - math.exp(-tp / tau_r)
        noise = self._rng.normal(0.0, self.noise_us, n).tolist() if self.noise_us else [0.0] * n
        scrs = [(s.onset_s, s.amplitude_us) for s in self._scrs]
        exp = math.exp
        out: list[float] = []
        t = t0
        for k in range(n):
            t = t0 + (i0 + k) / rate
            x = tonic + drift * (t - t0) + self._wander_at(i0 + k)
            if scrs:
                horizon = t - window
                total = 0.0
                for onset, amp in scrs:
                    lag = t - onset
                    if onset > horizon and lag > 0:
                        total += amp * ((exp(-lag / tau_d) - exp(-lag / tau_r)) / norm)
                x += total
            if drops[k]:
                out.append(math.nan)
            elif self.off_wrist:
                out.append(abs(noise[k]) / 4 if self.noise_us else 0.0)
            else:
                x += noise[k]
                if self.quantum_us:
                    x = round(x / self.quantum_us) * self.quantum_us
                out.append(x)
        horizon = t - window  # responses older than ten decay constants have vanished
        self._scrs = [s for s in self._scrs if s.onset_s > horizon]
        return out

    def next_sample(self) -> tuple[float, float]:
        """The next (time_s, value_us) sample."""
        t = self.next_t_s
        x = self.tonic_us + self.drift_us_per_s * (t - self.t0_s) + self._wander_at(self._i)
        self._i += 1
        # Responses older than ten decay constants have vanished; forget them.
        horizon = t - 10 * self.tau_decay_s
        self._scrs = [s for s in self._scrs if s.onset_s > horizon]
        if self._scrs:
            onsets = np.array([t - s.onset_s for s in self._scrs])
            amps = np.array([s.amplitude_us for s in self._scrs])
            x += float(np.dot(amps, scr_shape(onsets, self.tau_rise_s, self.tau_decay_s)))
        noise = float(self._rng.normal(0.0, self.noise_us)) if self.noise_us else 0.0
        if self.dropout:
            return t, math.nan
        if self.off_wrist:
            return t, abs(noise) / 4 if self.noise_us else 0.0
        x += noise
        if self.quantum_us:
            x = round(x / self.quantum_us) * self.quantum_us
        return t, x
