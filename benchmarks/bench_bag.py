"""Print write/read throughput of bags (MCAP and sqlite3) for a plant-topic experiment.

Usage: python benchmarks/bench_bag.py [seconds_of_experiment]   (default 60 s)
The experiment is mocap 2 x 120 Hz poses + 100 Hz joint states + 100 Hz torque commands.
Prints numbers only; asserts nothing about time.
"""
import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from kf_board_ros.bag.check import check_experiment  # noqa: E402
from kf_board_ros.bag.experiment import Experiment, JointSeries, PoseSeries, ScalarSeries  # noqa: E402
from kf_board_ros.bag.reader import read_experiment  # noqa: E402
from kf_board_ros.bag.writer import BagSink, experiment_messages, make_qos  # noqa: E402


def experiment(duration: float) -> Experiment:
    rng = np.random.default_rng(0)
    t0 = 1_765_000_000.0
    tp = t0 + np.arange(0, duration, 1 / 120)
    tj = t0 + np.arange(0, duration, 1 / 100)
    pos = (np.c_[0.01 * (tp - t0), np.zeros_like(tp), np.zeros_like(tp)]
           + rng.normal(0, 2e-4, (tp.size, 3)))
    return Experiment(board=PoseSeries.from_arrays(tp, pos),
                      slider=PoseSeries.from_arrays(tp, pos),
                      crank=JointSeries.from_arrays(tj, tj - t0, np.ones_like(tj),
                                                    np.ones_like(tj)),
                      torque_command=ScalarSeries.from_arrays(tj, np.full_like(tj, 0.18)))


def main() -> None:
    ap = argparse.ArgumentParser(description='bag write/read throughput (prints, never asserts)')
    ap.add_argument('duration', nargs='?', type=float, default=60.0, help='experiment length [s]')
    ap.add_argument('--quick', action='store_true', help='a 20 s experiment (CI budget)')
    args = ap.parse_args()
    duration = 20.0 if args.quick else args.duration
    exp = experiment(duration)
    t = time.perf_counter()
    msgs = experiment_messages(exp)
    t_ser = time.perf_counter() - t
    n = len(msgs)
    nbytes = sum(len(m[3]) for m in msgs)
    print(f'experiment: {duration:g} s, {n} messages, {nbytes / 1e6:.2f} MB CDR; '
          f'serialize {n / t_ser:,.0f} msg/s')
    with tempfile.TemporaryDirectory() as tmp:
        for storage in ('mcap', 'sqlite3'):
            for flush_every in (0, 100):
                path = Path(tmp) / f'{storage}_{flush_every}'
                t = time.perf_counter()
                with BagSink(path, storage, min_free_bytes=0) as sink:
                    for k, (t_ns, topic, msgtype, raw) in enumerate(msgs):
                        sink.add_topic(topic, msgtype, [make_qos()])
                        sink.write(topic, t_ns, raw)
                        if flush_every and k % flush_every == flush_every - 1:
                            sink.flush()
                t_write = time.perf_counter() - t
                size = sum(f.stat().st_size for f in path.iterdir())
                t = time.perf_counter()
                back = read_experiment(path)
                t_read = time.perf_counter() - t
                t = time.perf_counter()
                check_experiment(back)
                t_check = time.perf_counter() - t
                label = f'flush every {flush_every} msgs' if flush_every else 'no flush'
                print(f'{storage:8s} {label:22s} write {n / t_write:9,.0f} msg/s '
                      f'({t_write:.3f} s)  read+decode {n / t_read:9,.0f} msg/s '
                      f'({t_read:.3f} s)  check {t_check:.3f} s  size {size / 1e6:.2f} MB')


if __name__ == '__main__':
    main()
