"""Simulator speed at equal accuracy, in one run: 10 s of the paper's Sec. 3.1 case (u = 0.3 N m).

Prints, never asserts. Compared, interleaved and repeated (min and median, CPU time beside wall
time), each with its x1 error after 10 s against a tight reference (the twin at rtol 1e-12,
itself checked against solve_ivp DOP853 rtol 1e-10 with events):

* the twin at its default settings (simulate(params, 10.0): DEFAULT_RTOL, 1 kHz outputs);
* scipy's solve_ivp with terminal events on the same model at EQUAL accuracy: the loosest
  rtol (DOP853, then RK45) whose x1 error is within the twin's;
* a cost bound: fixed-step RK4 compiled with numba, dt 1 ms, on the same right-hand side as
  the twin's steps (dynamics.rhs_scalar, the basic specialisation the default model runs) with
  the slip direction taken at each step's start (no stick, no event location; not a solution,
  its error is printed to show it);

then a sweep of --sweep-sets parameter sets x 10 s through kf_board_ros.engine: serial, on a
local Dask cluster of worker processes and on threads, with the results compared.

Usage: python benchmarks/bench_sim.py [--quick] [--sweep-sets N] [--repeats R]
CI: bench_sim.py --quick --sweep-sets 1000 (budget 240 s on 2 shared cores).
"""
import argparse
import functools
import math
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), '..'))

import numpy as np  # noqa: E402
from numba import njit  # noqa: E402

from kf_board_ros import engine  # noqa: E402
from kf_board_ros.model.dynamics import is_basic, pack, rhs_scalar, SLIP_NEG, SLIP_POS  # noqa: E402,E501
from kf_board_ros.model.params import BoardParams  # noqa: E402
from kf_board_ros.model.reference import simulate_reference  # noqa: E402
from kf_board_ros.model.simulator import _initial_state, DEFAULT_RTOL, simulate  # noqa: E402
from kf_board_ros.model.sweep import run_one  # noqa: E402

T_END = 10.0


@njit(cache=False)
def _rk4_stage(mode, y, u, pv, k):
    """k = f(y) by the twin's right-hand side of the basic model (is_basic(pv) must hold)."""
    d = rhs_scalar(mode, y[1], y[2], y[3], u, pv, math.sin(y[1]), math.cos(y[1]), True)
    for i in range(6):
        k[i] = d[i]


@njit(cache=False)
def rk4_fixed(y0, pv, u, dt, n):
    """Fixed-step RK4 of the slip dynamics (direction from v at each step start); x1 per step."""
    y = y0.copy()
    k1 = np.empty(6)
    k2 = np.empty(6)
    k3 = np.empty(6)
    k4 = np.empty(6)
    yt = np.empty(6)
    x1 = np.empty(n + 1)
    x1[0] = y[0]
    for j in range(n):
        mode = SLIP_POS if y[2] >= 0.0 else SLIP_NEG
        _rk4_stage(mode, y, u, pv, k1)
        for i in range(6):
            yt[i] = y[i] + 0.5 * dt * k1[i]
        _rk4_stage(mode, yt, u, pv, k2)
        for i in range(6):
            yt[i] = y[i] + 0.5 * dt * k2[i]
        _rk4_stage(mode, yt, u, pv, k3)
        for i in range(6):
            yt[i] = y[i] + dt * k3[i]
        _rk4_stage(mode, yt, u, pv, k4)
        for i in range(6):
            y[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        x1[j + 1] = y[0]
    return x1


def timed(fn):
    """(cpu s, wall s, result) of one call."""
    c0 = time.process_time()
    w0 = time.perf_counter()
    out = fn()
    return time.process_time() - c0, time.perf_counter() - w0, out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--sweep-sets', type=int, default=1000)
    ap.add_argument('--quick', action='store_true', help='3 repeats instead of 7 (CI)')
    ap.add_argument('--repeats', type=int, default=None)
    args = ap.parse_args()
    repeats = args.repeats or (3 if args.quick else 7)
    t_start = time.perf_counter()
    p = BoardParams()
    pv = pack(p)
    if not is_basic(pv):
        sys.exit('the defaults are no longer the basic model: the RK4 bound would run the wrong '
                 'right-hand side (rhs_scalar with basic=True)')
    print(f'machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} '
          f'(1 min) at start; times are CPU (process_time) and wall (perf_counter)')
    c, w, _ = timed(lambda: simulate(p, 0.1))
    rk4_fixed(_initial_state(p), pv, p.torque, 1e-3, 10)
    print(f'compile / cache load: {w:.2f} s wall')

    # reference: the twin at rtol 1e-12, checked against solve_ivp DOP853 rtol 1e-10
    x_ref = simulate(p, T_END, rtol=1e-12, t_out=np.array([T_END])).x1[-1]
    c, w, ref2 = timed(lambda: simulate_reference(p, T_END, rtol=1e-10, method='DOP853'))
    print(f'reference x1(10 s) = {x_ref:.9f} m (twin rtol 1e-12); solve_ivp DOP853 rtol 1e-10 '
          f'+ events differs by {ref2["x1"][-1] - x_ref:+.1e} m ({c:.1f} s CPU)')

    def err(x):
        return abs(x - x_ref)

    twin_err = err(simulate(p, T_END).x1[-1])
    # solve_ivp at equal accuracy: the loosest tolerance within the twin's error
    chosen = None
    for method in ('DOP853', 'RK45'):
        for rtol in (1e-6, 1e-7, 1e-8, 1e-9, 1e-10):
            e = err(simulate_reference(p, T_END, rtol=rtol, method=method)['x1'][-1])
            if e <= twin_err:
                chosen = (method, rtol, e)
                break
        if chosen:
            break
    method, s_rtol, _ = chosen or ('DOP853', 1e-10, float('nan'))
    print(f'solve_ivp at equal accuracy: {method} rtol {s_rtol:.0e} (the loosest of 1e-6..1e-10 '
          f"with |x1 error| <= the twin's {twin_err:.1e} m)")

    n_rk = int(round(T_END / 1e-3))
    runs = {
        f'twin default (rtol {DEFAULT_RTOL:.0e}, 1 kHz out)':
            lambda: simulate(p, T_END).x1[-1],
        f'solve_ivp {method} rtol {s_rtol:.0e} + events':
            lambda: simulate_reference(p, T_END, rtol=s_rtol, method=method)['x1'][-1],
        'RK4 dt 1 ms, twin rhs, no events (bound)':
            lambda: rk4_fixed(_initial_state(p), pv, p.torque, 1e-3, n_rk)[-1],
    }
    cpu = {k: [] for k in runs}
    wall = {k: [] for k in runs}
    x_end = {}
    for _ in range(repeats):                     # interleaved: each round runs every variant
        for name, fn in runs.items():
            c, w, x = timed(fn)
            cpu[name].append(c)
            wall[name].append(w)
            x_end[name] = x
    print(f'\n10 s of Sec. 3.1, {repeats} interleaved repeats; CPU ms min / median, wall ms min / '
          f'median, real-time factor from the CPU minimum')
    print(f'{"implementation":44s} {"CPU min":>8s} {"CPU med":>8s} {"wall min":>8s} '
          f'{"wall med":>8s} {"x real":>7s}  x1 error')
    base = min(cpu[next(iter(runs))])
    for name in runs:
        cm = min(cpu[name])
        print(f'{name:44s} {cm * 1e3:8.2f} {statistics.median(cpu[name]) * 1e3:8.2f} '
              f'{min(wall[name]) * 1e3:8.2f} {statistics.median(wall[name]) * 1e3:8.2f} '
              f'{T_END / cm:7.0f}  {err(x_end[name]):.1e} m  ({cm / base:.2f}x the twin)')

    # sweep through the engine
    rng = np.random.default_rng(0)
    sets = [p.replace(torque=float(rng.uniform(0.15, 0.6)), mu=float(rng.uniform(0.1, 0.5)),
                      slider_angle=float(rng.uniform(0.2, 1.2)))
            for _ in range(args.sweep_sets)]
    n_w = engine.default_workers()
    print(f'\nsweep of {len(sets)} sets x {T_END:.0f} s (rtol {DEFAULT_RTOL:.0e}), once each '
          f'in this order; CPU = sum over tasks; local includes its cluster start-up')
    results = {}
    # importable task (workers are spawned and unpickle it by reference); CPU per task
    task = engine.timed(functools.partial(run_one, t_end=T_END, settle=None, rtol=DEFAULT_RTOL,
                                   dt_out=2e-3))
    for sched in ('serial', 'local', 'threads'):
        w0 = time.perf_counter()
        out = engine.map_tasks(task, sets, scheduler=sched, workers=n_w)
        w = time.perf_counter() - w0
        results[sched] = [r for r, _ in out]
        c = sum(t for _, t in out)
        failed = sum(r.metrics is None for r in results[sched])
        label = {'serial': 'serial (this process)',
                 'local': f'local Dask cluster, {n_w} processes',
                 'threads': f'{n_w} threads (this process)'}[sched]
        print(f'  {label:36s} wall {w:6.2f} s, tasks CPU {c:6.2f} s, '
              f'{len(sets) * T_END / w:7.0f}x real time, {failed} failed')
    same = all(results[s] == results['serial'] for s in results)
    print(f'  results identical to the serial run: {same}')
    print(f'\nbenchmark wall time {time.perf_counter() - t_start:.0f} s')


if __name__ == '__main__':
    main()
