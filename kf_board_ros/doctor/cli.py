"""``doctor BAG [BAG...] [--calibration TAKE:HANGING_MASS_KG]... [--total-mass KG]
[--params FILE] [--out DIR]``: find what the simulation gets wrong in a recording, name the
cause, extend.

Several BAGs are takes of one board fitted jointly (one set of board parameters, window states
and offsets per take); a take recorded with the board turned around is recognised from the
board's yaw in the mocap frame (``--heading`` overrides it). Writes DIR/report.json
(interfaces.md), DIR/extended.yaml (a parameters file the simulator runs), DIR/report.md with
DIR/residuals.png and DIR/heldout.png. Exit status 0 on a completed diagnosis (whatever it
found), 2 on unusable inputs.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path

from kf_board_ros.bag.check import check_experiment
from kf_board_ros.bag.errors import BagError
from kf_board_ros.bag.experiment import CALIBRATION_TOPICS
from kf_board_ros.bag.reader import read_experiment
from kf_board_ros.doctor.doctor import DoctorConfig, diagnose
from kf_board_ros.doctor.errors import DoctorError, ReportWriteError
from kf_board_ros.doctor.report import write
from kf_board_ros.ident.calibration import calibrate
from kf_board_ros.ident.cli import (COMMAND_AT_EFFORT_HELP, DROP_OUTLIERS_HELP,
                                    calibration_arg, positive_float, screened_take)
from kf_board_ros.ident.errors import IdentError
from kf_board_ros.ident.pipeline import check, mass_checks
from kf_board_ros.model.errors import ModelError
from kf_board_ros.model.params import BoardParams, load_params

DEFAULT_PARAMS = 'config/paper_experiment.yaml'


def default_params() -> BoardParams:
    """config/paper_experiment.yaml from the source tree or the installed share directory,
    else the embedded Sec. 3.2 values."""
    here = Path(__file__).resolve().parents[2] / DEFAULT_PARAMS
    candidates = [here]
    try:
        from ament_index_python.packages import get_package_share_directory  # noqa: PLC0415
        candidates.append(Path(get_package_share_directory('kf_board_ros')) / DEFAULT_PARAMS)
    except (ImportError, LookupError, ValueError):
        pass
    for path in candidates:
        if path.is_file():
            return load_params(path)
    return BoardParams.paper_experiment()


def build_parser() -> argparse.ArgumentParser:
    """The argument parser."""
    ap = argparse.ArgumentParser(prog='doctor', description=__doc__.split('\n\n')[0])
    ap.add_argument('bags', nargs='+', metavar='BAG',
                    help='the recording (rosbag2 directory or .mcap/.db3 file); several: '
                         'takes of one board, fitted jointly')
    ap.add_argument('--heading', type=headings_arg, default=None, metavar='H[,H...]',
                    help='per BAG +1 (as the first take), -1 (board turned around) or auto '
                         '(from the board yaw in the mocap frame; the default); a list that '
                         'begins with -1 needs the = form: --heading=-1,+1')
    ap.add_argument('--calibration', action='append', type=calibration_arg, default=[],
                    metavar='TAKE:HANGING_MASS_KG',
                    help='a pulley calibration take (bag) and its hanging mass [kg]; repeat')
    ap.add_argument('--total-mass', type=positive_float, default=None, metavar='KG',
                    help='weighed total mass M + m [kg]')
    ap.add_argument('--command-at-effort', action='store_true', help=COMMAND_AT_EFFORT_HELP)
    ap.add_argument('--drop-outliers', action='store_true', help=DROP_OUTLIERS_HELP)
    ap.add_argument('--params', default=None, metavar='FILE',
                    help=f'known constants and starting values (default {DEFAULT_PARAMS})')
    ap.add_argument('--out', default='doctor_out', metavar='DIR', help='output directory')
    ap.add_argument('--namespace', default='/kf_board', help='namespace of the plant topics')
    ap.add_argument('--no-plots', action='store_true', help='skip the PNG plots')
    ap.add_argument('--quiet', action='store_true', help='no progress lines')
    return ap


def headings_arg(text: str) -> list[int | None]:
    """``--heading``: comma-separated +1 / -1 / auto per BAG."""
    out: list[int | None] = []
    for part in text.split(','):
        p = part.strip().lower()
        if p in ('auto', ''):
            out.append(None)
        elif p in ('+1', '1', '+'):
            out.append(1)
        elif p in ('-1', '-'):
            out.append(-1)
        else:
            raise argparse.ArgumentTypeError(f'heading must be +1, -1 or auto, got {part!r}')
    return out


def _read_takes(args: argparse.Namespace) -> tuple[list, dict]:
    """The BAGs read and checked (the same data checks as identify: bag errors, then spikes
    and jumps per channel, an error naming channel, time and sample unless --drop-outliers);
    the data checks of one BAG as they are, of several joined (issues and dropped samples
    named by bag, ``takes``: each BAG's checks)."""
    experiments, all_checks = [], []
    for bag in args.bags:
        experiment = read_experiment(bag, args.namespace)
        try:
            experiment, checks = check(experiment, drop_outliers=args.drop_outliers)
        except IdentError as err:
            raise DoctorError(f'{bag}: unusable recording: {err}') from err
        experiments.append(experiment)
        all_checks.append(checks)
    if len(all_checks) == 1:
        return experiments, all_checks[0]
    issues = [dict(i, detail=f'{bag}: {i["detail"]}')
              for bag, c in zip(args.bags, all_checks) for i in c['issues']]
    samples = {f'{bag}: {topic}': rows for bag, c in zip(args.bags, all_checks)
               if c['screening']['dropped'] for topic, rows in
               c['screening']['dropped']['samples'].items()}
    merged = {'ok': all(c['ok'] for c in all_checks), 'issues': issues,
              'screening': {'dropped': {'samples': samples, 'span': None} if samples else None},
              'takes': [dict(c, bag=bag) for bag, c in zip(args.bags, all_checks)]}
    return experiments, merged


def run(args: argparse.Namespace) -> dict:
    """Run a diagnosis for parsed arguments; returns the report dict."""
    log = (lambda _m: None) if args.quiet else (lambda m: print(f'doctor: {m}', flush=True))
    params0 = load_params(args.params) if args.params else default_params()
    if args.heading is not None and len(args.heading) != len(args.bags):
        raise DoctorError(f'--heading gives {len(args.heading)} heading(s) for '
                          f'{len(args.bags)} BAG(s)')
    experiments, checks = _read_takes(args)
    calibration = None
    if args.calibration:
        takes = []
        for path, mass in args.calibration:
            take = read_experiment(path, args.namespace)
            tcheck = check_experiment(take, CALIBRATION_TOPICS)
            if not tcheck.ok:
                raise DoctorError(f'calibration take {path}: unusable: ' + '; '.join(
                    line.strip() for line in tcheck.summary().splitlines()))
            takes.append((screened_take(take, path, args.drop_outliers), mass))
        calibration = calibrate(takes, g=params0.g)
        log(f'calibration: inertial mass {calibration.inertial_mass:.4f} kg, friction '
            f'{calibration.friction_force:.4f} N')
    notes = mass_checks(params0, {'M': None, 'm': None}, calibration, args.total_mass)
    for note in notes:
        print(f'doctor: WARNING: {note}', file=sys.stderr, flush=True)
    several = len(experiments) > 1 or args.heading is not None
    diag = diagnose(experiments if several else experiments[0], params0,
                    calibration=calibration, total_mass=args.total_mass, config=DoctorConfig(),
                    log=log, align_commands=args.command_at_effort, headings=args.heading)
    if len(diag.data.takes) > 1:
        log('takes: ' + '; '.join(f'{t.source} heading {t.heading:+d} ({t.heading_from})'
                                  for t in diag.data.takes))
    rep = write(diag, args.out, plots=not args.no_plots)
    rep = add_data_checks(rep, checks, notes, args)
    cause = rep['cause'] if rep['discrepancy_detected'] else 'none (model explains the data)'
    gain = f', held-out gain {rep["gain"]:.2f}' if rep.get('gain') is not None else ''
    log(f'cause: {cause}{gain}; report in {args.out}/report.md')
    return rep


def add_data_checks(rep: dict, checks: dict, notes: list[str], args) -> dict:
    """Put the data checks (bag issues, screening, dropped samples) and the mass cautions
    into report.json and report.md; a weighed mass the baseline fit did not meet is a
    warning (it did not anchor the scale)."""
    warnings = list(notes)
    base = (rep.get('baseline') or {}).get('params') or {}
    if args.total_mass is not None and base.get('M') is not None and base.get('m') is not None:
        got = float(base['M']) + float(base['m'])
        if math.isfinite(got) and abs(got - args.total_mass) > 0.01 * args.total_mass:
            warnings.append(f'the weighed total mass was NOT met: baseline M + m = {got:.5g} '
                            f'kg vs --total-mass {args.total_mass:.5g} kg; it did not anchor '
                            'the scale')
    for w in warnings[len(notes):]:
        print(f'doctor: WARNING: {w}', file=sys.stderr, flush=True)
    rep = dict(rep)
    rep['data_checks'] = checks
    rep['warnings'] = list(rep.get('warnings') or []) + warnings
    out = Path(args.out)
    lines = ['', '## Data checks', '']
    lines += [f'- {i["severity"]} {i["topic"]} {i["kind"]} x{i["count"]} {i["detail"]}'
              for i in checks['issues']] or ['No issue found.']
    dropped = checks['screening']['dropped']
    if dropped:
        for topic, rows in dropped['samples'].items():
            lines.append(f'- dropped from {topic}: ' + ', '.join(
                f'sample {i} (stamp {t:.6f} s)' for i, t in rows))
        if dropped['span'] is not None:
            lines.append(f'- cut to the span without a jump: stamps {dropped["span"]}')
    lines += [f'- WARNING: {w}' for w in warnings]
    try:
        (out / 'report.json').write_text(json.dumps(rep, indent=2) + '\n')
        with (out / 'report.md').open('a') as md:
            md.write('\n'.join(lines) + '\n')
    except (OSError, TypeError, ValueError) as err:
        raise ReportWriteError(f'cannot write the data checks to {out}: {err}') from err
    return rep


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``doctor``."""
    __import__('kf_board_ros.threads').threads.limit_blas_threads()   # BLAS off the sim threads
    args = build_parser().parse_args(argv)
    try:
        run(args)
    except (BagError, IdentError, ModelError, DoctorError, ReportWriteError) as err:
        print(f'doctor: error: {err}', file=sys.stderr)
        return 2
    return 0


if __name__ == '__main__':
    sys.exit(main())
