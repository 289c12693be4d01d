"""Multi-axle trucks (closed forms, statics) and vehicles driving either way (mirror symmetry)."""

import copy

import numpy as np
import pytest

from vbi_twin.errors import FieldError
from vbi_twin.model import vehicles as vm
from vbi_twin.model.kinematics import VehiclePath, crossing_duration, entering_path
from vbi_twin.scenario import build, run
from vbi_twin.scenario.loader import scenario_from_mapping

G = 9.81


def test_two_axle_truck_is_the_half_car():
    """Two axles: the body's statics are determinate, so the truck is the half car with the same masses,
    springs and lever arms (same frequencies, same static loads)."""
    loads, spacing, mw = [62e3, 118e3], 5.2, [600.0, 1100.0]
    ks, kt = [4e5, 1.1e6], [1.8e6, 3.6e6]
    t = vm.truck(loads, [spacing], mw, ks, kt, pitch_inertia=9e4, gravity=G)
    body = sum(loads) / G - sum(mw)
    front_share = (loads[0] - G * mw[0]) / (sum(loads) - G * sum(mw))
    a_front, a_rear = spacing * (1 - front_share), spacing * front_share
    h = vm.half_car(body, 9e4, mw[::-1], ks[::-1], [0, 0], kt[::-1], [0, 0], a_rear, a_front, gravity=G)
    assert t.frequencies_hz() == pytest.approx(h.frequencies_hz(), rel=1e-12)
    assert t.static_load == pytest.approx(h.static_load[::-1], rel=1e-12)   # truck front first, half car rear first
    assert t.contact_x == pytest.approx(h.contact_x[::-1], rel=1e-12)


@pytest.mark.parametrize("n_axles", [2, 3, 5, 6])
def test_truck_static_loads_balance_the_body(n_axles):
    rng = np.random.default_rng(n_axles)
    loads = rng.uniform(40e3, 110e3, n_axles)
    spacing = rng.uniform(1.3, 5.0, n_axles - 1)
    mw = rng.uniform(500, 1200, n_axles)
    t = vm.truck(loads, spacing, mw, 8e5, 3e6, 2e4, 1e3, gravity=G)
    assert t.n_dof == n_axles + 2 and t.n_contacts == n_axles
    assert t.weight == pytest.approx(loads.sum(), rel=1e-12)
    assert t.M.trace() - t.M[1, 1] == pytest.approx(loads.sum() / G, rel=1e-12)   # gross mass
    sprung = loads - G * mw
    assert float(sprung @ t.contact_x) == pytest.approx(0.0, abs=1e-9 * loads.sum())   # moment about the CoM
    assert np.diff(t.contact_x) == pytest.approx(-spacing, rel=1e-12)


def test_truck_decoupled_limits():
    """Centre of stiffness at the centre of mass and near-rigid tyres: bounce and pitch decouple,
    ω_z² = Σks/m, ω_θ² = Σks·x²/J (to O(ks/kt)); very stiff suspensions: each axle hops at (ks+kt)/mw."""
    loads = [90e3, 90e3, 90e3]                   # equal loads and springs: CoM at the middle axle
    mw, ks, J = 800.0, 6e5, 1.2e5
    t = vm.truck(loads, [1.4, 1.4], mw, ks, 1e13, pitch_inertia=J, gravity=G)
    body = sum(loads) / G - 3 * mw
    fz, ft = np.sqrt(3 * ks / body), np.sqrt(ks * 2 * 1.4**2 / J)
    assert t.frequencies_hz()[:2] == pytest.approx(np.sort([fz, ft]) / (2 * np.pi), rel=1e-6)
    # soft body springs against the wheels: wheel hop at sqrt((ks + kt)/mw) for every axle
    kt = 3e6
    hop = vm.truck(loads, [1.4, 1.4], mw, 1e3, kt, pitch_inertia=J, gravity=G).frequencies_hz()[2:]
    assert hop == pytest.approx(np.full(3, np.sqrt((1e3 + kt) / mw) / (2 * np.pi)), rel=1e-6)


@pytest.mark.parametrize("bad,field", [
    (dict(axle_loads=[1e5]), "axle_loads"), (dict(axle_loads=[1e5] * 7, axle_spacing=[1.0] * 6), "axle_loads"),
    (dict(axle_spacing=[4.0, 1.3]), "axle_spacing"), (dict(wheel_masses=[500.0, 600.0, 700.0]), "wheel_masses"),
    (dict(wheel_masses=20000.0), "wheel_masses[0]"), (dict(k_tyre=[-1.0]), "k_tyre"),
])
def test_truck_bad_parameters_name_the_field(bad, field):
    args = dict(axle_loads=[6e4, 1e5], axle_spacing=[4.0], wheel_masses=700.0, k_suspension=5e5,
                k_tyre=2e6) | bad
    with pytest.raises(FieldError) as err:
        vm.truck(**args)
    assert err.value.field == field


def test_reverse_path_kinematics():
    cx = np.array([2.0, -3.0])
    p = entering_path(cx, 20.0, direction="reverse", deck_length=30.0, t_start=1.0)
    x, y = p.contact_positions(np.array([1.0, 2.0]), cx, np.array([0.5, -0.5]))
    assert x[0] == pytest.approx([30.0, 35.0]) and x[1] == pytest.approx([10.0, 15.0])
    assert y == pytest.approx([-0.5, 0.5])          # the vehicle's left is the deck's right
    assert p.velocity(np.array([2.0]))[0] == -20.0
    assert p.front_time_at(cx, 30.0) == pytest.approx(1.0)
    assert crossing_duration(p, cx, 30.0) == pytest.approx(1.0 + 35.0 / 20.0)
    with pytest.raises(FieldError, match="forward, reverse"):
        VehiclePath(0.0, 1.0, direction="backwards")


SCENARIO = {
    "bridge": {"type": "beam", "spans": [24.0], "elements_per_span": 16,
               "section": {"E": 3.5e10, "nu": 0.2, "A": 2.0, "I": 0.35, "J": 0.6, "rho": 2400, "width": 6.0},
               "supports": ["pinned", "roller"], "torsion": True},
    "modes": {"count": 8, "selection": "all", "damping": {"type": "rayleigh", "modes": [1, 2],
                                                            "ratios": [0.02, 0.02]}},
    "vehicles": [{"type": "full_car_7dof", "name": "car", "body_mass": 12000.0, "pitch_inertia": 3e4,
                  "roll_inertia": 8e3, "wheel_masses": [500.0, 550.0, 450.0, 600.0],
                  "k_suspension": [4e5, 5e5, 3e5, 6e5], "c_suspension": 1e4, "k_tyre": [2e6, 1.5e6, 2.5e6, 1.8e6],
                  "a_rear": 1.5, "a_front": 2.5, "half_track": 0.9, "speed": 18.0, "y": 1.2}],
    "simulation": {"dt": 1e-3},
    "sensors": [{"name": "a", "x": 6.0, "y": 2.0}, {"name": "b", "x": 18.0, "y": -2.0}],
}


def _reverse(data):
    out = copy.deepcopy(data)
    out["vehicles"][0].update(direction="reverse", y=-data["vehicles"][0]["y"])
    return out


def test_reverse_crossing_mirrors_the_forward_one():
    """A symmetric deck under a vehicle turned 180° about the vertical axis at midspan: the response at
    (x, y) of the forward crossing is the reverse crossing's at (L − x, −y), at every step (an asymmetric
    vehicle, eccentric, with torsion: a wrong contact x, y or road rate would break it)."""
    fwd = run(build(scenario_from_mapping(SCENARIO)))
    rev = run(build(scenario_from_mapping(_reverse(SCENARIO))))
    assert fwd.result.t.size == rev.result.t.size
    for x, y in ((6.0, 2.0), (12.0, 0.0), (20.0, -1.0)):
        wf = fwd.result.displacement([x], y)[:, 0]
        wr = rev.result.displacement([24.0 - x], -y)[:, 0]
        af = fwd.result.acceleration([x], y)[:, 0]
        ar = rev.result.acceleration([24.0 - x], -y)[:, 0]
        assert np.abs(wf).max() > 1e-4
        assert np.allclose(wr, wf, rtol=0, atol=1e-9 * np.abs(wf).max())
        assert np.allclose(ar, af, rtol=0, atol=1e-9 * np.abs(af).max())
    assert np.allclose(rev.result.contact_force, fwd.result.contact_force, rtol=1e-9)
    assert rev.result.contact_x == pytest.approx(24.0 - fwd.result.contact_x, abs=1e-9)
    # and not the same crossing: the forward vehicle loads x = 6 first
    peak = [int(np.argmax(np.abs(o.result.displacement([6.0], 0.0)))) for o in (fwd, rev)]
    assert peak[0] < peak[1]


def test_direction_and_entry_validation_name_the_field():
    bad = copy.deepcopy(SCENARIO)
    bad["vehicles"][0]["direction"] = "backward"
    with pytest.raises(FieldError) as err:
        scenario_from_mapping(bad)
    assert err.value.field == "vehicles[0].direction" and "forward, reverse" in str(err.value)
    bad = _reverse(SCENARIO)
    bad["vehicles"][0]["entry_x"] = 0.0
    with pytest.raises(FieldError) as err:
        scenario_from_mapping(bad)
    assert err.value.field == "vehicles[0].entry_x" and "reverse" in str(err.value)
    ok = _reverse(SCENARIO)
    ok["vehicles"][0]["entry_x"] = 30.0          # a reverse vehicle may start beyond the far end
    assert scenario_from_mapping(ok).vehicles[0].entry_x_on(24.0) == 30.0


def test_truck_scenario_builds_and_crosses():
    data = copy.deepcopy(SCENARIO)
    data["vehicles"] = [{"type": "truck", "name": "t5", "axle_loads": [60e3, 95e3, 95e3, 80e3, 80e3],
                         "axle_spacing": [3.6, 1.3, 5.5, 1.3], "wheel_masses": 700.0, "k_suspension": 1e6,
                         "c_suspension": 2e4, "k_tyre": 3.5e6, "speed": 22.0, "direction": "reverse"}]
    built = build(scenario_from_mapping(data))
    truck = built.traffic.vehicles[0]
    assert truck.weight == pytest.approx(410e3, rel=1e-12)
    out = run(built)
    # off the deck at both ends: the deck carries the axle loads in between, each in turn
    on = out.result.on_deck
    assert on[0].any() and not on[-1].any()
    assert out.result.contact_force[on].mean() == pytest.approx(82e3, rel=0.1)
    data["vehicles"][0]["axle_spacing"] = [3.6, 1.3]
    with pytest.raises(FieldError) as err:
        build(scenario_from_mapping(data))
    assert err.value.field == "vehicles[0].axle_spacing"


def _penalty_semitrailer(P, spacing, n1, kingpin_x, m1, mw, ks, kt, J1, J2, k_hinge):
    """The tractor and the trailer as two free bodies (z1, θ1, z2, θ2, wheels) joined by a stiff vertical
    spring at the kingpin, masses and centres of mass from the statics of the stated loads."""
    n = len(P)
    x = -np.concatenate([[0.0], np.cumsum(spacing)])
    S = np.asarray(P) - G * np.asarray(mw)
    K = S[:n1].sum() - G * m1
    m2 = (S[n1:].sum() + K) / G
    xh = -kingpin_x
    x1 = (S[:n1] @ x[:n1] - K * xh) / (G * m1)
    x2 = (S[n1:] @ x[n1:] + K * xh) / (G * m2)
    nd = n + 4
    Kmat = np.zeros((nd, nd))
    for j in range(n):
        b = np.zeros(nd)
        b[0:2] = (1.0, x[j] - x1) if j < n1 else (0.0, 0.0)
        b[2:4] = (1.0, x[j] - x2) if j >= n1 else (0.0, 0.0)
        b[4 + j] = -1.0
        Kmat += ks[j] * np.outer(b, b)
        Kmat[4 + j, 4 + j] += kt[j]
    h = np.array([1.0, xh - x1, -1.0, -(xh - x2)] + [0.0] * n)
    Kmat += k_hinge * np.outer(h, h)
    M = np.diag([m1, J1, m2, J2, *mw])
    d = np.linalg.solve(Kmat, -G * np.array([m1, 0.0, m2, 0.0, *mw]))
    loads = -np.asarray(kt) * d[4:]
    w2 = np.sort(np.linalg.eigvals(np.linalg.solve(M, Kmat)).real)
    return loads, np.sqrt(w2[:n + 3]) / (2 * np.pi)


def test_tractor_semitrailer_is_two_bodies_and_a_hinge():
    """Against an independent model (two free bodies and a stiff kingpin spring): same rigid-ground
    frequencies (to the penalty's O(1/k)), and for a 2 + 1 axle rig (statically determinate) the springs'
    own equilibrium carries exactly the stated axle loads."""
    P, spacing, mw = [6.2e4, 1.05e5, 8.8e4], [3.7, 7.9], [650.0, 1050.0, 800.0]
    ks, kt = [3.8e5, 9e5, 7e5], [1.8e6, 3.6e6, 3.2e6]
    v = vm.tractor_semitrailer(P, spacing, 2, 3.2, 6500.0, mw, ks, kt, tractor_pitch_inertia=2.2e4,
                               trailer_pitch_inertia=2.5e5, gravity=G)
    loads, freqs = _penalty_semitrailer(P, spacing, 2, 3.2, 6500.0, mw, ks, kt, 2.2e4, 2.5e5, 1e13)
    assert loads == pytest.approx(P, rel=1e-6)
    assert v.frequencies_hz() == pytest.approx(freqs, rel=1e-6)
    assert v.weight == pytest.approx(sum(P), rel=1e-12) and v.n_dof == 6
    # 2 + 3 axles (a tri-axle trailer, indeterminate): the frequencies are still the penalty model's
    P5, s5 = [6.5e4, 1.1e5, 7.5e4, 7.5e4, 7.5e4], [3.6, 6.3, 1.31, 1.31]
    mw5, ks5, kt5 = [650.0, 1050.0, 750, 750, 750], [3.8e5, 9e5, 6.5e5, 6.5e5, 6.5e5], [1.8e6, 3.6e6, 3e6, 3e6, 3e6]
    v5 = vm.tractor_semitrailer(P5, s5, 2, 3.3, 6000.0, mw5, ks5, kt5, tractor_pitch_inertia=2e4,
                                trailer_pitch_inertia=3e5, gravity=G)
    assert v5.frequencies_hz() == pytest.approx(_penalty_semitrailer(P5, s5, 2, 3.3, 6000.0, mw5, ks5, kt5, 2e4,
                                                                     3e5, 1e13)[1], rel=1e-6)
    assert v5.static_load == pytest.approx(P5, rel=1e-12)
    with pytest.raises(FieldError) as err:
        vm.tractor_semitrailer(P5, s5, 2, 3.3, 20000.0, mw5, ks5, kt5)
    assert err.value.field == "tractor_mass"


def test_twin_time_at_position_inverts_a_reverse_path():
    """The twin's time at a recorded position (how a bag is aligned by vehicle/position) for a vehicle
    driving −x: the path's own times back, and nan beyond its travel."""
    from vbi_twin.analysis.twin import signals_from_result
    built = build(scenario_from_mapping(_reverse(SCENARIO)))
    signals = signals_from_result(built, run(built).result)
    path = built.traffic.paths[0]
    t = np.array([0.05, 0.4, 1.1])
    assert signals.time_at_position(path.position(t)) == pytest.approx(t, abs=1e-9)
    far = np.array([signals.vehicle_x[0] + 1.0, signals.vehicle_x[-1] - 1.0])
    assert np.isnan(signals.time_at_position(far)).all()


def test_synth_record_reverse_event_mirrors_the_forward_one(tmp_path):
    """`bag synth --event T,V,S,reverse`: on a symmetric deck (smooth road, vehicle on the centreline) a
    3-axle truck driving −x gives at x the record the same truck driving +x gives at L − x (an entry at
    the wrong end, a contact order not mirrored or a wrong road rate sign would break it); its
    vehicle/position runs down from L + the front overhang, and the truth says reverse."""
    from vbi_twin.analysis.synth import SynthOptions, VehicleEvent, record_settings, synth_record
    from vbi_twin.bags import read_imu, read_positions
    data = copy.deepcopy(SCENARIO)
    data["bridge"]["torsion"] = False
    data["sensors"] = [{"name": "a", "x": 6.0}, {"name": "b", "x": 18.0}]
    data["simulation"] = {"dt": 2e-3}
    data["vehicles"] = [{"type": "truck", "name": "t3", "axle_loads": [60e3, 95e3, 95e3], "axle_spacing": [4.2, 1.3],
                         "wheel_masses": 700.0, "k_suspension": 1e6, "c_suspension": 2e4, "k_tyre": 3.5e6,
                         "speed": 20.0}]
    built = build(scenario_from_mapping(data))
    opts = SynthOptions(rate_hz=100.0)
    acc = {}
    for direction in ("forward", "reverse"):
        report = synth_record(built, [VehicleEvent(0.5, 20.0, 1.2, direction)], tmp_path / direction, opts, 3.5)
        assert report.events[0]["direction"] == direction
        assert record_settings(tmp_path / direction)["events"][0]["direction"] == direction
        acc[direction] = {s: read_imu(tmp_path / direction, f"/bridge/imu/{s}").linear_acceleration[:, 2] - G
                          for s in ("a", "b")}
    scale = np.abs(acc["forward"]["a"]).max()
    assert scale > 1e-3
    assert np.allclose(acc["reverse"]["b"], acc["forward"]["a"], rtol=0, atol=1e-9 * scale)
    assert np.allclose(acc["reverse"]["a"], acc["forward"]["b"], rtol=0, atol=1e-9 * scale)
    assert not np.allclose(acc["reverse"]["a"], acc["forward"]["a"], rtol=0, atol=0.05 * scale)
    pos = read_positions(tmp_path / "reverse")
    front = float(np.max(built.traffic.vehicles[0].contact_x))
    t = (pos.stamp_ns - pos.stamp_ns[0]) * 1e-9
    assert np.all(np.diff(pos.x) < 0)
    assert np.interp(0.5, t, pos.x) == pytest.approx(24.0 + front, abs=1e-9)
    with pytest.raises(FieldError) as err:
        VehicleEvent.parse("1,20,1,backwards", 20.0)
    assert err.value.field == "event[0].direction"


def test_bag_compare_aligns_a_reverse_crossing_by_its_position(tmp_path):
    """`bag compare` of a bag whose vehicle drives −x (vehicle/position decreasing) with its twin: aligned by
    the position topic (not a fallback) at the injected delay, and the record is the twin's."""
    from pathlib import Path

    from vbi_twin.analysis.compare import compare_bag
    from vbi_twin.analysis.synth import SynthOptions, synth_bag
    from vbi_twin.analysis.twin import twin_signals
    lab = Path(__file__).resolve().parent.parent / "config" / "lab_beam.yaml"
    twin = twin_signals(lab, overrides=["vehicles[0].direction=reverse"])
    assert twin.direction_sign == -1.0
    delay = 1.37                                       # s; not a whole number of 128 Hz samples
    synth_bag(twin, tmp_path / "bag", SynthOptions(rate_hz=128.0, noise_std=5e-4, seed=3, delay_s=delay))
    result = compare_bag(tmp_path / "bag", twin)
    assert result.alignment["method"] == "vehicle_position"
    assert result.alignment["lag_s"] == pytest.approx(delay, abs=1e-6)
    assert all(s.correlation > 0.99 for s in result.sensors.values())


@pytest.mark.parametrize("direction", ["forward", "reverse"])
def test_estimate_takes_entry_and_speed_from_a_position_topic_either_way(tmp_path, direction):
    """`bag estimate` without --speed/--entry-time reads the crossing off vehicle/position: for a vehicle
    driving −x as for +x, the front contact's entry (the twin's entry time + the synth delay) and the speed."""
    from pathlib import Path

    from vbi_twin.analysis.estimate import EstimateOptions, identify_crossing
    from vbi_twin.analysis.synth import SynthOptions, synth_bag
    from vbi_twin.analysis.twin import load_built, twin_signals
    from vbi_twin.bags import bag_info
    from vbi_twin.model.kinematics import entry_time
    lab = Path(__file__).resolve().parent.parent / "config" / "lab_beam.yaml"
    overrides = [f"vehicles[0].direction={direction}"]
    delay = 1.37
    synth_bag(twin_signals(lab, overrides=overrides), tmp_path / "bag", SynthOptions(rate_hz=128.0, delay_s=delay))
    built = load_built(lab, None, overrides)
    found = identify_crossing(tmp_path / "bag", built, bag_info(tmp_path / "bag").start_ns, EstimateOptions())
    assert found.source == "vehicle/position"
    want = delay + entry_time(built.traffic.paths[0], built.traffic.vehicles[0].contact_x, built.deck_length)
    assert found.t_enter_s == pytest.approx(want, abs=1e-6)
    assert found.speed_m_s == pytest.approx(0.5, rel=1e-9)


def test_off_deck_and_past_position_either_way():
    from vbi_twin.model.kinematics import off_deck_position, past_position
    cx = np.array([2.0, -3.0])
    fwd = entering_path(cx, 20.0, deck_length=30.0)
    rev = entering_path(cx, 20.0, direction="reverse", deck_length=30.0)
    assert off_deck_position(fwd, cx, 30.0) == 33.0 and off_deck_position(rev, cx, 30.0) == -3.0
    t = np.linspace(0.0, 3.0, 61)
    for path in (fwd, rev):       # the rear contact is off the deck from the first index past it on
        x = path.position(t)
        past = past_position(np.where(t == 0.5, np.nan, x), off_deck_position(path, cx, 30.0))
        rear = path.contact_positions(t, cx, np.zeros(2))[0][:, 1]
        assert np.array_equal(past, np.flatnonzero((rear >= 30.0) if path.sign > 0 else (rear <= 0.0)))


def test_calibrate_uses_the_free_vibration_after_a_reverse_vehicle(tmp_path, capsys):
    """`calibrate --bag` of a reverse crossing with 10 s of free vibration: it sees the vehicle leave the
    deck at x = 0 in vehicle/position (decreasing) and fits the free vibration only, recovering the bag's
    k_rot = 700 N·m/rad from the shipped 1656 (as for a forward crossing, test_calibrate)."""
    import json
    from pathlib import Path

    from vbi_twin.cli import main
    lab = Path(__file__).resolve().parent.parent / "config" / "lab_beam.yaml"
    reverse = ["--set", "vehicles[0].direction=reverse"]
    truth = ["--set", "bridge.supports.0.k_rot=700", "--set", "bridge.supports.1.k_rot=700",
             "--set", "road={type: smooth}", *reverse]
    bag = tmp_path / "bag"
    assert main(["bag", "synth", str(lab), *truth, "--out", str(bag), "--noise", "0.001", "--seed", "3",
                 "--tail", "10"]) == 0
    capsys.readouterr()
    assert main(["calibrate", str(lab), *reverse, "--bag", str(bag), "--json"]) == 0
    captured = capsys.readouterr()
    assert "using the free vibration only" in captured.err
    assert json.loads(captured.out)["fitted"]["k_rot"] == pytest.approx(700.0, rel=0.02)
