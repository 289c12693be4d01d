"""Operational modal analysis: SSI-cov against a modal system of known poles driven by white noise, and
``bag modes`` on synthetic records of the beam (ambient vibration, traffic, gaps)."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.signal import lfilter, ss2tf

from vbi_twin.analysis.oma import OmaSettings, covariances, identify_modes, mac_vectors

SCENARIO = Path(__file__).resolve().parents[1] / 'config' / 'ss25_sprung_mass.yaml'
THREE_IMUS = 'sensors=[{name: a_quarter, x: 6.25}, {name: b_mid, x: 12.5}, {name: c_three_quarter, x: 18.75}]'


def modal_white_noise(freqs_hz, zetas, shapes, fs, n, seed, noise_rms=0.0):
    """Accelerations (l, n) of uncoupled modes under independent white-noise loads held constant over each
    sample (exact zero-order-hold discretisation, so the discrete poles are exactly exp(λ/fs) of the
    continuous ones), each mode scaled to unit RMS, plus white measurement noise."""
    rng = np.random.default_rng(seed)
    y = np.zeros((shapes.shape[0], n))
    for r, (f, z) in enumerate(zip(freqs_hz, zetas, strict=True)):
        w = 2 * np.pi * f
        a = np.array([[0.0, 1.0], [-w * w, -2 * z * w]])
        m = expm(np.block([[a, np.array([[0.0], [1.0]])], [np.zeros((1, 3))]]) / fs)
        num, den = ss2tf(m[:2, :2], m[:2, 2:], np.array([[-w * w, -2 * z * w]]), np.array([[1.0]]))
        acc = lfilter(num[0], den, rng.standard_normal(n))
        y += np.outer(shapes[:, r], acc / np.sqrt(np.mean(acc**2)))
    return y + noise_rms * rng.standard_normal(y.shape)


FREQS = np.array([4.0, 16.0, 36.0])
ZETAS = np.array([0.02, 0.02, 0.0378])
X = np.array([0.25, 0.5, 0.75])
SHAPES = np.sin(np.outer(X, [1, 2, 3]) * np.pi)     # a simply supported beam's modes at 1/4, 1/2, 3/4 span


def _check_modes(modes, n_sigma=4.0):
    assert len(modes) == 3, [m.frequency_hz for m in modes]
    for r, mode in enumerate(modes):
        assert abs(mode.frequency_hz / FREQS[r] - 1) < 0.003
        assert abs(mode.frequency_hz - FREQS[r]) < n_sigma * mode.frequency_std_hz
        assert abs(mode.damping_ratio / ZETAS[r] - 1) < 0.3
        assert abs(mode.damping_ratio - ZETAS[r]) < n_sigma * mode.damping_std
        assert mac_vectors(mode.shape, SHAPES[:, r]) > 0.99
        assert abs(mode.fdd_frequency_hz / FREQS[r] - 1) < 0.01     # FDD agrees within a 1/16 Hz bin
        assert mode.mac_fdd > 0.99


def test_covariances_over_valid_pairs_only():
    rng = np.random.default_rng(0)
    y = rng.standard_normal((2, 50))
    valid = rng.random(50) > 0.3
    r, pairs = covariances(y, valid, 3)
    y0 = y - y[:, valid].mean(axis=1, keepdims=True)
    for lag in range(4):
        both = [t for t in range(50 - lag) if valid[t] and valid[t + lag]]
        assert pairs[lag] == len(both)
        expected = sum(np.outer(y0[:, t + lag], y0[:, t]) for t in both) / len(both)
        np.testing.assert_allclose(r[lag], expected, rtol=1e-12, atol=1e-14)


def test_ssi_cov_recovers_a_modal_system_driven_by_white_noise():
    fs, n = 100.0, 300 * 100
    y = modal_white_noise(FREQS, ZETAS, SHAPES, fs, n, seed=1, noise_rms=0.3)
    result = identify_modes(y, np.ones(n, bool), fs, OmaSettings(f_min_hz=2.0))
    _check_modes(result.modes)
    assert result.block_rows == 25
    assert all(p.stable.any() for p in result.diagram[1:4])


def test_gaps_and_masked_stretches_are_left_out_not_interpolated():
    fs, n = 100.0, 300 * 100
    y = modal_white_noise(FREQS, ZETAS, SHAPES, fs, n, seed=2, noise_rms=0.3)
    rng = np.random.default_rng(5)
    valid = rng.random(n) > 0.05                   # 5 % of the samples dropped at random
    valid[10_000:12_000] = False                   # and a 20 s hole
    y[:, ~valid] = rng.normal(0, 50, (3, np.count_nonzero(~valid)))    # garbage where invalid: never read
    result = identify_modes(y, valid, fs, OmaSettings(f_min_hz=2.0))
    _check_modes(result.modes)
    assert result.used_s == pytest.approx(np.count_nonzero(valid) / fs)


def test_settings_errors_name_the_field():
    from vbi_twin.errors import FieldError
    y = np.zeros((3, 1000))
    with pytest.raises(FieldError, match='max_order'):
        identify_modes(y, np.ones(1000, bool), 100.0, OmaSettings(max_order=2, min_order=4))
    with pytest.raises(FieldError, match='record'):
        identify_modes(y[:, :500], np.ones(500, bool), 100.0, OmaSettings(f_min_hz=2.0))
    with pytest.raises(FieldError, match='valid'):
        identify_modes(y, np.ones(10, bool), 100.0)


# ------------------------------------------------------------------------------------------------
# bag modes on synthetic records of the beam

def _record(tmp: Path, name: str, duration_s: float, traffic: bool, seed: int, overrides=(), spacing_s=60.0,
            **opts):
    from vbi_twin.analysis.synth import SynthOptions, VehicleEvent, synth_record
    from vbi_twin.analysis.twin import load_built
    built = load_built(SCENARIO, overrides=[THREE_IMUS, *overrides])
    events = [VehicleEvent(float(t), 20.0 + 5 * (i % 3), 1.0 + 0.3 * (i % 2))
              for i, t in enumerate(np.arange(20.0, duration_s - 20.0, spacing_s))] if traffic else []
    out = tmp / name
    synth_record(built, events, out, SynthOptions(rate_hz=100.0, noise_std=2e-3, ambient_rms=5e-3, seed=seed,
                                                  include_position=False, epoch_ns=1_765_000_000 * 10**9, **opts),
                 duration_s)
    return out, built, events


@pytest.mark.slow
def test_bag_modes_with_traffic_meet_the_goals(tmp_path):
    """10 min at 100 Hz from three IMUs with 5 vehicles (20–26 t, 20–30 m/s): f1–f3 within 0.3 %, ζ1 within
    30 %, the truth within 4 σ, each mode paired with its twin mode by MAC; the events are found and left out."""
    from vbi_twin.analysis.modes import bag_modes
    bag, built, events = _record(tmp_path, 'traffic', 600.0, True, seed=3, spacing_s=120.0)
    report = bag_modes(bag, built)
    truth_hz, truth_zeta = built.bridge.frequencies_hz, built.bridge.zeta
    assert len(report.record.events) == len(events) == 5
    assert 450 < report.record.ambient_s < 560
    assert report.twin_mode == [0, 1, 2]
    for mode, j, mac in zip(report.modes, report.twin_mode, report.mac_twin, strict=True):
        assert abs(mode.frequency_hz / truth_hz[j] - 1) < 0.003
        assert abs(mode.frequency_hz - truth_hz[j]) < 4 * mode.frequency_std_hz
        assert abs(mode.damping_ratio - truth_zeta[j]) < 4 * mode.damping_std
        assert mac > 0.99
    assert abs(report.modes[0].damping_ratio / truth_zeta[0] - 1) < 0.3


@pytest.mark.slow
def test_bag_modes_cli_without_traffic_and_with_gaps(tmp_path, capsys):
    """5 min of ambient vibration; the same record with 5 % of every IMU's samples dropped and a 10 s gap:
    refused without --allow-partial, within the goals with it (gaps are counted, not interpolated;
    runs of a few dropped samples are filled)."""
    from bagtools import rewrite_bag

    from vbi_twin.cli import main
    bag, built, _ = _record(tmp_path, 'ambient', 300.0, False, seed=11)
    rng = np.random.default_rng(4)
    dropped = []

    def drop(topic, stamps, logs, acc):
        keep = rng.random(stamps.size) > 0.05
        t = (stamps - stamps[0]) * 1e-9
        keep &= ~((t > 100.0) & (t < 110.0))
        dropped.append(~keep)
        return stamps[keep], logs[keep], acc[keep]

    gappy = rewrite_bag(bag, tmp_path / 'gappy', drop)
    truth_hz = built.bridge.frequencies_hz
    for path, partial in ((bag, False), (gappy, True)):
        args = ['bag', 'modes', str(path), '--scenario', str(SCENARIO), '--set', THREE_IMUS, '--json']
        if partial:
            assert main(args) == 2
            assert 'allow-partial' in capsys.readouterr().err
            args.append('--allow-partial')
        assert main(args) == 0
        data = json.loads(capsys.readouterr().out)
        assert [m['twin_mode'] for m in data['modes']] == [1, 2, 3]
        assert data['events'] == []
        assert data['partial'] is partial
        if partial:     # every gap of any IMU (a run of more than MAX_FILLED_SAMPLES dropped samples; shorter
            # runs are filled, signals.dsp.GridResampler) is left out, at most one grid point more per gap
            from vbi_twin.signals.dsp import MAX_FILLED_SAMPLES
            in_gap = np.zeros_like(dropped[0])
            for missing in dropped:
                edges = np.flatnonzero(np.diff(np.concatenate([[0], missing.astype(int), [0]])))
                for lo, hi in zip(edges[::2], edges[1::2], strict=True):
                    if hi - lo > MAX_FILLED_SAMPLES:
                        in_gap[lo:hi] = True
            union_s = np.count_nonzero(in_gap) / 100.0
            n_gaps = sum(q['gap_count'] for q in data['quality'].values())
            assert union_s <= data['gaps_excluded_s'] <= union_s + n_gaps / 100.0
        for m, f in zip(data['modes'], truth_hz, strict=False):
            assert abs(m['frequency_hz'] / f - 1) < 0.003
            assert abs(m['frequency_hz'] - f) < 4 * m['frequency_std_hz']
            assert set(m['shape']) == {'a_quarter', 'b_mid', 'c_three_quarter'}
            assert m['mac_twin'] > 0.99
        freqs = [m['frequency_hz'] for m in data['modes']]
        assert freqs == sorted(freqs)
    assert not math.isnan(data['modes'][0]['damping_std'])
    shutil.rmtree(tmp_path / 'gappy')


@pytest.mark.slow
def test_calibrate_bag_recovers_a_stiffness_change_from_a_record_with_traffic(tmp_path, capsys):
    """The girder 3 % stiffer than the scenario (a cold morning) and damped otherwise (1.5 / 2.5 % where the
    scenario has 2 / 2 %), 10 min with 5 vehicles: the nominal scenario calibrated with --bag (OMA of the
    ambient stretches, crossings left out, modes paired by MAC) gets e_scale within 0.5 % of 1.03, and its σ
    covers the truth; the same with 5 % of the samples dropped (--allow-partial). (Before: the PSD of the whole
    record gave 43 % of the change.)"""
    from vbi_twin.cli import main
    truth = ['bridge.e_scale=1.03', 'modes.damping={type: rayleigh, modes: [1, 2], ratios: [0.015, 0.025]}']
    bag, _, _ = _record(tmp_path, 'stiffer', 600.0, True, seed=21, overrides=truth, spacing_s=120.0)
    assert main(['calibrate', str(SCENARIO), '--bag', str(bag), '--params', 'e_scale', '--set', THREE_IMUS,
                 '--json']) == 0
    data = json.loads(capsys.readouterr().out)
    assert data['source'].startswith(f'bag {bag} (OMA of')
    assert data['bending_modes'] == [1, 2, 3]
    assert data['oma']['events'] == 5
    scale, sigma = data['fitted']['e_scale'], data['std']['e_scale']
    assert abs(scale - 1.03) < 0.005
    assert abs(scale - 1.03) < 4 * sigma
    assert 0 < sigma < 0.005
    # the dropped samples: 5 % of every IMU's samples missing (refused without --allow-partial, as
    # before; with it the PSD path had f1 3.2 % off): the same recovery
    from bagtools import rewrite_bag
    rng = np.random.default_rng(9)

    def drop(topic, stamps, logs, acc):
        keep = rng.random(stamps.size) > 0.05
        return stamps[keep], logs[keep], acc[keep]

    gappy = rewrite_bag(bag, tmp_path / 'dropped', drop)
    args = ['calibrate', str(SCENARIO), '--bag', str(gappy), '--params', 'e_scale', '--set', THREE_IMUS, '--json']
    assert main(args) == 2
    capsys.readouterr()
    assert main([*args, '--allow-partial']) == 0
    data = json.loads(capsys.readouterr().out)
    assert data['partial'] is True
    scale, sigma = data['fitted']['e_scale'], data['std']['e_scale']
    assert abs(scale - 1.03) < 0.005
    assert abs(scale - 1.03) < 4 * sigma
