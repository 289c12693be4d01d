"""The live onset trigger (vbi_twin.signals.onset) and the entry refinement, without ROS.

The stream is what a field driver sends: a 25 m beam crossed by trucks heavier and lighter than the
scenario's (mass × 0.8–1.3) at 22–28 m/s (the scenario's 25), on top of ambient deck vibration and sensor
noise, stamped with 1 ms jitter and 2 % of the samples dropped, at 100 and 200 Hz. The trigger and the
refinement see only the stamps and the nominal scenario's crossing (no inverse crime).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from vbi_twin.analysis.synth import VehicleEvent, ambient_record, vehicle_record
from vbi_twin.errors import FieldError
from vbi_twin.ros.live_compare import SampleBuffer, refine_entry
from vbi_twin.scenario import build, load_scenario, run
from vbi_twin.signals.onset import OnsetDetector, OnsetTuning, aic_pick

SS25 = 'config/ss25_sprung_mass.yaml'
T0 = 1.8e9                       # ROS time of the stream's start, s (float stamps as the node has them)


@pytest.fixture(scope='module')
def ss25():
    from pathlib import Path

    built = build(load_scenario(str(Path(__file__).resolve().parents[1] / SS25)))
    names = sorted(built.sensors)
    xy = np.array([built.sensors[n] for n in names])
    template = run(built).result.acceleration(xy[:, 0], xy[:, 1]).T
    return built, names, template


def _field_stream(built, names, rate_hz, n_events, spacing_s, seed):
    """(stamps s, {sensor: values m/s²}, entries s): trucks of other masses and speeds, ambient, noise,
    1 ms stamp jitter, 2 % drops."""
    rng = np.random.default_rng(seed)
    entries = 8.0 + spacing_s * np.arange(n_events) + rng.uniform(0.0, 1.0, n_events)
    events = [VehicleEvent(float(t), float(rng.uniform(22, 28)), float(rng.uniform(0.8, 1.3))) for t in entries]
    duration = float(entries[-1] + spacing_s)
    acc = vehicle_record(built, events, duration)
    n = int(duration * rate_hz)
    ambient = ambient_record(built, n, rate_hz, 0.004, rng)
    t = np.arange(n) / rate_hz + rng.normal(0.0, 1e-3, n)
    keep = (rng.random(n) > 0.02) & (np.r_[1.0, np.diff(t)] > 0)
    t = t[keep]
    grid = np.arange(acc.shape[0]) * built.dt
    values = {s: np.interp(t, grid, acc[:, j]) + ambient[keep, j] + 3e-3 * rng.standard_normal(t.size)
              for j, s in enumerate(names)}
    return T0 + t, values, T0 + entries


@pytest.mark.parametrize('rate_hz', [100.0, 200.0])
def test_onset_fires_within_a_second_and_the_refined_entry_is_within_50_ms_without_drift(ss25, rate_hz):
    built, names, template = ss25
    stamps, values, entries = _field_stream(built, names, rate_hz, 12, 6.0, seed=int(rate_hz))
    detector = OnsetDetector()
    buffers = {s: SampleBuffer(600.0) for s in names}
    onsets = []
    for i, t in enumerate(stamps):
        for s in names:
            buffers[s].add(t, values[s][i])
        onsets += detector.push(t, values['midspan'][i])
    assert len(onsets) == len(entries), detector.state()
    errors = []
    for onset, entry in zip(onsets, entries, strict=True):
        assert 0.0 < onset.t_trigger_s - entry <= 1.0            # fired at the arrival, not after the ringing
        assert abs(onset.t_pick_s - entry) < 0.2
        first = refine_entry(list(buffers.values()), template, built.dt, onset.t_pick_s, 500.0, after_s=1.0)
        final = refine_entry(list(buffers.values()), template, built.dt, first, 500.0, search=(-0.1, 0.1))
        assert abs(first - entry) < 0.05 and abs(final - entry) < 0.05
        errors.append(final - entry)
    slope = np.polyfit(np.arange(len(errors)), errors, 1)[0]
    assert abs(slope) < 1e-3                                      # s per event: no drift with the index
    assert detector.rejected_stamps == 0 and detector.gaps == 0


def test_ambient_alone_gives_no_trigger_and_the_threshold_follows_the_floors_tail(ss25):
    built, names, _ = ss25
    rate = 100.0
    n = int(600 * rate)
    rng = np.random.default_rng(11)
    ambient = ambient_record(built, n, rate, 0.01, rng)[:, names.index('midspan')] + 3e-3 * rng.standard_normal(n)
    detector = OnsetDetector()
    stamps = T0 + np.arange(n) / rate + rng.normal(0.0, 1e-3, n)
    fired = [o for t, a in zip(stamps, ambient, strict=True) for o in detector.push(t, a)]
    assert fired == []
    # 0.1 false alarms per hour over 0.2 s frames of an exponential (narrow-band) STA: ln(180 000)
    assert detector.shape <= 1.0
    assert detector.threshold == pytest.approx(math.log(3600 / (0.1 * 0.2)), rel=1e-6)


def test_stamps_not_after_the_previous_are_rejected_and_a_long_gap_restarts_the_grid():
    detector = OnsetDetector()
    assert detector.push(T0, 0.0) == []
    detector.push(T0 + 0.01, 0.0)
    detector.push(T0 + 0.01, 0.0)             # duplicate
    detector.push(T0 + 0.005, 0.0)            # back in time
    detector.push(T0 + 0.02, math.nan)        # not finite
    assert detector.rejected_stamps == 3 and detector.samples == 2
    detector.push(T0 + 5.0, 0.0)              # 5 s gap > max_gap_s
    assert detector.gaps == 1


def test_aic_picks_a_variance_step_at_its_sample():
    rng = np.random.default_rng(5)
    x = np.r_[0.01 * rng.standard_normal(300), rng.standard_normal(200)]
    assert abs(aic_pick(x) - 300) <= 2


def test_bad_tuning_names_the_field():
    with pytest.raises(FieldError, match='onset.sta_s'):
        OnsetDetector(OnsetTuning(sta_s=-1.0))
    with pytest.raises(FieldError, match='onset.lta_s'):
        OnsetDetector(OnsetTuning(lta_s=1.0))


@pytest.mark.slow
def test_the_grid_keeps_the_stamps_time_over_a_long_stream():
    """Grid instants are t_start + k / grid_hz, not a running sum: after 2000 s of 100 Hz stamps at ROS time
    1.8e9 s the grid is still on the stamps (a running sum of 0.01 s is off by more than 1 ms by then)."""
    detector = OnsetDetector()
    rng = np.random.default_rng(2)
    n = 200_000
    stamps = T0 + np.arange(n) / 100.0
    for t, a in zip(stamps, 1e-3 * rng.standard_normal(n), strict=True):
        detector.push(t, a)
    next_grid = detector._t_start + detector._k * detector.dt
    assert next_grid - stamps[-1] == pytest.approx(0.01, abs=1e-6)
    total = T0
    for _ in range(n):
        total += 0.01
    assert abs(total - (T0 + n * 0.01)) > 1e-3
