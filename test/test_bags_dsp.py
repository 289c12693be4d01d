"""Signal processing for bag comparison: closed forms and agreement with scipy one-shot routines."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from vbi_twin.errors import FieldError
from vbi_twin.signals import dsp, quality


def test_streaming_welch_equals_scipy_welch():
    rng = np.random.default_rng(3)
    x = rng.normal(size=10_000) + np.sin(2 * np.pi * 5.0 * np.arange(10_000) / 128.0)
    est = dsp.StreamingWelch(128.0, 1024, 4096)
    for chunk in np.array_split(x, 37):                 # uneven blocks
        est.update(chunk)
    f, p = est.result()
    f_ref, p_ref = signal.welch(x, 128.0, window='hann', nperseg=1024, noverlap=512, nfft=4096)
    np.testing.assert_allclose(f, f_ref)
    np.testing.assert_allclose(p, p_ref, rtol=1e-10, atol=1e-14)


def test_psd_peak_picking_finds_a_known_sine_in_noise():
    fs, f0 = 128.0, 7.3                                 # 7.3 Hz is not on a bin of the 8 s segments
    t = np.arange(int(60 * fs)) / fs
    x = 0.01 * np.sin(2 * np.pi * f0 * t) + np.random.default_rng(0).normal(0.0, 0.01, t.size)
    f, p = dsp.welch_psd(x, fs, segment_s=8.0)
    peaks = dsp.dominant_frequencies(f, p, fmin=0.5, fmax=32.0, min_separation_hz=2 * fs / (8 * fs))
    assert abs(peaks[0] - f0) < 0.02                    # resolution 1/8 s = 0.125 Hz, refined


def test_psd_peak_picking_orders_two_sines_by_power():
    fs = 128.0
    t = np.arange(int(20 * fs)) / fs
    x = 1.0 * np.sin(2 * np.pi * 4.4 * t) + 0.3 * np.sin(2 * np.pi * 8.65 * t)
    f, p = dsp.welch_psd(x, fs, segment_s=10.0)
    peaks = dsp.dominant_frequencies(f, p, fmax=32.0, min_separation_hz=0.2)
    assert len(peaks) == 2                              # Hann side lobes are not reported
    assert abs(peaks[0] - 4.4) < 0.02 and abs(peaks[1] - 8.65) < 0.02


def test_stream_filter_equals_one_sosfilt_call():
    sos = dsp.design_band(128.0, 32.0)
    x = np.random.default_rng(1).normal(size=3000) + 9.81
    filt = dsp.StreamFilter(sos, steady_start=True)
    y = np.concatenate([filt(c) for c in np.array_split(x, 11)])
    y_ref, _ = signal.sosfilt(sos, x, zi=signal.sosfilt_zi(sos) * x[0])
    np.testing.assert_allclose(y, y_ref, rtol=1e-12, atol=1e-12)
    # a constant passes a low-pass unchanged from the first sample (steady start)
    np.testing.assert_allclose(dsp.StreamFilter(sos, steady_start=True)(np.full(100, 9.81)), 9.81, rtol=1e-12)


def test_band_errors_name_the_limit():
    with pytest.raises(FieldError, match=r'^lowpass: 70.* \(0, 64\) Hz'):
        dsp.design_band(128.0, 70.0)
    with pytest.raises(FieldError, match='^highpass: 40 Hz must be below lowpass 32 Hz'):
        dsp.design_band(128.0, 32.0, 40.0)


@pytest.mark.parametrize(('fs_in', 'fs_out'), [(1000.0, 128.0), (1548.6, 128.0), (128.0, 200.0)])
def test_resample_uniform_reproduces_an_in_band_sine(fs_in, fs_out):
    """Sample k of the output is the signal at k/fs_out (rational ratio or not)."""
    f0 = 4.58
    t_in = np.arange(int(10 * fs_in)) / fs_in
    y = dsp.resample_uniform(np.sin(2 * np.pi * f0 * t_in), fs_in, fs_out)
    t_out = np.arange(len(y)) / fs_out
    inner = (t_out > 1.0) & (t_out < 9.0)                # away from the record ends
    np.testing.assert_allclose(y[inner], np.sin(2 * np.pi * f0 * t_out[inner]), atol=2e-3)
    assert abs(len(y) - round(t_in[-1] * fs_out) - 1) <= 1


def test_resample_removes_out_of_band_content():
    """A 100 Hz tone sampled at 128 Hz would alias to 28 Hz; the anti-alias filter removes it."""
    fs_in = 1000.0
    t = np.arange(int(10 * fs_in)) / fs_in
    y = dsp.resample_uniform(np.sin(2 * np.pi * 100.0 * t), fs_in, 128.0)
    assert np.sqrt(np.mean(y[200:-200] ** 2)) < 1e-3


def test_streaming_xcorr_recovers_a_known_shift():
    rng = np.random.default_rng(5)
    fs = 128.0
    t = np.arange(int(4 * fs)) / fs
    template = np.sin(2 * np.pi * 4.4 * t) * np.exp(-t)
    shift = 517                                         # samples
    stream = rng.normal(0.0, 0.05, 4000)
    stream[shift:shift + template.size] += template
    xc = dsp.StreamingXcorr(template)
    for chunk in np.array_split(stream, 9):
        xc.update(chunk)
    assert abs(xc.best - shift) < 0.25
    assert xc.best_value > 0.9


def test_pair_statistics_match_numpy():
    rng = np.random.default_rng(2)
    t = rng.normal(size=5000)
    m = 0.9 * t + rng.normal(0.0, 0.2, t.size) + 0.05
    stats = dsp.PairStatistics()
    for a, b in zip(np.array_split(m, 7), np.array_split(t, 7), strict=True):
        stats.update(a, b)
    assert stats.correlation == pytest.approx(np.corrcoef(m, t)[0, 1], rel=1e-12)
    assert stats.rms_error == pytest.approx(np.sqrt(np.mean((m - t) ** 2)), rel=1e-12)
    assert stats.nrmse == pytest.approx(np.sqrt(np.mean((m - t) ** 2)) / np.sqrt(np.mean(t**2)), rel=1e-12)
    assert stats.peak_ratio == pytest.approx(np.max(np.abs(m)) / np.max(np.abs(t)), rel=1e-12)
    c = stats.bias
    assert c == pytest.approx(np.mean(m - t), rel=1e-12)
    assert stats.rms_error_at(c) == pytest.approx(np.sqrt(np.mean((m - c - t) ** 2)), rel=1e-10)
    assert stats.nrmse_at(c) == pytest.approx(np.sqrt(np.mean((m - c - t) ** 2)) / np.sqrt(np.mean(t**2)), rel=1e-10)
    assert stats.peak_ratio_at(c) == pytest.approx(np.max(np.abs(m - c)) / np.max(np.abs(t)), rel=1e-12)


def test_pair_summary_removes_the_offset_and_writes_null_for_undefined_metrics():
    # measured = 2·twin + 0.5: bias = mean(measured − twin); with it removed the error is twin − mean(twin)
    t = np.sin(np.linspace(0.0, 20.0, 2001))
    stats = dsp.PairStatistics()
    stats.update(2.0 * t + 0.5, t)
    summary = stats.summary()
    assert summary['pairs'] == t.size and summary['correlation'] == pytest.approx(1.0, abs=1e-12)
    assert summary['bias_m_s2'] == pytest.approx(0.5 + np.mean(t), abs=1e-12)      # mean(measured − twin)
    assert summary['nrmse_raw'] == pytest.approx(np.sqrt(np.mean((t - np.mean(t)) ** 2) / np.mean(t**2)), rel=1e-9)
    assert summary['peak_ratio'] == pytest.approx(np.max(np.abs(2 * t + 0.5 - summary['bias_m_s2'])) /
                                                  np.max(np.abs(t)), rel=1e-12)
    empty = dsp.PairStatistics().summary()          # no pairs: every metric null, never NaN in a JSON report
    assert empty['pairs'] == 0 and all(v is None for k, v in empty.items() if k != 'pairs')


def test_grid_resampler_is_exact_for_linear_signals_at_irregular_exact_stamps():
    """Without the clock lock (stamps taken as exact, sampling irregular) a ramp is reproduced exactly."""
    rng = np.random.default_rng(4)
    fs = 100.0
    t = np.sort(np.arange(1000) / fs + rng.uniform(-2e-3, 2e-3, 1000))
    v = 3.0 * t - 1.0
    grid = dsp.GridResampler(fs, dejitter=False)
    ks, vals = zip(*(grid(a, b) for a, b in zip(np.array_split(t, 6), np.array_split(v, 6), strict=True)),
                   strict=True)
    k = np.concatenate(ks)
    np.testing.assert_array_equal(np.diff(k), 1)        # every grid point exactly once
    np.testing.assert_allclose(np.concatenate(vals), 3.0 * k / fs - 1.0, rtol=1e-12, atol=1e-12)


def test_grid_resampler_removes_stamp_jitter_and_fills_dropped_samples():
    """A logger as it is: a tone at 0.32 × rate sampled on a uniform clock, stamped with ±2 ms of jitter
    (100 Hz), 5 % of the samples dropped. Every grid point comes once; the kept samples come back to within
    the clock loop's phase wander (rms 0.6 %, at most 3 % of the tone, whose slope is steep: ±2 ms of jitter
    left in would make ±40 %), the dropped ones by band-limited interpolation (rms 5 %; linear filling: 102 %)."""
    rng = np.random.default_rng(11)
    fs, n = 100.0, 20_000
    k_true = np.arange(n)
    x = np.cos(2 * np.pi * 0.32 * k_true + 0.4) + 9.81           # g stays
    keep = rng.random(n) >= 0.05
    keep[:2] = keep[-2:] = True
    stamps = k_true / fs + rng.uniform(-2e-3, 2e-3, n)
    grid = dsp.GridResampler(fs)
    parts = [grid(a, b) for a, b in zip(np.array_split(stamps[keep], 7), np.array_split(x[keep], 7), strict=True)]
    k = np.concatenate([p[0] for p in parts])
    v = np.concatenate([p[1] for p in parts])
    np.testing.assert_array_equal(k, k_true)                      # every grid point once, none invented
    err = v - x

    def rms(e):
        return float(np.sqrt(np.mean(e ** 2)))

    assert np.abs(err[keep]).max() < 0.05 and rms(err[keep]) < 0.01
    linear = np.interp(k_true[~keep], k_true[keep], x[keep]) - x[~keep]
    assert rms(err[~keep]) < 0.1 and rms(linear) > 10 * rms(err[~keep])


def test_nominal_rate_and_gap_threshold_from_jittered_stamps_with_drops():
    """The rate comes from the stamps (not sample counts): 100 Hz with ±2 ms jitter and 5 % drops is 100 Hz
    (the median step of one second gave 97–99.4 Hz). Up to 3 missing samples in a row are dropped (counted,
    filled), 4 make a gap."""
    rng = np.random.default_rng(5)
    n = 2000
    stamps = (np.arange(n) * 10_000_000 + rng.uniform(-2e6, 2e6, n)).astype(np.int64)
    keep = rng.random(n) >= 0.05
    keep[0] = True
    keep[1000:1003] = False           # 3 in a row: dropped
    keep[1500:1504] = False           # 4 in a row: a gap
    keep[1499] = keep[1504] = True
    keep[999] = keep[1003] = True
    assert quality.nominal_rate_hz(stamps[keep]) == 100.0
    checker = quality.QualityChecker('t', 100.0, 0)
    checker.push(stamps[keep], np.zeros((int(keep.sum()), 3)))
    report = checker.finish()
    assert len(report.gaps) == 1 and report.gaps[0].start_s == pytest.approx(14.99, abs=0.005)
    assert report.dropped == int(np.count_nonzero(~keep)) - 4
    assert report.intact is False and report.resampled == n - 4


@pytest.mark.parametrize('seed', [0, 1, 2, 3])
def test_psd_peaks_of_two_tones_in_noise_have_no_side_lobe_peaks(seed):
    """A crossing-like record: a 'fundamental' whose frequency dips from 4.58 to 4.28 Hz while the load is
    on the deck (as the loaded beam's does) plus a steady 8.84 Hz tone and white noise, one 6 s Hann
    segment. Exactly the two tones come back; the window side lobes next to the first (about 2.2 bins
    away and well above 1 % here) are not reported."""
    fs, duration = 128.0, 6.0
    t = np.arange(int(duration * fs)) / fs
    f1 = 4.58 - 0.3 * np.sin(np.pi * t / t[-1])
    mean_f1 = float(np.mean(f1))
    x = (np.sin(2 * np.pi * np.cumsum(f1) / fs) + 0.25 * np.sin(2 * np.pi * 8.84 * t + 1.0)
         + np.random.default_rng(seed).normal(0.0, 0.02, t.size))
    f, p = dsp.welch_psd(x, fs, segment_s=8.0)           # the record is shorter: one segment
    nperseg = t.size
    peaks = dsp.dominant_frequencies(f, p, fmin=0.5, fmax=32.0,
                                     min_separation_hz=dsp.side_lobe_separation_hz(fs, nperseg))
    assert len(peaks) == 2
    assert abs(peaks[0] - mean_f1) < 2 * fs / nperseg    # within the main lobe of the swept tone
    assert abs(peaks[1] - 8.84) < 0.02
    # the signal does have side peaks that a main-lobe-only separation (2 bins) would report
    main_lobe_only = dsp.dominant_frequencies(f, p, fmin=0.5, fmax=32.0, min_separation_hz=2 * fs / nperseg)
    assert len(main_lobe_only) > 2
