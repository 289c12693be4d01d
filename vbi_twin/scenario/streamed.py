"""A crossing of any length in bounded memory: :func:`run_streamed`.

The engine runs segment by segment (``coupling.simulate_segments``); everything :func:`~.builder.run`
derives from the whole histories is folded in as the segments arrive:

- the peaks and the DAF at the reference point and along the deck: running maxima over the same fixed
  blocks of steps as ``response.point_response`` (each block with its two samples before and one after,
  held back until they have run), and the quasi-static peaks, which need no simulated sample;
- the modal participation (MPN, DAC): the running sum of ξ² over the steps, in step order;
- the sensor peaks, the coupling statistics (iterations, lift-off) and the histories of ``simulate --out``,
  segment by segment.

So the numbers equal :func:`~.builder.run`'s bit for bit (``test/test_streamed.py``), while memory holds
one segment, one block and the contact paths (8 bytes per step and contact, a few arrays): a sink
(:class:`HistorySink`) receives the history rows, every ``decimate``-th step, and the reference histories
kept for a plot are thinned to at most :data:`PLOT_SAMPLES`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from ..model import response as resp
from ..model.coupling import simulate_segments
from ..model.results import SimulationResult
from .builder import (
    BuiltScenario,
    CrossingOutcome,
    FieldResponse,
    SensorPeaks,
    crossing_segments,
    gauge_values,
    segment_of,
    sensor_histories,
)

__all__ = ['PLOT_SAMPLES', 'HistorySink', 'history_columns', 'run_streamed']

PLOT_SAMPLES = 200_000          # reference-point samples kept for a plot (every k-th step)


class HistorySink(Protocol):
    """Receives the history rows of a streamed crossing, in step order."""

    def write(self, columns: dict[str, np.ndarray]) -> None:
        """Rows of every column (same length each; the names as :func:`history_columns` gives them)."""


def history_columns(built: BuiltScenario, seg: SimulationResult, w_reference: np.ndarray,
                    w_static: np.ndarray, modal: bool = False,
                    sensors: dict[str, tuple[np.ndarray, ...]] | None = None,
                    gauges: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The named time histories of ``simulate --out`` (SI units) for one piece of a crossing
    (``crossing_segments``); with ``modal`` also the modal coordinates ``xi``, ``xi_dot``, ``xi_ddot``
    (rows × modes); ``sensors``, ``gauges``: the piece's ``sensor_histories`` and ``gauge_values`` if
    already evaluated."""
    cols: dict[str, np.ndarray] = {'t_s': seg.t, 'w_reference_m': w_reference, 'w_static_reference_m': w_static}
    for name, (w, v, a) in (sensor_histories(built, seg) if sensors is None else sensors).items():
        cols[f'w_{name}_m'] = w
        cols[f'v_{name}_m_s'] = v
        cols[f'a_{name}_m_s2'] = a
    if built.gauges is not None:
        values = gauge_values(built, seg) if gauges is None else gauges
        for j, name in enumerate(built.gauges.names):
            unit = 'strain_{}' if built.gauges.kind[j] == 'strain' else 'w_{}_m'
            cols[unit.format(name)] = values[:, j]
    vehicle = built.traffic.combined
    for j, name in enumerate(vehicle.contact_names):
        cols[f'x_{name}_m'] = seg.contact_x[:, j]
        cols[f'force_{name}_N'] = seg.contact_force[:, j]
    for j, name in enumerate(vehicle.dof_names):
        cols[f'd_{name}'] = seg.vehicle_d[:, j]
        cols[f'v_{name}'] = seg.vehicle_v[:, j]
        cols[f'a_{name}'] = seg.vehicle_a[:, j]
    cols['iterations'] = seg.iterations.astype(float)
    if modal:
        cols.update(xi=seg.xi, xi_dot=seg.xi_dot, xi_ddot=seg.xi_ddot)
    return cols


@dataclass
class _Window:
    """The last samples of the crossing that a pending block still needs (arrays by name, from ``start``)."""

    start: int = 0
    arrays: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def stop(self) -> int:
        return self.start + (len(self.arrays['t']) if self.arrays else 0)

    def extend(self, seg: SimulationResult) -> None:
        new = {'t': seg.t, 'xi': seg.xi, 'xi_dot': seg.xi_dot, 'contact_x': seg.contact_x,
               'contact_force': seg.contact_force}
        self.arrays = ({k: np.concatenate([self.arrays[k], v]) for k, v in new.items()} if self.arrays
                       else {k: np.array(v) for k, v in new.items()})

    def drop_before(self, sample: int) -> None:
        cut = sample - self.start
        if cut > 0:
            self.arrays = {k: v[cut:].copy() for k, v in self.arrays.items()}
            self.start = sample

    def view(self, sl: slice) -> dict[str, np.ndarray]:
        lo, hi = sl.start - self.start, sl.stop - self.start
        return {k: v[lo:hi] for k, v in self.arrays.items()}


class _Rows:
    """The engine's segments held until the reference histories (which lag by up to a block) reach them,
    then cut into the pieces of ``crossing_segments`` whose histories are evaluated, folded into the sensor
    peaks and handed on, whole pieces in step order."""

    def __init__(self, built: BuiltScenario, nt: int, emit: Callable[[int, SimulationResult, dict], None]) -> None:
        self.pieces = crossing_segments(built, nt)
        self.emit = emit
        self.segments: list[tuple[int, SimulationResult]] = []
        self.reference: dict[str, list[np.ndarray]] = {'w_reference_m': [], 'w_static_reference_m': []}
        self.start = 0           # sample of the first value held in ``reference``
        self.ready = dict.fromkeys(self.reference, 0)
        self.next_piece = 0

    def add_segment(self, lo: int, seg: SimulationResult) -> None:
        self.segments.append((lo, seg))

    def add(self, name: str, values: np.ndarray) -> None:
        self.reference[name].append(values)
        self.ready[name] += len(values)

    def flush(self) -> None:
        upto = min(self.ready.values())
        joined = {k: (np.concatenate(v) if len(v) > 1 else v[0]) if v else np.empty(0)
                  for k, v in self.reference.items()}
        while self.next_piece < len(self.pieces) and self.pieces[self.next_piece].stop <= upto:
            piece = self.pieces[self.next_piece]
            lo, seg = next((lo, seg) for lo, seg in self.segments if lo <= piece.start < lo + seg.t.size)
            part = segment_of(seg, slice(piece.start - lo, piece.stop - lo))
            values = {k: v[piece.start - self.start:piece.stop - self.start] for k, v in joined.items()}
            self.emit(piece.start, part, values)
            self.next_piece += 1
        done = self.pieces[self.next_piece].start if self.next_piece < len(self.pieces) else upto
        self.reference = {k: [v[done - self.start:].copy()] for k, v in joined.items()}
        self.start = done
        self.segments = [(lo, seg) for lo, seg in self.segments if lo + seg.t.size > done]


def run_streamed(built: BuiltScenario, sink: HistorySink | None = None, decimate: int = 1, modal: bool = False,
                 progress: bool = False) -> CrossingOutcome:
    """Simulate the crossing of ``built`` segment by segment, folding the DAF, peaks, participation and
    statistics in as it runs (the numbers of :func:`~.builder.run`, bit for bit) and writing every
    ``decimate``-th step's histories to ``sink`` (with the modal coordinates if ``modal``). The outcome has
    ``result`` None; its ``dynamic_history``/``static_history`` are the reference histories at every k-th
    step (``history_t``), k = max(decimate, steps / PLOT_SAMPLES)."""
    import time

    if decimate < 1:
        raise ValueError(f'decimate must be >= 1, got {decimate}')
    sim = built.scenario.simulation
    t0 = time.perf_counter()
    nt = int(round(built.duration / built.dt)) + 1
    vehicle = built.traffic.combined
    pts = built.static_points
    peaks = resp.PointPeaks(built.bridge, built.static, pts[:, 0], pts[:, 1], nt, vehicle.n_contacts,
                            history_points=1)
    blocks = peaks.blocks()
    static_blocks = resp.time_blocks(nt, 8 * pts.shape[0] * 8)
    plot_every = max(decimate, math.ceil(nt / PLOT_SAMPLES))
    field_x = built.field_x
    y_field = float(pts[0, 1])
    field_phi = built.bridge.shapes.values(field_x, np.full(field_x.size, y_field))
    kept_t: list[np.ndarray] = []
    kept_dynamic: list[np.ndarray] = []
    kept_static: list[np.ndarray] = []

    sensors = SensorPeaks(built)

    def emit(first: int, piece: SimulationResult, reference: dict[str, np.ndarray]) -> None:
        index = np.arange(first, first + piece.t.size)
        keep = index % plot_every == 0
        kept_t.append(piece.t[keep])
        kept_dynamic.append(reference['w_reference_m'][keep])
        kept_static.append(reference['w_static_reference_m'][keep])
        histories, gauges = sensor_histories(built, piece), gauge_values(built, piece)
        sensors.fold(histories, gauges)
        pick = index % decimate == 0
        if sink is not None and pick.any():
            columns = history_columns(built, piece, reference['w_reference_m'], reference['w_static_reference_m'],
                                      modal, histories, gauges)
            sink.write({k: v[pick] for k, v in columns.items()})

    rows = _Rows(built, nt, emit)
    window = _Window()
    square_sum = np.zeros(built.bridge.n_modes)
    contact_y = None
    next_block = next_static = 0
    t_all = np.arange(nt) * built.dt
    iterations_sum = iterations_max = not_converged = lift_off = lo = 0
    for seg in simulate_segments(built.bridge, built.traffic, built.dt, built.duration, method=sim.method,
                                 tol=sim.tol, max_iter=sim.max_iter, relax=sim.relax, progress=progress):
        contact_y = seg.contact_y
        square_sum = np.sum(np.vstack([square_sum[None], seg.xi**2]), axis=0)
        rows.add_segment(lo, seg)
        its = seg.iterations if lo > 0 else seg.iterations[1:]
        forces = seg.contact_force if lo > 0 else seg.contact_force[1:]
        iterations_sum += int(np.sum(np.abs(its)))
        iterations_max = max(iterations_max, int(np.max(np.abs(its)))) if its.size else iterations_max
        not_converged += int(np.sum(its < 0))
        lift_off += int(np.sum(np.any(forces < 0, axis=1)))
        window.extend(seg)
        while next_static < len(static_blocks) and static_blocks[next_static].start < window.stop:
            b = static_blocks[next_static]
            rows.add('w_static_reference_m', resp.quasi_static_response(built.static, built.traffic, t_all[b])[:, 0])
            next_static += 1
        while next_block < len(blocks) and blocks[next_block][1].stop <= window.stop:
            b, ext = blocks[next_block]
            a = window.view(ext)
            rows.add('w_reference_m', peaks.block(b, ext, a['t'], a['xi'], a['xi_dot'], a['contact_x'], contact_y,
                                                  a['contact_force'])[:, 0])
            next_block += 1
            if next_block < len(blocks):
                window.drop_before(blocks[next_block][1].start)
        rows.flush()
        lo += seg.t.size
    rows.flush()
    t1 = time.perf_counter()
    point = peaks.finish(built.traffic, float(t_all[0]), float(t_all[-1]))
    part = resp.modal_participation(None, field_phi, mean_square=square_sum / nt)
    amplitude = resp.displacement_amplitude(part.mpn_field, built.bridge.modal_mass, built.bridge.omega,
                                            built.vehicle_omega, built.bridge.zeta)
    ref_index = int(np.argmin(np.abs(field_x - built.daf_point[0])))
    dac = resp.dac(amplitude, ref_index)
    field_daf = point.daf[1:]
    steps = nt - 1
    coupling: dict[str, Any] = {
        'method': sim.method, 'iterations_mean': float(iterations_sum) / steps if steps else 0.0,
        'iterations_max': int(iterations_max), 'not_converged_steps': int(not_converged),
        'lift_off_steps': int(lift_off), 'converged': not_converged == 0}
    t2 = time.perf_counter()
    return CrossingOutcome(
        built=built, result=None, daf=float(point.daf[0]), max_dynamic_m=float(point.max_dynamic[0]),
        max_static_m=float(point.max_static[0]),
        field=FieldResponse(x=field_x, y=y_field, max_dynamic=point.max_dynamic[1:],
                            max_static=point.max_static[1:], daf=field_daf, dac=dac,
                            corrected_daf=resp.corrected_daf(field_daf, dac), mpn=part.mpn),
        static_history=np.concatenate(kept_static), dynamic_history=np.concatenate(kept_dynamic),
        history_t=np.concatenate(kept_t), timings={'simulate': t1 - t0, 'post': t2 - t1},
        streamed={'coupling': coupling, 'sensors': sensors.values(), 'n_steps': steps, 'decimate': int(decimate),
                  'plot_every': int(plot_every)})


class CsvSink:
    """History rows as CSV text into an open binary file: a header of the column names, then one line per
    row (``%.10g``), written as they arrive."""

    def __init__(self, handle: Any) -> None:
        self.handle = handle
        self.names: list[str] | None = None

    def write(self, columns: dict[str, np.ndarray]) -> None:
        """Append rows (the scalar columns; the modal coordinates are not written to CSV)."""
        if self.names is None:
            self.names = [k for k, v in columns.items() if np.ndim(v) == 1]
            self.handle.write((','.join(self.names) + '\n').encode('latin1'))
        table = np.column_stack([columns[n] for n in self.names])
        np.savetxt(self.handle, table, delimiter=',', fmt='%.10g')

    def close(self, extra: dict[str, np.ndarray] | None = None) -> None:
        """Nothing left to write (a CSV holds the rows only)."""


class NpzSink:
    """History rows into an ``.npz`` archive (one array per column, rows × modes for the modal coordinates):
    each column is appended to a raw file in ``scratch`` (a folder) as it arrives, and the archive (deflate)
    is assembled on :meth:`close`, copying in blocks, so no column is ever whole in memory."""

    COPY_BYTES = 16 * 2**20

    def __init__(self, handle: Any, scratch: str) -> None:
        from pathlib import Path
        self.handle = handle
        self.scratch = Path(scratch)
        self.files: dict[str, Any] = {}
        self.shapes: dict[str, tuple[int, ...]] = {}

    def write(self, columns: dict[str, np.ndarray]) -> None:
        """Append rows of every column."""
        for name, values in columns.items():
            key = name.replace('.', '_')
            values = np.ascontiguousarray(values, dtype=np.float64)
            if key not in self.files:
                self.files[key] = open(self.scratch / f'{len(self.files)}.raw', 'wb')  # noqa: SIM115
                self.shapes[key] = (0, *values.shape[1:])
            self.files[key].write(values.tobytes())
            self.shapes[key] = (self.shapes[key][0] + values.shape[0], *values.shape[1:])

    def close(self, extra: dict[str, np.ndarray] | None = None) -> None:
        """Write the archive: the streamed columns, then ``extra`` (small arrays kept whole)."""
        import zipfile
        with zipfile.ZipFile(self.handle, 'w', compression=zipfile.ZIP_DEFLATED, allowZip64=True) as archive:
            for key, raw in self.files.items():
                raw.close()
                header = {'descr': '<f8', 'fortran_order': False, 'shape': self.shapes[key]}
                with archive.open(f'{key}.npy', 'w', force_zip64=True) as entry, open(raw.name, 'rb') as src:
                    np.lib.format.write_array_header_2_0(entry, header)
                    while block := src.read(self.COPY_BYTES):
                        entry.write(block)
            for key, value in (extra or {}).items():
                with archive.open(f'{key.replace(".", "_")}.npy', 'w', force_zip64=True) as entry:
                    np.lib.format.write_array(entry, np.asarray(value), allow_pickle=False)
