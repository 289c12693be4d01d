"""Warm the numba cache at install time, so that no user's first crossing compiles.

Every kernel of the project is compiled by numba with ``cache=True`` (``vbi_twin.model.jit.kernel``, or
``@njit(cache=True)``): compiled once per signature and stored beside the source (or in
``NUMBA_CACHE_DIR``), then loaded in a fraction of a second by later processes. (A small run does not
use numba at all: ``vbi_twin.model.jit`` interprets its kernels.) This module runs each kind of work the
commands and nodes do, on small cases, with every kernel compiled (``VBI_TWIN_KERNELS=compiled``, also
for its child process), so that every kernel is compiled for the argument types those paths pass:

- a crossing of every shipped scenario (``vbi-twin simulate``, ``demo``, the node's model build);
- a two-row sweep batch (``vbi-twin sweep``: ``simulate_batch`` and the sweep's DAF);
- a lock-step exchange through ``BridgeStepper`` / ``VehicleStepper`` (the per-step node API);
- the ROS twin in one process over the half-vehicle crossing (the nodes' block exchange and message
  codecs), in a child process on a ROS domain of its own; skipped when rclpy is not installed;

after byte-compiling the package (so that no process compiles its sources, even where it may not write
byte-code), and then counts the project's kernels and how many signatures were compiled now rather than loaded
from the cache (0 on a second run: the cache is warm). ``make install`` runs it after ``pip install`` (``make demo`` and
``make test`` depend on it). Run by hand:

    .venv/bin/python -m vbi_twin.warmup [--json]

A workload that fails is reported on stderr (``warning: ...``: its kernels then compile on first use)
and the others still run; the exit code is 0 unless every workload failed.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from vbi_twin.config_dir import CONFIG_DIR  # the shipped scenarios (source tree or installed share/)
from vbi_twin.model import jit

HALF_VEHICLE = 'lin_trethewey_1990_undamped.yaml'
LAB_BEAM = 'lab_beam.yaml'
LOCKSTEP_STEPS = 20     # steps of the stepper exchange: enough to call every per-step kernel
TWIN_TIMEOUT_S = 300.0  # wall-time limit of the twin workload, s


def shipped_scenarios() -> list[Path]:
    """The scenario files shipped in ``config/`` (the ROS parameter file aside)."""
    return sorted(p for p in Path(CONFIG_DIR).glob('*.yaml') if not p.name.endswith('.params.yaml'))


def crossing(path: Path) -> None:
    """One crossing as ``vbi-twin simulate`` runs it (build, step, DAF, response field)."""
    from vbi_twin.scenario import build, load_scenario, run
    run(build(load_scenario(path)))


def sweep_batch() -> None:
    """Two rows of a sweep stepped together, as a sweep worker does."""
    from vbi_twin.sweep.backends import Backend
    from vbi_twin.sweep.grid import SweepGrid
    from vbi_twin.sweep.runner import run_sweep
    run_sweep(Path(CONFIG_DIR) / HALF_VEHICLE, SweepGrid(speeds=(334.8, 502.2)), backend=Backend('serial', 1),
              chunk_size=2, progress=False)


def exchange(built: Any, block: int, n_steps: int) -> tuple[Any, Any]:
    """The bridge and vehicle halves of ``built`` stepped as the nodes step them, for ``n_steps`` steps:
    per step (``block`` 0: ``BridgeStepper`` / ``VehicleStepper``) or ``block`` steps per round trip
    (``BlockBridge`` / ``BlockVehicle``). Returns the contact loads of every step (n_steps + 1, nc) N and
    the bridge's final modal displacements."""
    import numpy as np

    from vbi_twin.model.block_exchange import BlockBridge, BlockVehicle
    from vbi_twin.model.coupling import BridgeStepper, VehicleStepper

    traffic, sim = built.traffic, built.scenario.simulation
    x, y, speed, r, rd = traffic.road_inputs(np.arange(n_steps + 1) * built.dt)
    bridge = BridgeStepper(built.bridge, built.dt)
    vehicle = VehicleStepper(traffic.combined, built.dt, method=sim.method, tol=sim.tol, max_iter=sim.max_iter,
                             relax=sim.relax)
    loads = [vehicle.initialize(r[0], rd[0])]
    bridge.initialize(x[0], y, loads[0])
    if block == 0:
        for k in range(1, n_steps + 1):
            loads.append(vehicle.solve(bridge.predict(x[k], y, speed[k]), r[k], rd[k]))
            bridge.commit(loads[-1])
        return np.array(loads), bridge.xi.copy()
    blocks_b = BlockBridge(bridge, block)
    blocks_v = BlockVehicle(vehicle, built.dt, sim.method, sim.tol, sim.max_iter, sim.relax)
    for lo in range(1, n_steps + 1, block):
        sl = slice(lo, min(n_steps + 1, lo + block))
        pred = blocks_b.predict(x[sl], y, speed[sl])
        solution = blocks_v.solve(pred, r[sl], rd[sl])
        blocks_b.commit(pred, solution.Q)
        loads.extend(solution.Q)
    return np.array(loads), bridge.xi.copy()


def lockstep_exchange() -> None:
    """The per-step and the block exchange of the bridge and vehicle nodes, in one process, for a few steps."""
    from vbi_twin.scenario import build, load_scenario

    built = build(load_scenario(Path(CONFIG_DIR) / LAB_BEAM))
    exchange(built, 0, LOCKSTEP_STEPS)
    exchange(built, 7, LOCKSTEP_STEPS)


class WorkloadSkippedError(Exception):
    """A workload that cannot run on this install (e.g. without rclpy)."""


def twin_one_process() -> None:
    """``vbi-twin twin`` on the half-vehicle scenario, all nodes in one child process."""
    if importlib.util.find_spec('rclpy') is None:
        raise WorkloadSkippedError('rclpy is not installed')
    from vbi_twin.ros.exit_codes import domain_id_from_pid

    with tempfile.TemporaryDirectory(prefix='vbi-warmup-') as out:
        command = [sys.executable, '-c', 'from vbi_twin.cli import main; raise SystemExit(main())', 'twin',
                   str(Path(CONFIG_DIR) / HALF_VEHICLE), '--json', '--out', out, '--domain-id',
                   str(domain_id_from_pid()), '--timeout', str(TWIN_TIMEOUT_S)]
        proc = subprocess.run(command, capture_output=True, text=True, timeout=TWIN_TIMEOUT_S + 30)
    if proc.returncode != 0:
        lines = proc.stderr.strip().splitlines()
        raise RuntimeError(f'vbi-twin twin exited {proc.returncode}: {lines[-1] if lines else ""}')


def byte_code() -> None:
    """Byte-compile the package (``compileall``): a process that may not write byte-code itself
    (``PYTHONDONTWRITEBYTECODE``, a read-only install) would otherwise compile every module it imports."""
    import compileall

    import vbi_twin
    if not compileall.compile_dir(str(Path(vbi_twin.__file__).parent), quiet=1):
        raise RuntimeError('some modules could not be byte-compiled (read-only install?)')


def workloads() -> dict[str, Callable[[], None]]:
    """Name -> workload, in the order they run."""
    jobs: dict[str, Callable[[], None]] = {'byte-code': byte_code}
    jobs.update({f'crossing {p.name}': (lambda p=p: crossing(p)) for p in shipped_scenarios()})
    jobs['sweep batch'] = sweep_batch
    jobs['lock-step exchange'] = lockstep_exchange
    jobs['ROS twin, one process'] = twin_one_process
    return jobs


def project_kernels() -> dict[str, Any]:
    """The numba dispatcher of every kernel defined in a loaded ``vbi_twin`` module, by qualified name."""
    from numba.core.dispatcher import Dispatcher

    kernels: dict[str, Any] = {name: k.dispatcher for name, k in jit.kernels().items()}
    for name, module in list(sys.modules.items()):
        if not name.startswith('vbi_twin.') or module is None:
            continue
        for attr, value in vars(module).items():
            if isinstance(value, Dispatcher) and value.py_func.__module__ == name:
                kernels[f'{name}.{attr}'] = value
    return kernels


def warm_up() -> dict[str, Any]:
    """Run the workloads; returns timings and, per kernel, its signatures and how they were obtained."""
    os.environ[jit.ENV] = 'compiled'         # every run compiled, here and in the twin's child process
    timings: dict[str, float] = {}
    problems: dict[str, str] = {}
    for name, job in workloads().items():
        t0 = time.perf_counter()
        try:
            job()
        except WorkloadSkippedError as exc:
            problems[name] = f'skipped: {exc}'
        except Exception as exc:  # reported, and the other workloads still warm their kernels
            problems[name] = f'failed: {type(exc).__name__}: {exc}'
        timings[name] = time.perf_counter() - t0
    kernels = {}
    for name, dispatcher in sorted(project_kernels().items()):
        stats = dispatcher.stats
        kernels[name] = {'signatures': len(dispatcher.signatures), 'compiled_now': sum(stats.cache_misses.values()),
                         'from_cache': sum(stats.cache_hits.values())}
    return {'workloads_s': timings, 'problems': problems, 'kernels': kernels,
            'compiled_now': sum(k['compiled_now'] for k in kernels.values()),
            'without_signatures': [name for name, k in kernels.items() if k['signatures'] == 0]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog='python -m vbi_twin.warmup', description=__doc__.splitlines()[0])
    parser.add_argument('--json', action='store_true', help='print one JSON object on stdout')
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    report = warm_up()
    report['wall_s'] = time.perf_counter() - t0
    for name, problem in report['problems'].items():
        print(f'warning: warm-up {name!r} {problem}; its kernels compile on first use', file=sys.stderr)
    code = 1 if len(report['problems']) == len(report['workloads_s']) else 0
    if args.json:
        print(json.dumps(report))
        return code
    for name, seconds in report['workloads_s'].items():
        print(f'  {name:40s} {seconds:7.2f} s')
    print(f'numba cache warm: {len(report["kernels"])} kernels, {report["compiled_now"]} signatures compiled now, '
          f'the rest loaded from the cache; {report["wall_s"]:.1f} s')
    if report['without_signatures']:   # called only from other kernels (inside their cached code), or unused
        print(f'kernels with no signature of their own in this process: {", ".join(report["without_signatures"])}')
    return code


if __name__ == '__main__':
    raise SystemExit(main())
