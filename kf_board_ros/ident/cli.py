"""``identify``: fit the board model to a recording (interfaces.md, "Offline tools").

    identify BAG [--calibration TAKE:HANGING_MASS_KG]... [--total-mass KG] [--params FILE]
             [--out DIR] [--free NAME[=LO:HI]]... [--window S] [--train-fraction F]
             [--namespace NS] [--workers N] [--no-plots] [--recover] [--drop-outliers]

Writes DIR/identified.yaml, DIR/report.json, DIR/report.md, DIR/fit.png, DIR/residuals.png.
Exit status 0 on success, 1 with a one-line ``identify: error: ...`` on bad data or a failed
fit, 2 on bad arguments.
"""
from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path

from kf_board_ros.ident.errors import IdentError


def calibration_arg(text: str) -> tuple[str, float]:
    """argparse type of ``--calibration TAKE:HANGING_MASS_KG`` (shared with ``doctor``)."""
    path, sep, mass = text.rpartition(':')
    if not sep or not path:
        raise argparse.ArgumentTypeError(f'{text!r}: expected TAKE:HANGING_MASS_KG')
    try:
        value = float(mass)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f'{text!r}: hanging mass {mass!r} is not a number'
                                         ) from err
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f'{text!r}: hanging mass must be > 0 kg')
    return path, value


def positive_float(text: str) -> float:
    """argparse type of a positive finite number (shared with ``doctor``)."""
    try:
        value = float(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f'{text!r} is not a number') from err
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f'{text!r} must be a positive number')
    return value


COMMAND_AT_EFFORT_HELP = (
    'a command took effect at the joint_states sample whose effort first shows it '
    '(motor_driver_node ev3 back end: effort stamped at the tick that applied it); moves each '
    'command step there')

DROP_OUTLIERS_HELP = (
    'drop spikes and jumps beyond what the board can do (else they stop the tool, named by '
    'channel, time and sample): spike samples are removed, the take is cut to the longest '
    'span without a jump; the report lists what was dropped')


def screened_take(take, path: str, drop_outliers: bool):
    """A pulley take screened like the experiment (board x spikes and jumps): the take, or
    the take without them with ``drop_outliers``; raises IdentError naming the take."""
    from kf_board_ros.ident.screen import drop, screen  # noqa: PLC0415
    screening = screen(take)
    if screening.ok:
        return take
    if not drop_outliers:
        raise IdentError(f'calibration take {path}: {screening.error_line()}')
    return drop(take, screening)[0]


def _free_arg(text: str) -> tuple[str, tuple[float, float] | None]:
    name, sep, bounds = text.partition('=')
    if not name:
        raise argparse.ArgumentTypeError(f'{text!r}: expected NAME or NAME=LO:HI')
    if not sep:
        return name, None
    lo, sep2, hi = bounds.partition(':')
    try:
        return name, (float(lo), float(hi))
    except ValueError as err:
        raise argparse.ArgumentTypeError(f'{text!r}: bounds must be LO:HI numbers') from err


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (exposed for docs and tests)."""
    p = argparse.ArgumentParser(
        prog='identify', description='Fit the KF board model (M, m, u, mu, ...) to a recorded '
        'experiment; the scale needs a pulley calibration take or the weighed total mass.')
    p.add_argument('bag', help='recording (rosbag2 directory or .mcap/.db3 file)')
    p.add_argument('--calibration', action='append', type=calibration_arg, default=[],
                   metavar='TAKE:HANGING_MASS_KG',
                   help='pulley take (board/pose only) and its hanging mass; two or more')
    p.add_argument('--total-mass', type=positive_float, metavar='KG',
                   help='weighed total mass M + m [kg]')
    p.add_argument('--command-at-effort', action='store_true', help=COMMAND_AT_EFFORT_HELP)
    p.add_argument('--drop-outliers', action='store_true', help=DROP_OUTLIERS_HELP)
    p.add_argument('--params', metavar='FILE',
                   help='ROS 2 parameters YAML with the known constants and starting values '
                        '(default: the paper Sec. 3.2 values, config/paper_experiment.yaml)')
    p.add_argument('--out', default='identify_out', metavar='DIR', help='output directory')
    p.add_argument('--free', action='append', type=_free_arg, default=None,
                   metavar='NAME[=LO:HI]',
                   help='free parameter (repeat); default M, m, torque (or torque_gain), mu')
    p.add_argument('--window', type=positive_float, default=1.5, help='shooting window [s]')
    p.add_argument('--train-fraction', type=float, default=0.7,
                   help='fraction of the experiment fitted; the rest is held out')
    p.add_argument('--namespace', default='/kf_board', help='namespace of the plant topics')
    p.add_argument('--workers', type=int, default=2, help='threads for the simulations')
    p.add_argument('--no-plots', action='store_true', help='skip the PNG plots')
    p.add_argument('--recover', action='store_true',
                   help='read an unfinished bag (recorder killed) as far as it was flushed')
    return p


def _read(path: str, namespace: str, recover: bool, calibration: bool = False):
    from kf_board_ros.bag.reader import read_experiment  # noqa: PLC0415
    if not Path(path).exists():
        raise IdentError(f'{path}: no such bag')
    try:
        return read_experiment(path, namespace, recover=recover)
    except (OSError, ValueError) as err:
        kind = 'calibration take' if calibration else 'bag'
        raise IdentError(f'{kind} {path}: {err}') from err


def run(args: argparse.Namespace) -> dict:
    """Run the identification for parsed arguments; returns the report dict."""
    from kf_board_ros.bag.check import check_experiment  # noqa: PLC0415
    from kf_board_ros.bag.experiment import CALIBRATION_TOPICS  # noqa: PLC0415
    from kf_board_ros.ident.calibration import calibrate  # noqa: PLC0415
    from kf_board_ros.ident.pipeline import identify  # noqa: PLC0415
    from kf_board_ros.ident.report import write  # noqa: PLC0415
    from kf_board_ros.model.errors import ModelError  # noqa: PLC0415
    from kf_board_ros.model.params import BoardParams, load_params  # noqa: PLC0415

    try:
        params0 = load_params(args.params) if args.params else BoardParams.paper_experiment()
    except ModelError as err:
        raise IdentError(f'--params: {err}') from err
    calibration = None
    if args.calibration:
        if len(args.calibration) < 2:
            raise IdentError('--calibration: Eq. 21 needs at least two takes with different '
                             'hanging masses')
        takes = []
        for path, mass in args.calibration:
            take = _read(path, args.namespace, args.recover, True)
            report = check_experiment(take, CALIBRATION_TOPICS)
            if not report.ok:
                raise IdentError('calibration take ' + '; '.join(
                    line.strip() for line in report.summary().splitlines()))
            takes.append((screened_take(take, path, args.drop_outliers), mass))
        calibration = calibrate(takes, params0.g)
    experiment = _read(args.bag, args.namespace, args.recover)
    free = dict(args.free) if args.free else None
    if not 1 <= args.workers <= 64:
        raise IdentError(f'--workers must be in [1, 64], got {args.workers}')
    try:
        ident = identify(experiment, params0, calibration=calibration,
                         total_mass=args.total_mass, free=free,
                         train_fraction=args.train_fraction, window=args.window,
                         workers=args.workers, align_commands=args.command_at_effort,
                         drop_outliers=args.drop_outliers)
    except ModelError as err:
        raise IdentError(f'{args.bag}: {err}') from err
    return write(ident, args.out, plots=not args.no_plots)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``identify``."""
    __import__('kf_board_ros.threads').threads.limit_blas_threads()   # BLAS off the sim threads
    args = build_parser().parse_args(argv)
    try:
        report = run(args)
    except IdentError as err:
        msg = str(err).replace('\n', '; ')
        print(f'identify: error: {msg}', file=sys.stderr)
        return 1
    p = report['params']
    print(f'identify: M = {p["M"]:.5g} kg, m = {p["m"]:.5g} kg, u = {p["u"]:.5g} N m, '
          f'mu = {p["mu"]:.5g}; fit % (held-out) '
          + ', '.join(f'{k} {v:.1f}' for k, v in report['fit_percent']['heldout'].items()
                      if v is not None)
          + f'; wrote {args.out}/identified.yaml, report.json, report.md')
    for d in report['unidentifiable']:
        print(f'identify: not determined by the data: {d["combination"]}')
    for w in report['warnings']:
        print(f'identify: WARNING: {w}', file=sys.stderr)
    dropped = (report['data_checks'].get('screening') or {}).get('dropped')
    if dropped:
        n = sum(len(rows) for rows in dropped['samples'].values())
        print(f'identify: WARNING: dropped {n} spike sample(s)'
              + (f', cut to stamps {dropped["span"]}' if dropped['span'] else '')
              + ' (see report.json data_checks.screening)', file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
