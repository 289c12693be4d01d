"""Signal processing for bag comparison: filters, resampling, streaming Welch PSD, peak picking.

All rates in Hz, times in s. Streaming classes keep O(segment) state, so a one-hour record is processed
block by block in bounded memory.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from fractions import Fraction

import numpy as np
from scipy import signal
from scipy.interpolate import make_interp_spline

from vbi_twin.errors import FieldError

PAPER_LOWPASS_HZ = 32.0   # Shao et al., Sec. 3.2: 32 Hz low-pass on the 128 Hz IMU records


def design_band(fs: float, lowpass_hz: float | None = PAPER_LOWPASS_HZ, highpass_hz: float | None = None,
                order: int = 4) -> np.ndarray | None:
    """Butterworth SOS for a low-pass / high-pass / band-pass (None: no filter).

    Raises FieldError naming the band edge (``lowpass``, ``highpass``) when it does not fit below the
    Nyquist frequency fs/2.
    """
    nyquist = fs / 2.0
    if lowpass_hz is not None and not 0.0 < lowpass_hz < nyquist:
        raise FieldError('lowpass', f'{lowpass_hz:g} Hz must lie in (0, {nyquist:g}) Hz (Nyquist of {fs:g} Hz)')
    if highpass_hz is not None and not 0.0 < highpass_hz < nyquist:
        raise FieldError('highpass', f'{highpass_hz:g} Hz must lie in (0, {nyquist:g}) Hz (Nyquist of {fs:g} Hz)')
    if lowpass_hz is not None and highpass_hz is not None:
        if highpass_hz >= lowpass_hz:
            raise FieldError('highpass', f'{highpass_hz:g} Hz must be below lowpass {lowpass_hz:g} Hz')
        return signal.butter(order, [highpass_hz, lowpass_hz], btype='bandpass', fs=fs, output='sos')
    if lowpass_hz is not None:
        return signal.butter(order, lowpass_hz, btype='lowpass', fs=fs, output='sos')
    if highpass_hz is not None:
        return signal.butter(order, highpass_hz, btype='highpass', fs=fs, output='sos')
    return None


class StreamFilter:
    """Causal SOS filter whose state carries over between blocks (identical to one sosfilt call)."""

    def __init__(self, sos: np.ndarray | None, steady_start: bool = False) -> None:
        self.sos = sos
        self.steady_start = steady_start
        self._zi: np.ndarray | None = None

    def __call__(self, x: np.ndarray) -> np.ndarray:
        if self.sos is None or x.size == 0:
            return np.asarray(x, dtype=float)
        if self._zi is None:
            zi = signal.sosfilt_zi(self.sos)
            self._zi = zi * x[0] if self.steady_start else zi * 0.0
        y, self._zi = signal.sosfilt(self.sos, x, zi=self._zi)
        return y


@functools.lru_cache(maxsize=32)
def _lowpass_sos(order: int, cutoff_hz: float, fs: float) -> np.ndarray:
    """Butterworth low-pass SOS, cached (a fit anti-aliases hundreds of twin records at one rate)."""
    return signal.butter(order, cutoff_hz, btype='lowpass', fs=fs, output='sos')


def antialias(x: np.ndarray, fs_in: float, fs_out: float, cutoff_hz: float | None = None) -> np.ndarray:
    """Zero-phase low-pass of ``x`` (rate fs_in) before sampling at fs_out.

    The default cutoff 0.4·fs_out keeps the band up to 80 % of the new Nyquist; a no-op when the signal
    is not being decimated and no cutoff is asked for.
    """
    cutoff = cutoff_hz if cutoff_hz is not None else (0.4 * fs_out if fs_out < fs_in else None)
    if cutoff is None or cutoff >= 0.5 * fs_in * 0.999:
        return np.asarray(x, dtype=float)
    sos = _lowpass_sos(8, float(cutoff), float(fs_in))
    padlen = min(3 * (2 * len(sos) + 1), max(len(x) - 1, 0))
    return signal.sosfiltfilt(sos, x, axis=0, padlen=padlen)


_GRID_TOLERANCE = 0.01    # on the sample clock, a sample within 1 % of a period of a grid point is on it
_EXACT_GRID_TOLERANCE = 1e-6   # stamps taken as exact (no clock lock): only round-off puts one on a grid point
CLOCK_CHUNK = 256         # samples per update of the sample-clock phase (GridResampler)
CLOCK_PHASE_GAIN = 0.2    # share of a chunk's median residual taken into the phase ...
CLOCK_DRIFT_GAIN = 0.02   # ... and into its drift (a stable second-order loop: poles at |z| = 0.89)
MAX_FILLED_SAMPLES = 3    # dropped samples in a row that GridResampler fills; a longer hole is a gap
FILL_TAPS = 16            # neighbours on each side that a dropped sample is interpolated from
FILL_BAND = 0.4           # the band assumed for that interpolation, × rate (an IMU's usual anti-alias band)
FILL_NOISE = 1e-6         # white-noise share in its prior (keeps the weights' noise gain about 3)


@functools.lru_cache(maxsize=4096)
def fill_weights(offsets: tuple[int, ...]) -> np.ndarray:
    """Weights of the neighbours at ``offsets`` (samples from a missing one) that interpolate it, for a signal
    band-limited to ``FILL_BAND`` × rate (the least-squares, kriging, estimate under a flat spectrum in that
    band plus ``FILL_NOISE`` white noise). A tone at 0.32 × rate is recovered to about 1e-5 of its amplitude
    from a single dropped sample (linear interpolation: 1.4), to about 1 % across two."""
    o = np.asarray(offsets, dtype=float)
    gram = 2 * FILL_BAND * np.sinc(2 * FILL_BAND * (o[:, None] - o[None, :])) + FILL_NOISE * np.eye(o.size)
    return np.linalg.solve(gram, 2 * FILL_BAND * np.sinc(2 * FILL_BAND * o))


def fill_dropped(ticks: np.ndarray, values: np.ndarray, first: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(missing ticks, their values) of the holes of up to ``MAX_FILLED_SAMPLES`` ticks after index ``first``
    of the ascending integer ``ticks``; each from the samples within ``FILL_TAPS`` ticks (``fill_weights``,
    applied to the deviations from their mean, so a constant such as g is kept exactly)."""
    steps = np.diff(ticks[first:])
    holes = np.flatnonzero((steps > 1) & (steps <= MAX_FILLED_SAMPLES + 1)) + first
    if holes.size == 0:
        return np.zeros(0, np.int64), np.zeros(0)
    missing = np.concatenate([np.arange(ticks[i] + 1, ticks[i + 1]) for i in holes])
    lo = np.searchsorted(ticks, missing - FILL_TAPS)
    hi = np.searchsorted(ticks, missing + FILL_TAPS, side='right')
    out = np.empty(missing.size)
    for i, (m, a, b) in enumerate(zip(missing.tolist(), lo.tolist(), hi.tolist(), strict=True)):
        near = values[a:b]
        mean = float(near.mean())
        out[i] = mean + float(fill_weights(tuple((ticks[a:b] - m).tolist())) @ (near - mean))
    return missing, out


class GridResampler:
    """Linear interpolation of a stream of (t, value) onto the uniform grid t_k = k/fs (s): the resampling of
    every measured signal (stamped samples, jitter and dropped samples included) onto its uniform grid.

    With ``dejitter`` (the default) the stamps are first moved onto the sensor's sample clock: an IMU samples
    on its own uniform clock and the host stamps each message with some jitter, so each stamp is rounded to
    the nearest tick ``phase + j/fs`` of a clock whose phase follows the median residual of the stamps over
    every ``CLOCK_CHUNK`` samples (a second-order loop: it follows a steady drift between the two clocks
    without lag). A jitter below about a
    third of the sample period is then removed exactly; exact stamps are left as they are (to round-off).
    Up to ``MAX_FILLED_SAMPLES`` dropped samples in a row (missing ticks) are then filled by band-limited
    interpolation (:func:`fill_dropped`; linear interpolation would turn a dropped sample of a tone at 0.3 ×
    rate into an error larger than the tone); between the samples, the grid values are linear interpolates.
    """

    def __init__(self, fs: float, dejitter: bool = True) -> None:
        self.fs = fs
        self.dejitter = dejitter
        self._last: tuple[float, float] | None = None
        self._next_k: int | None = None
        self._phase: float | None = None        # a tick of the sample clock, s
        self._drift = 0.0                       # its drift per CLOCK_CHUNK samples, s
        self._tick0: float | None = None        # the first tick, s: tick numbers count from it
        self._hist = (np.zeros(0, np.int64), np.zeros(0), np.zeros(0))    # last FILL_TAPS (tick, t, value)

    def on_clock(self, t: np.ndarray) -> np.ndarray:
        """The stamps ``t`` (s, ascending) moved to the nearest tick of the sample clock."""
        period = 1.0 / self.fs
        out = np.empty_like(t)
        for i in range(0, t.size, CLOCK_CHUNK):
            seg = t[i:i + CLOCK_CHUNK]
            if self._phase is None:      # the first chunk: two passes, so its first stamp's jitter does not count
                self._phase = float(seg[0])
                self._phase += float(np.median(seg - self._phase - np.rint((seg - self._phase) / period) * period))
            ticks = self._phase + np.rint((seg - self._phase) / period) * period
            out[i:i + CLOCK_CHUNK] = ticks
            residual = float(np.median(seg - ticks))     # a second-order loop: it follows a steady drift
            self._drift += CLOCK_DRIFT_GAIN * residual
            self._phase += CLOCK_PHASE_GAIN * residual + self._drift
        return out

    def break_run(self) -> None:
        """Forget the last sample: the next one starts a new stretch (nothing is interpolated across a gap)."""
        self._last = None
        self._next_k = None
        self._hist = (np.zeros(0, np.int64), np.zeros(0), np.zeros(0))

    def _fill(self, t: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The samples with their dropped ones filled (``t`` on the clock, ascending, one sample per tick)."""
        if self._tick0 is None:
            self._tick0 = float(t[0])
        ticks = np.rint((t - self._tick0) * self.fs).astype(np.int64)
        h_ticks, h_t, h_v = self._hist
        new = ticks > h_ticks[-1] if h_ticks.size else np.ones(ticks.size, bool)
        ticks, t, v = ticks[new], t[new], v[new]
        all_ticks = np.concatenate([h_ticks, ticks])
        all_t, all_v = np.concatenate([h_t, t]), np.concatenate([h_v, v])
        missing, filled = fill_dropped(all_ticks, all_v, max(h_ticks.size - 1, 0))
        self._hist = (all_ticks[-FILL_TAPS:], all_t[-FILL_TAPS:], all_v[-FILL_TAPS:])
        if missing.size == 0:
            return t, v
        before = np.searchsorted(all_ticks, missing) - 1          # the sample before each missing tick
        t_missing = all_t[before] + (missing - all_ticks[before]) / self.fs
        order = np.argsort(np.concatenate([t, t_missing]), kind='stable')
        return np.concatenate([t, t_missing])[order], np.concatenate([v, filled])[order]

    def __call__(self, t: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(grid indices k, values) covered by the samples so far."""
        if t.size == 0:
            return np.zeros(0, np.int64), np.zeros(0)
        order = np.argsort(t, kind='stable')
        t, v = t[order], v[order]
        if self.dejitter:
            t = self.on_clock(t)
            one = np.concatenate([[True], np.diff(t) > 0])      # two stamps on one tick: the first is kept
            t, v = self._fill(t[one], v[one])
            if t.size == 0:
                return np.zeros(0, np.int64), np.zeros(0)
        if self._last is not None:
            t = np.concatenate([[self._last[0]], t])
            v = np.concatenate([[self._last[1]], v])
        keep = np.concatenate([[True], np.diff(t) > 0])
        t, v = t[keep], v[keep]
        tolerance = _GRID_TOLERANCE if self.dejitter else _EXACT_GRID_TOLERANCE
        if self._next_k is None:
            self._next_k = int(math.ceil(t[0] * self.fs - tolerance))
        k_end = int(math.floor(t[-1] * self.fs + tolerance))
        ks = np.arange(self._next_k, k_end + 1, dtype=np.int64)
        self._last = (float(t[-1]), float(v[-1]))
        if ks.size == 0:
            return ks, np.zeros(0)
        self._next_k = int(ks[-1]) + 1
        return ks, np.interp(ks / self.fs, t, v)


class UniformSignal:
    """A signal sampled at t = k/fs (k = 0..n-1), evaluated anywhere by cubic interpolation, 0 outside."""

    def __init__(self, values: np.ndarray, fs: float) -> None:
        self.values = np.asarray(values, dtype=float)
        self.fs = float(fs)
        self.duration = (len(self.values) - 1) / self.fs
        t = np.arange(len(self.values)) / self.fs
        self._spline = make_interp_spline(t, self.values, k=3) if len(self.values) >= 4 else None

    def __call__(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        out = np.zeros_like(t)
        inside = (t >= 0.0) & (t <= self.duration)
        if self._spline is not None and inside.any():
            out[inside] = self._spline(t[inside])
        return out


def resample_uniform(x: np.ndarray, fs_in: float, fs_out: float, cutoff_hz: float | None = None) -> np.ndarray:
    """Resample a uniformly sampled record (sample k at k/fs_in) to k/fs_out over the same span.

    A rational rate ratio with small terms uses ``scipy.signal.resample_poly`` (polyphase FIR with its
    own anti-aliasing); otherwise a zero-phase anti-alias low-pass then cubic interpolation. An extra
    ``cutoff_hz`` (sensor band-limiting) is applied zero-phase first.
    """
    x = np.asarray(x, dtype=float)
    if cutoff_hz is not None:
        x = antialias(x, fs_in, fs_in, cutoff_hz)
    n_out = int(np.floor((len(x) - 1) * fs_out / fs_in + 1e-9)) + 1
    ratio = Fraction(fs_out / fs_in).limit_denominator(2000)
    if abs(float(ratio) - fs_out / fs_in) < 1e-12 * fs_out / fs_in and max(ratio.numerator,
                                                                           ratio.denominator) <= 2000:
        if ratio == 1:
            return x[:n_out].copy()
        y = signal.resample_poly(x, ratio.numerator, ratio.denominator, padtype='line')
        return y[:n_out]
    smooth = antialias(x, fs_in, fs_out)
    return UniformSignal(smooth, fs_in)(np.arange(n_out) / fs_out)


class StreamingWelch:
    """Welch PSD (Hann window, 50 % overlap, constant detrend, one-sided density) fed block by block.

    Matches ``scipy.signal.welch(x, fs, window='hann', nperseg, noverlap=nperseg//2, nfft)`` on the
    concatenated blocks. Units: (input unit)²/Hz.
    """

    def __init__(self, fs: float, nperseg: int, nfft: int | None = None) -> None:
        if nperseg < 8:
            raise ValueError(f'nperseg {nperseg} too short for a PSD (need ≥ 8 samples)')
        self.fs = float(fs)
        self.nperseg = int(nperseg)
        self.step = self.nperseg - self.nperseg // 2
        self.nfft = max(int(nfft or self.nperseg), self.nperseg)
        self.window = signal.get_window('hann', self.nperseg)
        self._scale = 1.0 / (self.fs * np.sum(self.window**2))
        self._sum = np.zeros(self.nfft // 2 + 1)
        self._segments = 0
        self._buffer = np.zeros(0)
        self._longest_run = np.zeros(0)     # the longest unfinished run dropped by break_run

    def update(self, x: np.ndarray) -> None:
        """Add samples."""
        self._buffer = np.concatenate([self._buffer, np.asarray(x, dtype=float)])
        while len(self._buffer) >= self.nperseg:
            self._add(self._buffer[:self.nperseg])
            self._buffer = self._buffer[self.step:]

    def break_run(self) -> None:
        """The next samples do not continue the previous ones (a gap): drop the unfinished segment, so no
        segment spans the gap. Completed segments are kept; without any, :meth:`result` uses the longest
        run."""
        if self._segments == 0 and len(self._buffer) > len(self._longest_run):
            self._longest_run = self._buffer
        self._buffer = np.zeros(0)

    def _add(self, seg: np.ndarray) -> None:
        spec = np.fft.rfft((seg - seg.mean()) * self.window, n=self.nfft)
        self._sum += np.abs(spec) ** 2
        self._segments += 1

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        """(frequencies Hz, PSD). With fewer samples than one segment, one shorter Hann segment (over the
        longest run between gaps)."""
        freqs = np.fft.rfftfreq(self.nfft, 1.0 / self.fs)
        if self._segments == 0:
            run = self._buffer if len(self._buffer) >= len(self._longest_run) else self._longest_run
            if len(run) < 8:
                return freqs, np.zeros_like(freqs)
            short = StreamingWelch(self.fs, len(run), self.nfft)
            short.update(run)
            return short.result()
        psd = self._sum / self._segments * self._scale
        if self.nfft % 2:
            psd[1:] *= 2.0
        else:
            psd[1:-1] *= 2.0
        return freqs, psd


def welch_psd(x: np.ndarray, fs: float, segment_s: float = 8.0, nfft_min: int = 4096
              ) -> tuple[np.ndarray, np.ndarray]:
    """Welch PSD of a whole record: segments of ``segment_s`` (or the record), zero-padded to nfft."""
    nperseg = int(min(len(x), max(8, round(segment_s * fs))))
    est = StreamingWelch(fs, nperseg, max(nfft_min, nperseg))
    est.update(x)
    return est.result()


SIDE_LOBE_BINS = 3.0
"""Peaks closer than this many ``fs/nperseg`` bins to a stronger one are window lobes of it: the Hann
main lobe reaches 2 bins, its first side lobe lies at about 2.5 bins and ends at the null at 3 bins."""


def side_lobe_separation_hz(fs: float, nperseg: int) -> float:
    """Minimum distance (Hz) of a reported PSD peak from a stronger one: main lobe + first side lobe of
    the Hann window of ``nperseg`` samples at ``fs`` Hz (``SIDE_LOBE_BINS`` · fs / nperseg)."""
    return SIDE_LOBE_BINS * float(fs) / int(nperseg)


def dominant_frequencies(freqs: np.ndarray, psd: np.ndarray, fmin: float = 0.5, fmax: float | None = None,
                         max_peaks: int = 5, rel_height: float = 0.01, min_separation_hz: float = 0.0
                         ) -> list[float]:
    """Peak frequencies (Hz) of a PSD, strongest first.

    Local maxima in [fmin, fmax] whose height is at least ``rel_height`` of the largest and whose
    prominence is at least half their height (so the shoulders of a peak are not peaks), at least
    ``min_separation_hz`` from any stronger peak (window lobes: pass
    :func:`side_lobe_separation_hz`, since a transient record, e.g. a crossing whose loaded frequency
    varies, has side lobes far above the stationary Hann level); each refined by a parabola through
    log-PSD at the three bins around it.
    """
    freqs = np.asarray(freqs)
    psd = np.asarray(psd)
    band = (freqs >= fmin) & (freqs <= (fmax if fmax is not None else freqs[-1]))
    idx = np.flatnonzero(band)
    if idx.size < 3 or not np.any(psd[idx] > 0):
        return []
    sub = psd[idx]
    top = sub.max()
    peaks, props = signal.find_peaks(sub, height=rel_height * top, prominence=0.0)
    keep = props['prominences'] >= 0.5 * props['peak_heights']
    peaks = peaks[keep]
    chosen: list[int] = []
    for p in peaks[np.argsort(sub[peaks])[::-1]]:
        if all(abs(freqs[idx[p]] - freqs[idx[q]]) >= min_separation_hz for q in chosen):
            chosen.append(int(p))
        if len(chosen) == max_peaks:
            break
    out: list[float] = []
    df = freqs[1] - freqs[0]
    for p in chosen:
        i = idx[p]
        if 0 < i < len(psd) - 1 and np.all(psd[i - 1:i + 2] > 0):
            a, b, c = np.log(psd[i - 1:i + 2])
            denom = a - 2 * b + c
            shift = 0.5 * (a - c) / denom if denom < 0 else 0.0
            out.append(float(freqs[i] + np.clip(shift, -0.5, 0.5) * df))
        else:
            out.append(float(freqs[i]))
    return out


@dataclass
class PairStatistics:
    """Running sums for comparing a measured signal m with a twin signal t (bounded memory).

    The properties compare m with t as given; the ``*_at(c)`` methods give the metrics of (m − c)
    without a second pass; ``bias`` is the c that minimises the rms error, mean(m − t).
    """

    n: int = 0
    sum_m: float = 0.0
    sum_t: float = 0.0
    sum_mm: float = 0.0
    sum_tt: float = 0.0
    sum_mt: float = 0.0
    max_m: float = -np.inf
    min_m: float = np.inf
    peak_t: float = 0.0

    def update(self, m: np.ndarray, t: np.ndarray) -> None:
        """Add paired samples."""
        if m.size == 0:
            return
        self.n += m.size
        self.sum_m += float(m.sum())
        self.sum_t += float(t.sum())
        self.sum_mm += float(m @ m)
        self.sum_tt += float(t @ t)
        self.sum_mt += float(m @ t)
        self.max_m = max(self.max_m, float(m.max()))
        self.min_m = min(self.min_m, float(m.min()))
        self.peak_t = max(self.peak_t, float(np.abs(t).max()))

    @property
    def bias(self) -> float:
        """mean(m − t), signal units."""
        return (self.sum_m - self.sum_t) / self.n if self.n else 0.0

    @property
    def correlation(self) -> float:
        """Pearson correlation coefficient (nan when a signal is constant); offset-independent."""
        if self.n < 2:
            return float('nan')
        cov = self.sum_mt - self.sum_m * self.sum_t / self.n
        var_m = self.sum_mm - self.sum_m**2 / self.n
        var_t = self.sum_tt - self.sum_t**2 / self.n
        if var_m <= 0 or var_t <= 0:
            return float('nan')
        return float(cov / np.sqrt(var_m * var_t))

    def undefined_reason(self) -> str | None:
        """Why correlation, nrmse or peak ratio cannot be computed (None when they can)."""
        if self.n < 2:
            return f'{self.n} paired samples'
        if self.sum_mm - self.sum_m**2 / self.n <= 0:
            return 'the measured signal is constant (a dead or saturated sensor?)'
        if self.sum_tt <= 0 or self.peak_t <= 0 or self.sum_tt - self.sum_t**2 / self.n <= 0:
            return 'the twin signal is constant over the window'
        return None

    def rms_error_at(self, offset: float) -> float:
        """sqrt(mean((m − c − t)²)), signal units."""
        if not self.n:
            return float('nan')
        sum_d = self.sum_m - self.sum_t
        sum_dd = self.sum_mm - 2 * self.sum_mt + self.sum_tt
        value = (sum_dd - 2 * offset * sum_d + self.n * offset**2) / self.n
        return float(np.sqrt(max(value, 0.0)))

    def nrmse_at(self, offset: float) -> float:
        """rms_error_at(c) / rms(t): 0 perfect, 1 as large as the twin signal itself."""
        if not self.n or self.sum_tt <= 0:
            return float('nan')
        return float(self.rms_error_at(offset) / np.sqrt(self.sum_tt / self.n))

    def peak_ratio_at(self, offset: float) -> float:
        """max|m − c| / max|t|."""
        if not self.n or self.peak_t <= 0:
            return float('nan')
        return float(max(abs(self.max_m - offset), abs(self.min_m - offset)) / self.peak_t)

    def summary(self) -> dict[str, int | float | None]:
        """The one pair summary of every live report (``bag compare``'s sensors aside: it fits its own offset
        and low-passes, its metric is ``nrmse``): pairs, correlation, ``nrmse_raw`` (unfiltered), RMS error
        (m/s²) and peak ratio with the mean offset removed, and that offset ``bias_m_s2`` = mean(measured − twin);
        NaN (and the bias of no pairs) → None."""
        from vbi_twin.numbers import finite_or_none as num
        bias = self.bias
        return {'pairs': self.n, 'correlation': num(self.correlation), 'nrmse_raw': num(self.nrmse_at(bias)),
                'rms_error_m_s2': num(self.rms_error_at(bias)), 'peak_ratio': num(self.peak_ratio_at(bias)),
                'bias_m_s2': num(bias) if self.n else None}

    @property
    def rms_error(self) -> float:
        """sqrt(mean((m − t)²)), signal units."""
        return self.rms_error_at(0.0)

    @property
    def nrmse(self) -> float:
        """rms_error / rms(t)."""
        return self.nrmse_at(0.0)

    @property
    def peak_ratio(self) -> float:
        """max|m| / max|t|."""
        return self.peak_ratio_at(0.0)


class StreamingXcorr:
    """Cross-correlation of a long stream against a short template, block by block.

    ``best`` is the template start index (in stream samples, fractional after parabolic refinement)
    maximising sum_i x[k+i]·(template[i] − mean): the largest matching energy, insensitive to an offset
    in the stream. (The normalised correlation is not maximised: it is blind to amplitude and can lock
    onto a faint, self-similar tail.) ``best_value`` is the normalised correlation at ``best``, in [-1, 1].
    """

    def __init__(self, template: np.ndarray) -> None:
        tpl = np.asarray(template, dtype=float)
        self.template = tpl - tpl.mean()
        self.norm_t = float(np.linalg.norm(self.template))
        self.L = len(tpl)
        self._tail = np.zeros(0)
        self._offset = 0           # stream index of _tail[0]
        self.best = float('nan')
        self.best_value = float('nan')
        self._best_raw = -np.inf
        self._best_index = -1
        self._best_at_edge = False

    def update(self, x: np.ndarray) -> None:
        """Add stream samples."""
        buf = np.concatenate([self._tail, np.asarray(x, dtype=float)])
        if len(buf) >= self.L and self.norm_t > 0:
            raw = signal.correlate(buf, self.template, mode='valid', method='fft')
            k = int(np.argmax(raw))
            index = self._offset + k
            # a maximum on the last position of a block is refined when the next block brings its neighbour
            revisit = self._best_at_edge and index == self._best_index
            if raw[k] > self._best_raw or revisit:
                self._best_raw = max(self._best_raw, float(raw[k]))
                self._best_index = index
                self._best_at_edge = k == len(raw) - 1
                shift = 0.0
                if 0 < k < len(raw) - 1:
                    a, b, c = raw[k - 1:k + 2]
                    denom = a - 2 * b + c
                    shift = float(np.clip(0.5 * (a - c) / denom, -0.5, 0.5)) if denom < 0 else 0.0
                self.best = index + shift
                seg = buf[k:k + self.L]
                norm_s = float(np.linalg.norm(seg - seg.mean()))
                self.best_value = float(raw[k] / (norm_s * self.norm_t)) if norm_s > 0 else float('nan')
            keep = self.L + 1          # overlap one position more than needed: edge maxima get refined
            self._offset += len(buf) - keep
            self._tail = buf[len(buf) - keep:]
        else:
            self._tail = buf

    @property
    def tail_level(self) -> float:
        """Mean of the most recent template-length of stream samples (0 before any)."""
        tail = self._tail[-self.L:]
        return float(tail.mean()) if tail.size else 0.0
