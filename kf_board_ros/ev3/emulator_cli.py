"""``ev3_emulator``: run a virtual EV3 brick over TCP (WiFi-like) and/or a pseudo-terminal.

Prints one line per endpoint (``tcp HOST:PORT``, ``pty PATH``) then ``ready``; runs until SIGINT
or SIGTERM. The crank is the twin's BoardStepper (``--plant board``, default, needs the model core)
or a bare crank on the bench (``--plant bench``).
"""
from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
import time
from typing import Sequence

from kf_board_ros.ev3.emulator import (
    Faults, PtyEndpoint, TcpEndpoint, VirtualBrick, bench_plant, board_plant)
from kf_board_ros.ev3.motor import DcMotorModel


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface of the emulator."""
    parser = argparse.ArgumentParser(prog='ev3_emulator', description=__doc__.splitlines()[0])
    parser.add_argument('--host', default='127.0.0.1', help='TCP bind address (default 127.0.0.1)')
    parser.add_argument('--port', type=int, default=5555,
                        help='TCP port, 0 = any free (default 5555)')
    parser.add_argument('--no-tcp', action='store_true', help='no TCP endpoint')
    parser.add_argument('--beacon-port', type=int, default=0,
                        help='send the WiFi beacon to HOST:PORT every second '
                             '(0 = off; a brick uses 3015)')
    parser.add_argument('--pty', action='store_true', help='also serve a pseudo-terminal')
    parser.add_argument('--pty-link', default=None, help='symlink to the pty slave (stable path)')
    parser.add_argument('--serial-number', default='0016533F0C1E', help='12 hex digits')
    parser.add_argument('--name', default='EV3',
                        help='brick name (beacon, GET_BRICKNAME); letters, digits, _')
    parser.add_argument('--motor-port', default='A', choices='ABCD')
    parser.add_argument('--gear-ratio', type=float, default=1.0, help='crank turns per motor turn')
    parser.add_argument('--stall-torque', type=float, default=0.4, help='motor stall torque [N m]')
    parser.add_argument('--no-load-speed', type=float, default=170.0 * 2.0 * math.pi / 60.0,
                        help='motor no-load speed [rad/s] (default 170 rpm = 17.8 rad/s)')
    parser.add_argument('--plant', choices=('board', 'bench'), default='board')
    parser.add_argument('--params', default=None,
                        help='board parameters YAML (default paper_experiment)')
    parser.add_argument('--battery', type=float, default=7.8, help='battery voltage [V]')
    parser.add_argument('--latency', type=float, default=0.0, help='reply latency [s]')
    parser.add_argument('--jitter', type=float, default=0.0, help='extra uniform latency [s]')
    parser.add_argument('--drop', type=float, default=0.0, help='probability of no reply')
    parser.add_argument('--garbage', type=float, default=0.0, help='probability of garbage bytes')
    parser.add_argument('--wrong-counter', type=float, default=0.0,
                        help='probability of a bad counter')
    parser.add_argument('--error-status', type=float, default=0.0,
                        help='probability of an error reply')
    parser.add_argument('--seed', type=int, default=None, help='random seed of the faults')
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    args = build_parser().parse_args(argv)
    try:
        motor = DcMotorModel(args.stall_torque, args.no_load_speed, args.gear_ratio)
        faults = Faults(args.latency, args.jitter, args.drop, args.garbage, args.wrong_counter,
                        args.error_status, args.seed)
    except ValueError as err:
        print(f'ev3_emulator: {err}', file=sys.stderr)
        return 2
    if args.plant == 'board':
        try:
            plant = board_plant(motor, args.params)
        except ImportError as err:
            print(f'ev3_emulator: the board plant needs the model core ({err}); use --plant bench',
                  file=sys.stderr)
            return 2
        except (OSError, ValueError) as err:
            print(f'ev3_emulator: cannot load board parameters: {err}', file=sys.stderr)
            return 2
    else:
        plant = bench_plant(motor)
    brick = VirtualBrick(plant, motor, time.monotonic, args.motor_port,
                         battery_voltage=args.battery, name=args.name,
                         log=lambda message: print(f'ev3_emulator: {message}', file=sys.stderr,
                                                   flush=True))
    endpoints: list[TcpEndpoint | PtyEndpoint] = []
    try:
        if not args.no_tcp:
            target = (args.host, args.beacon_port) if args.beacon_port else None
            tcp = TcpEndpoint(brick, args.host, args.port, args.serial_number, args.name, target,
                              faults=faults).start()
            endpoints.append(tcp)
            print(f'tcp {tcp.host}:{tcp.port}', flush=True)
        if args.pty:
            pty = PtyEndpoint(brick, args.pty_link, faults=faults).start()
            endpoints.append(pty)
            print(f'pty {pty.path}', flush=True)
    except OSError as err:
        print(f'ev3_emulator: {err}', file=sys.stderr)
        for endpoint in endpoints:
            endpoint.stop()
        return 1
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    print('ready', flush=True)
    try:
        while not done.wait(1.0):
            pass
    finally:
        for endpoint in endpoints:
            endpoint.stop()
    return 0


if __name__ == '__main__':
    sys.exit(main())
