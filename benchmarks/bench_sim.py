"""Simulator speed: one 10 s run of the paper's Sec. 3.1 case, against scipy's solve_ivp
(RK45, rtol 1e-9, with events, on the same model), and a 1000-set sweep. Prints, never asserts.

Usage: python benchmarks/bench_sim.py [--sweep-sets N] [--quick]
"""
import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), '..'))

import numpy as np  # noqa: E402

from kf_board_ros.model.gait import gait_metrics, trajectory_gait  # noqa: E402
from kf_board_ros.model.params import BoardParams  # noqa: E402
from kf_board_ros.model.reference import simulate_reference  # noqa: E402
from kf_board_ros.model.simulator import simulate  # noqa: E402
from kf_board_ros.model.sweep import run_batch  # noqa: E402


def best_of(fn, n):
    times = []
    out = None
    for _ in range(n):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument('--sweep-sets', type=int, default=1000)
    ap.add_argument('--quick', action='store_true', help='fewer repetitions')
    args = ap.parse_args()
    p = BoardParams()
    t_end = 10.0
    t0 = time.perf_counter()
    simulate(p, 0.1)
    print(f'compile / cache load: {time.perf_counter() - t0:.2f} s')
    ref_wall, ref = best_of(lambda: simulate_reference(p, t_end, rtol=1e-9, method='RK45'),
                            1 if args.quick else 2)
    g_ref = gait_metrics(ref['t'], ref['x1'], ref['theta'], ref['omega'], ref['mode'], settle=4.0)
    print(f'baseline solve_ivp RK45 rtol 1e-9 + events: {ref_wall * 1e3:8.1f} ms  '
          f'({t_end / ref_wall:7.0f}x real time), {int(ref["n_events"])} events, '
          f'displacement/cycle {g_ref.displacement_per_cycle * 1e3:.6f} mm')
    for rtol in (1e-6, 1e-7, 1e-8, 1e-9):
        wall, traj = best_of(lambda: simulate(p, t_end, rtol=rtol, dt_out=1e-3),
                             3 if args.quick else 10)
        g = trajectory_gait(traj, settle=4.0)
        err = g.displacement_per_cycle / g_ref.displacement_per_cycle - 1
        print(f'kf_board DP5 kernel rtol {rtol:.0e}:            {wall * 1e3:8.1f} ms  '
              f'({t_end / wall:7.0f}x real time, {ref_wall / wall:6.1f}x faster than baseline), '
              f'{traj.n_steps} steps, {len(traj.events.t)} events, '
              f'displacement/cycle error {err * 100:+.2e} %')
    # sweep throughput
    rng = np.random.default_rng(0)
    sets = [p.replace(torque=float(rng.uniform(0.15, 0.6)), mu=float(rng.uniform(0.1, 0.5)),
                      slider_angle=float(rng.uniform(0.2, 1.2)))
            for _ in range(args.sweep_sets)]
    for workers in (1, os.cpu_count() or 1):
        t0 = time.perf_counter()
        res = run_batch(sets, t_end=t_end, rtol=1e-8, workers=workers)
        wall = time.perf_counter() - t0
        failed = sum(r.metrics is None for r in res)
        print(f'sweep {len(sets)} sets x {t_end:.0f} s on {workers} thread(s): {wall:6.2f} s '
              f'({len(sets) / wall:6.1f} sets/s, {len(sets) * t_end / wall:8.0f}x real time), '
              f'{failed} failed')


if __name__ == '__main__':
    main()
