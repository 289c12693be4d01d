"""The ``track --plot`` figure: frequencies and stiffness over time with temperature, and the novelty chart."""

from __future__ import annotations

import io as _io
import os
from pathlib import Path

import numpy as np

from vbi_twin.analysis.tracking import TrackReport
from vbi_twin.atomic import atomic_write_bytes


def plot_tracking(report: TrackReport, out: str | os.PathLike[str]) -> Path:
    """Write the figure to ``out`` (PNG, atomically): per tracked mode its frequency (± σ) by record with the
    reference regression's prediction, the temperature and stiffness scale, and the novelty against the
    threshold (alarms in red, the reference period shaded)."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    rows = report.rows
    k = np.arange(len(rows))
    temp = np.array([r['temperature_c'] for r in rows], float)
    fig, axes = plt.subplots(report.n_modes + 2, 1, figsize=(11, 2.2 * (report.n_modes + 2)), sharex=True)
    t = np.nan_to_num(temp) if report.model.with_temperature else np.zeros_like(temp)
    for i in range(report.n_modes):
        ax = axes[i]
        f = np.array([r[f'f{i + 1}_hz'] for r in rows], float)
        s = np.array([r[f'f{i + 1}_std_hz'] for r in rows], float)
        ax.errorbar(k, f, yerr=np.nan_to_num(s), fmt='o', ms=3, color='tab:blue', label='identified ± σ')
        if report.chart == 'frequencies':
            ax.plot(k, report.model.intercept[i] + report.model.slope[i] * t, color='tab:green', lw=1,
                    label='reference regression on temperature')
        ax.set_ylabel(f'f{i + 1} (Hz)')
        ax.axvspan(-0.5, report.reference - 0.5, color='0.9')
        ax.legend(fontsize=7)
    ax = axes[report.n_modes]
    ax.plot(k, [r['stiffness_scale'] for r in rows], 'o-', ms=3, color='tab:purple')
    if report.chart == 'stiffness':
        ax.plot(k, report.model.intercept[0] + report.model.slope[0] * t, color='tab:green', lw=1)
    ax.set_ylabel('stiffness scale')
    twin = ax.twinx()
    twin.plot(k, temp, color='tab:orange', lw=1)
    twin.set_ylabel('temperature (°C)')
    ax = axes[-1]
    novelty = np.array(report.novelty, float)
    alarm = novelty > np.array(report.thresholds, float)
    ax.semilogy(k, novelty, 'o-', ms=3, color='tab:blue')
    ax.semilogy(k[alarm], novelty[alarm], 'o', color='tab:red', label='alarm')
    ax.axhline(report.threshold, color='tab:red', ls='--', lw=1,
               label=f'threshold ({report.false_alarm:g} false alarms per record)')
    ax.axvspan(-0.5, report.reference - 0.5, color='0.9')
    ax.set_ylabel('novelty (mean z²)')
    ax.set_xlabel('record')
    ax.legend(fontsize=7)
    fig.tight_layout()
    buf = _io.BytesIO()
    fig.savefig(buf, format='png', dpi=100)
    plt.close(fig)
    return atomic_write_bytes(out, buf.getvalue())
