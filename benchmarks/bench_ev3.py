"""Benchmark: EV3 link round-trip time and achieved control-loop rate against the emulator.

Prints, per transport (TCP with the WiFi unlock, pty as a serial port) and per emulated reply
latency: RTT p50 / p99 / max [ms] of the per-tick combined command in the paced loop, the
free-running exchange rate, and the rate achieved by a 100 Hz (``--rate``) paced loop like
motor_driver_node's.
Numbers only; nothing is asserted.

    python benchmarks/bench_ev3.py [--duration 2] [--rate 100] [--latency 0 0.006]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from kf_board_ros.ev3.emulator import Faults, PtyEndpoint, TcpEndpoint, VirtualBrick, bench_plant  # noqa: E402
from kf_board_ros.ev3.errors import Ev3Error  # noqa: E402
from kf_board_ros.ev3.link import Ev3Link  # noqa: E402
from kf_board_ros.ev3.motor import DcMotorModel  # noqa: E402
from kf_board_ros.ev3.transport import SerialTransport, TcpTransport  # noqa: E402


def make_plant(motor: DcMotorModel, kind: str):
    if kind == 'board':
        try:
            from kf_board_ros.ev3.emulator import board_plant
            return board_plant(motor)
        except ImportError:
            pass
    return bench_plant(motor, damping=0.05)


def run(link: Ev3Link, duration: float, rate: float | None) -> tuple[int, int, float]:
    """Exchanges for ``duration`` s, paced at ``rate`` Hz (None = as fast as possible)."""
    good = bad = 0
    period = 1.0 / rate if rate else 0.0
    t0 = time.monotonic()
    next_tick = t0
    while time.monotonic() - t0 < duration:
        try:
            link.exchange(30)
            good += 1
        except Ev3Error:
            bad += 1
        if period:
            next_tick += period
            delay = next_tick - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -period:
                next_tick = time.monotonic()
    return good, bad, time.monotonic() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--duration', type=float, default=2.0, help='seconds per measurement')
    parser.add_argument('--rate', type=float, default=100.0, help='paced loop rate [Hz]')
    parser.add_argument('--latency', type=float, nargs='*', default=[0.0, 0.006],
                        help='emulated reply latencies [s] (0.006 ~ a USB brick)')
    parser.add_argument('--plant', choices=('board', 'bench'), default='board')
    args = parser.parse_args()
    motor = DcMotorModel()
    print(f'{"transport":<10} {"latency":>8} {"p50 ms":>8} {"p99 ms":>8} {"max ms":>8} '
          f'{"free Hz":>9} {"paced Hz":>9} {"drops":>6}')
    for latency in args.latency:
        for kind in ('tcp', 'pty'):
            brick = VirtualBrick(make_plant(motor, args.plant), motor, time.monotonic)
            faults = Faults(latency=latency)
            if kind == 'tcp':
                endpoint = TcpEndpoint(brick, faults=faults).start()
                transport = TcpTransport('127.0.0.1', endpoint.port)
            else:
                endpoint = PtyEndpoint(brick, faults=faults).start()
                transport = SerialTransport(endpoint.device)
            link = Ev3Link(transport, 'A', time.monotonic, reply_timeout=0.5)
            try:
                if not link.connect():
                    print(f'{kind}: connect failed: {link.stats.last_error}')
                    continue
                good, bad, elapsed = run(link, args.duration / 2, None)
                free = good / elapsed
                link.stats.rtts.clear()
                paced_good, paced_bad, paced_elapsed = run(link, args.duration / 2, args.rate)
                rtts = sorted(link.stats.rtts)      # of the paced loop, as the node sees them
                p50 = link.stats.rtt_percentile(0.5) * 1e3
                print(f'{kind:<10} {latency * 1e3:>6.1f}ms {p50:>8.3f} '
                      f'{link.stats.rtt_percentile(0.99) * 1e3:>8.3f} {rtts[-1] * 1e3:>8.3f} '
                      f'{free:>9.0f} {paced_good / paced_elapsed:>9.1f} {bad + paced_bad:>6}')
            finally:
                link.close()
                endpoint.stop()


if __name__ == '__main__':
    main()
