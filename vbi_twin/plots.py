"""Figures (matplotlib, headless Agg): deflection histories, DAF against speed, the DAF field, MPN.

Each ``draw_*`` function draws on a given Axes; each ``save_*`` function makes a figure and writes a PNG
atomically (temporary file, then ``os.replace``). Deflections are plotted in mm, positive upward (a
loaded deck deflects downward, so histories are negative).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use('Agg')

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from .scenario.loader import atomic_write  # noqa: E402

__all__ = [
    'draw_daf_field', 'draw_daf_vs_speed', 'draw_deflection', 'draw_mpn', 'save_crossing', 'save_daf_field',
    'save_daf_vs_speed', 'save_deflection', 'save_deflection_panels', 'save_figure', 'save_mpn',
]

_DYNAMIC = '#1f4e9c'
_STATIC = '#d1495b'
_CORRECTED = '#2a9d4b'


def save_figure(fig: Figure, path: str | Path, dpi: int = 120) -> Path:
    """Write ``fig`` as PNG to ``path`` atomically and close it."""
    try:
        return atomic_write(path, lambda out: fig.savefig(out, format='png', dpi=dpi))
    finally:
        plt.close(fig)


def _length_unit(peak_m: float) -> tuple[float, str]:
    """(scale, unit) so that a peak of ``peak_m`` metres reads between 0.1 and 1000."""
    if peak_m >= 0.1:
        return 1.0, 'm'
    if peak_m >= 1e-4:
        return 1e3, 'mm'
    return 1e6, 'µm'


def draw_deflection(ax: Axes, t: np.ndarray, dynamic: np.ndarray, static: np.ndarray, title: str = '',
                    x_axis: np.ndarray | None = None, x_label: str = 'time (s)') -> None:
    """Deck displacement at one point (m, + up) against time (or ``x_axis``), dynamic and static."""
    abscissa = np.asarray(t if x_axis is None else x_axis, float)
    dynamic, static = np.asarray(dynamic, float), np.asarray(static, float)
    scale, unit = _length_unit(max(np.max(np.abs(dynamic), initial=0.0), np.max(np.abs(static), initial=0.0)))
    ax.plot(abscissa, scale * dynamic, color=_DYNAMIC, lw=1.4, label='dynamic')
    ax.plot(abscissa, scale * static, color=_STATIC, lw=1.2, ls='--', label='quasi-static')
    ax.axhline(0.0, color='0.6', lw=0.6)
    ax.set_xlabel(x_label)
    ax.set_ylabel(f'displacement ({unit}, + up)')
    if title:
        ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc='lower left')


def draw_daf_vs_speed(ax: Axes, speeds: Sequence[float], series: Mapping[str, Sequence[float]],
                      references: Mapping[str, Sequence[float]] | None = None) -> None:
    """DAF against speed (m/s): one line per series, references as open markers."""
    colors = plt.rcParams['axes.prop_cycle'].by_key()['color']
    for i, (label, values) in enumerate(series.items()):
        ax.plot(speeds, values, '-o', color=colors[i % len(colors)], ms=4, lw=1.4, label=label)
    for i, (label, values) in enumerate((references or {}).items()):
        ax.plot(speeds, values, 's', mfc='none', color=colors[i % len(colors)], ms=8, mew=1.2, label=label)
    ax.set_xlabel('speed (m/s)')
    ax.set_ylabel('DAF (midspan)')
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


def draw_daf_field(ax: Axes, x: np.ndarray, daf: np.ndarray, corrected: np.ndarray,
                   dac: np.ndarray | None = None, length: float | None = None) -> None:
    """DAF and corrected DAF along the deck (NaN where the static response vanishes, at supports)."""
    x = np.asarray(x, float)
    xs = x / length if length else x
    ax.plot(xs, daf, '-', color=_DYNAMIC, lw=1.4, label='DAF (Eq. 12)')
    ax.plot(xs, corrected, '-', color=_CORRECTED, lw=1.6, label='corrected DAF = 1 + (DAF − 1)·DAC')
    ax.axhline(1.0, color='0.6', lw=0.6)
    ax.set_xlabel('x / L' if length else 'x (m)')
    ax.set_ylabel('DAF')
    finite = np.concatenate([np.asarray(daf, float), np.asarray(corrected, float)])
    finite = finite[np.isfinite(finite)]
    if finite.size:
        lo, hi = float(finite.min()), float(np.percentile(finite, 98))
        pad = 0.1 * max(hi - lo, 1e-3)
        ax.set_ylim(min(lo, 1.0) - pad, hi + 3 * pad)
    handles, labels = ax.get_legend_handles_labels()
    if dac is not None:
        twin = ax.twinx()
        (line,) = twin.plot(xs, dac, ':', color='0.35', lw=1.2)
        twin.set_ylabel('DAC (Eq. 14)', color='0.35')
        twin.set_ylim(0, 1.6 * max(1.0, float(np.nanmax(dac))))
        handles.append(line)
        labels.append('DAC (Eq. 14, right axis)')
    ax.grid(alpha=0.3)
    ax.legend(handles, labels, fontsize=8, loc='upper left')


def draw_mpn(ax: Axes, shares: np.ndarray | Mapping[str, np.ndarray], selected: Sequence[int] = (),
             frequencies_hz: np.ndarray | None = None, kinds: Sequence[str] = (), label: str = 'MPN') -> None:
    """Bar chart of modal participation per mode (1-based numbers, log scale, %).

    ``shares`` is one array or a mapping label -> array (grouped bars, e.g. MPS and MPN); the selected
    modes (0-based indices) are shaded and their numbers bold.
    """
    series = dict(shares) if isinstance(shares, Mapping) else {label: np.asarray(shares, float)}
    n = max(np.asarray(v).size for v in series.values())
    numbers = np.arange(1, n + 1)
    width = 0.8 / len(series)
    palette = (_DYNAMIC, _CORRECTED, _STATIC, '0.4')
    smallest = np.inf
    for k, (name, values) in enumerate(series.items()):
        values = np.asarray(values, float)
        offset = (k - (len(series) - 1) / 2) * width
        ax.bar(numbers[:values.size] + offset, 100 * values, width=width, color=palette[k % len(palette)],
               edgecolor='0.25', lw=0.4, label=name, zorder=3)
        positive = values[values > 0]
        if positive.size:
            smallest = min(smallest, float(positive.min()))
    chosen = sorted(int(i) for i in selected)
    for i in chosen:
        ax.axvspan(i + 0.5, i + 1.5, color='#f6e7b4', lw=0, zorder=0)
    ax.set_yscale('log')
    ax.set_ylim(max(1e-4, 50 * smallest) if np.isfinite(smallest) else 1e-4, 300)
    ax.set_xlim(0.4, n + 0.6)
    ax.set_xlabel('mode (shaded: selected)')
    ax.set_ylabel('participation (%)')
    step = 1 if n <= 30 else int(np.ceil(n / 30))
    ticks = numbers[::step]
    if frequencies_hz is not None and n <= 16:
        tags = [f'{m}\n{f:.3g} Hz' + (f'\n{kinds[m - 1][:4]}' if kinds else '')
                for m, f in zip(ticks, np.asarray(frequencies_hz)[ticks - 1], strict=True)]
    else:
        tags = [str(m) for m in ticks]
    ax.set_xticks(ticks, tags, fontsize=7 if frequencies_hz is not None and n <= 16 else 8)
    for tick, m in zip(ax.get_xticklabels(), ticks, strict=True):
        if m - 1 in chosen:
            tick.set_fontweight('bold')
    ax.grid(alpha=0.3, axis='y', zorder=1)
    ax.legend(fontsize=8, loc='upper right')


# --------------------------------------------------------------------------------------------------

def save_deflection(path: str | Path, t: np.ndarray, dynamic: np.ndarray, static: np.ndarray,
                    title: str = '') -> Path:
    """One deflection history, dynamic against quasi-static."""
    fig, ax = plt.subplots(figsize=(7, 4), layout='constrained')
    draw_deflection(ax, t, dynamic, static, title)
    return save_figure(fig, path)


def save_deflection_panels(path: str | Path, panels: Sequence[Mapping], columns: int = 3,
                           suptitle: str = '') -> Path:
    """A grid of deflection histories; each panel maps t, dynamic, static, title (and optional x_axis,
    x_label) as for :func:`draw_deflection`."""
    rows = int(np.ceil(len(panels) / columns))
    fig, axes = plt.subplots(rows, columns, figsize=(4.2 * columns, 3.2 * rows), layout='constrained',
                             squeeze=False, sharey=True)
    for ax, panel in zip(axes.ravel(), panels, strict=False):
        draw_deflection(ax, panel['t'], panel['dynamic'], panel['static'], panel.get('title', ''),
                        panel.get('x_axis'), panel.get('x_label', 'time (s)'))
    for ax in axes.ravel()[len(panels):]:
        ax.set_visible(False)
    if suptitle:
        fig.suptitle(suptitle)
    return save_figure(fig, path)


def save_daf_vs_speed(path: str | Path, speeds: Sequence[float], series: Mapping[str, Sequence[float]],
                      references: Mapping[str, Sequence[float]] | None = None, title: str = '') -> Path:
    """DAF against speed."""
    fig, ax = plt.subplots(figsize=(7, 4.2), layout='constrained')
    draw_daf_vs_speed(ax, speeds, series, references)
    if title:
        ax.set_title(title, fontsize=10)
    return save_figure(fig, path)


def save_daf_field(path: str | Path, x: np.ndarray, daf: np.ndarray, corrected: np.ndarray,
                   dac: np.ndarray | None = None, length: float | None = None, title: str = '') -> Path:
    """DAF and corrected DAF along the deck."""
    fig, ax = plt.subplots(figsize=(7, 4.2), layout='constrained')
    draw_daf_field(ax, x, daf, corrected, dac, length)
    if title:
        ax.set_title(title, fontsize=10)
    return save_figure(fig, path)


def save_mpn(path: str | Path, shares: np.ndarray | Mapping[str, np.ndarray], selected: Sequence[int] = (),
             frequencies_hz: np.ndarray | None = None, kinds: Sequence[str] = (), label: str = 'MPN',
             title: str = '') -> Path:
    """MPN (or MPS) per mode as a bar chart."""
    fig, ax = plt.subplots(figsize=(8, 4.2), layout='constrained')
    draw_mpn(ax, shares, selected, frequencies_hz, kinds, label)
    if title:
        ax.set_title(title, fontsize=10)
    return save_figure(fig, path)


def save_crossing(path: str | Path, t: np.ndarray, dynamic: np.ndarray, static: np.ndarray, x: np.ndarray,
                  daf: np.ndarray, corrected: np.ndarray, dac: np.ndarray | None = None,
                  length: float | None = None, title: str = '') -> Path:
    """One crossing: the reference-point histories (top) and the DAF field along the deck (bottom)."""
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7.5, 7), layout='constrained')
    draw_deflection(top, t, dynamic, static, title)
    draw_daf_field(bottom, x, daf, corrected, dac, length)
    return save_figure(fig, path)
