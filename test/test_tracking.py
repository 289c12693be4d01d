"""Tracking: the novelty chart's statistics (closed forms, false-alarm rate), a generated day with a
temperature swing and a stiffness loss (no alarm before, an alarm after), and the archive on the Dask
backend against the serial run, resumed after a kill."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from vbi_twin.analysis.tracking import NoveltyModel, novelty_chart

HERE = Path(__file__).resolve().parent


def test_regression_recovers_a_line_and_the_threshold_is_the_f_quantile():
    t = np.array([0.0, 3.0, 5.0, 8.0, 12.0, 15.0])
    f = np.column_stack([4.0 - 0.003 * t, 16.0 - 0.012 * t])
    model = NoveltyModel.fit(t, f)
    np.testing.assert_allclose(model.slope, [-0.003, -0.012], rtol=1e-12)
    np.testing.assert_allclose(model.intercept, [4.0, 16.0], rtol=1e-12)
    # one feature: z is t(n-2), so z² is F(1, n-2): the Monte Carlo quantile against the closed form
    one = NoveltyModel.fit(t, f[:, :1] + np.array([[0.01, -0.01, 0.02, 0.0, -0.02, 0.005]]).T)
    for alpha in (0.05, 0.01):
        assert one.threshold(alpha) == pytest.approx(stats.f.ppf(1 - alpha, 1, 4), rel=0.03)


def test_false_alarm_rate_of_records_like_the_reference():
    """Gaussian residuals about a temperature line: a new record at any temperature (leverage included)
    alarms at the chosen rate."""
    rng = np.random.default_rng(3)
    t_ref = np.linspace(0.0, 12.0, 8)
    alarms, trials = 0, 4000
    model0 = NoveltyModel.fit(t_ref, np.column_stack([4 - 0.01 * t_ref + rng.normal(0, 0.01, 8)] * 2))
    threshold = model0.threshold(0.05)       # depends only on the degrees of freedom: the same for every trial
    for _ in range(trials):
        f_ref = np.column_stack([4 - 0.01 * t_ref, 16 - 0.04 * t_ref]) + rng.normal(0, [0.01, 0.03], (8, 2))
        model = NoveltyModel.fit(t_ref, f_ref)
        t_new = rng.uniform(0, 20)
        f_new = np.array([4 - 0.01 * t_new, 16 - 0.04 * t_new]) + rng.normal(0, [0.01, 0.03])
        alarms += float(np.mean(model.z(t_new, f_new) ** 2)) > threshold
    rate = alarms / trials
    assert abs(rate - 0.05) < 4 * np.sqrt(0.05 * 0.95 / trials)


def _rows(temps, scales):
    return [{'row_id': str(i), 'index': i, 'path': f'r{i}', 'time_ns': i * 3600 * 10**9, 'temperature_c': t,
             'f1_hz': 4.0 * np.sqrt(s), 'f1_std_hz': 0.01, 'zeta1': 0.02, 'zeta1_std': 0.002, 'mac1': 1.0,
             'stiffness_scale': s, 'stiffness_std': 0.002, 'ambient_s': 100.0, 'events': 1}
            for i, (t, s) in enumerate(zip(temps, scales, strict=True))]


def test_chart_errors_name_the_field():
    from vbi_twin.errors import FieldError
    rows = _rows(range(6), [1.0, 1.001, 0.999, 1.002, 0.998, 1.0])
    with pytest.raises(FieldError, match='reference'):
        novelty_chart(rows, 1, reference=3)
    with pytest.raises(FieldError, match='false_alarm'):
        novelty_chart(rows, 1, false_alarm=0.7)
    with pytest.raises(FieldError, match='chart'):
        novelty_chart(rows, 1, chart='modes')


@pytest.mark.slow
def test_a_day_with_a_temperature_swing_and_a_stiffness_loss(tmp_path, capsys):
    """12 records every 2 h (3 min each, one vehicle each): E follows the temperature (±3 %, f1 ±1.5 %), and
    3 % is lost from the ninth record on. With the default reference (the first 8 records): no alarm before
    the damage, an alarm at most two records after it; the stiffness of each record within 4 σ of its truth."""
    sys.path.insert(0, str(HERE))
    from daytools import SCENARIO, THREE_IMUS, stiffness_scale, synth_day

    from vbi_twin.cli import main
    synth_day(tmp_path, n_records=12, duration_s=180.0, damage_from=8, hours=2.0)
    assert main(['track', str(tmp_path), '--scenario', str(SCENARIO), '--set', THREE_IMUS, '--json',
                 '--plot', str(tmp_path / 'track.png')]) == 0
    data = json.loads(capsys.readouterr().out)
    records = data['records']
    assert len(records) == 12 and data['reference'] == 8
    assert [r['temperature_c'] for r in records][6] == pytest.approx(20.0)
    assert not any(r['alarm'] for r in records[:8])
    assert any(r['alarm'] for r in records[8:11])
    f1 = [r['frequencies_hz'][0] for r in records[:8]]
    assert (max(f1) - min(f1)) / np.mean(f1) > 0.02           # the temperature swing (±1.5 %) is there
    for k, r in enumerate(records):
        truth = stiffness_scale(k, 8, 2.0)
        assert abs(r['stiffness_scale'] - truth) < 4 * r['stiffness_std']
    assert (tmp_path / 'track.png').stat().st_size > 10_000


@pytest.mark.slow
def test_archive_on_dask_gives_the_serial_rows_and_resumes_after_a_kill(tmp_path):
    sys.path.insert(0, str(HERE))
    from daytools import SCENARIO, THREE_IMUS, synth_day

    from vbi_twin.analysis.tracking import TrackTask
    from vbi_twin.sweep.archive import run_archive
    from vbi_twin.sweep.backends import Backend
    from vbi_twin.sweep.store import read_table
    bags = synth_day(tmp_path / 'bags', n_records=6, duration_s=60.0, damage_from=None)
    tasks = [TrackTask(i, str(b), str(SCENARIO), (THREE_IMUS,)) for i, b in enumerate(bags)]
    from threadpoolctl import threadpool_limits
    with threadpool_limits(limits=1):          # one BLAS thread, as each worker runs (sweep.backends)
        serial = run_archive(tasks, Backend('serial', 1)).rows
    assert len(serial) == 6
    out = tmp_path / 'archive.csv'
    cmd = [sys.executable, '-m', 'vbi_twin.cli', 'track', str(tmp_path / 'bags'), '--scenario', str(SCENARIO),
           '--set', THREE_IMUS, '--workers', '2', '--out', str(out), '--reference', '4']
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
                            env={**os.environ, 'PYTHONPATH': str(HERE.parent)})
    parts = Path(str(out) + '.parts')
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and len(list(parts.glob('chunk-*.json'))) < 2:
            assert proc.poll() is None, 'the run ended before it could be killed'
            time.sleep(0.2)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    done = len(list(parts.glob('chunk-*.json')))
    assert 2 <= done < 6
    resumed = run_archive(tasks, Backend('dask', 2, 'local'), out)
    assert resumed.resumed == done and resumed.computed == 6 - done
    table = read_table(out, __import__('vbi_twin.analysis.tracking', fromlist=['columns']).columns(3))
    for a, b, c in zip(serial, resumed.rows, table, strict=True):
        assert a.keys() == b.keys() == c.keys()
        for key in a:
            if isinstance(a[key], float):
                np.testing.assert_allclose([b[key], c[key]], a[key], rtol=1e-9, equal_nan=True, err_msg=key)
            else:
                assert a[key] == b[key] == c[key], key


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_synthetic_records_carry_the_temperature(tmp_path, storage):
    """sensor_msgs/Temperature on bridge/temperature at 1 Hz, read back by track (a real rosbag2 bag; a bag
    without the topic gives NaN)."""
    import math

    from vbi_twin.analysis.synth import SynthOptions, synth_record
    from vbi_twin.analysis.tracking import read_temperature
    from vbi_twin.analysis.twin import load_built
    from vbi_twin.bags.cdr import decode_temperature
    from vbi_twin.bags.reader import bag_info, iter_raw
    built = load_built(HERE.parent / 'config' / 'ss25_sprung_mass.yaml')
    bag = tmp_path / 'warm'
    synth_record(built, [], bag, SynthOptions(rate_hz=50.0, ambient_rms=5e-3, temperature_c=-3.25, storage=storage,
                                              epoch_ns=7 * 10**9), 5.0)
    info = bag_info(bag)
    assert info.topics['/bridge/temperature'].msgtype == 'sensor_msgs/msg/Temperature'
    samples = [decode_temperature(m.data, m.topic) for m in iter_raw(bag, ['/bridge/temperature'])]
    assert [s for s, _ in samples] == [7 * 10**9 + k * 10**9 for k in range(6)]
    assert {c for _, c in samples} == {-3.25}
    assert read_temperature(bag, 'bridge/temperature') == -3.25
    plain = tmp_path / 'plain'
    synth_record(built, [], plain, SynthOptions(rate_hz=50.0, ambient_rms=5e-3, storage=storage), 5.0)
    assert math.isnan(read_temperature(plain, 'bridge/temperature'))
