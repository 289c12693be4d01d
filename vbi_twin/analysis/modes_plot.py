"""The ``bag modes --plot`` figure: the stabilisation diagram over the FDD spectrum, and the mode shapes."""

from __future__ import annotations

import io as _io
import os
from pathlib import Path
from typing import Any

import numpy as np

from vbi_twin.analysis.modes import ModesReport, twin_shapes
from vbi_twin.atomic import atomic_write_bytes


def plot_modes(report: ModesReport, built: Any, out: str | os.PathLike[str]) -> Path:
    """Write the figure to ``out`` (PNG, atomically): top, every pole of every order (stable ones filled)
    with the identified modes and the twin's frequencies marked, over the first singular value of the FDD
    spectrum; below, each mode's shape at the sensors (± its std) beside the paired twin mode's."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    modes = report.modes
    n_shapes = max(1, len(modes))
    fig = plt.figure(figsize=(12, 4.5 + 2.4 * ((n_shapes + 2) // 3)))
    grid = fig.add_gridspec(1 + (n_shapes + 2) // 3, 3, height_ratios=[1.8] + [1.0] * ((n_shapes + 2) // 3))
    ax = fig.add_subplot(grid[0, :])
    f_lo, f_hi = 0.0, 0.5 * report.oma.fs
    for poles in report.oma.diagram:
        order = np.full(poles.frequency_hz.size, poles.order)
        ax.scatter(poles.frequency_hz[~poles.stable], order[~poles.stable], s=6, marker='.', color='0.7')
        ax.scatter(poles.frequency_hz[poles.stable], order[poles.stable], s=10, marker='o', color='tab:blue')
    for mode in modes:
        ax.axvline(mode.frequency_hz, color='tab:red', lw=0.8)
        ax.annotate(f'{mode.frequency_hz:.3f} Hz\nζ {100 * mode.damping_ratio:.2f} %', (mode.frequency_hz, 1.0),
                    xycoords=('data', 'axes fraction'), fontsize=7, va='top', ha='left')
    for f in report.twin_hz:
        if f < f_hi:
            ax.axvline(f, color='tab:green', lw=0.8, ls=':')
    ax.set_xlim(f_lo, f_hi)
    ax.set_xlabel('frequency (Hz)')
    ax.set_ylabel('model order')
    ax.set_title(f'{Path(report.bag).name}: stabilisation diagram (blue stable, red identified, green dotted the '
                 f'twin), {report.record.ambient_s:.0f} s ambient')
    spec = ax.twinx()
    if report.oma.fdd_s1.size and np.any(report.oma.fdd_s1 > 0):
        spec.semilogy(report.oma.fdd_hz, np.maximum(report.oma.fdd_s1, 1e-30), color='0.3', lw=0.7)
    spec.set_ylabel('FDD first singular value')
    sensors = report.record.sensors
    x = np.array([built.sensors[name][0] for name in sensors])
    phi = twin_shapes(built, sensors)
    order = np.argsort(x)
    for i, mode in enumerate(modes):
        a = fig.add_subplot(grid[1 + i // 3, i % 3])
        std = mode.shape_std if mode.shape_std.size == mode.shape.size else np.zeros_like(mode.shape)
        a.errorbar(x[order], mode.shape[order], yerr=std[order], marker='o', color='tab:red', label='identified')
        j = report.twin_mode[i]
        if j is not None:
            twin = phi[:, j] / np.max(np.abs(phi[:, j]))
            twin = twin * np.sign(twin @ mode.shape or 1.0)
            a.plot(x[order], twin[order], 's--', color='tab:green',
                   label=f'twin mode {j + 1} (MAC {report.mac_twin[i]:.3f})')
        a.axhline(0, color='0.8', lw=0.5)
        a.set_title(f'{mode.frequency_hz:.3f} ± {mode.frequency_std_hz:.3f} Hz', fontsize=9)
        a.set_xlabel('x (m)')
        a.legend(fontsize=7)
    fig.tight_layout()
    buf = _io.BytesIO()
    fig.savefig(buf, format='png', dpi=110)
    plt.close(fig)
    return atomic_write_bytes(out, buf.getvalue())
