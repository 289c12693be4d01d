"""The same sweep on every backend (in-process, local processes, Dask LocalCluster): identical bits."""

from pathlib import Path

import pytest

from vbi_twin.sweep.backends import Backend, backend_from_options
from vbi_twin.sweep.grid import SweepGrid
from vbi_twin.sweep.runner import run_sweep

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / 'config' / 'lin_trethewey_1990_undamped.yaml'
GRID = SweepGrid(speeds=(150.0, 400.0, 700.0), road_classes=('B',), seeds=(0, 1))
OVERRIDES = ['simulation.dt=2e-5']


def _sweep(backend: Backend):
    return run_sweep(SCENARIO, GRID, overrides=OVERRIDES, backend=backend, chunk_size=2, progress=False)


def test_backend_options():
    assert backend_from_options(None, 2) == Backend('processes', 2)
    assert backend_from_options(None, 1).kind == 'serial'
    assert backend_from_options('local', 2) == Backend('dask', 2, 'local')
    assert backend_from_options('tcp://10.0.0.1:8786', 2).address == 'tcp://10.0.0.1:8786'


@pytest.mark.subprocess
def test_processes_and_dask_local_cluster_give_bit_identical_rows():
    serial = _sweep(Backend('serial', 1))
    processes = _sweep(Backend('processes', 2))
    dask = _sweep(Backend('dask', 2, 'local'))
    assert len(serial.rows) == 6
    assert len({r['daf'] for r in serial.rows}) == 6       # six different crossings
    for other in (processes, dask):
        assert other.rows == serial.rows                   # every column, floats compared exactly
        assert [r['daf'].hex() for r in other.rows] == [r['daf'].hex() for r in serial.rows]
    assert dask.backend.startswith('dask(local')


@pytest.mark.subprocess
def test_cli_on_a_running_dask_scheduler(capsys):
    import json
    import logging

    from distributed import LocalCluster

    from vbi_twin.cli.sweep import main as sweep_main

    args = ['sweep', str(SCENARIO), '--speeds', '150,400', '--json', '--no-progress', '--set', OVERRIDES[0]]
    cluster = LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None,
                           silence_logs=logging.ERROR)
    try:
        assert sweep_main([*args, '--scheduler', cluster.scheduler_address]) == 0
        remote = json.loads(capsys.readouterr().out)
    finally:
        cluster.close()
    assert sweep_main([*args, '--workers', '1']) == 0
    local = json.loads(capsys.readouterr().out)
    assert remote['backend'] == f'dask({cluster.scheduler_address})'
    assert remote['daf'] == local['daf'] and len(local['daf']) == 2
