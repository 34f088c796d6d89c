"""gait_sweep: the paper's simulation figures (Fig. 7-11, 19-21) as CSV + PNG, or any sweep.

Examples::

    gait_sweep --figure all --out out/figures
    gait_sweep --figure fig10 --points 37
    gait_sweep --params config/paper_experiment.yaml --sweep torque --values 0.1:0.4:16
    gait_sweep --sweep mu --values 0.1:0.5:2000 --scheduler tcp://10.0.0.5:8786

The runs of a sweep go through kf_board_ros.engine: --scheduler threads (default: the compiled
simulator releases the GIL, no start-up), serial, local (a Dask cluster of one process per core
started for the run), auto (local for >= 256 runs), or the address of a Dask scheduler
(``dask scheduler`` + ``dask worker ADDRESS --nthreads 1`` on each machine).
"""
from __future__ import annotations

import argparse
import csv
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from kf_board_ros.engine import check_scheduler, EngineError
from kf_board_ros.model.errors import ModelError
from kf_board_ros.model.params import BoardParams, field_names, load_params
from kf_board_ros.model.simulator import simulate, Trajectory
from kf_board_ros.model.sweep import metrics_table, run_batch, sweep

FIGURES = ('fig7', 'fig8', 'fig9', 'fig10', 'fig11', 'fig19', 'fig20', 'fig21')


def _plt():
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def write_csv(path: Path, columns: dict[str, np.ndarray]) -> None:
    """Write equal-length columns to a CSV file with a header row."""
    names = list(columns)
    with path.open('w', newline='') as fh:
        w = csv.writer(fh)
        w.writerow(names)
        for row in zip(*(columns[n] for n in names)):
            w.writerow([f'{v:.9g}' for v in row])


def _history(traj: Trajectory, out: Path, name: str, title: str, simplified: bool) -> None:
    plt = _plt()
    rel = traj.x2 - traj.x1
    write_csv(out / f'{name}.csv', {'t': traj.t, 'x1': traj.x1, 'x2': traj.x2, 'rel': rel,
                                     'y2': traj.z2, 'omega': traj.omega, 'v': traj.v,
                                     'N': traj.normal, 'friction': traj.friction,
                                     'mode': traj.mode.astype(float)})
    fig, ax = plt.subplots(2, 2, figsize=(11, 8))
    ax[0, 0].plot(traj.t, traj.x1, label='x1 (board)')
    ax[0, 0].plot(traj.t, traj.x2, label='x2 (mass)')
    ax[0, 0].plot(traj.t, rel, label='x2 - x1')
    ax[0, 0].plot(traj.t, traj.z2, label='y2')
    ax[0, 0].set_xlabel('t [s]')
    ax[0, 0].set_ylabel('position [m]')
    ax[0, 0].legend()
    if simplified:
        p = traj.params
        m2 = p.m
        # inputs of Eq. 31 and 33 from the prescribed path (x2dd = x1dd + rel dd)
        x1dd = np.gradient(traj.v, traj.t)
        rel_dd = -p.ellipse_alpha * p.crank_speed ** 2 * np.cos(traj.theta)
        u1 = -m2 * (x1dd + rel_dd)
        u2 = -m2 * p.g + p.ellipse_beta * p.crank_speed ** 2 * m2 * np.cos(
            traj.theta + p.ellipse_phase)
        ax[0, 1].plot(traj.t, u1, label='u1 [N]')
        ax[0, 1].plot(traj.t, u2, label='u2 [N]')
        ax[0, 1].plot(traj.t, traj.normal, label='N [N]')
        ax[0, 1].legend()
    else:
        ax[0, 1].plot(traj.t, traj.omega)
        ax[0, 1].set_ylabel('crank speed [rad/s]')
    ax[0, 1].set_xlabel('t [s]')
    ax[1, 0].plot(rel, traj.z2)
    ax[1, 0].set_xlabel('x2 - x1 [m]')
    ax[1, 0].set_ylabel('y2 [m]')
    ax[1, 0].set_aspect('equal', adjustable='datalim')
    ax[1, 1].plot(rel, traj.v)
    ax[1, 1].set_xlabel('x2 - x1 [m]')
    ax[1, 1].set_ylabel('board velocity [m/s]')
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out / f'{name}.png', dpi=90)
    plt.close(fig)


def figure(name: str, base: BoardParams, out: Path, points: int, t_end: float,
           scheduler: str | None = None, workers: int | None = None) -> Path:
    """Produce one paper figure (CSV + PNG) into ``out``; return the PNG path.

    ``scheduler``/``workers``: where the sweeps run (kf_board_ros.engine.map_tasks).
    """
    batch = {'scheduler': scheduler, 'workers': workers}
    plt = _plt()
    out.mkdir(parents=True, exist_ok=True)
    if name in ('fig7', 'fig8'):
        p = base.replace(torque=0.3 if name == 'fig7' else 0.4)
        traj = simulate(p, 2.0, dt_out=5e-4)
        _history(traj, out, name, f'KF board, u = {p.torque} N m '
                 f'(contact lost {traj.events.count("contact_lost")} times)', False)
    elif name == 'fig9':
        p = base.replace(torque=0.3)
        traj = simulate(p, 4.0, dt_out=2e-4)
        turns = (traj.theta - traj.theta[0]) / (2 * math.pi)
        sel = (turns >= 12) & (turns <= 13)
        rel = traj.x2 - traj.x1
        write_csv(out / 'fig9.csv', {'t': traj.t[sel], 'x1': traj.x1[sel], 'rel': rel[sel],
                                     'v': traj.v[sel], 'mode': traj.mode[sel].astype(float)})
        fig, ax = plt.subplots(1, 2, figsize=(11, 4))
        ax[0].plot(traj.t[sel], traj.x1[sel] - traj.x1[sel][0], label='x1 - x1(0)')
        ax[0].plot(traj.t[sel], rel[sel] - rel[sel].mean(), label='x2 - x1 (centred)')
        stick = traj.mode[sel] == 0
        ax[0].plot(traj.t[sel][stick], np.zeros(stick.sum()), 'k.', ms=2, label='stick')
        ax[0].legend()
        ax[0].set_xlabel('t [s]')
        ax[1].plot(rel[sel], traj.v[sel])
        ax[1].set_xlabel('x2 - x1 [m]')
        ax[1].set_ylabel('board velocity [m/s]')
        fig.suptitle('one steady gait cycle, u = 0.3 N m')
        fig.tight_layout()
        fig.savefig(out / 'fig9.png', dpi=90)
        plt.close(fig)
    elif name == 'fig10':
        values = np.linspace(0.1, 1.0, points)
        fig, ax = plt.subplots(1, 3, figsize=(14, 4))
        for policy in ('free', 'literal'):
            res = sweep(base.replace(contact_loss=policy), 'torque', values, t_end=t_end,
                        **batch)
            tab = metrics_table(res, 'torque')
            write_csv(out / f'fig10_{policy}.csv', tab)
            ax[0].plot(tab['gait_frequency'], 1e3 * tab['displacement_per_cycle'], 'o-',
                       label=f'contact loss: {policy}')
            ax[1].plot(tab['gait_frequency'], tab['average_velocity'], 'o-', label=policy)
            ax[2].plot(tab['torque'], tab['flight_fraction'], 'o-', label=policy)
        ax[0].set_xlabel('gait frequency [Hz]')
        ax[0].set_ylabel('displacement per cycle [mm]')
        ax[1].set_xlabel('gait frequency [Hz]')
        ax[1].set_ylabel('average velocity [m/s]')
        ax[2].set_xlabel('torque u [N m]')
        ax[2].set_ylabel('fraction of time without contact')
        ax[0].legend()
        fig.tight_layout()
        fig.savefig(out / 'fig10.png', dpi=90)
        plt.close(fig)
    elif name == 'fig11':
        angles = np.linspace(math.radians(5), math.radians(85), points)
        fig, ax = plt.subplots(figsize=(7, 4))
        for u in (0.3, 0.4, 0.5):
            res = sweep(base.replace(torque=u), 'slider_angle', angles, t_end=t_end,
                        **batch)
            tab = metrics_table(res, 'slider_angle')
            write_csv(out / f'fig11_u{u:.1f}.csv', tab)
            ax.plot(np.degrees(tab['slider_angle']), tab['average_velocity'], 'o-',
                    label=f'u = {u} N m')
        ax.set_xlabel('slider angle [deg]')
        ax.set_ylabel('average velocity [m/s]')
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / 'fig11.png', dpi=90)
        plt.close(fig)
    elif name in ('fig19', 'fig21'):
        p = BoardParams.paper_simplified(0.0 if name == 'fig19' else -0.6)
        traj = simulate(p, 2.0, dt_out=5e-4)
        _history(traj, out, name, f'simplified model, phase p = {p.ellipse_phase} rad', True)
    elif name == 'fig20':
        phases = np.linspace(-math.pi, math.pi, points)
        res = sweep(BoardParams.paper_simplified(0.0), 'ellipse_phase', phases, t_end=t_end,
                    **batch)
        tab = metrics_table(res, 'ellipse_phase')
        write_csv(out / 'fig20.csv', tab)
        fig, ax = plt.subplots(figsize=(7, 4))
        ax.plot(tab['ellipse_phase'], 1e3 * tab['displacement_per_cycle'], 'o-')
        ax.set_xlabel('phase difference p [rad]')
        ax.set_ylabel('displacement per cycle [mm]')
        fig.tight_layout()
        fig.savefig(out / 'fig20.png', dpi=90)
        plt.close(fig)
    else:
        raise ValueError(f'unknown figure {name!r}; choose from {FIGURES}')
    return out / f'{name}.png'


def parse_values(text: str) -> np.ndarray:
    """'a:b:n' (n points from a to b) or 'v1,v2,...'."""
    try:
        if ':' in text:
            a, b, n = text.split(':')
            return np.linspace(float(a), float(b), int(n))
        return np.array([float(v) for v in text.split(',')])
    except ValueError as err:
        raise argparse.ArgumentTypeError(f'bad --values {text!r}: {err}') from err


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point."""
    ap = argparse.ArgumentParser(prog='gait_sweep', description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--params', help='ROS 2 parameters YAML (default: paper Sec. 3.1 values)')
    ap.add_argument('--figure', choices=FIGURES + ('all',), help='a paper figure, or all')
    ap.add_argument('--sweep', metavar='NAME', help='parameter to sweep (a BoardParams field)')
    ap.add_argument('--values', type=parse_values, help="'a:b:n' or 'v1,v2,...'")
    ap.add_argument('--t-end', type=float, default=10.0, help='simulated seconds per run')
    ap.add_argument('--points', type=int, default=19, help='points per figure sweep')
    ap.add_argument('--out', default='out/figures', help='output directory')
    ap.add_argument('--scheduler', default='threads',
                    help='threads, serial, local, auto, or a Dask address (tcp://host:8786)')
    ap.add_argument('--workers', type=int, default=None,
                    help='threads / local worker processes (default: cores)')
    args = ap.parse_args(argv)
    try:
        check_scheduler(args.scheduler)
    except EngineError as err:
        ap.error(str(err))
    if args.workers is not None and not 1 <= args.workers <= 1024:
        ap.error(f'--workers must be in [1, 1024], got {args.workers}')
    try:
        base = load_params(args.params) if args.params else BoardParams.paper_simulation()
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        if args.figure:
            names = FIGURES if args.figure == 'all' else (args.figure,)
            for name in names:
                path = figure(name, base, out, args.points, args.t_end,
                              args.scheduler, args.workers)
                print(f'{name}: {path}  ({time.perf_counter() - t0:.1f} s)')
        if args.sweep:
            if args.sweep not in field_names():
                ap.error(f'--sweep {args.sweep}: not a model parameter')
            if args.values is None:
                ap.error('--sweep needs --values')
            res = run_batch((base.replace(**{args.sweep: float(v)}) for v in args.values),
                            t_end=args.t_end, scheduler=args.scheduler, workers=args.workers)
            tab = metrics_table(res, args.sweep)
            path = out / f'sweep_{args.sweep}.csv'
            write_csv(path, tab)
            failed = [r for r in res if r.error]
            for r in failed:
                print(f'  {args.sweep} = {getattr(r.params, args.sweep)}: {r.error}',
                      file=sys.stderr)
            print(f'sweep {args.sweep}: {len(res)} runs ({len(failed)} failed) -> {path}')
        if not (args.figure or args.sweep):
            ap.error('nothing to do: give --figure and/or --sweep')
    except (ModelError, EngineError, OSError) as err:
        print(f'gait_sweep: error: {err}', file=sys.stderr)
        return 2
    return 0


if __name__ == '__main__':
    sys.exit(main())
