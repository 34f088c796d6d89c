"""The README's main job on the embedded default (no hardware, no arguments needed).

Runs the twin on the paper's parameters (Sec. 3.1 and the Sec. 3.2 LEGO board), prints the
steady gait next to the paper's reference figures and writes the paper's simulation figures
(CSV + PNG) under ``--out``.
"""
from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from kf_board_ros.model.errors import ModelError
from kf_board_ros.model.gait import trajectory_gait
from kf_board_ros.model.params import BoardParams, load_params
from kf_board_ros.model.simulator import simulate
from kf_board_ros.model.sweep_cli import FIGURES, figure


def twin_summary(params: BoardParams, t_end: float = 20.0) -> str:
    """One line of steady gait metrics of a parameter set."""
    traj = simulate(params, t_end)
    g = trajectory_gait(traj)
    return (f'crank {g.crank_speed:6.2f} rad/s  gait {g.gait_frequency:5.2f} Hz  '
            f'{g.displacement_per_cycle * 1e3:6.2f} mm/cycle  (back {g.backward_per_cycle * 1e3:5.2f}'
            f' mm)  {g.average_velocity:6.3f} m/s  stick {g.stick_fraction * 100:4.1f} %  '
            f'no contact {g.flight_fraction * 100:4.1f} %')


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point."""
    ap = argparse.ArgumentParser(prog='virtual_lab', description=__doc__)
    ap.add_argument('--out', default='out/lab', help='output directory')
    ap.add_argument('--params', help='extra ROS 2 parameters YAML to simulate as well')
    args = ap.parse_args(argv)
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        print('KF board twin, steady gait (paper reference in brackets, NOTES.md):')
        cases = [('Sec. 3.1 u = 0.3', BoardParams.paper_simulation(), '[29.0 rad/s, 4.61 Hz, '
                  '33.8 mm, 0.156 m/s]'),
                 ('Sec. 3.1 u = 0.4', BoardParams(torque=0.4), '[38.7 rad/s, 6.15 Hz, 33.8 mm, '
                  '0.208 m/s, contact lost ~11 %]'),
                 ('Sec. 3.2 LEGO  ', BoardParams.paper_experiment(), '[18.1 rad/s, 2.88 Hz, '
                  '10.3 mm, 0.030 m/s]')]
        if args.params:
            cases.append((args.params, load_params(args.params), ''))
        for name, params, ref in cases:
            print(f'  {name}: {twin_summary(params)} {ref}')
        for name in FIGURES:
            figure(name, BoardParams.paper_simulation(), out, 13, 8.0)
        print(f'paper figures (CSV + PNG) written to {out.resolve()} '
              f'in {time.perf_counter() - t0:.1f} s')
    except (ModelError, OSError) as err:
        print(f'virtual_lab: error: {err}', file=sys.stderr)
        return 2
    return 0


if __name__ == '__main__':
    sys.exit(main())
