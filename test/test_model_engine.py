"""The task engine: sweeps and doctor trials on a local Dask cluster of worker processes give
exactly the serial results, in order; bad schedulers are clear errors."""
import math

import numpy as np
import pytest

from kf_board_ros.engine import check_scheduler, EngineError, map_tasks
from kf_board_ros.model.params import BoardParams
from kf_board_ros.model.sweep import run_batch

distributed = pytest.importorskip('dask.distributed')


@pytest.fixture(scope='module')
def cluster():
    """Three single-threaded worker processes on loopback (dashboard on a free port)."""
    import logging
    with distributed.LocalCluster(n_workers=3, threads_per_worker=1, processes=True,
                                  host='127.0.0.1', dashboard_address='127.0.0.1:0',
                                  silence_logs=logging.ERROR) as c:
        yield c.scheduler_address


def _sets(n):
    rng = np.random.default_rng(4)
    return [BoardParams(torque=float(rng.uniform(0.15, 0.45)), mu=float(rng.uniform(0.1, 0.5)),
                        slider_angle=float(rng.uniform(0.2, 1.2))) for _ in range(n)]


def test_sweep_on_a_cluster_equals_the_serial_sweep(cluster):
    sets = _sets(30) + [BoardParams(torque=0.4, contact_loss='stop')]
    serial = run_batch(sets, t_end=3.0, scheduler='serial')
    remote = run_batch(sets, t_end=3.0, scheduler=cluster)
    assert [r.params for r in remote] == sets
    assert remote == serial                      # bit for bit, failures included
    assert serial[-1].metrics is None and 'contact lost' in serial[-1].error
    freq = [r.metrics.gait_frequency for r in serial[:-1]]
    assert len(set(freq)) == len(freq)           # 30 different runs, not one repeated


def test_local_scheduler_starts_processes_and_keeps_order():
    out = map_tasks(math.factorial, range(40), scheduler='local', workers=2)
    assert out == [math.factorial(i) for i in range(40)]
    assert map_tasks(math.sqrt, [], scheduler='local') == []


def test_bad_scheduler_and_workers_are_errors(monkeypatch):
    import kf_board_ros.engine as engine
    monkeypatch.setattr(engine, 'CONNECT_TIMEOUT', 1.0)
    with pytest.raises(EngineError, match='scheduler'):
        check_scheduler('cluster-please')
    with pytest.raises(EngineError, match='workers'):
        map_tasks(abs, [1, 2], scheduler='threads', workers=0)
    with pytest.raises(EngineError, match='cannot reach'):
        map_tasks(abs, [1, 2], scheduler='tcp://127.0.0.1:1')


def _trial_cell(key):
    """One cell of a confusion table: (hidden, named, gain) of a seeded 4.5 s trial."""
    from kf_board_ros.doctor.doctor import diagnose
    from kf_board_ros.doctor.trials import make_trial, START
    seed, effect = key
    trial = make_trial(np.random.default_rng(seed), [effect] if effect else [], duration=4.5)
    d = diagnose(trial.experiment, START)
    return effect or 'none', d.cause if d.discrepancy_detected else 'none', d.gain


def test_confusion_table_on_a_cluster_equals_the_serial_one(cluster):
    from threadpoolctl import threadpool_limits

    from kf_board_ros.doctor.trials import run_trials
    keys = [(11, None), (12, None)]
    with threadpool_limits(1):                   # as in the workers (one BLAS thread each)
        serial = run_trials(_trial_cell, keys, scheduler='serial')
    remote = run_trials(_trial_cell, keys, scheduler=cluster)
    assert remote == serial
    assert [row[0] for row in serial] == ['none', 'none']
