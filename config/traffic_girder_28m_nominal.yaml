# The scenario a careful user writes for the 28 m girder of config/traffic_girder_28m.yaml, to identify
# traffic on records synthesised from it (bag synth --traffic): the nominal bridge (modal damping 1.5 %
# where the generator has 1.2 %), a generic 15.6 t half car, a smooth road. It differs from the generator
# in damping, vehicle model and road on purpose (no inverse crime). Schema: docs/scenario.md.
name: traffic_girder_28m_nominal
description: >-
  Nominal model of the 28 m two-lane girder (f1 ≈ 4 Hz, ζ = 1.5 %), a generic 15.6 t half car at 20 m/s
  on a smooth road; IMUs at 1/4, 1/2 and 3/4 span and at the midspan edge.
bridge:
  type: beam
  spans: [28.0]                # m
  elements_per_span: 28
  section:
    E: 3.5e10                  # Pa
    nu: 0.2
    A: 5.0                     # m²
    I: 1.424                   # m⁴
    J: 2.0                     # m⁴
    rho: 2500                  # kg/m³
    width: 9.0                 # m
  supports: [pinned, roller]
  torsion: true
modes:
  count: 12
  selection: mps
  threshold: 0.995
  damping: {type: modal, ratios: 0.015}
vehicles:
  - type: half_car
    name: generic_truck
    body_mass: 14000.0         # kg (+ 1600 kg of wheels: 15.6 t)
    pitch_inertia: 6.0e4       # kg·m²
    wheel_masses: [1000.0, 600.0]          # (rear, front) kg
    k_suspension: [9.0e5, 3.5e5]           # N/m
    c_suspension: [2.5e4, 1.0e4]           # N·s/m
    k_tyre: [3.5e6, 1.8e6]                 # N/m
    a_rear: 2.0                # m behind the centre of mass
    a_front: 3.0               # m ahead
    speed: 20.0                # m/s
    y: -2.25                   # m: the forward lane
road: {type: smooth}
simulation:
  steps_per_period: 20
  duration: auto
sensors:
  - {name: quarter_span, x: 7.0}
  - {name: midspan, x: 14.0}
  - {name: three_quarter_span, x: 21.0}
  - {name: midspan_edge, x: 14.0, y: 4.0}
daf: {x: 14.0}
