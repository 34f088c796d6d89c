"""
Benchmark of the identification: prints numbers, asserts nothing.

A synthetic experiment (truth at rtol 1e-11, the full sensor model: mocap 120 Hz, 0.2 mm noise,
jitter, drops, marker offsets; encoder 100 Hz, 1 degree) of ``--duration`` seconds (default 20)
plus two pulley takes, truth drawn away from the start values; the wall time of the whole
identification (check, fit on 70 %, held-out free run, statistics), the recovery errors and the
held-out fit %. Goal: < 30 s for 20 s on 2 cores. Also the wall time per simulated second of
one residual evaluation.

Usage: python benchmarks/bench_identify.py [--duration S] [--workers N] [--seeds K] [--quick]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from kf_board_ros.ident.calibration import calibrate, pulley_take  # noqa: E402
from kf_board_ros.ident.pipeline import identify  # noqa: E402
from kf_board_ros.ident.synthetic import synthesize  # noqa: E402
from kf_board_ros.model.params import BoardParams  # noqa: E402
from kf_board_ros.model.simulator import simulate  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[1])
    ap.add_argument('--duration', type=float, default=20.0, help='experiment length [s]')
    ap.add_argument('--workers', type=int, default=2, help='simulation threads')
    ap.add_argument('--seeds', type=int, default=1, help='number of experiments')
    ap.add_argument('--quick', action='store_true', help='6 s experiment, one seed (CI)')
    args = ap.parse_args()
    duration = 6.0 if args.quick else args.duration
    start = BoardParams.paper_experiment()
    simulate(start, 0.1)  # compile / load the kernels outside the timing
    print(f'identify benchmark: {duration:g} s experiments, {args.workers} worker(s)')
    for seed in range(args.seeds):
        rng = np.random.default_rng(100 + seed)
        f = rng.uniform(0.85, 1.15, 4)
        truth = start.replace(M=start.M * f[0], m=start.m * f[1], torque=start.torque * f[2],
                              mu=start.mu * f[3])
        t0 = time.perf_counter()
        run = synthesize(truth, duration, rng)
        cal = calibrate([(pulley_take(truth, w, rng), w) for w in (0.03, 0.06)], truth.g)
        t_gen = time.perf_counter() - t0
        t0 = time.perf_counter()
        ident = identify(run.experiment, start, calibration=cal, workers=args.workers)
        wall = time.perf_counter() - t0
        res = ident.fit
        errs = []
        for name, true in (('M', truth.M), ('m', truth.m), ('torque', truth.torque),
                           ('mu', truth.mu)):
            z = (res.values[name] - true) / res.std[name]
            errs.append(f'{name} {100 * (res.values[name] / true - 1):+.3f} % (z {z:+.2f})')
        held = ident.heldout_fit_percent()
        print(f'  seed {seed}: identify wall time {wall:.2f} s (generation {t_gen:.2f} s, '
              f'{res.nfev} evaluations, {len(res.shooting)} windows, '
              f'{res.n_residuals} residuals)')
        print('    recovery: ' + ', '.join(errs))
        print('    held-out fit %: ' + ', '.join(f'{c} {v:.2f}' for c, v in held.items()))
    t_out = np.arange(0, duration, 1 / 120)
    t0 = time.perf_counter()
    for _ in range(5):
        simulate(start, duration, t_out=t_out, rtol=1e-9)
    per = (time.perf_counter() - t0) / 5 / duration
    print(f'  simulation at the fit tolerance (rtol 1e-9): {1e3 * per:.2f} ms per simulated s')


if __name__ == '__main__':
    main()
