"""Benchmark of the model doctor (prints; asserts nothing).

1. Wall and CPU time of a full diagnosis of a 20 s experiment, as the machine is and with one
   core kept busy by another process (goal < 60 s wall on 2 cores either way).
2. A confusion table over random trials: every effect id (and 'none') hidden at a random
   plausible magnitude (kf_board_ros.doctor.trials), diagnosed blind; rows = hidden effect,
   columns = named cause; per-effect detection rate, mean held-out gain, mean wall time.

    python benchmarks/bench_doctor.py [--quick] [--trials N] [--duration S]
        [--protocol staircase|constant] [--seed K]
    python benchmarks/bench_doctor.py --alt [--trials N] [--truths a,b,...] [--seed K]
    python benchmarks/bench_doctor.py --heading [--trials N] [--duration S] [--seed K]

``--alt``: the confusion table over the second truth generator (kf_board_ros.doctor.alt_truth:
other friction and motor laws, effects outside the vocabulary, its own integrator and sensor
model), with the verdicts of alt_truth.verdict: right (or a tie including it), none,
unexplained, partial (a cause not there, with remaining_discrepancy) and **false** (a cause not
there, presented as the whole story).

``--heading``: the heading pair (floor_slope, direction_dependent_friction) drawn from the
alternative truths, two takes of one board, the second turned around; each diagnosed on its
first take alone and on both jointly. Per trial the one-take and joint answers; separated =
the truth's effect named jointly and the other of the pair not tied to it.

``--timing-truth NAME``: the 20 s timing also on an alternative truth (a 20 s staircase take;
default strong_static, the slowest kind the issue measured; 'none' skips it; with ``--quick``
only when named).
``--quick`` (CI): the 20 s timing with a constant take (``--busy``: also with one core kept busy,
as the full run always does), then one trial each of three effects.
Protocol 'staircase' is the doctor's recommended take: a 4-level torque staircase, with pulley
takes and the weighed mass for wheel_inertia and motor_torque_speed; 'constant' is one
constant-torque take (the three torque/mass-like effects are then expected as 'confounded').
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from kf_board_ros.doctor.alt_truth import (  # noqa: E402
    alt_trial_task, ALT_TRUTHS, HEADING_TRUTHS, make_alt_takes, make_alt_trial, verdict)
from kf_board_ros.doctor.doctor import diagnose  # noqa: E402
from kf_board_ros.doctor.effects import EFFECT_IDS  # noqa: E402
from kf_board_ros.doctor.trials import (  # noqa: E402
    make_trial, run_trials, START, TrialError)
from kf_board_ros.ident.calibration import calibrate  # noqa: E402

NEEDS_PULLEY = ('wheel_inertia', 'motor_torque_speed')


def one(rng, effect: str | None, duration: float, protocol: str):
    """Run one trial; returns (named cause or 'none', gain, wall time, confounded ids)."""
    stair = protocol == 'staircase'
    trial = make_trial(rng, [effect] if effect else [], duration=duration, staircase_take=stair,
                       pulley=stair and effect in NEEDS_PULLEY)
    cal = calibrate(trial.takes) if trial.takes else None
    t = time.perf_counter()
    c = time.process_time()
    d = diagnose(trial.experiment, START, calibration=cal, total_mass=trial.total_mass)
    wall = time.perf_counter() - t
    one.cpu = time.process_time() - c      # CPU seconds of the last diagnosis (all threads)
    named = d.cause if d.discrepancy_detected else 'none'
    return named, d.gain, wall, [s.effect for s in d.confounded], trial.effects


def one_alt(rng, name: str, duration: float):
    """One diagnosis of an alternative truth's take (staircase, pulley takes where the truth's
    protocol has them); returns (verdict, named cause, gain, wall time) and sets one.cpu."""
    trial = make_alt_trial(name, rng, duration=duration)
    cal = calibrate(trial.takes) if trial.takes else None
    t = time.perf_counter()
    c = time.process_time()
    d = diagnose(trial.experiment, START, calibration=cal, total_mass=trial.total_mass)
    wall = time.perf_counter() - t
    one.cpu = time.process_time() - c
    return verdict(trial.spec, d.report()), d.cause, d.gain, wall


def _pair_text(rep: dict) -> str:
    ties = rep.get('equally_explained_by') or []
    return f'{rep["cause"] if rep["discrepancy_detected"] else "none"}' + (
        f' (tie {"+".join(ties)})' if ties else '')


def heading_table(trials: int, seed: int, duration: float) -> None:
    """Print the heading pair's runs: one take vs both takes (the second turned around)."""
    pair = {'floor_slope', 'direction_dependent_friction'}
    separated = n = 0
    cpu = []
    for row, (name, spec) in enumerate(HEADING_TRUTHS.items()):
        for k in range(trials):
            takes = make_alt_takes(spec, np.random.default_rng([seed, row, k]),
                                   duration=duration)
            reps = []
            for exps in ([takes[0].experiment], [t.experiment for t in takes]):
                c = time.process_time()
                reps.append(diagnose(exps if len(exps) > 1 else exps[0], START).report())
                cpu.append(time.process_time() - c)
            joint = reps[1]
            right = spec.right[0]
            ok = (joint['discrepancy_detected'] and joint['cause'] == right
                  and not (pair - {right}) & set(joint.get('equally_explained_by') or []))
            separated += ok
            n += 1
            print(f'  [{seed},{row},{k}] {name:20s} one take -> {_pair_text(reps[0]):48s} '
                  f'[{verdict(spec, reps[0])}, {cpu[-2]:.0f} s CPU]  both headings -> '
                  f'{_pair_text(joint):40s} [{verdict(spec, joint)}, {cpu[-1]:.0f} s CPU]'
                  f'{"  separated" if ok else ""}', flush=True)
    print(f'heading pair ({duration:g} s staircase takes, the second turned around): separated '
          f'in {separated} of {n} joint runs; mean CPU per diagnosis {np.mean(cpu):.1f} s')


def _busy_core() -> subprocess.Popen:
    """Another process keeping one core busy (a spinning interpreter; killed by the caller)."""
    # it spins until its parent is gone, should the benchmark be killed before its cleanup
    return subprocess.Popen([sys.executable, '-c', 'import os\np = os.getppid()\n'
                             'while os.getppid() == p:\n    pass'])


VERDICTS = ('right', 'none', 'unexplained', 'partial', 'false', 'error')


def alt_table(names, trials: int, seed: int, duration: float, scheduler: str | None = 'local',
              workers: int | None = None) -> None:
    """Print the confusion table over the alternative truths; the trials run through the
    engine (kf_board_ros.engine: a local cluster of processes by default, or a Dask scheduler
    address). Each trial is seeded from its key: the table is the same on any scheduler."""
    rows = {name: dict.fromkeys(VERDICTS, 0) for name in names}
    cpu = []
    keys = [(name, seed, row, k, duration) for row, name in enumerate(names)
            for k in range(trials)]
    outs = run_trials(alt_trial_task, keys, scheduler=scheduler, workers=workers)
    for (name, _, row, k, _), out in zip(keys, outs):
        v = out['verdict']
        if v == 'skipped':
            print(f'  [{seed},{row},{k}] {name:20s} skipped: {out["error"]}', flush=True)
            continue
        rows[name][v if v in rows[name] else 'error'] += 1
        if 'cpu_s' in out:
            cpu.append(out['cpu_s'])
        gains = out.get('channel_gains') or {}
        gtxt = ' '.join(f'{c}={g:+.2f}' for c, g in gains.items() if g is not None)
        print(f'  [{seed},{row},{k}] {name:20s} -> {str(out.get("cause")):28s} {v:11s} '
              f'remaining={out.get("remaining")} ties={out.get("ties")} {gtxt} '
              f'cpu {out.get("cpu_s", float("nan")):.0f} s  {out.get("error", "")}',
              flush=True)
    print(f'\nconfusion table, alternative truths ({duration:g} s takes, {trials} trial(s) '
          'each; right = a right cause or a tie including it; false = a cause not there with '
          'remaining_discrepancy false)')
    print(f'{"truth":20s} {"vocab":>5s} ' + ' '.join(f'{v:>11s}' for v in VERDICTS))
    n_all = n_false = n_in = n_right = 0
    for name, r in rows.items():
        spec = ALT_TRUTHS[name]
        total = sum(r.values())
        n_all += total
        n_false += r['false']
        if spec.in_vocabulary:
            n_in += total
            n_right += r['right']
        print(f'{name:20s} {"yes" if spec.in_vocabulary else "no":>5s} '
              + ' '.join(f'{r[v]:11d}' for v in VERDICTS))
    print(f'false causes: {n_false} of {n_all} trials ({100 * n_false / max(n_all, 1):.1f} %); '
          f'in-vocabulary detection: {n_right} of {n_in} '
          f'({100 * n_right / max(n_in, 1):.0f} %); mean CPU per diagnosis '
          f'{np.mean(cpu) if cpu else float("nan"):.1f} s')


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--quick', action='store_true')
    ap.add_argument('--trials', type=int, default=3, help='trials per effect')
    ap.add_argument('--duration', type=float, default=10.0, help='trial length [s]')
    ap.add_argument('--protocol', choices=('staircase', 'constant'), default='staircase')
    ap.add_argument('--seed', type=int, default=12345)
    ap.add_argument('--alt', action='store_true',
                    help='confusion table over the alternative truths (alt_truth)')
    ap.add_argument('--heading', action='store_true',
                    help='the heading pair: one take vs two takes, the second turned around')
    ap.add_argument('--timing-truth', default=None,
                    help='alternative truth also timed on a 20 s staircase take (default '
                         "strong_static; with --quick none; 'none': skip)")
    ap.add_argument('--truths', default=','.join(ALT_TRUTHS),
                    help='comma-separated alternative truths (with --alt)')
    ap.add_argument('--scheduler', default='local',
                    help='engine for the --alt trials: local (a cluster of processes on this '
                         'machine, default), serial, threads, or a Dask scheduler address')
    ap.add_argument('--busy', action='store_true',
                    help='with --quick: repeat the 20 s timing with one core kept busy (the '
                         'full run always does)')
    ap.add_argument('--workers', type=int, default=None,
                    help='local worker processes (default: the cores)')
    args = ap.parse_args(argv)
    if args.alt:
        names = [n for n in args.truths.split(',') if n]
        unknown = [n for n in names if n not in ALT_TRUTHS]
        if unknown:
            ap.error(f'unknown truths {unknown}; known: {", ".join(ALT_TRUTHS)}')
        alt_table(names, args.trials, args.seed, args.duration, args.scheduler,
                  args.workers)
        return 0
    if args.timing_truth is None:
        args.timing_truth = 'none' if args.quick else 'strong_static'
    if args.timing_truth not in ('none', *ALT_TRUTHS):
        ap.error(f'unknown --timing-truth {args.timing_truth}; known: none, '
                 f'{", ".join(ALT_TRUTHS)}')
    if args.heading:
        heading_table(args.trials, args.seed, args.duration)
        return 0
    # 1. timing of a 20 s diagnosis: as the machine is, then with one core kept busy by
    # another process (issue 11: < 60 s on 2 cores while another process loads one)
    for busy in (False, True) if (args.busy or not args.quick) else (False,):
        t = time.perf_counter()
        hog = _busy_core() if busy else None
        try:
            named, gain, wall, conf, eff = one(np.random.default_rng(args.seed),
                                               'viscous_friction', 20.0, 'constant')
        finally:
            if hog is not None:
                hog.kill()
                hog.wait()
        print(f'full diagnosis of a 20 s constant-torque experiment ({eff}), '
              f'{"one core kept busy by another process" if busy else "as the machine is"} '
              f'(load {os.getloadavg()[0]:.1f}): {wall:.1f} s wall, {one.cpu:.1f} s CPU '
              f'(goal < 60 s wall); named {named}, gain '
              f'{gain if gain is None else round(gain, 3)}; '
              f'generation + diagnosis {time.perf_counter() - t:.1f} s', flush=True)
        if args.timing_truth == 'none':
            continue
        hog = _busy_core() if busy else None
        try:
            v, named, gain, wall = one_alt(np.random.default_rng(args.seed), args.timing_truth,
                                           20.0)
        finally:
            if hog is not None:
                hog.kill()
                hog.wait()
        print(f'full diagnosis of a 20 s staircase take of the alternative truth '
              f'{args.timing_truth}, '
              f'{"one core kept busy by another process" if busy else "as the machine is"} '
              f'(load {os.getloadavg()[0]:.1f}): {wall:.1f} s wall, {one.cpu:.1f} s CPU '
              f'(goal < 60 s wall); named {named} ({v})', flush=True)

    # 2. confusion table
    effects = (['sensor_latency', 'rod_mass', 'viscous_friction'] if args.quick
               else [None] + list(EFFECT_IDS))
    n = 1 if args.quick else args.trials
    cols = list(EFFECT_IDS) + ['unexplained', 'none']
    table = {(e or 'none'): dict.fromkeys(cols, 0) for e in effects}
    gains = {(e or 'none'): [] for e in effects}
    walls = []
    invalid = 0
    for row, e in enumerate(effects):
        for k in range(n):
            # one generator per trial: any row can be reproduced alone (--seed, row, k)
            trial_rng = np.random.default_rng([args.seed, row, k])
            key = e or 'none'
            try:
                named, gain, wall, conf, eff = one(trial_rng, e, args.duration, args.protocol)
            except TrialError as err:
                invalid += 1
                print(f'  [{args.seed},{row},{k}] hidden {key:30s} skipped: {err}', flush=True)
                continue
            table[key][named if named in cols else 'unexplained'] += 1
            if gain is not None and named == e:
                gains[key].append(gain)
            walls.append(wall)
            print(f'  [{args.seed},{row},{k}] hidden {key:30s} {str(eff):60s} -> {named:28s} '
                  f'gain {"-" if gain is None else f"{gain:.2f}"}  {wall:.1f} s', flush=True)
    short = {c: c[:6] for c in cols}
    print(f'\nconfusion table ({args.protocol} protocol, {args.duration:g} s takes, {n} '
          f'trial(s) per effect): rows hidden, columns named')
    print(f'{"hidden":30s} ' + ' '.join(f'{short[c]:>6s}' for c in cols) + '  detect  gain')
    for key, row in table.items():
        total = sum(row.values())
        right = row.get(key, 0) if key != 'none' else row['none']
        g = np.mean(gains[key]) if gains[key] else float('nan')
        rate = f'{right / total:6.2f}' if total else '   n/a'
        print(f'{key:30s} ' + ' '.join(f'{row[c]:6d}' for c in cols) + f'  {rate}  {g:5.2f}')
    print(f'mean wall time per diagnosis {np.mean(walls):.1f} s ({len(walls)} trials; '
          f'{invalid} skipped: invalid simulated truth)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
