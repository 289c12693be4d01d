"""The ``bag events --plot`` figure: the whole record with the events marked, then each event's fit."""

from __future__ import annotations

import io as _io
import os
from pathlib import Path

import numpy as np

from vbi_twin.analysis.events import EventsReport
from vbi_twin.atomic import atomic_write_bytes

MAX_EVENT_ROWS = 8


def plot_events(report: EventsReport, out: str | os.PathLike[str]) -> Path:
    """Write the figure to ``out`` (PNG, atomically): the record's envelope with each detected event
    shaded and its identified entry marked, and for the first ``MAX_EVENT_ROWS`` events the measured
    and fitted (filtered) accelerations of every sensor."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    shown = report.events[:MAX_EVENT_ROWS]
    fig, axes = plt.subplots(1 + len(shown), 1, figsize=(12, 2.6 * (1 + len(shown))), squeeze=False)
    ax = axes[0, 0]
    if report.overview:
        t, peak = np.array(report.overview).T
        ax.plot(t, peak, lw=0.6, color='0.3', label='largest |a| over the sensors')
    for i, e in enumerate(report.events):
        ax.axvspan(e.detected.t_start_s, e.detected.t_end_s, color='tab:orange' if e.fitted else 'tab:gray',
                   alpha=0.25)
        if not e.fitted:
            ax.annotate(f'{i}: not fitted (excluded samples)', (e.detected.t_start_s, 1.0),
                        xycoords=('data', 'axes fraction'), fontsize=7, va='top', rotation=90)
            continue
        ax.axvline(e.t_enter_s, color='tab:red', lw=0.8)
        ax.annotate(f'{i}: {e.speed_m_s:.1f} m/s, {e.mass_kg / 1000:.1f} t', (e.t_enter_s, 1.0),
                    xycoords=('data', 'axes fraction'), fontsize=7, va='top', rotation=90)
    label = ' (SYNTHETIC)' if report.synthetic else ''
    ax.set_title(f'{Path(report.bag).name}{label}: {len(report.events)} events '
                 f'(shaded: detector; red: identified entry)', fontsize=9)
    ax.set_xlabel('bag time (s after the first IMU stamp)')
    ax.set_ylabel('m/s²')
    ax.grid(alpha=0.3)
    for row, (i, e) in enumerate(zip(range(len(shown)), shown, strict=True), start=1):
        ax = axes[row, 0]
        fit = e.fit if e.fit is not None else e.load_fit
        if fit is None:
            ax.set_title(f'event {i}: not fitted, {e.excluded_s:.3f} s of its window excluded', fontsize=8)
            continue
        if fit.t.size:
            for j, name in enumerate(report.sensors):
                line = ax.plot(fit.t, fit.measured[j], lw=0.7, label=f'{name} bag')[0]
                ax.plot(fit.t, fit.fitted[j], lw=0.9, ls='--', color=line.get_color(), label=f'{name} twin')
        ax.axvline(e.t_enter_s, color='tab:red', lw=0.8)
        metrics = ', '.join(f'{s}: r = {e.correlation[s]:.3f}, NRMSE = {e.nrmse[s]:.3f}' for s in report.sensors)
        kind = f'{e.direction}, with {list(e.overlaps_with)}' if e.model == 'moving_load' else f'DAF {e.daf:.3f}'
        ax.set_title(f'event {i}: t_enter = {e.t_enter_s:.3f} ± {e.sigma_t_enter_s:.1e} s, '
                     f'{e.speed_m_s:.2f} ± {e.sigma_speed_m_s:.2g} m/s, {e.mass_kg:.0f} ± {e.sigma_mass_kg:.2g} kg, '
                     f'{kind}; {metrics}', fontsize=8)
        ax.set_ylabel('m/s² (filtered)')
        ax.legend(fontsize=7, loc='upper right', ncol=2)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel('bag time (s after the first IMU stamp)')
    fig.tight_layout()
    buf = _io.BytesIO()
    try:
        fig.savefig(buf, format='png', dpi=100)
    finally:
        plt.close(fig)
    return atomic_write_bytes(out, buf.getvalue())
