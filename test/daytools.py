"""Test helper: a day of hourly synthetic records of the beam whose stiffness follows the temperature, with
a stiffness loss from a given record on (what ``track`` must see through)."""

from __future__ import annotations

import math
from pathlib import Path

SCENARIO = Path(__file__).resolve().parents[1] / 'config' / 'ss25_sprung_mass.yaml'
THREE_IMUS = 'sensors=[{name: a_quarter, x: 6.25}, {name: b_mid, x: 12.5}, {name: c_three_quarter, x: 18.75}]'
DAY_START_NS = 1_765_000_000 * 10**9
STIFFNESS_PER_C = -0.003        # E × (1 − 0.003/°C · (T − 10 °C)): ±3 % of E, ±1.5 % of f over 0–20 °C

def temperature_c(hour: float) -> float:
    """The deck's temperature ``hour`` h after the coldest hour: 0 °C then, 20 °C 12 h later."""
    return 10.0 - 10.0 * math.cos(2 * math.pi * hour / 24)

def stiffness_scale(k: int, damage_from: int | None, hours: float = 1.0, loss: float = 0.03) -> float:
    """E scale of record k (taken every ``hours``): the temperature's, times (1 − loss) from record
    ``damage_from`` on."""
    scale = 1.0 + STIFFNESS_PER_C * (temperature_c(k * hours) - 10.0)
    return scale * (1.0 - loss) if damage_from is not None and k >= damage_from else scale

def synth_day(out_dir: Path, n_records: int = 24, duration_s: float = 180.0, damage_from: int | None = 8,
              seed: int = 100, hours: float = 1.0) -> list[Path]:
    """``n_records`` records every ``hours`` h (100 Hz, three IMUs, 5 mm/s² ambient, 2 mm/s² noise, one
    20–26 t vehicle each, a 1 Hz bridge/temperature); returns their paths."""
    from vbi_twin.analysis.synth import SynthOptions, VehicleEvent, synth_record
    from vbi_twin.analysis.twin import load_built
    paths = []
    for k in range(n_records):
        built = load_built(SCENARIO, overrides=[THREE_IMUS,
                                                f'bridge.e_scale={stiffness_scale(k, damage_from, hours)!r}'])
        events = [VehicleEvent(duration_s / 3, 20.0 + 5 * (k % 3), 1.0 + 0.3 * (k % 2))]
        path = out_dir / f'record_{k:02d}'
        synth_record(built, events, path, SynthOptions(
            rate_hz=100.0, noise_std=2e-3, ambient_rms=5e-3, seed=seed + k, include_position=False,
            epoch_ns=DAY_START_NS + int(k * hours * 3600) * 10**9, temperature_c=temperature_c(k * hours)),
            duration_s)
        paths.append(path)
    return paths
