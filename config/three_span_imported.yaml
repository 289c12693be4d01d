# A three-span continuous girder (20 + 30 + 20 m, deck 10 m wide) brought in as imported modes, the way a
# model from ANSYS / OpenSees / ... enters the twin. The modes file (format: docs/modes_file.md) holds
# 12 mass-normalised modes on three deck lines (y = -5, 0, 5 m) with 2 % damping each.
# Two vehicles: a 7-DOF two-axle truck in the right-hand lane (eccentric: it excites torsion) and, 1.5 s
# later, a 10 t moving-force car in the left lane; ISO 8608 class B road. Schema: docs/scenario.md.
name: three_span_imported
description: >-
  Three-span continuous girder 20 + 30 + 20 m from an imported-modes file, crossed by a 7-DOF truck
  (right lane, 20 m/s) and a moving-force car (left lane) on an ISO 8608 class B road.
bridge:
  type: imported
  file: modes/three_span_girder.modes.yaml     # relative to this file
modes:
  selection: mps               # moving-force pre-run, cumulative MPS share >= threshold
  threshold: 0.995
  damping: {type: file}        # the file's damping_ratios
vehicles:
  - type: full_car_7dof
    name: truck
    body_mass: 12000.0         # kg
    pitch_inertia: 4.0e4       # kg·m²
    roll_inertia: 1.2e4        # kg·m²
    wheel_masses: 500.0        # kg, each of four
    k_suspension: 5.0e5        # N/m
    c_suspension: 1.5e4        # N·s/m
    k_tyre: 1.5e6              # N/m
    c_tyre: 1.0e3              # N·s/m
    a_rear: 1.5                # m
    a_front: 2.5               # m
    half_track: 1.0            # m
    speed: 20.0                # m/s
    y: -1.75                   # m, right-hand lane
  - type: moving_force
    name: car
    loads: [4.9e4, 4.9e4]      # N, rear and front axle
    x_offsets: [-1.25, 1.25]   # m
    speed: 25.0                # m/s
    y: 1.75                    # m, left lane
    entry_time: 1.5            # s
road:
  type: iso8608
  class: B
  seed: 7
simulation:
  steps_per_period: 20
  duration: auto
sensors:
  - {name: span1_mid, x: 10.0}
  - {name: span2_mid, x: 35.0}
  - {name: span2_mid_edge, x: 35.0, y: -5.0}
daf: {x: 35.0}                 # middle of the main span
