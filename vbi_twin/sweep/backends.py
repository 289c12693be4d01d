"""Where sweep chunks run: in-process, local processes (default) or a Dask distributed cluster.

Every backend calls the same picklable top-level function on the same chunk objects, so results do
not depend on the backend. Results are yielded as chunks finish (any order); the caller persists them.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from typing import Any, TypeVar

T = TypeVar('T')
R = TypeVar('R')

log = logging.getLogger(__name__)

_SINGLE_THREAD_ENV = ('OMP_NUM_THREADS', 'OPENBLAS_NUM_THREADS', 'MKL_NUM_THREADS', 'NUMBA_NUM_THREADS')


@dataclass(frozen=True)
class Backend:
    """``kind``: 'serial' (this process), 'processes' (ProcessPoolExecutor) or 'dask'."""

    kind: str = 'processes'
    workers: int = 2
    address: str | None = None   # dask: scheduler address ('tcp://host:8786') or 'local' (LocalCluster)

    def describe(self) -> str:
        if self.kind == 'dask':
            return f'dask({self.address}, {self.workers} workers)' if self.address == 'local' \
                else f'dask({self.address})'
        return f'{self.kind}({self.workers})' if self.kind == 'processes' else 'serial'


def backend_from_options(scheduler: str | None, workers: int) -> Backend:
    """The backend for ``--scheduler`` / ``--workers`` (workers 1 without scheduler = serial)."""
    if workers < 1:
        raise ValueError(f'--workers: must be >= 1, got {workers}')
    if scheduler:
        return Backend('dask', workers, scheduler)
    return Backend('serial', 1) if workers == 1 else Backend('processes', workers)


WORKER_BYTES = 320 * 2**20   # one local worker process once it has run a chunk (measured 247 MB on ss25)


def check_workers_memory(backend: Backend, limit_gb: float, n_chunks: int) -> None:
    """FieldError on ``--workers`` when this process plus the local worker processes it would start (at
    most one per chunk, WORKER_BYTES each, before their crossings' own arrays, which each worker's
    ``build`` checks against the same limit) exceed ``limit_gb`` (GB, simulation.memory_limit_gb)."""
    from vbi_twin.errors import FieldError
    from vbi_twin.scenario.memory import process_rss_bytes
    if backend.kind == 'serial' or (backend.kind == 'dask' and backend.address != 'local'):
        return                   # in this process, or a cluster's own workers
    started = min(backend.workers, max(1, n_chunks))
    parent = process_rss_bytes()
    need = parent + started * WORKER_BYTES
    if need <= limit_gb * 1e9:
        return
    most = max(1, int((limit_gb * 1e9 - parent) // WORKER_BYTES))
    raise FieldError('--workers', f'{started} worker processes need about {need / 1e9:.3g} GB '
                                  f'({WORKER_BYTES // 2**20} MiB each), above simulation.memory_limit_gb = '
                                  f'{limit_gb:g}: use at most {most} workers, or raise simulation.memory_limit_gb '
                                  '(--set simulation.memory_limit_gb=GB)')


def _one_thread_per_worker() -> None:
    """Workers share the cores: keep BLAS / numba to one thread each (inherited by child processes)."""
    for name in _SINGLE_THREAD_ENV:
        os.environ.setdefault(name, '1')


PR_SET_PDEATHSIG = 1          # linux/prctl.h: signal sent to this process when its parent dies
PARENT_POLL_S = 1.0           # elsewhere: how often a worker checks that its parent is alive, s


def die_with_parent(parent_pid: int) -> None:
    """Worker initializer: end this worker when the process that started it dies, even by SIGKILL.

    On Linux the kernel sends SIGKILL to the worker (``prctl(PR_SET_PDEATHSIG)``); elsewhere a daemon
    thread polls the parent id. With the workers gone, multiprocessing's resource tracker sees its
    pipe close and exits too. A parent already gone before this ran ends the worker at once."""
    if sys.platform.startswith('linux'):
        import ctypes
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    else:  # pragma: no cover - not Linux
        def watch() -> None:
            while os.getppid() == parent_pid:
                time.sleep(PARENT_POLL_S)
            os._exit(1)
        threading.Thread(target=watch, name='parent-watch', daemon=True).start()
    if os.getppid() != parent_pid:
        os._exit(1)


def run_tasks(fn: Callable[[T], R], tasks: Sequence[T], backend: Backend) -> Iterator[tuple[int, R]]:
    """Yield ``(task_index, fn(task))`` as tasks finish. Stops (cancelling the rest) on the first error."""
    if not tasks:
        return
    if backend.kind == 'serial':
        for i, task in enumerate(tasks):
            yield i, fn(task)
    elif backend.kind == 'processes':
        yield from _run_processes(fn, tasks, backend.workers)
    elif backend.kind == 'dask':
        yield from _run_dask(fn, tasks, backend)
    else:
        raise ValueError(f'backend kind {backend.kind!r}: allowed serial, processes, dask')


def _run_processes(fn: Callable[[T], R], tasks: Sequence[T], workers: int) -> Iterator[tuple[int, R]]:
    _one_thread_per_worker()
    context = multiprocessing.get_context('spawn')  # no fork of a threaded parent (tqdm, numba)
    pool = ProcessPoolExecutor(max_workers=min(workers, len(tasks)), mp_context=context,
                               initializer=die_with_parent, initargs=(os.getpid(),))
    try:
        pending = {pool.submit(fn, task): i for i, task in enumerate(tasks)}
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                index = pending.pop(future)
                yield index, future.result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _run_dask(fn: Callable[[T], R], tasks: Sequence[T], backend: Backend) -> Iterator[tuple[int, R]]:
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise RuntimeError('--scheduler needs dask.distributed: pip install "vbi_twin[scale]"') from exc
    cluster: Any = None
    client: Any = None
    quiet = logging.getLogger('distributed')
    level = quiet.level
    quiet.setLevel(logging.WARNING)   # the scheduler's INFO chatter would drown the progress bar
    try:
        if backend.address == 'local':
            _one_thread_per_worker()
            cluster = LocalCluster(n_workers=backend.workers, threads_per_worker=1, processes=True,
                                   dashboard_address=None, silence_logs=logging.ERROR)
            client = Client(cluster)
        else:
            client = Client(backend.address, timeout='20s')
        log.info('dask scheduler %s', client.scheduler.address)
        futures = client.map(fn, list(tasks), pure=False)
        index_of = {future.key: i for i, future in enumerate(futures)}
        for future in as_completed(futures):
            yield index_of[future.key], future.result()
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
        quiet.setLevel(level)
