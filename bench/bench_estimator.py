"""Benchmark of virtual sensing: does the estimator keep pace with four IMUs at 1 kHz?

Lab beam with four IMUs (1/8, 1/4, 1/2, 3/4 span), filter at 1 kHz (every selected mode is a filter
state: 5 modes + 1 load scale + 4 sensor biases = 15 states; 11 without the biases). Measured in one run,
with the bias states (the default) and without them (``bias_std`` 0), as a same-run ratio:

1. the filter alone (``ModalKalmanFilter.step`` with four scalar updates, plus the point outputs), against
   the bare PIM propagation of the same state (``x ← F x``, the same-run baseline): steps per second and
   the real-time factor at 1 kHz, best of ``--repeats`` (wall and this process's CPU time), interleaved;
2. the live node (``estimator_node`` in its own process, real DDS, own domain): four IMU topics published
   at 1 kHz (wall-clock paced) for ``--seconds``; the node's CPU time per second of data (< 1 keeps pace
   on one core), the steps it fused, and how far its last estimate trailed the last sample (wall s); run
   without and then with the bias states.

The load average is printed before and after: the machine is shared, so figures move with its load.
3. the filter with four IMUs and one strain gauge at 200 Hz against the four IMUs alone (same run).

Prints a summary and one JSON object on stdout.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.timing import footer, header, load_average, ratio, time_interleaved  # noqa: E402

LAB = str(ROOT / 'config' / 'lab_beam.yaml')
RATE = 1000.0
SENSORS = ('s1', 's2', 's3', 's4')
SENSOR_SET = ('sensors=[{name: s1, x: 0.27}, {name: s2, x: 0.54}, {name: s3, x: 1.08}, {name: s4, x: 1.62}]')


def _setups():
    """The filter setups with the default bias states and without them (bias_std 0)."""
    from vbi_twin.analysis.estimate import Crossing, EstimateOptions, filter_setup, twin_input
    from vbi_twin.model import kalman
    twin = twin_input(LAB, Crossing(0.0, 0.5, 1.0, 'scenario'), 1 / RATE, (SENSOR_SET,))
    return {label: filter_setup(twin, list(SENSORS), EstimateOptions(overrides=(SENSOR_SET,),
                                                                     noise=kalman.NoiseSettings(bias_std=b)))
            for label, b in (('bias', kalman.NoiseSettings.bias_std), ('no_bias', 0.0))}


def filter_throughput(n_steps: int, repeats: int) -> dict[str, float]:
    from vbi_twin.model import kalman
    setups = _setups()
    rng = np.random.default_rng(0)
    z = rng.normal(0.0, 1e-3, (n_steps, len(SENSORS)))
    npts = len(setups['bias'].points)
    out = [np.zeros(npts) for _ in range(4)]
    cpu: dict[str, list[float]] = {}

    def timed(name, fn):
        def run() -> None:
            c0 = time.process_time()
            fn()
            cpu.setdefault(name, []).append(time.process_time() - c0)
        return run

    def run_filter(setup) -> None:
        kf = kalman.ModalKalmanFilter(setup.model, setup.load, np.full(len(SENSORS), 1e-6))
        for k in range(n_steps):
            kf.step(z[k])
            kf.outputs(*out)

    model, load = setups['bias'].model, setups['bias'].load
    F = kalman.initial_transition(model)

    def run_propagation() -> None:
        x, y = model.x0.copy(), np.zeros(model.n)
        for k in range(n_steps):
            model.fill_transition(load, k, F)
            np.matmul(F, x, out=y)
            x, y = y, x

    for setup in setups.values():
        run_filter(setup)                            # compile / warm up
    t = time_interleaved({'filter': timed('filter', lambda: run_filter(setups['bias'])),
                          'filter_no_bias': timed('filter_no_bias', lambda: run_filter(setups['no_bias'])),
                          'propagation': timed('propagation', run_propagation)}, repeats)
    best_f, best_n, best_p = t['filter'].best, t['filter_no_bias'].best, t['propagation'].best
    return {'states': model.n, 'states_no_bias': setups['no_bias'].model.n, 'dynamic_modes': model.m,
            'steps': n_steps, 'filter_s': best_f, 'filter_no_bias_s': best_n, 'propagation_s': best_p,
            'filter_cpu_s': min(cpu['filter']), 'filter_no_bias_cpu_s': min(cpu['filter_no_bias']),
            'bias_over_no_bias': ratio(best_f, best_n),
            'bias_over_no_bias_cpu': ratio(min(cpu['filter']), min(cpu['filter_no_bias'])),
            'filter_steps_per_s': n_steps / best_f,
            'real_time_factor_1khz': n_steps / best_f / RATE, 'filter_over_propagation': ratio(best_f, best_p),
            'us_per_step': best_f / n_steps * 1e6, 'us_per_step_no_bias': best_n / n_steps * 1e6}


def _cpu_seconds(pid: int) -> float:
    """utime + stime of a process, s (Linux /proc)."""
    fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def live_node(seconds: float, bias_std: float | None = None) -> dict[str, float]:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from sensor_msgs.msg import Imu

    from vbi_twin.ros import topics
    from vbi_twin.ros.conversions import ns_from_time, time_from_ns
    from vbi_twin.ros.exit_codes import domain_id_from_pid
    from vbi_twin.ros.launcher import stop_processes

    domain = (domain_id_from_pid() + 53) % 101 + 1
    namespace = f'/bench_est{os.getpid()}'
    t0_ns = time.time_ns() + 1000 * 1_000_000_000      # stamps ahead of ROS time: the samples alone pace the filter
    names = "[" + ",".join(f"'imu/{s}'" for s in SENSORS) + "]"
    sensors = "[" + ",".join(f"'{s}'" for s in SENSORS) + "]"
    cmd = [sys.executable, '-m', 'vbi_twin.ros.estimator_node', '--ros-args', '-r', f'__ns:={namespace}',
           '-p', f'scenario:={LAB}', '-p', f'overrides:=["{SENSOR_SET}"]', '-p', f'imu_topics:={names}',
           '-p', f'imu_sensors:={sensors}', '-p', f'imu_rate:={RATE!r}',
           '-p', f'external_time_offset:={t0_ns * 1e-9!r}', '-p', 'publish_decimation:=10',
           '-p', 'diagnostics_period:=0.25', *(('-p', f'bias_std:={bias_std!r}') if bias_std is not None else ())]
    proc = subprocess.Popen(cmd, env=dict(os.environ, ROS_DOMAIN_ID=str(domain), PYTHONPATH=str(ROOT)),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    node = Node('bench_estimator_driver', namespace=namespace, context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    n = int(seconds * RATE)
    published = np.full(n, np.nan)                   # wall time each step's samples were published
    lags: list[float] = []
    counts: dict[str, str] = {}

    def on_estimate(msg: PoseWithCovarianceStamped) -> None:
        k = int(round((ns_from_time(msg.header.stamp) - t0_ns) * 1e-9 * RATE))
        if 0 <= k < n and np.isfinite(published[k]):
            lags.append(time.monotonic() - published[k])

    def on_diagnostics(msg: DiagnosticArray) -> None:
        for st in msg.status:
            if st.name == 'vbi_twin/estimator':
                counts.update({kv.key: kv.value for kv in st.values})

    try:
        node.create_subscription(PoseWithCovarianceStamped, 'estimator/s3/deflection', on_estimate, topics.STATE_QOS)
        node.create_subscription(DiagnosticArray, '/diagnostics', on_diagnostics, topics.DIAGNOSTICS_QOS)
        pubs = [node.create_publisher(Imu, f'imu/{s}', topics.SENSOR_QOS) for s in SENSORS]
        deadline = time.monotonic() + 120
        while any(p.get_subscription_count() == 0 for p in pubs) or \
                node.count_publishers('estimator/s3/deflection') == 0:
            if time.monotonic() > deadline or proc.poll() is not None:
                why = proc.stderr.read()[-400:] if proc.poll() is not None else 'timeout'
                raise RuntimeError(f'estimator_node did not come up: {why}')
            executor.spin_once(timeout_sec=0.05)
        msg = Imu()
        msg.linear_acceleration_covariance[8] = 1e-6
        rng = np.random.default_rng(1)
        values = 9.80665 + rng.normal(0.0, 1e-3, (n, len(SENSORS)))
        cpu0 = _cpu_seconds(proc.pid)
        start = time.monotonic()
        behind = 0
        for k in range(n):
            msg.header.stamp = time_from_ns(t0_ns + int(k * 1e9 / RATE))
            for j, p in enumerate(pubs):
                msg.linear_acceleration.z = float(values[k, j])
                p.publish(msg)
            published[k] = time.monotonic()
            target = start + (k + 1) / RATE
            if time.monotonic() > target + 0.05:
                behind += 1                          # the driver itself could not keep 1 kHz
            executor.spin_once(timeout_sec=0.0)
            while time.monotonic() < target:
                executor.spin_once(timeout_sec=max(0.0, target - time.monotonic()))
        end_publish = time.monotonic()
        settle = end_publish + 2.0
        while time.monotonic() < settle:
            executor.spin_once(timeout_sec=0.05)
        cpu = _cpu_seconds(proc.pid) - cpu0
        data_s = n / RATE
        lag = np.array(lags) if lags else np.full(1, np.nan)
        return {'seconds_of_data': data_s, 'publish_wall_s': end_publish - start, 'driver_late_steps': behind,
                'node_cpu_s': cpu, 'node_cpu_per_data_s': cpu / data_s, 'steps_published': n,
                'node_cpu_us_per_sample': cpu / max(1, int(counts.get('received', 0))) * 1e6,
                'samples_received': int(counts.get('received', -1)), 'fused_steps': int(counts.get('fused_steps', -1)),
                'predict_only_steps': int(counts.get('predict_only_steps', -1)),
                'rejected_late': int(counts.get('rejected_late', -1)), 'estimates_received': len(lags),
                'lag_median_s': float(np.median(lag)), 'lag_p95_s': float(np.percentile(lag, 95))}
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        stop_processes({'estimator_node': proc}, signal.SIGINT, grace_s=10.0)


GAUGE_RATE = 200.0
GAUGE_SET = ('sensors=[{name: s1, x: 0.27}, {name: s2, x: 0.54}, {name: s3, x: 1.08}, {name: s4, x: 1.62}, '
             '{name: g1, kind: strain, x: 1.08, z: -0.003}]')


def gauge_throughput(n_steps: int, repeats: int) -> dict[str, float]:
    """The filter step with 4 IMUs + 1 strain gauge at 200 Hz (the gauge's quasi-static share per step
    included), against 4 IMUs alone at 200 Hz in the same run (interleaved): µs per sample, the ratio."""
    from vbi_twin.analysis.estimate import Crossing, EstimateOptions, filter_setup, twin_input
    from vbi_twin.model import kalman
    twin = twin_input(LAB, Crossing(0.0, 0.5, 1.0, 'scenario'), 1 / GAUGE_RATE, (GAUGE_SET,))
    opts = EstimateOptions(overrides=(GAUGE_SET,))
    setups = {'imu_gauge': filter_setup(twin, list(SENSORS), opts, ['g1']),
              'imu': filter_setup(twin, list(SENSORS), opts)}
    rng = np.random.default_rng(0)
    z = {'imu_gauge': np.column_stack([rng.normal(0.0, 1e-3, (n_steps, 4)), rng.normal(0.0, 1e-7, n_steps)]),
         'imu': rng.normal(0.0, 1e-3, (n_steps, 4))}
    r = {'imu_gauge': np.array([1e-6] * 4 + [1e-14]), 'imu': np.full(4, 1e-6)}
    npts = len(setups['imu'].points)
    out = [np.zeros(npts) for _ in range(4)]

    def run(label: str) -> None:
        setup = setups[label]
        kf = kalman.ModalKalmanFilter(setup.model, setup.load, r[label])
        for k in range(n_steps):
            kf.step(z[label][k])
            kf.outputs(*out)

    for label in setups:
        run(label)
    t = time_interleaved({label: (lambda label=label: run(label)) for label in setups}, repeats)
    us = {label: t[label].best / n_steps * 1e6 for label in setups}
    return {'rate_hz': GAUGE_RATE, 'states': setups['imu_gauge'].model.n, 'steps': n_steps,
            'us_per_step_imu_gauge': us['imu_gauge'], 'us_per_step_imu': us['imu'],
            'gauge_over_imu': ratio(t['imu_gauge'].best, t['imu'].best),
            'real_time_factor': 1e6 / us['imu_gauge'] / GAUGE_RATE}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--steps', type=int, default=5000, help='filter steps of the throughput case (default 5000)')
    parser.add_argument('--repeats', type=int, default=3, help='best of N (default 3)')
    parser.add_argument('--seconds', type=float, default=5.0, help='seconds of live 4 × 1 kHz data (default 5)')
    parser.add_argument('--no-live', action='store_true', help='skip the live-node case')
    args = parser.parse_args()
    header('bench_estimator: four IMUs at 1 kHz')
    result: dict[str, object] = {'load_before': load_average()}
    f = filter_throughput(args.steps, args.repeats)
    result['filter'] = f
    print(f"filter: {f['states']} states, {f['us_per_step']:.1f} µs per step with 4 updates + outputs "
          f"({f['filter_steps_per_s']:.0f} steps/s, RTF {f['real_time_factor_1khz']:.1f} at 1 kHz; "
          f"{f['filter_over_propagation']:.1f}× the bare propagation); without the 4 bias states "
          f"({f['states_no_bias']} states) {f['us_per_step_no_bias']:.1f} µs: with / without "
          f"{f['bias_over_no_bias']:.2f}× (wall), {f['bias_over_no_bias_cpu']:.2f}× (CPU)")
    g = gauge_throughput(args.steps, args.repeats)
    result['gauge'] = g
    print(f"filter with 4 IMUs + 1 strain gauge at {g['rate_hz']:g} Hz ({g['states']} states): "
          f"{g['us_per_step_imu_gauge']:.1f} µs per sample step (RTF {g['real_time_factor']:.0f}); 4 IMUs alone "
          f"{g['us_per_step_imu']:.1f} µs: {g['gauge_over_imu']:.2f}×")
    if not args.no_live:
        lives = {'no_bias': live_node(args.seconds, 0.0), 'bias': live_node(args.seconds)}
        result['live'], result['live_no_bias'] = lives['bias'], lives['no_bias']
        for label, live in lives.items():
            print(f"live node ({'with' if label == 'bias' else 'without'} bias states): "
                  f"{live['node_cpu_per_data_s']:.2f} CPU s per s of 4 × 1 kHz data; received "
                  f"{live['samples_received']} of {4 * live['steps_published']} samples, fused "
                  f"{live['fused_steps']} of {live['steps_published']} steps ({live['predict_only_steps']} "
                  f"predict-only), {live['rejected_late']} late; estimate lag behind the sample "
                  f"median {live['lag_median_s'] * 1e3:.1f} ms, p95 {live['lag_p95_s'] * 1e3:.1f} ms; the driver "
                  f"was late on {live['driver_late_steps']} steps")
        result['live_bias_over_no_bias_cpu'] = ratio(lives['bias']['node_cpu_per_data_s'],
                                                     lives['no_bias']['node_cpu_per_data_s'])
        result['live_bias_over_no_bias_cpu_per_sample'] = ratio(lives['bias']['node_cpu_us_per_sample'],
                                                                lives['no_bias']['node_cpu_us_per_sample'])
        print(f"live node CPU, with / without bias states: {result['live_bias_over_no_bias_cpu']:.2f}× per s of "
              f"data, {result['live_bias_over_no_bias_cpu_per_sample']:.2f}× per sample received "
              f"({lives['bias']['node_cpu_us_per_sample']:.0f} / {lives['no_bias']['node_cpu_us_per_sample']:.0f} µs)")
    result['load_after'] = load_average()
    footer()
    print(json.dumps(result))


if __name__ == '__main__':
    main()
