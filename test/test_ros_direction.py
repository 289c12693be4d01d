"""The ROS 2 twin over real DDS with vehicles driving −x and with a multi-axle truck: the co-simulation
over topics is the in-process crossing (`vbi-twin simulate`), and `vehicle/position` runs down the deck.

Acceptance as in test_ros_cosim: peak within 0.5 % and relative RMS ≤ 1e-3, and with the block exchange
the same computation, so the modal history and the wheel loads to 1e-12 of their largest value. Each test
file isolates itself on a ROS_DOMAIN_ID derived from the pid.
"""

from __future__ import annotations

import copy
import os
from pathlib import Path

import numpy as np
import pytest
import yaml

pytest.importorskip('rclpy')

from vbi_twin.ros.node_support import domain_id_from_pid  # noqa: E402

os.environ['ROS_DOMAIN_ID'] = str(domain_id_from_pid())

from geometry_msgs.msg import PointStamped  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rostools import modal_state_probe, ros_nodes  # noqa: E402

from vbi_twin.ros import topics  # noqa: E402
from vbi_twin.ros.bridge_node import BridgeNode  # noqa: E402
from vbi_twin.ros.conversions import ns_from_time  # noqa: E402
from vbi_twin.ros.launcher import TwinOptions, run_twin  # noqa: E402
from vbi_twin.ros.monitor_node import MonitorNode  # noqa: E402
from vbi_twin.ros.vehicle_node import VehicleNode  # noqa: E402
from vbi_twin.scenario import build, load_scenario, run  # noqa: E402

pytestmark = [pytest.mark.ros]

DECK = {
    "bridge": {"type": "beam", "spans": [24.0], "elements_per_span": 16,
               "section": {"E": 3.5e10, "nu": 0.2, "A": 2.0, "I": 0.35, "J": 0.6, "rho": 2400, "width": 6.0},
               "supports": ["pinned", "roller"], "torsion": True},
    "modes": {"count": 8, "selection": "all",
              "damping": {"type": "rayleigh", "modes": [1, 2], "ratios": [0.02, 0.02]}},
    "road": {"type": "iso8608", "class": "B", "seed": 3},     # the road rate slope·dx/dt changes sign too
    "simulation": {"dt": 1e-3},
    "sensors": [{"name": "a", "x": 6.0, "y": 2.0}, {"name": "b", "x": 18.0, "y": -2.0}],
    "daf": {"x": 12.0},
}
# asymmetric, eccentric: a wrong contact x, y (the vehicle's left is the deck's right) would show
CAR = {"type": "full_car_7dof", "name": "car", "body_mass": 12000.0, "pitch_inertia": 3e4, "roll_inertia": 8e3,
       "wheel_masses": [500.0, 550.0, 450.0, 600.0], "k_suspension": [4e5, 5e5, 3e5, 6e5], "c_suspension": 1e4,
       "k_tyre": [2e6, 1.5e6, 2.5e6, 1.8e6], "a_rear": 1.5, "a_front": 2.5, "half_track": 0.9, "speed": 18.0,
       "y": -1.2, "direction": "reverse"}
TRUCK = {"type": "truck", "name": "t5", "axle_loads": [60e3, 95e3, 95e3, 80e3, 80e3],
         "axle_spacing": [3.6, 1.3, 5.5, 1.3], "wheel_masses": 700.0, "k_suspension": 1e6, "c_suspension": 2e4,
         "k_tyre": 3.5e6, "speed": 22.0, "y": 1.0}


def _scenario(tmp_path: Path, name: str, vehicles: list[dict]) -> str:
    data = copy.deepcopy(DECK) | {"name": name, "vehicles": vehicles}
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data))
    return str(path)


def _same_crossing(h, ref) -> None:
    """The twin's history is the in-process crossing: the DAF point's acceptance and the modal history and
    wheel loads to round-off."""
    w = h['point_displacement'][:, list(h['point_names']).index('reference')]
    w_ref = ref.dynamic_history
    assert w.shape == w_ref.shape
    peak = abs(np.max(np.abs(w)) - np.max(np.abs(w_ref))) / np.max(np.abs(w_ref))
    rms = np.sqrt(np.mean((w - w_ref) ** 2)) / np.sqrt(np.mean(w_ref**2))
    assert peak <= 5e-3 and rms <= 1e-3
    assert np.max(np.abs(h['xi'] - ref.result.xi)) <= 1e-12 * np.max(np.abs(ref.result.xi))
    assert np.max(np.abs(h['contact_force'] - ref.result.contact_force)) <= 1e-12 * np.max(ref.result.contact_force)


@pytest.mark.timeout(150)
def test_reverse_car_and_forward_truck_meeting_over_dds_match_the_in_process_run(tmp_path):
    """A reverse full car (eccentric, with roll) meeting a forward 5-axle truck on a class-B road, one
    process and the default block exchange: the history of `simulate` to round-off."""
    path = _scenario(tmp_path, 'meeting', [CAR, TRUCK])
    built = build(load_scenario(path))
    assert [p.direction for p in built.traffic.paths] == ['reverse', 'forward']
    ref = run(built)
    outcome = run_twin(TwinOptions(scenario=path, out_dir=str(tmp_path / 'out')))
    assert outcome.exit_code == 0, outcome.message
    s = outcome.summary
    assert s['complete'] and s['missing_steps'] == 0 and s['steps_received'] == built.n_steps + 1
    assert s['daf'] == pytest.approx(ref.daf, rel=5e-3)
    _same_crossing(np.load(Path(outcome.out_dir) / 'history.npz'), ref)


class _PositionProbe(Node):
    """Keeps (step, x, y) of every ``vehicle/position`` message."""

    def __init__(self, context, dt: float) -> None:
        super().__init__('position_probe', context=context)
        self.got: list[tuple[int, float, float]] = []
        self.create_subscription(PointStamped, topics.VEHICLE_POSITION, lambda m: self.got.append(
            (round(ns_from_time(m.header.stamp) / (dt * 1e9)), m.point.x, m.point.y)), topics.STATE_QOS)


@pytest.mark.timeout(150)
def test_reverse_truck_position_runs_down_the_deck_and_the_state_is_the_in_process_one(tmp_path):
    """A reverse 5-axle truck, nodes in one context with two listeners: ``vehicle/position`` decreases
    step by step from beyond x = L (the front axle enters at L) to below 0 at the last step, at −speed;
    ``bridge/modal_state`` carries the in-process modal history."""
    truck = dict(TRUCK, direction='reverse')
    path = _scenario(tmp_path, 'reverse_truck', [truck])
    built = build(load_scenario(path))
    ref = run(built).result
    common = [Parameter('scenario', value=path), Parameter('session', value='reverse_truck')]
    with ros_nodes() as nodes:
        probe = nodes.add(_PositionProbe(nodes.context, built.dt))
        states = modal_state_probe(nodes, built.dt)
        monitor = nodes.add(MonitorNode(built, parameter_overrides=common, context=nodes.context))
        nodes.add(BridgeNode(built, parameter_overrides=common, context=nodes.context))
        vehicle = nodes.add(VehicleNode(built, parameter_overrides=common, context=nodes.context))
        nodes.spin_until_done(monitor)
        assert monitor.summary['complete']
        steps, x, y = (np.array(c) for c in zip(*probe.got, strict=True))
    truck_path = built.traffic.paths[0]
    assert steps.size >= 10 and steps[-1] == built.n_steps
    every = vehicle.values['output_decimation']
    assert np.array_equal(steps, np.union1d(np.arange(0, built.n_steps + 1, every), [built.n_steps]))
    assert np.array_equal(x, truck_path.position(steps * built.dt))
    assert np.all(np.diff(x) < 0)
    assert np.diff(x) / (np.diff(steps) * built.dt) == pytest.approx(-22.0, rel=1e-9)
    assert x[0] > 24.0 and x[-1] < 0.0 and np.all(y == 1.0)
    k = np.array([s for s, _ in states])
    xi = np.array([v for _, v in states])
    assert k.size > 2 and np.max(np.abs(xi - ref.xi[k])) <= 1e-9 * np.max(np.abs(ref.xi))


@pytest.mark.timeout(60)
@pytest.mark.parametrize('direction', ['forward', 'reverse'])
def test_replay_starts_where_the_bag_position_says_the_crossing_starts_in_either_direction(tmp_path, direction):
    """`twin --replay BAG` aligns the bag with the twin from its `vehicle/position`: for a vehicle driving
    −x (positions decreasing) as for +x, the offset is the bag time of the twin's time 0 (the bag's first
    stamp + the synth delay) and the replay skips the delay, not the bag start."""
    from vbi_twin.analysis.synth import SynthOptions, synth_bag
    from vbi_twin.analysis.twin import twin_signals
    from vbi_twin.ros.launcher import replay_setup

    lab = str(Path(__file__).resolve().parents[1] / 'config' / 'lab_beam.yaml')
    overrides = [f'vehicles[0].direction={direction}']
    epoch_ns, delay = 1_765_000_000 * 10**9, 1.25
    signals = twin_signals(lab, overrides=overrides)
    assert np.sign(signals.vehicle_x[-1] - signals.vehicle_x[0]) == (1 if direction == 'forward' else -1)
    bag = tmp_path / 'bag'
    synth_bag(signals, bag, SynthOptions(delay_s=delay, epoch_ns=epoch_ns))
    built = build(load_scenario(lab, overrides))
    monitor, replay = replay_setup(TwinOptions(scenario=lab, overrides=overrides, replay=str(bag)), built)
    # float seconds since 1970 resolve 0.24 µs; the positions are the twin's, interpolated at 128 Hz
    assert monitor['external_time_offset'] == pytest.approx(epoch_ns * 1e-9 + delay, abs=1e-6)
    assert replay['skip'] == pytest.approx(delay, abs=1e-6)
