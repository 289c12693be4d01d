"""Peak-memory estimate of building and running one crossing, and the refusal above the limit.

The estimate follows the arrays the engine keeps (bytes, float64), phase by phase; the peak is the
process's resident memory when estimated (interpreter, libraries, the model built so far) plus the
largest phase:

- modal analysis: the dense generalised eigenproblem (up to ``DENSE_LIMIT`` DOFs) or the sparse
  shift-invert factor and the requested eigenvectors;
- the moving-force pre-run of the MPS selection (every computed mode, at most 20,000 steps);
- the crossing: contact kinematics and road under the contacts (per step and contact), the modal and
  vehicle state histories (per step and mode), the block of mode ordinates under the contacts;
- the post-processing: the result, the DAF field (peaks as running maxima over blocks of steps, the
  reference point's histories, the modal participation), the quasi-static response;
- a road profile (samples over the travelled length) and the FE static flexibility (DOFs × points);
- streamed (``simulate``, ``scenario/streamed.py``): one phase, ``crossing (streamed)``, with the contact
  paths per step and contact, one engine segment of the histories and the scratch blocks, instead of the
  whole histories.

:func:`check_record_memory` does the same for a synthetic record's ``--duration`` and
``sweep.backends.check_workers_memory`` for ``--workers``.

Measured against peak RSS in ``test/test_scenario_memory.py`` (the estimate is an upper bound within a
factor of about two). :func:`check_memory` refuses a scenario above ``simulation.memory_limit_gb``,
naming the field that drives the largest part.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

from ..errors import FieldError

__all__ = ['BASELINE_BYTES', 'CrossingSize', 'MemoryEstimate', 'check_memory', 'check_record_memory',
           'estimate_memory', 'modal_analysis_bytes', 'process_rss_bytes', 'record_bytes', 'runtime_bytes',
           'with_histories_output']

F64 = 8
BASELINE_BYTES = 300 * 2**20        # interpreter, numpy, scipy, numba and the kernels, where /proc is absent
RUNTIME_BYTES = 256 * 2**20         # what a run loads beyond a build: the compiled kernels, plotting
BLOCK_BYTES = 100 * 2**20           # the engine's scratch blocks (mode ordinates, flexibility blocks)
DENSE_LIMIT = 600                   # DOFs: vbi_twin.model.modes uses the dense solver up to this


@dataclass(frozen=True)
class CrossingSize:
    """Sizes that set the memory of one crossing (counts; steps are time samples, steps + 1)."""

    n_dof: int                      # free FE DOFs (0 for imported modes)
    n_modes_all: int                # computed / imported modes
    n_modes: int                    # integrated (selected) modes
    n_samples: int                  # time samples of the crossing
    n_contacts: int
    n_states: int                   # vehicle state size (2 × DOFs)
    n_points: int                   # DAF reference point + field points (deck nodes)
    n_sensors: int = 0
    pre_run_samples: int = 0        # time samples of the MPS pre-run (0: no pre-run)
    road_samples: int = 0           # samples of a generated road profile, all tracks


@dataclass(frozen=True)
class MemoryEstimate:
    """Estimated peak memory: ``phases`` maps each phase to its arrays and their bytes; the peak is the
    baseline plus the largest phase."""

    phases: dict[str, dict[str, int]] = field(default_factory=dict)
    baseline: int = field(default_factory=lambda: process_rss_bytes() + runtime_bytes())
    size: CrossingSize | None = None

    @property
    def parts(self) -> dict[str, int]:
        """Bytes of each phase."""
        return {name: sum(arrays.values()) for name, arrays in self.phases.items()}

    @property
    def largest(self) -> str:
        """The phase with the most bytes."""
        parts = self.parts
        return max(parts, key=parts.__getitem__)

    @property
    def largest_array(self) -> str:
        """The largest array kind of the largest phase."""
        arrays = self.phases[self.largest]
        return max(arrays, key=arrays.__getitem__)

    @property
    def peak(self) -> int:
        """Baseline (the process's resident memory when estimated, and what a run still loads) plus the
        largest phase, bytes."""
        return self.baseline + max(self.parts.values(), default=0)

    @property
    def peak_gb(self) -> float:
        """:attr:`peak` in GB (10⁹ bytes)."""
        return self.peak / 1e9


def process_rss_bytes() -> int:
    """Resident memory of this process now, bytes (BASELINE_BYTES where /proc is not available)."""
    try:
        with open('/proc/self/statm', encoding='ascii') as statm:
            return int(statm.read().split()[1]) * os.sysconf('SC_PAGE_SIZE')
    except (OSError, ValueError, IndexError):
        return BASELINE_BYTES


def runtime_bytes() -> int:
    """RUNTIME_BYTES unless this process has already loaded the compiled step kernel."""
    from ..model import step_kernels
    return 0 if step_kernels.run_steps.signatures else RUNTIME_BYTES


def modal_analysis_bytes(n_dof: int, n_modes: int) -> int:
    """The eigen-solution of an FE beam with n_dof free DOFs for n_modes modes."""
    if n_dof <= DENSE_LIMIT:
        return 4 * n_dof * n_dof * F64                     # K, M dense, the shifted copy, eigenvectors
    return 12 * n_dof * F64 * 10 + 6 * n_dof * n_modes * F64   # banded LU factor, Lanczos basis, modes


def estimate_memory(size: CrossingSize, streamed: bool = False) -> MemoryEstimate:
    """Peak bytes of each phase of building and running a crossing of this size, by array kind;
    ``streamed``: run segment by segment (``scenario.streamed``), the histories never whole."""
    s = size
    # FE static influence lines: the (DOFs, points) solution with its right-hand side and solve scratch, and
    # their Hermite fields ([w, w', θ] at every node per point, built when first evaluated, with a copy while
    # built): 300 spans × 20 elements (12,000 DOFs, 6,003 points) peaked at 3.10 GB, 2.34 GB estimated without
    lines = 6 * s.n_points * s.n_points * F64 if s.n_dof else 0
    static = {'static flexibility': 3 * s.n_dof * s.n_points * F64 + lines, 'road profile': 8 * s.road_samples * F64}
    phases: dict[str, dict[str, int]] = {}
    if s.n_dof:
        phases['modal analysis'] = {'modal analysis': modal_analysis_bytes(s.n_dof, s.n_modes_all)}
    if s.pre_run_samples:
        phases['mode selection pre-run'] = {
            'pre-run modal history': 7 * s.pre_run_samples * s.n_modes_all * F64,
            'contact paths': 10 * s.pre_run_samples * s.n_contacts * F64, 'scratch blocks': BLOCK_BYTES}
    if s.n_samples and streamed:
        # whole-crossing arrays: times, contact paths, road and speed under the contacts, on-deck masks; one
        # segment of the engine (CHUNK_BYTES of ordinates and slopes, the segment's histories) and of the
        # post-processing blocks; the reference histories kept for a plot
        from ..model.coupling import CHUNK_BYTES
        segment = CHUNK_BYTES // max(1, s.n_contacts * s.n_modes * 8 * 4)
        rows = min(s.n_samples, segment)
        phases['crossing (streamed)'] = {
            **static, 'contact paths': (6 * s.n_contacts + 3) * s.n_samples * F64,
            'modal history': 3 * rows * (6 * s.n_modes + 2 * s.n_states + 6 * s.n_contacts) * F64,
            'scratch blocks': CHUNK_BYTES + 3 * BLOCK_BYTES}
    elif s.n_samples:
        phases['crossing'] = {**static,
                              'modal history': s.n_samples * (6 * s.n_modes + 2 * s.n_states) * F64,
                              'contact paths': 10 * s.n_samples * s.n_contacts * F64, 'scratch blocks': BLOCK_BYTES}
        phases['DAF field and peaks'] = {**static,
                                         'modal history': s.n_samples * (3 * s.n_modes + s.n_states) * F64,
                                         'contact paths': 5 * s.n_samples * s.n_contacts * F64,
                                         'DAF field': s.n_samples * (s.n_modes + 4) * F64,
                                         'scratch blocks': 2 * BLOCK_BYTES}
    return MemoryEstimate(phases, size=size)


def with_histories_output(estimate: MemoryEstimate, n_columns: int, npz: bool) -> MemoryEstimate:
    """``estimate`` with the phase of writing ``n_columns`` time histories (``simulate --out``; an NPZ
    file also holds the modal coordinates) while the result is alive."""
    s = estimate.size
    assert s is not None
    phase = {'modal history': s.n_samples * ((6 if npz else 3) * s.n_modes + s.n_states) * F64,
             'contact paths': 5 * s.n_samples * s.n_contacts * F64,
             'time histories': 2 * n_columns * s.n_samples * F64}
    return MemoryEstimate({**estimate.phases, 'writing --out': phase}, baseline=estimate.baseline, size=s)


def record_bytes(duration_s: float, dt: float, rate_hz: float, n_sensors: int, n_modes: int) -> int:
    """Memory of a synthetic record (``bag synth --duration``, ``analysis.synth.synth_record``) beyond the
    process: it holds whole-record arrays, about 10 float64 per sensor per twin step (the deck
    accelerations, their anti-alias filtering and resampling) and, per bag sample, the ambient modal
    histories (5 per mode), the sensor series with noise and bias (16 per sensor) and the stamps and
    positions. Measured on ss25_sprung_mass (2 sensors, 4 modes, 1280 steps/s, 128 Hz): 188 kB per s of
    record (464 MB peak at 900 s, 633 MB at 1800 s); this gives 270 kB/s."""
    per_second = (n_sensors * 10 / dt + rate_hz * (16 * n_sensors + 5 * n_modes + 8)) * F64
    return int(duration_s * per_second)


def check_record_memory(duration_s: float, dt: float, rate_hz: float, n_sensors: int, n_modes: int,
                        limit_gb: float) -> None:
    """FieldError on ``--duration`` when this process plus a record of ``duration_s`` s (:func:`record_bytes`)
    exceeds ``limit_gb`` (GB, simulation.memory_limit_gb), naming the longest record that fits."""
    base = process_rss_bytes() + runtime_bytes()
    need = base + record_bytes(duration_s, dt, rate_hz, n_sensors, n_modes)
    if need <= limit_gb * 1e9:
        return
    longest = max(0.0, (limit_gb * 1e9 - base) / max(1, record_bytes(1.0, dt, rate_hz, n_sensors, n_modes)))
    raise FieldError('--duration', f'a record of {duration_s:g} s needs about {need / 1e9:.3g} GB of memory '
                                   f'({n_sensors} sensors, twin step {dt:.3g} s, {rate_hz:g} Hz), above '
                                   f'simulation.memory_limit_gb = {limit_gb:g}: record at most {longest:.0f} s, '
                                   'or raise simulation.memory_limit_gb')


_ADVICE = {   # array kind -> (the field to change, what to do)
    'modal analysis': ('modes.count', 'fewer modes (modes.count) or elements (bridge.elements_per_span)'),
    'pre-run modal history': ('modes.count', 'fewer computed modes (modes.count), or modes.selection all or list'),
    'modal history': ('simulation.dt', 'fewer steps (a larger simulation.dt or a smaller steps_per_period, a '
                                       'shorter duration) or fewer modes (modes.count, modes.threshold)'),
    'contact paths': ('simulation.dt', 'fewer steps (a larger simulation.dt or a smaller steps_per_period) or '
                                       'fewer vehicles'),
    'DAF field': ('bridge.elements_per_span', 'fewer deck nodes (bridge.elements_per_span: the DAF field is '
                                              'evaluated at every node) or fewer steps (simulation.dt)'),
    'static flexibility': ('bridge.elements_per_span', 'fewer elements (bridge.elements_per_span)'),
    'road profile': ('road.n_max', 'a lower road.n_max (the road is sampled at 1/(20 n_max) m)'),
    'scratch blocks': ('simulation.memory_limit_gb', 'a limit of at least 0.5 GB'),
    'time histories': ('--out', 'fewer sensors or steps, or simulate without --out'),
}


def check_memory(estimate: MemoryEstimate, limit_gb: float, dt_given: bool = True) -> None:
    """FieldError when the estimated peak exceeds ``limit_gb`` (GB), naming the field that drives the
    largest array kind of the largest phase."""
    if estimate.peak_gb <= limit_gb:
        return
    phase, kind = estimate.largest, estimate.largest_array
    field_name, advice = _ADVICE[kind]
    if field_name == 'simulation.dt' and not dt_given:
        field_name = 'simulation.steps_per_period'
    raise FieldError(field_name, f'the crossing needs about {estimate.peak_gb:.3g} GB of memory ({phase}: {kind} '
                                 f'{estimate.phases[phase][kind] / 1e9:.3g} GB), above simulation.memory_limit_gb = '
                                 f'{limit_gb:g}: use {advice}, or raise simulation.memory_limit_gb')
