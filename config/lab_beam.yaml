# The laboratory case of Shao et al., Sec. 3.2 (ERRATA: laboratory case): a steel strip
# 2.16 × 0.2 × 0.006 m, both ends bolted, crossed by the 3-DOF lab vehicle at about 0.5 m/s, with
# IMUs at 1/4 and 1/2 span (128 Hz in the experiment). The bolted ends are rotational springs; k_rot is
# an estimate giving f1 = 4.58 Hz (measured); calibrate it with `vbi-twin calibrate`.
# Model: f = 4.58 / 14.02 / 29.25 Hz against 4.58 / 13.99 / 31.86 Hz measured.
# Schema: docs/scenario.md.
name: lab_beam
description: >-
  Steel strip on rotationally flexible (bolted) supports crossed by the 3-DOF lab vehicle
  (bounce, pitch, roll) at 0.5 m/s; virtual IMUs at quarter span and midspan.
bridge:
  type: beam
  spans: [2.16]                # m
  elements_per_span: 40
  section:
    E: 2.06e11                 # Pa
    nu: 0.28
    A: 1.2e-3                  # m², 0.2 × 0.006
    I: 3.6e-9                  # m⁴, 0.2 × 0.006³ / 12
    rho: 7800                  # kg/m³
    width: 0.2                 # m; J defaults to the solid rectangle 0.2 × 0.006
  supports:
    - {kind: rotational_spring, k_rot: 1656.0}   # N·m/rad (estimate: f1 = 4.58 Hz)
    - {kind: rotational_spring, k_rot: 1656.0}
modes:
  count: 30
  selection: mps               # moving-force pre-run, cumulative MPS share ≥ threshold (paper Sec. 3.3)
  threshold: 0.995
  damping: {type: none}        # the paper neglects damping in the lab case
vehicles:
  - type: lab_vehicle
    name: lab_vehicle
    speed: 0.5                 # m/s
road: {type: smooth}
simulation:
  steps_per_period: 20         # dt = shortest retained period / 20
  duration: auto
sensors:
  - {name: quarter_span, x: 0.54, y: 0.0}
  - {name: midspan, x: 1.08, y: 0.0}
daf: {x: 1.08}
