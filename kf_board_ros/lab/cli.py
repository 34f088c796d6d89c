"""The README's main job: the virtual lab, end to end, without hardware (``bash run.sh``).

By default it runs the full lab: the twin's gait summary, then a hidden truth board behind an
EV3 emulator and a NatNet emulator, motor_driver_node + mocap_node against them, two recorded
experiments (identification, held-out validation), identify and doctor on the recording, the
twins (before, identified, extended) beside the replayed experiment, and a report (markdown +
PNG) whose path it prints. ``--twin-only`` runs just the twin: the gait on the paper's
parameters next to the paper's figures, and the paper's simulation figures (CSV + PNG).

Exit status: 0 done, 2 bad options/inputs, 3 a stage failed (a child died, a tool failed, an
output is missing: the message names it), 130 interrupted (every child is stopped).
"""
from __future__ import annotations

import argparse
import datetime
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from kf_board_ros.lab.errors import LabError, TruthError
from kf_board_ros.lab.exit_codes import (
    bad_input, guarded, stage_failed, STOPPED, usage_error)
from kf_board_ros.model.errors import ModelError
from kf_board_ros.model.gait import trajectory_gait
from kf_board_ros.model.params import BoardParams, load_params
from kf_board_ros.model.simulator import simulate

COMMAND = 'virtual_lab'
# the exit status of a run by the exception that ended it (the module doc)
EXIT_CODES = (STOPPED, bad_input(TruthError), stage_failed(LabError, ModelError, OSError))


def twin_summary(params: BoardParams, t_end: float = 20.0) -> str:
    """One line of steady gait metrics of a parameter set."""
    traj = simulate(params, t_end)
    g = trajectory_gait(traj)
    return (f'crank {g.crank_speed:6.2f} rad/s  gait {g.gait_frequency:5.2f} Hz  '
            f'{g.displacement_per_cycle * 1e3:6.2f} mm/cycle  '
            f'(back {g.backward_per_cycle * 1e3:5.2f} mm)  {g.average_velocity:6.3f} m/s  '
            f'stick {g.stick_fraction * 100:4.1f} %  '
            f'no contact {g.flight_fraction * 100:4.1f} %')


def twin_step(out: Path, extra_params: str | None, figures: bool) -> None:
    """The twin alone: gait on the paper's parameters (+ figures); raises ModelError/OSError."""
    from kf_board_ros.model.sweep_cli import FIGURES, figure
    t0 = time.perf_counter()
    print('KF board twin, steady gait (paper reference in brackets, NOTES.md):')
    cases = [('Sec. 3.1 u = 0.3', BoardParams.paper_simulation(), '[29.0 rad/s, 4.61 Hz, '
              '33.8 mm, 0.156 m/s]'),
             ('Sec. 3.1 u = 0.4', BoardParams(torque=0.4), '[38.7 rad/s, 6.15 Hz, 33.8 mm, '
              '0.208 m/s, contact lost ~11 %]'),
             ('Sec. 3.2 LEGO  ', BoardParams.paper_experiment(), '[18.1 rad/s, 2.88 Hz, '
              '10.3 mm, 0.030 m/s]')]
    if extra_params:
        cases.append((extra_params, load_params(extra_params), ''))
    for name, params, ref in cases:
        print(f'  {name}: {twin_summary(params)} {ref}')
    if figures:
        out.mkdir(parents=True, exist_ok=True)
        for name in FIGURES:
            figure(name, BoardParams.paper_simulation(), out, 13, 8.0)
        print(f'paper figures (CSV + PNG) written to {out.resolve()} '
              f'in {time.perf_counter() - t0:.1f} s')


def build_parser() -> argparse.ArgumentParser:
    """Command-line options of virtual_lab."""
    from kf_board_ros.lab.pipeline import STAGES
    from kf_board_ros.lab.truth import EFFECT_IDS
    ap = argparse.ArgumentParser(prog='virtual_lab', description=__doc__.split('\n\n')[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog='effect ids: ' + ', '.join(EFFECT_IDS))
    ap.add_argument('--out', default='out/lab', help='output directory (default out/lab)')
    ap.add_argument('--run-dir', help='directory of this lab run (default OUT/run-<UTC time>)')
    ap.add_argument('--twin-only', action='store_true',
                    help='only the twin: gait summary and the paper figures (the old main job)')
    ap.add_argument('--no-figures', action='store_true',
                    help='skip the paper figures (the twin gait summary still prints)')
    ap.add_argument('--params', help='twin-only: extra ROS 2 parameters YAML to simulate as well')
    ap.add_argument('--truth', default='config/lab_truth.yaml',
                    help='hidden truth file (sections truth_board, virtual_lab)')
    ap.add_argument('--effect', help="draw a random truth with this effect id ('random': any)")
    ap.add_argument('--seed', type=int, default=0, help='seed of --effect (magnitude, M, m, mu)')
    ap.add_argument('--experiment', default='config/lab_experiment.yaml',
                    help='torque profile of the identification run')
    ap.add_argument('--validation', default='config/lab_validation.yaml',
                    help='torque profile of the held-out validation run')
    ap.add_argument('--twin-params', default='config/paper_experiment.yaml',
                    help="the twin's parameters before identification (also identify's --params)")
    ap.add_argument('--time-scale', type=float, default=1.0,
                    help="multiply the profiles' times (e.g. 0.5 for a short run)")
    ap.add_argument('--no-replay', action='store_true',
                    help='skip the twins beside the replayed experiment (ROS stage)')
    ap.add_argument('--no-separating-takes', action='store_true',
                    help='never record the takes a tie asks for (by default, when the doctor '
                         'reports floor_slope and direction_dependent_friction tied, the lab '
                         'records the board turned around and runs the doctor on both takes)')
    ap.add_argument('--until', choices=STAGES, default='report',
                    help='stop after this stage (default: the whole pipeline)')
    ap.add_argument('--domain-id', type=int, help='ROS_DOMAIN_ID (default: a free one, leased)')
    ap.add_argument('--verbose', action='store_true', help="echo every child's output")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point (see the module doc for the exit status)."""
    args = build_parser().parse_args(argv)
    out = Path(args.out)
    status, _ = guarded(COMMAND, (bad_input(ModelError, OSError),), lambda: twin_step(
        out / 'twin' if not args.twin_only else out, args.params, figures=not args.no_figures))
    if status or args.twin_only:
        return status
    if not 0.05 <= args.time_scale <= 10:
        return usage_error(COMMAND, '--time-scale must be within [0.05, 10]')
    from kf_board_ros.lab.pipeline import LabOptions, LabPipeline
    from kf_board_ros.lab.supervisor import Supervisor
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime('%Y%m%d-%H%M%S')
    run_dir = Path(args.run_dir) if args.run_dir else out / f'run-{stamp}'
    if run_dir.exists() and any(run_dir.iterdir()):
        return usage_error(COMMAND, f'run directory {run_dir} exists and is not empty')
    options = LabOptions(
        run_dir=run_dir, truth_file=Path(args.truth), effect=args.effect, seed=args.seed,
        experiment=Path(args.experiment), validation=Path(args.validation),
        twin_params=Path(args.twin_params), time_scale=args.time_scale,
        replay=not args.no_replay, until=args.until,
        separating_takes=not args.no_separating_takes)
    if args.effect is not None:
        print(f'virtual_lab: hidden truth drawn with --effect {args.effect} --seed {args.seed}')
    echo = (lambda name, line: print(f'    {name}: {line}', flush=True)) if args.verbose else None
    status, sup = guarded(COMMAND, (bad_input(LabError),), lambda: Supervisor(
        domain_id=args.domain_id, log_dir=run_dir / 'logs', echo=echo))
    if status:
        return status
    print(f'virtual lab run in {run_dir} (ROS_DOMAIN_ID={sup.domain_id}, discovery LOCALHOST; '
          f'child logs in {run_dir / "logs"})', flush=True)
    with sup.signals():
        try:
            status, result = guarded(COMMAND, EXIT_CODES, lambda: LabPipeline(
                options, sup, say=lambda s: print(s, flush=True)).run())
        finally:
            codes = sup.stop_all()
            sup.close()
            left = [n for n, c in codes.items() if c is None]
            if left:
                print(f'virtual_lab: could not stop {left}', file=sys.stderr)
    if status == 0 and result.report_md is None:
        print(f'virtual_lab: stopped after stage {args.until!r}; outputs in {run_dir}')
    elif status == 0:
        r = result
        print(f'hidden cause {r.hidden_effects}, doctor named '
              f'{(r.doctor_report or {}).get("cause")!r}; held-out RMSE before '
              f'{r.scores.get("before", float("nan")) * 1e3:.2f} mm -> after '
              f'{r.scores.get("extended", float("nan")) * 1e3:.2f} mm')
        print(f'report: {Path(r.report_md).resolve()}')
    return status


if __name__ == '__main__':
    sys.exit(main())
