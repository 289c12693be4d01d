"""Coupling kernel: invariances (linearity, symmetry, batching, step-wise API) and rigid-ground physics."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from vbi_twin.errors import FieldError
from vbi_twin.model import vehicles as vm
from vbi_twin.model.beam import Section, build_beam
from vbi_twin.model.coupling import BridgeStepper, Traffic, VehicleStepper, simulate, simulate_batch
from vbi_twin.model.kinematics import VehiclePath, crossing_duration, entering_path
from vbi_twin.model.modes import Damping, modal_analysis
from vbi_twin.model.roughness import iso8608_profile, profile_from_samples

L = 20.0


@pytest.fixture(scope="module")
def basis():
    sec = Section.from_poisson(3.5e10, 0.2, 2.0, 0.8, 1.2, 2500.0, 6.0)
    beam = build_beam([L], 24, sec, ["pinned", "pinned"])
    return modal_analysis(beam, 12, Damping.rayleigh(0.02, 0.02))


def test_superposition_of_two_moving_forces(basis):
    dt = 2e-3
    pa, pb = VehiclePath(-1.0, 15.0), VehiclePath(-6.0, 22.0, y=1.5)
    fa, fb = vm.moving_forces([1e5], name="a"), vm.moving_forces([7e4], name="b")
    both = simulate(basis, Traffic((fa, fb), (pa, pb)), dt, 1.5)
    ra = simulate(basis, Traffic((fa,), (pa,)), dt, 1.5)
    rb = simulate(basis, Traffic((fb,), (pb,)), dt, 1.5)
    assert np.allclose(both.xi, ra.xi + rb.xi, rtol=0, atol=1e-12 * np.abs(both.xi).max())


def test_eccentric_loads_mirror(basis):
    dt = 2e-3
    f = vm.moving_forces([1e5])
    left = simulate(basis, Traffic((f,), (VehiclePath(0.0, 20.0, y=1.2),)), dt, 1.0)
    right = simulate(basis, Traffic((f,), (VehiclePath(0.0, 20.0, y=-1.2),)), dt, 1.0)
    centre = simulate(basis, Traffic((f,), (VehiclePath(0.0, 20.0, y=0.0),)), dt, 1.0)
    torsion = np.array([k == "torsion" for k in basis.kind])
    assert torsion.any()
    assert np.allclose(left.xi[:, ~torsion], right.xi[:, ~torsion], atol=1e-14)
    assert np.allclose(left.xi[:, torsion], -right.xi[:, torsion], atol=1e-14)
    assert np.abs(left.xi[:, torsion]).max() > 0.01 * np.abs(left.xi).max()
    assert np.abs(centre.xi[:, torsion]).max() < 1e-12 * np.abs(centre.xi).max()
    # the deck edge under the load deflects more than the far edge
    assert np.abs(left.displacement(L / 2, 3.0)).max() > np.abs(left.displacement(L / 2, -3.0)).max()


def test_batch_equals_individual_runs(basis):
    veh = vm.half_car_massless(2e4, 5e4, 4e5, 4e5, 2.0, 2.0, 1e4, 1e4)
    road = iso8608_profile("C", -10, 40, seed=4)
    speeds = [10.0, 17.0, 25.0]
    trs = [Traffic((veh,), (entering_path(veh.contact_x, v),), road) for v in speeds]
    durs = [crossing_duration(tr.paths[0], veh.contact_x, L) for tr in trs]
    batch = simulate_batch(basis, trs, 1e-3, durs)
    for tr, d, b in zip(trs, durs, batch, strict=True):
        one = simulate(basis, tr, 1e-3, d)
        assert np.array_equal(one.xi, b.xi) and np.array_equal(one.vehicle_d, b.vehicle_d)


def test_stepwise_api_reproduces_simulate(basis):
    """The BridgeStepper/VehicleStepper exchange (what the ROS nodes do) equals the fused kernel."""
    veh = vm.full_car_7dof(1200.0, 1800.0, 500.0, 35.0, 3e4, 2e3, 2e5, 100.0, 1.1, 1.4, 0.8)
    road = iso8608_profile("B", -10, 40, seed=1, tracks_y=(-0.8, 0.8))
    path = entering_path(veh.contact_x, 18.0, accel=-1.0, y=0.5)
    tr = Traffic((veh,), (path,), road)
    dt = 2e-3
    ref = simulate(basis, tr, dt, 1.2)
    t = ref.t
    x, y, s, r, rd = tr.road_inputs(t)
    bridge, vehicle = BridgeStepper(basis, dt), VehicleStepper(veh, dt)
    Q = vehicle.initialize(r[0], rd[0])
    bridge.initialize(x[0], y, Q)
    xi = [bridge.xi.copy()]
    for k in range(1, t.size):
        pred = bridge.predict(x[k], y, s[k])
        Q = vehicle.solve(pred, r[k], rd[k])
        bridge.commit(Q)
        xi.append(bridge.xi.copy())
    assert np.allclose(np.array(xi), ref.xi, rtol=0, atol=1e-13 * np.abs(ref.xi).max())
    assert np.allclose(vehicle.y[:7], ref.vehicle_d[-1], atol=1e-12 * np.abs(ref.vehicle_d).max())


def test_fixed_point_iteration_agrees_with_newton(basis):
    veh = vm.half_car_massless(2e4, 5e4, 4e5, 4e5, 2.0, 2.0, 1e4, 1e4)
    path = entering_path(veh.contact_x, 20.0)
    tr = Traffic((veh,), (path,), iso8608_profile("C", -10, 40, seed=2))
    dur = crossing_duration(path, veh.contact_x, L)
    newton = simulate(basis, tr, 1e-3, dur)
    fixed = simulate(basis, tr, 1e-3, dur, method="fixed_point", tol=1e-12, max_iter=200, relax=0.5)
    assert newton.iteration_stats()["max"] == 1 and newton.converged
    assert fixed.converged and fixed.iteration_stats()["mean"] > 2
    assert np.allclose(fixed.xi, newton.xi, rtol=0, atol=1e-9 * np.abs(newton.xi).max())


def test_non_convergence_is_reported(basis):
    veh = vm.sprung_mass(2e3, 1e6)
    tr = Traffic((veh,), (entering_path(veh.contact_x, 20.0),))
    res = simulate(basis, tr, 1e-3, 0.5, method="fixed_point", max_iter=2, relax=0.05)
    assert not res.converged and res.iteration_stats()["not_converged_steps"] > 0


def test_divergence_raises_with_the_step(basis):
    veh = vm.sprung_mass(1.0, 1e7)  # k Δt²/(6m) > 1: the unrelaxed partitioned iteration diverges
    tr = Traffic((veh,), (entering_path(veh.contact_x, 20.0),))
    with pytest.raises(FloatingPointError, match="at step"):
        simulate(basis, tr, 1e-3, 0.5, method="fixed_point", max_iter=5, relax=1.0)


@pytest.mark.slow
def test_rigid_ground_base_excitation_matches_ode(basis):
    """Off the deck a sprung mass rides rigid ground: m z'' = k(r − z) + c(r' − z'), r' = v dr/dx."""
    m, k, c, v = 500.0, 2e5, 3e3, 12.0
    xs = np.linspace(-400, -1, 4000)
    road = profile_from_samples(xs, 0.01 * np.sin(2 * np.pi * xs / 7.0), interpolation="cubic")  # smooth
    veh = vm.sprung_mass(m, k, c)
    res = simulate(basis, Traffic((veh,), (VehiclePath(-390.0, v),), road), 1e-3, 5.0)
    assert not res.on_deck.any() and np.all(res.xi == 0)

    def rhs(t, s):
        x = -390.0 + v * t
        r, rd = 0.01 * np.sin(2 * np.pi * x / 7), 0.01 * 2 * np.pi / 7 * np.cos(2 * np.pi * x / 7) * v
        return [s[1], (k * (r - s[0]) + c * (rd - s[1])) / m]

    # starts in quasi-static equilibrium on the road: z = r(x0), z' = r'(x0)
    x0 = -390.0
    z0 = [0.01 * np.sin(2 * np.pi * x0 / 7), 0.01 * 2 * np.pi / 7 * np.cos(2 * np.pi * x0 / 7) * v]
    sol = solve_ivp(rhs, (0, res.t[-1]), z0, rtol=1e-10, atol=1e-13, t_eval=res.t)
    assert np.max(np.abs(res.vehicle_d[:, 0] - sol.y[0])) < 2e-3 * np.max(np.abs(sol.y[0]))


def test_constant_acceleration_kinematics():
    p = VehiclePath(x0=-1.0, speed=2.0, accel=0.5)
    assert p.position(np.array([2.0]))[0] == pytest.approx(-1 + 4 + 1)
    assert p.time_at(4.0) == pytest.approx(2.0)
    assert crossing_duration(p, np.array([0.0]), 10.0) == pytest.approx((-2 + np.sqrt(4 + 11)) / 0.5)
    stopping = VehiclePath(x0=0.0, speed=2.0, accel=-1.0)
    assert stopping.position(np.array([10.0]))[0] == pytest.approx(2.0)
    with pytest.raises(FieldError, match="stops on the deck"):
        crossing_duration(stopping, np.array([0.0]), 10.0)


def test_vehicle_starts_in_equilibrium_on_a_rough_road(basis):
    """docs/paper.md: the springs start at their static compression — relative to the road under the wheels."""
    veh = vm.lab_vehicle()
    road = iso8608_profile("C", -5, 30, seed=11, tracks_y=(-0.04, 0.04))
    path = entering_path(veh.contact_x, 5.0)
    res = simulate(basis, Traffic((veh,), (path,), road), 1e-3, 0.2)
    F0 = res.contact_force[0] - veh.static_load
    r0 = road.elevation(res.contact_x[0], res.contact_y)
    assert np.abs(r0).max() > 1e-4                      # the road really is off zero under the wheels
    assert np.allclose(veh.L.T @ F0, 0.0, atol=1e-12 * veh.weight)  # no net force or moment on the body
    single = vm.sprung_mass(100.0, 1e5, 500.0)
    res1 = simulate(basis, Traffic((single,), (entering_path(single.contact_x, 5.0),), road), 1e-3, 0.2)
    assert res1.contact_force[0, 0] == pytest.approx(single.static_load[0], rel=1e-12)
    assert res1.vehicle_d[0, 0] == pytest.approx(road.elevation(res1.contact_x[0], res1.contact_y)[0], rel=1e-12)
