"""Comparison figure: per sensor a time-history overlay and a PSD overlay (matplotlib, Agg)."""

from __future__ import annotations

import os
from pathlib import Path

from vbi_twin.analysis.compare import ComparisonResult, SensorComparison
from vbi_twin.atomic import atomic_write


def plot_comparison(result: ComparisonResult, out: str | os.PathLike[str]) -> Path:
    """Write the figure to ``out`` (PNG, atomically) and return its path."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    rows: list[SensorComparison] = list(result.sensors.values())
    if result.vehicle is not None:
        rows.append(result.vehicle)
    fig, axes = plt.subplots(len(rows), 2, figsize=(12, 3.0 * len(rows)), squeeze=False)
    band = f'low-pass {result.lowpass_hz:g} Hz' if result.lowpass_hz else 'unfiltered'
    if result.highpass_hz:
        band += f', high-pass {result.highpass_hz:g} Hz'
    label = 'bag (SYNTHETIC)' if result.synthetic else 'bag'
    for (ax_t, ax_f), s in zip(axes, rows, strict=True):
        ax_t.plot(s.plot_t, s.plot_bag, lw=0.8, label=label)
        ax_t.plot(s.plot_t, s.plot_twin, lw=0.8, label='twin', alpha=0.85)
        ax_t.set_xlabel('bag time (s)')
        ax_t.set_ylabel('vertical accel. (m/s²)')
        ax_t.set_title(f'{s.name}: r = {s.correlation:.3f}, NRMSE = {s.nrmse:.3f}, lag = {s.lag_s:.3f} s',
                       fontsize=9)
        ax_t.legend(fontsize=8, loc='upper right')
        ax_t.grid(alpha=0.3)
        positive = (s.psd_bag > 0) & (s.psd_twin > 0)
        if positive.any():
            ax_f.semilogy(s.psd_freqs[positive], s.psd_bag[positive], lw=0.8, label=label)
            ax_f.semilogy(s.psd_freqs[positive], s.psd_twin[positive], lw=0.8, label='twin', alpha=0.85)
            top = float(max(s.psd_bag.max(), s.psd_twin.max()))
            ax_f.set_ylim(top * 1e-8, top * 3.0)          # 80 dB below the strongest peak
        for f in s.dominant_frequencies_hz[:3]:
            ax_f.axvline(f, color='0.5', lw=0.6, ls='--')
        fmax = result.lowpass_hz * 1.25 if result.lowpass_hz else s.rate_hz / 2
        ax_f.set_xlim(0.0, min(fmax, s.rate_hz / 2))
        ax_f.set_xlabel('frequency (Hz)')
        ax_f.set_ylabel('PSD ((m/s²)²/Hz)')
        peaks = ', '.join(f'{f:.2f}' for f in s.dominant_frequencies_hz[:3])
        ax_f.set_title(f'{s.name}: Welch PSD ({band}); peaks {peaks} Hz', fontsize=9)
        ax_f.legend(fontsize=8, loc='upper right')
        ax_f.grid(alpha=0.3, which='both')
    fig.suptitle(f'{Path(result.bag).name} vs twin of {result.scenario}', fontsize=10)
    fig.tight_layout()
    try:
        return atomic_write(out, lambda handle: fig.savefig(handle, dpi=110, format='png'))
    finally:
        plt.close(fig)
