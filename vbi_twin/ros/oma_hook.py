"""The monitor's live OMA: external IMU samples → :class:`vbi_twin.analysis.rolling.RollingModes` →
``monitor/modes`` (std_msgs/Float64MultiArray) and one /diagnostics status. Thin: the logic is in analysis/.

``monitor/modes``: ``data`` = [f1, ζ1, f2, ζ2, …] of the tracked bending modes (Hz, damping ratio; NaN:
not identified in that window), ``layout.dim`` = [('mode', n, 2n), ('frequency_hz,damping_ratio', 2, 2)],
one message per analysed window (every ``oma_step_s`` of stream).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from vbi_twin.errors import FieldError

from . import topics
from .node_support import ERROR, OK, WARN

STATUS_WHAT = 'monitor: modes'      # the status name is <namespace>/monitor: modes (TwinNodeMixin.status_name)


def reference_chart(path: str) -> Any:
    """The NoveltyModel of a ``track --chart frequencies --json`` output file (its ``regression``)."""
    from vbi_twin.analysis.tracking import NoveltyModel
    try:
        data = json.loads(Path(path).read_text())
        reg = data['regression']
        if data.get('chart') != 'frequencies':
            raise ValueError('made with --chart stiffness; the live chart needs --chart frequencies')
        return NoveltyModel(np.asarray(reg['intercept_hz'], float), np.asarray(reg['slope_hz_per_c'], float),
                            np.asarray(reg['residual_std_hz'], float), np.asarray(reg['t_mean_c'], float),
                            np.asarray([math.inf if v is None else v for v in reg['t_sxx']], float),
                            np.asarray(reg['n'], float), bool(reg['with_temperature']))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise FieldError('monitor_node.oma_reference', f'{path}: not a track --chart frequencies --json output '
                                                       f'({exc})') from None


class OmaHook:
    """Feeds the monitor's external IMU samples to a RollingModes and publishes what it finds."""

    def __init__(self, node: Any, built: Any, sensors: list[str], values: dict[str, Any]) -> None:
        from vbi_twin.analysis.modes import default_settings, twin_shapes
        from vbi_twin.analysis.rolling import RollingModes
        self.node = node
        self.n = 3
        reference = str(values['oma_reference'])
        chart = reference_chart(reference) if reference else None
        self.rolling = RollingModes(float(values['oma_rate_hz']), sensors, default_settings(built),
                                    window_s=float(values['oma_window_s']), step_s=float(values['oma_step_s']),
                                    twin_hz=np.asarray(built.bridge.frequencies_hz), n_tracked=self.n,
                                    twin_shapes=twin_shapes(built, sensors), chart=chart)
        self.publisher = node.create_publisher(Float64MultiArray, topics.MODES, topics.MODES_QOS)
        self.last = None

    def push(self, sensor: str, stamp_s: float, a: float) -> None:
        """One external sample (s, m/s² up, constant level included: SSI removes the mean)."""
        for update in self.rolling.push_sample(sensor, stamp_s, a):
            self.last = update
            msg = Float64MultiArray()
            msg.layout.dim = [MultiArrayDimension(label='mode', size=self.n, stride=2 * self.n),
                              MultiArrayDimension(label='frequency_hz,damping_ratio', size=2, stride=2)]
            msg.data = [float(v) for pair in zip(update.frequencies_hz, update.damping, strict=True) for v in pair]
            self.publisher.publish(msg)

    def status(self) -> tuple[str, int, str, dict[str, object], bool]:
        """The /diagnostics entry: OK / WARN / ERROR from the chart (OK with a note before the first window)."""
        u = self.last
        if u is None:
            return self.node.status_name(STATUS_WHAT), OK, 'no window analysed yet', {}, True
        level = {'OK': OK, 'WARN': WARN, 'ERROR': ERROR}[u.level]
        values = {f'f{i + 1}_hz': f'{f:.6f}' for i, f in enumerate(u.frequencies_hz)}
        values.update(novelty=f'{u.novelty:.4f}' if math.isfinite(u.novelty) else 'nan',
                      ambient_s=f'{u.ambient_s:.1f}', t_end_s=f'{u.t_end_s:.3f}')
        return self.node.status_name(STATUS_WHAT), level, u.message, values, True
