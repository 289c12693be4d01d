"""Live OMA on rolling windows: the modes of a modal system under white noise with a transient burst left
out, and the health level against a reference chart."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from vbi_twin.analysis.oma import OmaSettings
from vbi_twin.analysis.rolling import RollingModes
from vbi_twin.analysis.tracking import NoveltyModel

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_oma import SHAPES, ZETAS, modal_white_noise  # noqa: E402

FS = 100.0
SENSORS = ('a', 'b', 'c')
TRUTH = np.array([4.0, 16.0, 36.0])


def _stream(freqs, seed, burst_at_s=None):
    n = int(240 * FS)
    y = modal_white_noise(freqs, ZETAS, SHAPES, FS, n, seed, noise_rms=0.3)
    if burst_at_s is not None:      # a vehicle-like transient: a 4 Hz ring-down 40× the ambient level
        t = np.arange(n) / FS - burst_at_s
        y += np.where(t >= 0, 40 * np.exp(-0.5 * np.clip(t, 0, None)) * np.sin(2 * np.pi * 4 * t), 0)[None, :] \
            * SHAPES[:, :1]
    return y


def _reference_chart(seed=0):
    """A chart from 8 reference windows: the truth plus the scatter OMA gives on 2 minutes (0.3 %)."""
    rng = np.random.default_rng(seed)
    ref = TRUTH * (1 + rng.normal(0, 0.003, (8, 3)))
    return NoveltyModel.fit(np.full(8, np.nan), ref)


def _run(y, chart):
    rolling = RollingModes(FS, SENSORS, OmaSettings(f_min_hz=2.0), window_s=120.0, step_s=60.0,
                           min_ambient_s=60.0, twin_hz=TRUTH, twin_shapes=SHAPES, chart=chart)
    updates = []
    for lo in range(0, y.shape[1], 1000):       # 10 s blocks, as a node would get them
        t = np.arange(lo, min(lo + 1000, y.shape[1])) / FS
        updates.extend(rolling.push_block(t, {s: y[i, lo:lo + 1000] for i, s in enumerate(SENSORS)}))
    return updates


@pytest.mark.slow
def test_rolling_windows_find_the_modes_and_leave_the_burst_out():
    updates = _run(_stream(TRUTH, seed=7, burst_at_s=150.0), _reference_chart())
    assert [round(u.t_end_s) for u in updates] == [120, 180, 240]
    assert updates[0].ambient_s > 115.0                   # before the burst: the whole window
    assert updates[1].ambient_s < 110.0                   # the burst and its margins are masked
    for u in updates:
        assert np.all(np.abs(np.array(u.frequencies_hz) / TRUTH - 1) < 0.01), u.frequencies_hz
        assert u.level == 'OK', u.message
        assert math.isfinite(u.novelty)


def test_a_stiffness_loss_raises_the_health_level():
    updates = _run(_stream(TRUTH * math.sqrt(0.97), seed=8), _reference_chart())
    assert updates and all(u.level == 'ERROR' for u in updates), [u.message for u in updates]


def test_samples_at_their_own_stamps_are_aligned_on_one_grid():
    """Two sensors, jittered stamps, one sample at a time in interleaved order: every grid point k/rate
    both cover comes out once, the linear interpolation of each sensor's samples."""
    from vbi_twin.analysis.rolling import AlignedStreams
    rng = np.random.default_rng(2)
    aligned = AlignedStreams(100.0, ('a', 'b'))
    stamps = {s: np.sort(np.arange(500) / 100.0 + rng.uniform(-0.002, 0.002, 500)) for s in 'ab'}
    signal = {'a': lambda t: 3 * t + 1, 'b': lambda t: -2 * t}     # linear: interpolation is exact
    ts, out = [], {'a': [], 'b': []}
    for i in range(500):
        for s in 'ab':
            block = aligned.push(s, stamps[s][i], signal[s](stamps[s][i]))
            if block is not None:
                ts.append(block[0])
                for name in 'ab':
                    out[name].append(block[1][name])
    t = np.concatenate(ts)
    np.testing.assert_allclose(np.diff(t), 0.01, rtol=1e-9)
    assert t[0] >= max(stamps['a'][0], stamps['b'][0]) - 1e-12 and t.size >= 495
    for name in 'ab':
        np.testing.assert_allclose(np.concatenate(out[name]), signal[name](t), rtol=1e-12, atol=1e-12)
