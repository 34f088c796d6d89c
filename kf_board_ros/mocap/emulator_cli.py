"""
natnet_emulator: a fake Motive server streaming NatNet frames on loopback.

Examples::

    natnet_emulator                                  # the board twin, NatNet 4.1, multicast
    natnet_emulator --unicast --version 3.1 --rate 240 --loss 0.01
    natnet_emulator --source csv --csv take.csv      # replay a Motive CSV export (looped)

It prints ``natnet_emulator: command port N`` once the sockets are open (useful with
``--command-port 0``), then streams until Ctrl-C or ``--duration`` seconds.
"""
from __future__ import annotations

import argparse
import sys
import time
from typing import Sequence

from kf_board_ros.mocap import natnet
from kf_board_ros.mocap.csv_take import read_motive_csv
from kf_board_ros.mocap.emulator import (BodyPose, EmulatorConfig, NatNetEmulator,
                                         SamplePoseSource, TwinPoseSource)
from kf_board_ros.mocap.errors import MocapError


def build_parser() -> argparse.ArgumentParser:
    """The command-line options."""
    p = argparse.ArgumentParser(prog='natnet_emulator', description=__doc__.split('\n\n')[0])
    p.add_argument('--version', default='4.1', help='NatNet bitstream version (3.0 .. 4.x)')
    p.add_argument('--rate', type=float, default=120.0, help='frame rate [Hz]')
    p.add_argument('--address', default='127.0.0.1', help='local address to serve on')
    p.add_argument('--command-port', type=int, default=1510)
    p.add_argument('--data-port', type=int, default=1511,
                   help='multicast data port (unicast: the client data port of '
                        '--unicast-target data)')
    mode = p.add_mutually_exclusive_group()
    mode.add_argument('--multicast', dest='multicast', action='store_true', default=True)
    mode.add_argument('--unicast', dest='multicast', action='store_false')
    p.add_argument('--multicast-group', default='239.255.42.99')
    p.add_argument('--unicast-target', choices=('command', 'data'), default='command')
    p.add_argument('--source', choices=('twin', 'csv'), default='twin')
    p.add_argument('--csv', help='Motive CSV take for --source csv')
    p.add_argument('--params', help='ROS params YAML of the twin (default: paper simulation)')
    p.add_argument('--torque', type=float, default=None, help='twin crank torque [N m]')
    p.add_argument('--up-axis', choices=('y', 'z'), default='y',
                   help="axes to stream: 'y' = Motive default (converted from REP-103)")
    p.add_argument('--latency', type=float, default=0.004, help='capture -> transmit [s]')
    p.add_argument('--jitter', type=float, default=0.0, help='max extra send delay [s]')
    p.add_argument('--loss', type=float, default=0.0, help='frame loss probability')
    p.add_argument('--corruption', type=float, default=0.0, help='frame corruption probability')
    p.add_argument('--seed', type=int, default=None)
    p.add_argument('--duration', type=float, default=0.0, help='stop after S seconds (0: never)')
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run the emulator; returns the exit status (2 on bad options)."""
    args = build_parser().parse_args(argv)
    try:
        if args.source == 'csv':
            if not args.csv:
                raise ValueError('--source csv needs --csv FILE')
            take = read_motive_csv(args.csv, up_axis='y')
            series = {}
            for name, body in take.bodies.items():
                poses = [BodyPose(tuple(p), tuple(q)) if ok else None
                         for p, q, ok in zip(body.positions, body.orientations, body.valid)]
                series[name] = (list(body.times), poses)
            source = SamplePoseSource(series)
            bodies = list(take.bodies)
        else:
            source = TwinPoseSource.from_params(args.params, args.torque)
            bodies = ['board', 'slider']
        config = EmulatorConfig(
            version=natnet.parse_version(args.version), rate=args.rate, address=args.address,
            command_port=args.command_port, data_port=args.data_port, multicast=args.multicast,
            multicast_group=args.multicast_group, unicast_target=args.unicast_target,
            client_data_port=args.data_port, up_axis=args.up_axis, latency=args.latency,
            jitter=args.jitter, loss=args.loss, corruption=args.corruption, seed=args.seed)
        emulator = NatNetEmulator(source, bodies, config)
    except ImportError as err:
        print(f'natnet_emulator: the twin needs the model core ({err}); use --source csv',
              file=sys.stderr)
        return 2
    except (MocapError, ValueError) as err:
        print(f'natnet_emulator: {err}', file=sys.stderr)
        return 2
    mode = (f'multicast {args.multicast_group}:{args.data_port}' if args.multicast
            else 'unicast')
    print(f'natnet_emulator: command port {emulator.command_port}, NatNet {args.version}, '
          f'{mode}, '
          f'{args.rate:g} Hz, bodies {bodies}', flush=True)
    emulator.start()
    try:
        end = time.monotonic() + args.duration if args.duration > 0 else float('inf')
        while time.monotonic() < end:
            time.sleep(min(0.2, max(0.0, end - time.monotonic())))
    except KeyboardInterrupt:
        pass
    finally:
        emulator.close()
        s = emulator.stats
        print(f'natnet_emulator: {s.frames} frames, {s.sent} sent, {s.lost} lost, '
              f'{s.corrupted} corrupted, {s.connects} connects', flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
