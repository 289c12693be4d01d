"""The coupled step's stability limit and the scenario checks built on it.

PIM integrates every bridge mode exactly at any step, but the contact forces vary linearly within a
step: the coupled vehicle–deck step is stable only with at least 2 steps per period of the fastest
vehicle mode. Scenarios above the limit are refused, coarse ones warned about.
"""

import numpy as np
import pytest

from vbi_twin.errors import FieldError
from vbi_twin.model.coupling import simulate
from vbi_twin.scenario import build, load_scenario

LAB = "config/lab_beam.yaml"


def _lab(dt):
    import os
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    return load_scenario(os.path.join(here, LAB), ["simulation.steps_per_period=null", f"simulation.dt={dt}"])


def test_coupled_step_is_stable_above_two_steps_per_vehicle_period_and_not_below():
    ref = build(_lab(6e-4))
    f_vehicle = ref.traffic.vehicles[0].frequencies_hz().max()
    peaks = {}
    for steps_per_period in (1.5, 2.5):
        dt = 1.0 / (steps_per_period * f_vehicle)
        res = simulate(ref.bridge, ref.traffic, dt, ref.duration)
        peaks[steps_per_period] = np.abs(res.contact_force).max()
    assert peaks[2.5] < 10 * ref.traffic.vehicles[0].weight          # bounded
    assert peaks[1.5] > 1e6 * ref.traffic.vehicles[0].weight         # grows without bound


@pytest.mark.slow
def test_scenario_refuses_an_unstable_step():
    f_vehicle = build(_lab(6e-4)).traffic.vehicles[0].frequencies_hz().max()
    with pytest.raises(FieldError) as info:
        build(_lab(1.0 / (1.5 * f_vehicle)))
    assert info.value.field == "simulation.dt" and "stable" in info.value.message


@pytest.mark.slow
def test_scenario_warns_about_a_coarse_step():
    f_vehicle = build(_lab(6e-4)).traffic.vehicles[0].frequencies_hz().max()
    with pytest.warns(RuntimeWarning, match="steps per period"):
        build(_lab(1.0 / (4 * f_vehicle)))
