"""``validate`` (build: modal analysis and the moving-force pre-run) costs linear time in the number of loads.

A train of n moving forces 2 m apart crosses a 25 m beam: the pre-run has n contacts over a duration
that grows with n, so any per-step cost above O(n) (the contact system's O(n³) elimination, which the
pre-run used to solve although moving forces have no contact law) makes the ratio grow as n² or n³.
Before the fix: 50 loads 10.3 s, 200 loads 24-49 s, 400 loads > 120 s.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import yaml

from vbi_twin.scenario import build, load_scenario

ROOT = Path(__file__).resolve().parent.parent


def _train(tmp_path: Path, n: int) -> Path:
    data = yaml.safe_load((ROOT / 'config' / 'ss25_sprung_mass.yaml').read_text())
    data['vehicles'] = [{'type': 'moving_force', 'name': f'f{i}', 'loads': [1e5], 'speed': 25.0, 'entry_x': -2.0 * i}
                        for i in range(n)]
    path = tmp_path / f'train{n}.yaml'
    path.write_text(yaml.safe_dump(data))
    return path


def _cost(path: Path, repeats: int = 2) -> float:
    best = float('inf')
    for _ in range(repeats):
        t0 = time.perf_counter()
        build(load_scenario(path))
        best = min(best, time.perf_counter() - t0)
    return best


@pytest.mark.slow
@pytest.mark.timing
def test_build_cost_of_400_loads_is_under_6_times_that_of_100(tmp_path):
    small, large = _train(tmp_path, 100), _train(tmp_path, 400)
    build(load_scenario(small))                      # compile / load the kernels first
    ratio = _cost(large) / _cost(small)
    assert ratio < 6.0, f'cost(400)/cost(100) = {ratio:.2f}'
