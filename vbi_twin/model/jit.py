"""The project's kernels and how each run executes them: compiled by numba, or as plain Python.

A kernel is written once, as a plain Python function over numpy arrays and scalars, and decorated
with :func:`kernel`. It then runs in one of two ways, the same for every kernel of a process:

- **compiled** (numba ``@njit(cache=True)``, loaded from the cache the install-time warm-up fills,
  ``python -m vbi_twin.warmup``): fast per step, but importing numba and loading its CPU target
  costs about 0.6 s of a process's start-up on a 2-core machine;
- **python**: the undecorated function (``Kernel.py_func``), interpreted: no start-up cost, about
  0.2 ms per coupled step of a half vehicle over 10 modes.

:func:`plan` decides once per run, from the run's size, before its kernels are first called: a run
whose work (:func:`crossing_work`: steps × the multiply-adds of one coupled step) is below
:data:`PYTHON_WORK_LIMIT` runs in Python while numba is not loaded; from the first larger run on, or
once numba is loaded anyway (another kernel, another run), every kernel runs compiled for the rest
of the process. ``simulate_batch`` plans each call; ``scenario.build`` plans the scenario's crossing, and
the ROS nodes plan again for their block exchange (``block_exchange.exchange_work``: its forward
substitution is quadratic in the block, so the half vehicle's 1843 steps, Python-sized step by step, are
compiled in its 1501-step default blocks). So ``vbi-twin simulate`` of a small scenario imports no numba.

One kernel, the mode-shape interpolation (``modes._hermite_interpolate``, called for every point a
crossing or a ROS step evaluates), declares an array form for the interpreted way
(:meth:`Kernel.interpreted`): its loop costs about 40 µs a point interpreted, the numpy form under 1 µs,
while compiled the loop is the faster (1 µs for the few points of a step, against 70 µs of numpy
overhead). The step kernels have no second form.

The two ways give the same numbers bit for bit: the kernels use only IEEE-754 double arithmetic
(``+ − × /``, comparisons, ``abs``, ``max``) in a fixed order, which numba compiles without fast-math
(no reassociation, no fused multiply-add), so each operation rounds as in the interpreter
(``test/test_jit.py`` checks both ways on the shipped scenarios, the fused loop, the steppers and the
block exchange).

``VBI_TWIN_KERNELS=compiled`` (or ``python``) fixes the way for a process regardless of size; the
install-time warm-up and its child processes use ``compiled``.
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
import sys
from collections.abc import Callable, Iterator
from typing import Any

__all__ = ['ENV', 'PYTHON_WORK_LIMIT', 'Kernel', 'compiled', 'crossing_work', 'kernel', 'kernels', 'plan', 'way']

ENV = 'VBI_TWIN_KERNELS'
#: Work (multiply-adds, :func:`crossing_work`) below which a run is interpreted while numba is not loaded:
#: about 0.5 s of Python on a 2-core machine (1.7 µs per unit), less than the start-up a compiled run pays
#: (importing numba, initialising its CPU target and loading the kernels: about 0.6 s).
PYTHON_WORK_LIMIT = 3.0e5

_KERNELS: list[Kernel] = []
_state = {'compiled': None}        # None: not decided yet (the first call decides: compiled)


def crossing_work(n_steps: int, n_contacts: int, n_modes: int, n_states: int, n_members: int = 1) -> float:
    """Multiply-adds of ``n_members`` crossings of ``n_steps`` coupled steps: per step, the contact response
    and flexibility over the modes (m·nc·(nc + 2)) and the vehicle's step (ns·(ns + 2·nc))."""
    nc, m, ns = int(n_contacts), int(n_modes), int(n_states)
    return float(n_members) * float(n_steps) * (m * nc * (nc + 2) + ns * (ns + 2 * nc))


def _forced() -> str:
    way = os.environ.get(ENV, 'auto').strip().lower() or 'auto'
    if way not in ('auto', 'compiled', 'python'):
        raise ValueError(f'{ENV} must be auto, compiled or python, got {way!r}')
    return way


def plan(work: float) -> bool:
    """Decide how this run's kernels execute, from its work (multiply-adds; ``math.inf``: compiled);
    returns True for compiled. Once compiled, a process stays compiled (numba is loaded then)."""
    forced = _forced()
    if forced != 'auto':
        _state['compiled'] = forced == 'compiled'
    elif not _state['compiled']:
        _state['compiled'] = 'numba' in sys.modules or not work < PYTHON_WORK_LIMIT
    return bool(_state['compiled'])


def compiled() -> bool:
    """Whether kernels run compiled now (deciding compiled, as before any plan, if nothing was planned)."""
    if _state['compiled'] is None:
        plan(math.inf)
    return bool(_state['compiled'])


@contextlib.contextmanager
def way(compiled_kernels: bool) -> Iterator[None]:
    """Run the enclosed calls compiled (True) or interpreted (False), whatever was planned (for checks
    that both ways agree); the previous way is restored after."""
    saved = _state['compiled']
    _state['compiled'] = bool(compiled_kernels)
    try:
        yield
    finally:
        _state['compiled'] = saved


class Kernel:
    """A kernel: ``py_func`` (the function as written) and its numba dispatcher, created on first use."""

    def __init__(self, py_func: Callable[..., Any]) -> None:
        self.py_func = py_func
        self._dispatcher: Any = None
        self._interpreted: Callable[..., Any] = py_func
        functools.update_wrapper(self, py_func)

    def interpreted(self, array_form: Callable[..., Any]) -> Callable[..., Any]:
        """Decorator: ``array_form`` runs instead of ``py_func`` when interpreted, for a loop too slow in
        the interpreter; it must give the loop's numbers bit for bit (``test/test_jit.py`` checks)."""
        self._interpreted = array_form
        return array_form

    @property
    def dispatcher(self) -> Any:
        """The ``numba.njit(cache=True)`` dispatcher (imports numba)."""
        if self._dispatcher is None:
            _numba()
            import numba
            self._dispatcher = numba.njit(cache=True)(self.py_func)
        return self._dispatcher

    @property
    def signatures(self) -> list:
        """Signatures compiled or loaded in this process ([] while it has only run in Python)."""
        return list(self._dispatcher.signatures) if self._dispatcher is not None else []

    def __call__(self, *args: Any) -> Any:
        if _state['compiled'] is None:
            plan(math.inf)
        if _state['compiled']:
            return self.dispatcher(*args)
        return self._interpreted(*args)

    def __repr__(self) -> str:
        return f'<kernel {self.py_func.__module__}.{self.py_func.__qualname__}>'


def kernel(py_func: Callable[..., Any]) -> Kernel:
    """Decorator: a :class:`Kernel` (the function must be numba-compilable, ``nopython`` mode)."""
    k = Kernel(py_func)
    _KERNELS.append(k)
    return k


def kernels() -> dict[str, Kernel]:
    """Every kernel defined so far (modules imported), by qualified name."""
    return {f'{k.py_func.__module__}.{k.py_func.__qualname__}': k for k in _KERNELS}


@functools.cache
def _numba() -> None:
    """Import numba and teach it that a Kernel global inside a compiled kernel is its dispatcher."""
    from numba.core import types
    from numba.extending import typeof_impl

    @typeof_impl.register(Kernel)
    def _typeof_kernel(value: Kernel, context: Any) -> Any:
        return types.Dispatcher(value.dispatcher)
