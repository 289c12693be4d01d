# The generator side of a traffic record (bag synth --traffic): a 28 m simply supported concrete girder
# with two lanes, f1 ≈ 4 Hz, 1.2 % modal damping, 12 modes (bending and torsion), IMUs at 1/4, 1/2 and 3/4
# span and one at midspan on the far edge. Its vehicles and road are not used by --traffic (the traffic
# list or generator gives the vehicles, --lane/--road-class the roads); dt 1e-3 s sets the engine step.
# Schema: docs/scenario.md; traffic records: docs/bags.md.
name: traffic_girder_28m
description: >-
  Simply supported 28 m girder (EI = 4.98e10 N·m², 12500 kg/m, f1 ≈ 4 Hz, ζ = 1.2 %), 9 m wide, two
  lanes; generator scenario of realistic traffic records.
bridge:
  type: beam
  spans: [28.0]                # m
  elements_per_span: 28
  section:
    E: 3.5e10                  # Pa
    nu: 0.2
    A: 5.0                     # m²
    I: 1.424                   # m⁴
    J: 2.0                     # m⁴ (box)
    rho: 2500                  # kg/m³
    width: 9.0                 # m
  supports: [pinned, roller]
  torsion: true
modes:
  count: 12
  selection: all
  damping: {type: modal, ratios: 0.012}
vehicles:
  - {type: sprung_mass, name: unused, mass: 20000.0, k: 4.9e6, c: 3.1e4, speed: 20.0}
road: {type: smooth}
simulation:
  dt: 0.001                    # s (the traffic synth steps at 1/(q·rate) <= dt)
  duration: auto
sensors:
  - {name: quarter_span, x: 7.0}
  - {name: midspan, x: 14.0}
  - {name: three_quarter_span, x: 21.0}
  - {name: midspan_edge, x: 14.0, y: 4.0}
daf: {x: 14.0}
