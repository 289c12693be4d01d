"""Model updating of the lab beam: recovery of known parameters, the shipped example, bad input, CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from vbi_twin.analysis.calibrate import (
    CalibrationError,
    apply_params,
    bag_frequencies,
    calibrate,
    mac,
    model_modes,
)
from vbi_twin.scenario import load_scenario, read_mapping

ROOT = Path(__file__).resolve().parent.parent
LAB = ROOT / 'config' / 'lab_beam.yaml'
BASE = LAB.parent
MEASURED_HZ = (4.58, 13.99, 31.86)        # docs/paper.md, laboratory case


@pytest.fixture(scope='module')
def lab():
    return read_mapping(LAB)


def _bending_hz(mapping, n=3):
    modes = model_modes(mapping, BASE, 3 * n + 8)
    return [f for f, k in zip(modes.frequencies_hz, modes.kinds, strict=True) if k == 'bending'][:n]


@pytest.mark.slow
def test_recovers_a_known_k_rot_from_frequencies_generated_with_it(lab):
    truth = 700.0                                    # N·m/rad; the file starts the fit at 1656
    targets = _bending_hz(apply_params(lab, {'k_rot': truth}))
    result = calibrate(lab, BASE, targets, ['k_rot'])
    assert result.success
    assert result.fitted['k_rot'] == pytest.approx(truth, rel=1e-5)
    assert max(abs(e) for e in result.errors_after_pct) < 1e-5
    assert max(abs(e) for e in result.errors_before_pct) > 1.0     # the start really was off
    # MAC against the initial (k_rot = 1656) bending modes: same modes, slightly changed end slopes
    assert min(result.mac_after) > 0.99


@pytest.mark.slow
def test_recovers_k_rot_and_e_scale_together(lab):
    truth = {'k_rot': 3000.0, 'e_scale': 0.9}
    targets = _bending_hz(apply_params(lab, truth))
    result = calibrate(lab, BASE, targets, ['k_rot', 'e_scale'], match='order')
    assert result.fitted['k_rot'] == pytest.approx(truth['k_rot'], rel=1e-4)
    assert result.fitted['e_scale'] == pytest.approx(truth['e_scale'], rel=1e-6)


@pytest.mark.slow
def test_lab_beam_measured_frequencies_example(lab):
    """docs/paper.md: 4.58/13.99/31.86 Hz lie between the pinned and clamped beams; the fit is a least-squares
    minimum (perturbing k_rot raises the cost) and brings f1 within 2 %."""
    pinned = _bending_hz(apply_params(lab, {'k_rot': 1e-2}))
    clamped = _bending_hz(apply_params(lab, {'k_rot': 1e9}))
    for lo, f, hi in zip(pinned, MEASURED_HZ, clamped, strict=True):
        assert lo < f < hi
    result = calibrate(lab, BASE, MEASURED_HZ, ['k_rot'])
    k = result.fitted['k_rot']
    assert 10.0 < k < 1e6

    def cost(k_rot):
        f = np.asarray(_bending_hz(apply_params(lab, {'k_rot': k_rot})))
        return float(np.sum(((f - MEASURED_HZ) / MEASURED_HZ) ** 2))

    assert cost(k) < cost(1.02 * k) and cost(k) < cost(k / 1.02)
    assert abs(result.errors_after_pct[0]) < 2.0
    both = calibrate(lab, BASE, MEASURED_HZ, ['k_rot', 'e_scale'])
    assert both.rms_error_after_pct < result.rms_error_after_pct   # one more parameter fits better


@pytest.mark.slow
def test_mac_and_order_matching_agree_for_separated_bending_modes(lab):
    targets = _bending_hz(apply_params(lab, {'k_rot': 250.0}))
    by_mac = calibrate(lab, BASE, targets, ['k_rot'], match='mac')
    by_order = calibrate(lab, BASE, targets, ['k_rot'], match='order')
    assert by_mac.fitted['k_rot'] == pytest.approx(by_order.fitted['k_rot'], rel=1e-6)
    assert by_mac.matched_modes_after == by_order.matched_modes_after


def test_mac_of_identical_and_orthogonal_shapes():
    a = np.array([[1.0, 2.0, 3.0], [1.0, 0.0, -1.0]])
    m = mac(a, np.vstack([2 * a[0], a[1]]))
    np.testing.assert_allclose(np.diag(m), 1.0)
    assert m[0, 1] == pytest.approx((1 - 3) ** 2 / (14 * 2))


def test_bad_input_names_the_field(lab):
    with pytest.raises(CalibrationError, match='params: unknown parameter'):
        calibrate(lab, BASE, MEASURED_HZ, ['stiffness'])
    with pytest.raises(CalibrationError, match='frequencies: must be strictly ascending'):
        calibrate(lab, BASE, (13.99, 4.58), ['k_rot'])
    with pytest.raises(CalibrationError, match='frequencies: entry 0 must be in'):
        calibrate(lab, BASE, (-1.0,), ['k_rot'])
    with pytest.raises(CalibrationError, match='match'):
        calibrate(lab, BASE, MEASURED_HZ, ['k_rot'], match='nearest')


def test_frequencies_identified_from_a_bag(tmp_path):
    """The shipped synthetic bag's PSD peaks sit at the coupled (vehicle-loaded) beam frequencies."""
    sample = ROOT / 'data' / 'lab_beam_synthetic_128hz'
    model = _bending_hz(read_mapping(LAB), 2)
    found = bag_frequencies(sample, model)
    matched, peaks = found.matched, found.peaks
    assert matched[0] == pytest.approx(model[0], rel=0.06)     # 4.4 Hz loaded vs 4.58 Hz empty
    assert matched[1] == pytest.approx(model[1], rel=0.06)
    assert peaks == sorted(peaks)


@pytest.mark.slow
def test_cli_writes_a_scenario_with_only_the_fitted_fields(tmp_path, capsys):
    from vbi_twin.cli import main
    out = tmp_path / 'lab_fitted.yaml'
    assert main(['calibrate', str(LAB), '--frequencies', '4.58,13.99,31.86', '--params', 'k_rot',
                 '--out', str(out), '--json']) == 0
    data = json.loads(capsys.readouterr().out)
    fitted = data['fitted']['k_rot']
    new, old = read_mapping(out), read_mapping(LAB)
    assert [s['k_rot'] for s in new['bridge']['supports']] == [fitted, fitted]
    assert new['name'] == old['name'] + '_calibrated'
    new['bridge']['supports'] = old['bridge']['supports']
    new['name'] = old['name']
    assert new == old                                          # nothing else changed
    header = out.read_text().splitlines()[:4]
    assert all(line.startswith('#') for line in header)
    assert f'k_rot = {fitted:.6g} N·m/rad (was 1656)' in header[1]
    assert '4.580 / 13.990 / 31.860 Hz' in header[2]
    assert data['bending_modes'] == [1, 2, 3]                  # 1-based, like every other output
    assert min(data['matched_modes_after']) >= 1
    spec = load_scenario(out)                                  # and it is a valid scenario
    assert spec.bridge.supports[0].k_rot == pytest.approx(fitted)
    assert main(['calibrate', str(LAB), '--frequencies', '4.58,x']) == 2
    assert main(['calibrate', str(LAB), '--frequencies', '4.58', '--params', 'k_rot,foo']) == 2
    assert 'params' in capsys.readouterr().err


@pytest.mark.slow
def test_targets_for_chosen_bending_modes(lab):
    """Frequencies of bending modes 1 and 3 only (mode 2 unseen, e.g. a midspan-only IMU)."""
    f = _bending_hz(apply_params(lab, {'k_rot': 450.0}))
    result = calibrate(lab, BASE, [f[0], f[2]], ['k_rot'], mode_numbers=[0, 2])
    assert result.fitted['k_rot'] == pytest.approx(450.0, rel=1e-5)
    assert result.bending_modes == [0, 2]
    with pytest.raises(CalibrationError, match='modes'):
        calibrate(lab, BASE, [f[0], f[2]], ['k_rot'], mode_numbers=[2, 0])


@pytest.mark.slow
def test_recovers_k_rot_from_the_free_vibration_in_a_synthetic_bag(tmp_path, capsys):
    """A bag of the lab beam with k_rot = 700 N·m/rad and 10 s of free vibration after the crossing:
    calibrating the shipped scenario (k_rot = 1656) to the bag's PSD peaks after the vehicle has left
    recovers 700 N·m/rad. Without a flag, calibrate sees the free vibration in vehicle/position and uses
    it on its own (saying so); --whole-record (vehicle on the deck, mass added) gives a lower value."""
    from vbi_twin.cli import main
    bag = tmp_path / 'bag'
    truth = ['--set', 'bridge.supports.0.k_rot=700', '--set', 'bridge.supports.1.k_rot=700',
             '--set', 'road={type: smooth}']          # explicit road: independent of the shipped one
    assert main(['bag', 'synth', str(LAB), *truth, '--out', str(bag), '--noise', '0.001', '--seed', '3',
                 '--tail', '10']) == 0
    capsys.readouterr()
    assert main(['calibrate', str(LAB), '--bag', str(bag), '--free-vibration', '--json']) == 0
    free = json.loads(capsys.readouterr().out)
    assert free['fitted']['k_rot'] == pytest.approx(700.0, rel=0.02)
    assert main(['calibrate', str(LAB), '--bag', str(bag), '--json']) == 0
    captured = capsys.readouterr()
    auto = json.loads(captured.out)
    assert 'using the free vibration only' in captured.err
    assert 'loaded by the vehicle' not in captured.err
    assert auto['fitted'] == free['fitted'] and auto['source'].endswith('(free vibration)')
    assert main(['calibrate', str(LAB), '--bag', str(bag), '--whole-record', '--json']) == 0
    loaded = json.loads(capsys.readouterr().out)
    assert loaded['fitted']['k_rot'] < free['fitted']['k_rot']


@pytest.mark.slow
def test_crossing_bag_without_free_vibration_warns_about_the_loaded_bridge(tmp_path, capsys):
    """A bag that ends as the vehicle leaves the deck (no --tail): calibrate uses the whole record and
    warns that its PSD holds the loaded bridge's frequencies; without vehicle/position it warns that it
    cannot tell."""
    from vbi_twin.cli import main
    bag = tmp_path / 'bag'
    assert main(['bag', 'synth', str(LAB), '--out', str(bag), '--noise', '0.001', '--seed', '3']) == 0
    capsys.readouterr()
    assert main(['calibrate', str(LAB), '--bag', str(bag), '--json']) == 0
    captured = capsys.readouterr()
    assert 'the PSD holds the frequencies of the bridge loaded by the vehicle' in captured.err
    assert 'using the free vibration' not in captured.err
    assert json.loads(captured.out)['source'].endswith('(whole record, vehicle on the deck)')
    assert main(['calibrate', str(LAB), '--bag', str(bag), '--free-vibration']) == 2   # asked, not there
    assert 'never reaches' in capsys.readouterr().err
    no_position = tmp_path / 'no_position'
    assert main(['bag', 'synth', str(LAB), '--out', str(no_position), '--no-vehicle']) == 0
    capsys.readouterr()
    assert main(['calibrate', str(LAB), '--bag', str(no_position), '--json']) == 0
    assert 'no vehicle/position topic' in capsys.readouterr().err
