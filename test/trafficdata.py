"""Traffic records for identification tests, from a richer model than the one identified (no inverse crime).

The generator: a 28 m simply supported girder (f1 ≈ 4 Hz, ζ = 1.2 %, 5 modes), pitch-plane trucks with
suspension and tyres (half_car: body bounce and pitch, two wheel masses) of chosen mass, axle spacing and
load split, each coupled to the deck (the engine's ``simulate``) on its own seeded ISO 8608 road, in both
directions (a reverse truck is the forward crossing read at the mirrored sensor positions x → L − x: exact
for a symmetric span), overlapping vehicles superposed (the cross-coupling between two vehicles through the
deck is of the order of the vehicle-to-bridge mass ratio times the other's deck motion), ambient vibration
(white-noise modal loads) and sensor noise, written as a real rosbag2 IMU record without vehicle/position.

The nominal scenario (what a user writes): the same girder with ζ = 1.5 %, a generic 15.6 t half_car, a
smooth road. Identification never sees the generator's trucks, damping or road.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

GIRDER = """
name: {name}
bridge:
  type: beam
  spans: [28.0]
  elements_per_span: 28
  section: {{E: 3.5e10, nu: 0.2, A: 2.0, I: 0.545, rho: 2400, width: 5.0}}
  supports: [pinned, roller]
  torsion: false
modes:
  count: {modes}
  selection: all
  damping: {{type: rayleigh, modes: [1, 2], ratios: [{zeta}, {zeta}]}}
vehicles:
  - type: half_car
    name: generic_15t6
    body_mass: 13600.0
    pitch_inertia: 6.0e4
    wheel_masses: [1200.0, 800.0]
    k_suspension: [2.4e6, 1.2e6]
    c_suspension: [3.0e4, 1.5e4]
    k_tyre: [7.0e6, 3.5e6]
    c_tyre: [0.0, 0.0]
    a_rear: 1.8
    a_front: 2.7
    speed: 20.0
road: {{type: smooth}}
simulation:
  steps_per_period: 20
  duration: auto
sensors:
{sensors}
daf: {{x: 14.0}}
"""
THREE_IMUS = '''  - {name: s1_quarter, x: 7.0}
  - {name: s2_mid, x: 14.0}
  - {name: s3_three_quarter, x: 21.0}'''
FOUR_IMUS = THREE_IMUS + '''
  - {name: s4_eighth, x: 3.5}'''

RATE_HZ = 128.0
G = 9.80665


def write_scenarios(folder: Path, nominal_modes: int = 6, sensors: str = THREE_IMUS) -> tuple[Path, Path]:
    """(generator, nominal) scenario files: ζ 1.2 % / 1.5 %, 5 / ``nominal_modes`` modes."""
    folder.mkdir(parents=True, exist_ok=True)
    truth = folder / 'girder_truth.yaml'
    nominal = folder / 'girder_nominal.yaml'
    truth.write_text(GIRDER.format(name='girder_truth', modes=5, zeta=0.012, sensors=sensors))
    nominal.write_text(GIRDER.format(name='girder_nominal', modes=nominal_modes, zeta=0.015, sensors=sensors))
    return truth, nominal


@dataclass(frozen=True)
class Truck:
    """A generator truck: entry (front axle at the entry end, s after the record start), speed m/s,
    direction +1/−1, gross mass kg, wheelbase m, rear share of the weight, ISO road class and seed."""

    t_enter_s: float
    speed_m_s: float
    direction: int = 1
    mass_kg: float = 18000.0
    wheelbase_m: float = 4.8
    rear_share: float = 0.6
    road: str = 'B'
    seed: int = 0

    def vehicle(self):
        from vbi_twin.model.vehicles import half_car
        wheels = np.array([0.06, 0.04]) * self.mass_kg          # unsprung: 10 % of the gross mass
        body = self.mass_kg - wheels.sum()
        a_rear = (1 - self.rear_share) * self.wheelbase_m        # body centre over the load split
        a_front = self.wheelbase_m - a_rear
        rear_load, front_load = self.rear_share * self.mass_kg * G, (1 - self.rear_share) * self.mass_kg * G
        # suspension stiffness for a 2.2 Hz / 1.8 Hz body bounce per axle, tyres 10× stiffer
        k_s = np.array([rear_load, front_load]) / G * (2 * np.pi * np.array([2.2, 1.8])) ** 2
        return half_car(body, 0.25 * body * self.wheelbase_m ** 2 / 4, wheels, k_s, 0.08 * np.sqrt(k_s * body / 2),
                        10 * k_s, [0.0, 0.0], a_rear, a_front, name='truck')


def crossing_response(built, truck: Truck, points: np.ndarray, after_s: float = 8.0) -> tuple[np.ndarray, float]:
    """(n, n_points) deck acceleration at the generator's dt from the front axle's entry, and dt."""
    from vbi_twin.model.coupling import simulate
    from vbi_twin.model.kinematics import VehiclePath
    from vbi_twin.model.roughness import iso8608_profile, smooth_profile
    from vbi_twin.model.traffic import Traffic
    vehicle = truck.vehicle()
    lead = 1.0                                                  # s on the road before the deck
    front = float(np.max(vehicle.contact_x))
    path = VehiclePath(x0=-front - truck.speed_m_s * lead, speed=truck.speed_m_s)
    length = float(built.deck_length)
    road = (smooth_profile() if truck.road == 'smooth' else
            iso8608_profile(truck.road, -front - truck.speed_m_s * lead - 10, length + 200, truck.seed))
    duration = lead + (length + np.ptp(vehicle.contact_x)) / truck.speed_m_s + after_s
    result = simulate(built.bridge, Traffic((vehicle,), (path,), road), built.dt, duration)
    x = points[:, 0] if truck.direction > 0 else length - points[:, 0]
    acc = result.acceleration(x, points[:, 1])
    skip = int(round(lead / built.dt))
    return acc[skip:], float(built.dt)


def traffic_record(truth_scenario: Path, trucks: list[Truck], out: Path, duration_s: float,
                   ambient_rms: float = 4e-3, noise_std: float = 2e-3, seed: int = 0,
                   storage: str = 'mcap') -> Path:
    """Write the record (rosbag2, 128 Hz IMUs, wall-clock stamps, no vehicle/position)."""
    from vbi_twin.analysis.synth import SynthOptions, ambient_record, synth_bag
    from vbi_twin.analysis.twin import TwinSignals, load_built
    from vbi_twin.signals.dsp import UniformSignal, antialias
    built = load_built(truth_scenario)
    names = sorted(built.sensors)
    points = np.array([built.sensors[n] for n in names], float)
    n = int(duration_s * RATE_HZ) + 1
    t = np.arange(n) / RATE_HZ
    deck = np.zeros((n, len(names)))
    for truck in trucks:
        acc, dt = crossing_response(built, truck, points)
        for j in range(len(names)):
            curve = UniformSignal(antialias(acc[:, j], 1.0 / dt, RATE_HZ), 1.0 / dt)
            tau = t - truck.t_enter_s
            inside = (tau >= 0) & (tau <= (acc.shape[0] - 1) * dt)
            deck[inside, j] += curve(tau[inside])
    deck += ambient_record(built, n, RATE_HZ, ambient_rms, np.random.default_rng([seed, 1]))
    signals = TwinSignals(scenario_name='girder_truth', dt=1.0 / RATE_HZ, gravity=float(built.gravity),
                          sensors={name: deck[:, j] for j, name in enumerate(names)},
                          sensor_positions={name: tuple(built.sensors[name]) for name in names},
                          vehicle_x=np.zeros(n), vehicle_az=None, vehicle_rates=None)
    synth_bag(signals, out, SynthOptions(rate_hz=RATE_HZ, noise_std=noise_std, seed=seed, include_vehicle=False,
                                         include_position=False, storage=storage,
                                         epoch_ns=1_765_000_000 * 10**9))
    return out
