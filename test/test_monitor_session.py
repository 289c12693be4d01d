"""The monitor's crossing session (``vbi_twin.ros.monitor_session.CrossingHistory``), without rclpy or DDS.

Fed the engine's own crossing (``vbi-twin simulate``'s histories) in state batches of uneven length, as the
bridge sends them, it must give ``simulate``'s DAF exactly (the same definition over the same numbers), a
running DAF that ends at the step-resolved value, and know which steps arrived and when the loads stopped.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vbi_twin.ros.monitor_session import CrossingHistory
from vbi_twin.scenario import build, load_scenario, run, static_flexibility

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope='module')
def crossing():
    built = build(load_scenario(str(ROOT / 'config' / 'ss25_sprung_mass.yaml')))
    outcome = run(built)
    points = np.array([built.daf_point, *built.sensors.values()], float)
    return built, outcome, points


def _feed(built, result, points, loads_until: int | None = None) -> CrossingHistory:
    flex = static_flexibility(built.beam, built.all_modes, points)
    history = CrossingHistory(built, points, flex, result.contact_x.shape[1])
    rng = np.random.default_rng(3)
    k, n = 0, built.n_steps + 1
    while k < n:
        m = min(int(rng.integers(1, 150)), n - k)
        steps = np.arange(k, k + m)
        loaded = steps <= (loads_until if loads_until is not None else n)
        history.store(steps, result.xi[steps], result.xi_dot[steps], result.xi_ddot[steps], result.contact_x[steps],
                      result.contact_force[steps], loaded)
        k += m
    return history


def test_batches_of_the_engines_crossing_give_simulates_daf(crossing):
    built, outcome, points = crossing
    history = _feed(built, outcome.result, points)
    _, _, dafs = history.final_daf()
    assert dafs[0] == pytest.approx(outcome.daf, rel=1e-12)
    assert history.missing_steps == 0 and not history.vehicle_lost and history.steps_received == built.n_steps + 1
    # the running DAF (Hermite-refined step peaks over the received quasi-static peak) ends near the final one
    assert history.running_daf[0] == pytest.approx(dafs[0], rel=5e-3)
    arrays = history.history_arrays(['reference', *built.sensors])
    assert arrays['point_displacement'].shape == (built.n_steps + 1, len(points))
    assert arrays['have_modal'].all()


def test_loads_that_stop_mark_the_vehicle_lost_at_the_last_loaded_step(crossing):
    built, outcome, points = crossing
    history = _feed(built, outcome.result, points, loads_until=built.n_steps // 2)
    assert history.vehicle_lost and history.last_loads_step == built.n_steps // 2
    assert history.missing_steps == 0
