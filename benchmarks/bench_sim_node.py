"""Benchmark: does sim_node hold its publish rate in real-time mode? Prints, never asserts.

Starts ``python -m kf_board_ros.ros.sim_node`` (real-time mode, default 200 Hz) in its own ROS
domain, subscribes to ``joint_states`` for a few seconds and prints the achieved message rate
and the inter-arrival jitter (|interval - 1/rate|: p50 / p99 / max) at the subscriber, plus the
stamp intervals (what the twin advanced per tick) and the node's CPU time.

    python benchmarks/bench_sim_node.py [--seconds 5] [--rate 200]
"""
from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time

import numpy as np


def _percentiles(values: np.ndarray) -> str:
    if values.size == 0:
        return 'n/a'
    p50, p99 = np.percentile(values, [50, 99])
    return f'p50 {p50 * 1e3:.3f} ms  p99 {p99 * 1e3:.3f} ms  max {values.max() * 1e3:.3f} ms'


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its numbers."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--seconds', type=float, default=5.0, help='measurement time [s]')
    ap.add_argument('--rate', type=float, default=200.0, help='sim_node rate [Hz]')
    ap.add_argument('--startup-timeout', type=float, default=60.0,
                    help='wait this long for the first message [s] (first run compiles)')
    args = ap.parse_args(argv)

    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(101 + os.getpid() % 100)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env.pop('ROS_LOCALHOST_ONLY', None)
    env.setdefault('AMENT_PREFIX_PATH', sys.prefix)
    os.environ.update({k: env[k] for k in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE',
                                           'AMENT_PREFIX_PATH')})
    os.environ.pop('ROS_LOCALHOST_ONLY', None)
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env['PYTHONPATH'] = root + os.pathsep + env.get('PYTHONPATH', '')
    proc = subprocess.Popen(
        [sys.executable, '-m', 'kf_board_ros.ros.sim_node', '--ros-args', '-p',
         f'rate:={args.rate}', '-r', '__ns:=/kf_board'],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    context = rclpy.context.Context()
    rclpy.init(context=context)
    arrivals: list[float] = []
    stamps: list[float] = []

    def joint_callback(msg: JointState) -> None:
        arrivals.append(time.perf_counter())
        stamps.append(msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9)

    node = rclpy.create_node('bench_probe', context=context)
    node.create_subscription(JointState, '/kf_board/joint_states', joint_callback, 100)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        deadline = time.monotonic() + args.startup_timeout
        while not arrivals and time.monotonic() < deadline and proc.poll() is None:
            executor.spin_once(timeout_sec=0.05)
        if not arrivals:
            print('bench_sim_node: no joint_states received; node output:')
            proc.kill()
            print(proc.communicate()[0].decode(errors='replace'))
            return 1
        warm = time.monotonic() + 0.5          # let discovery and caches settle
        while time.monotonic() < warm:
            executor.spin_once(timeout_sec=0.01)
        arrivals.clear()
        stamps.clear()
        cpu0 = _cpu_seconds(proc.pid)
        t_end = time.monotonic() + args.seconds
        while time.monotonic() < t_end:
            executor.spin_once(timeout_sec=0.01)
        cpu = _cpu_seconds(proc.pid) - cpu0
    finally:
        executor.remove_node(node)
        node.destroy_node()
        executor.shutdown()
        rclpy.try_shutdown(context=context)
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()

    a = np.asarray(arrivals)
    s = np.asarray(stamps)
    period = 1.0 / args.rate
    span = a[-1] - a[0] if a.size > 1 else float('nan')
    achieved = (a.size - 1) / span if a.size > 1 else 0.0
    gaps = np.diff(a)
    sgaps = np.diff(s)
    print(f'sim_node real-time mode, rate {args.rate:g} Hz, measured {args.seconds:g} s at a '
          f'subscriber (joint_states)')
    print(f'  messages {a.size}, achieved rate {achieved:.1f} Hz '
          f'({achieved / args.rate * 100:.1f} % of the set rate)')
    print(f'  arrival interval: mean {gaps.mean() * 1e3:.3f} ms' if gaps.size else '')
    print(f'  arrival jitter |dt - 1/rate|: {_percentiles(np.abs(gaps - period))}')
    print(f'  stamp interval (twin advance per tick): mean {sgaps.mean() * 1e3:.3f} ms, '
          f'jitter {_percentiles(np.abs(sgaps - period))}' if sgaps.size else '')
    late = a - (a[0] + (s - s[0])) if a.size else a
    print(f'  latency drift (arrival - stamp, relative to the first): '
          f'{_percentiles(np.abs(late))}')
    if cpu is not None:
        print(f'  node CPU: {cpu / args.seconds * 100:.1f} % of one core')
    return 0


def _cpu_seconds(pid: int) -> float | None:
    """User + system CPU time [s] of a process (Linux /proc), None elsewhere."""
    try:
        with open(f'/proc/{pid}/stat') as f:
            fields = f.read().rsplit(')', 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


if __name__ == '__main__':
    sys.exit(main())
