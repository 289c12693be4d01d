"""A constant sensor bias (a MEMS zero-g offset) on the IMUs does not bias the estimated deflection: the bias
is a filter state (``NoiseSettings.bias_std``). Offline on bags from ``bag synth --bias`` (a record with
ambient vibration, wall-clock stamps, no vehicle/position), on the estimator's own (damped) model: the
midspan deflection error with 0.05 / 0.03 m/s² of bias equals the bias-free bag's, and is many times
smaller than without bias states; the bias is reported in the JSON. (The live node over DDS:
test_estimator_node.)"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from vbi_twin.analysis.estimate import EstimateOptions, estimate_bag
from vbi_twin.analysis.synth import SynthOptions, VehicleEvent, synth_record
from vbi_twin.analysis.twin import load_built
from vbi_twin.bags import read_imu
from vbi_twin.model import kalman

pytestmark = pytest.mark.slow      # module fixtures that simulate or write bags for seconds

ROOT = Path(__file__).resolve().parents[1]
LAB = str(ROOT / 'config' / 'lab_beam.yaml')
DAMPED = 'modes.damping={type: modal, ratios: 0.01}'     # ambient vibration needs damped modes
BIAS = {'quarter_span': 0.05, 'midspan': 0.03}            # m/s², typical MEMS offsets
ENTRY_S, SPEED, DURATION_S = 1.0, 0.5, 7.0
NOISE, AMBIENT, SEED = 0.001, 0.002, 4


def _synth_cli(out: Path, epoch_ns: int) -> None:
    """The biased record, written by the ``bag synth`` command."""
    cmd = [sys.executable, '-c', 'import sys; from vbi_twin.cli import main; sys.exit(main())', 'bag', 'synth', LAB,
           '--out', str(out), '--set', DAMPED, '--event', f'{ENTRY_S},{SPEED}', '--duration', str(DURATION_S),
           '--ambient-rms', str(AMBIENT), '--noise', str(NOISE), '--seed', str(SEED), '--no-position',
           '--epoch', str(epoch_ns), *[a for name, b in BIAS.items() for a in ('--bias', f'{name}={b}')]]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr


def _rms_rel(estimate: np.ndarray, reference: np.ndarray) -> float:
    return float(np.sqrt(np.mean((estimate - reference)**2)) / np.max(np.abs(reference)))


@pytest.fixture(scope='module')
def bags(tmp_path_factory):
    folder = tmp_path_factory.mktemp('bias')
    epoch = time.time_ns()                                   # wall-clock stamps
    _synth_cli(folder / 'biased', epoch)
    built = load_built(LAB, overrides=[DAMPED])
    synth_record(built, [VehicleEvent(ENTRY_S, SPEED)], folder / 'clean',
                 SynthOptions(noise_std=NOISE, ambient_rms=AMBIENT, seed=SEED, include_position=False,
                              epoch_ns=epoch), DURATION_S)
    return folder / 'clean', folder / 'biased'


def _estimate(bag: Path, **noise):
    opts = EstimateOptions(speed=SPEED, entry_time_s=ENTRY_S, overrides=(DAMPED,),
                           noise=kalman.NoiseSettings(**noise))
    return estimate_bag(bag, LAB, opts)


@pytest.mark.subprocess
def test_bias_option_adds_the_offset(bags):
    clean, biased = bags
    for name, b in BIAS.items():
        a = read_imu(clean, f'/bridge/imu/{name}').linear_acceleration[:, 2]
        c = read_imu(biased, f'/bridge/imu/{name}').linear_acceleration[:, 2]
        assert np.allclose(c - a, b, rtol=0, atol=1e-12)


@pytest.mark.subprocess
def test_sensor_bias_does_not_bias_the_deflection(bags):
    """The truth is the matched twin's crossing (the open-loop deflection on this model; the ambient part,
    a few µm, left out as in test_estimate). Measured: RMS error 0.0067 of the peak without bias, 0.0067
    with it, 0.11 (16×) without bias states."""
    clean, biased = bags
    est_clean, est_bias = _estimate(clean), _estimate(biased)
    est_plain = _estimate(biased, bias_std=0.0)
    errors = {}
    for label, est in (('clean', est_clean), ('bias', est_bias), ('unmodelled', est_plain)):
        mid = est.points['midspan']
        errors[label] = _rms_rel(mid.w, mid.twin_w)
    assert errors['clean'] < 0.02, errors
    assert errors['bias'] < 1.1 * errors['clean'], errors
    assert errors['unmodelled'] > 10 * errors['bias'], errors
    data = est_bias.to_json()
    for name, b in BIAS.items():
        rep = data['bias'][name]
        assert abs(rep['bias_m_s2'] - b) < max(3 * rep['sigma_m_s2'], 1e-3), rep
        assert abs(data['bias'][name]['bias_m_s2']) > 0.9 * b
        assert abs(est_clean.bias[name]['bias_m_s2']) < 1e-3
    assert all(v['verdict'] != 'mismatch' for v in data['nis'].values()), data['nis']
    assert data['mismatch'] is False
    # the reported measurement has the estimated bias removed
    for name in BIAS:
        assert abs(np.nanmedian(est_bias.measured[name] - est_clean.measured[name])) < 1e-3


def test_bad_bias_names_the_field():
    from vbi_twin.analysis.synth import SensorBias
    from vbi_twin.errors import FieldError
    assert SensorBias.parse('midspan=0.03,1e-4') == SensorBias('midspan', 0.03, 1e-4)
    for text, field in (('midspan', 'bias[0]'), ('midspan=x', 'bias[0]'), ('=0.1', 'bias[0]'),
                        ('midspan=1000', 'bias[0].value'), ('midspan=0,50', 'bias[0].drift')):
        with pytest.raises(FieldError, match=field.replace('[', r'\[').replace(']', r'\]')):
            SensorBias.parse(text)
    built = load_built(LAB)
    with pytest.raises(FieldError, match=r'bias\[0\]\.sensor'):
        SynthOptions(bias=(SensorBias('nowhere', 0.1),)).bias_series(list(built.sensors), 4)
    with pytest.raises(FieldError, match='bias_std'):
        kalman.NoiseSettings(bias_std=-1.0).validate()
