"""Run independent tasks (parameter sweeps, doctor trials) serially, on threads, or on Dask.

The sweeps of the paper's figures and the doctor's confusion table are embarrassingly parallel:
one task per parameter set or trial, no shared state. :func:`map_tasks` runs ``fn(item)`` for
every item and returns the results in input order, whatever ran where:

    ``'serial'``   in this process, one after the other (the reference for "same results");
    ``'threads'``  a thread pool in this process: no start-up, good for the compiled simulator
                   (it releases the GIL) but capped where Python holds it (a sweep holds it for
                   ~5 % of each item, a doctor trial for most of it);
    ``'local'``    a Dask ``LocalCluster`` of worker processes (one thread each) started for this
                   call on 127.0.0.1 (dashboard on a free loopback port): no set-up, no GIL;
                   start-up ~2-4 s (processes import the package and load the numba cache);
    ``'auto'``     (the default of map_tasks) ``'local'`` when there are at least
                   ``AUTO_CLUSTER_TASKS`` tasks and more than one worker, else ``'threads'``
                   (the sweeps default to 'threads', the doctor trials to 'local': see there);
    an address     (``tcp://host:8786``) an existing Dask cluster (``dask scheduler`` +
                   ``dask worker ADDRESS --nthreads 1`` on each machine; the workers need this
                   package installed).

Why Dask distributed and not Ray: it is a pure-Python wheel already in our environment, its
LocalCluster needs nothing but the processes it starts, a cluster is two commands on any machine
with SSH or a batch system (dask-jobqueue), and tasks are plain picklable functions. Ray brings a
C++ runtime, an object store and version-locked wheels for the same map-and-gather.

Items and results must be picklable and ``fn`` importable (a module-level function or a
``functools.partial`` of one). Worker processes are spawned: a script that uses 'local' needs
the ``if __name__ == '__main__':`` guard. Tasks are sent in chunks (several per worker) so
that the per-task overhead of the scheduler (~1 ms) stays small against simulations of a few
milliseconds.
Determinism is the caller's: a task must not depend on which process runs it (seed each trial
from its key, not from a shared generator).
"""
from __future__ import annotations

import functools
import logging
import os
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

AUTO_CLUSTER_TASKS = 256
LOCAL_SCHEDULERS = ('auto', 'serial', 'threads', 'local')
CHUNKS_PER_WORKER = 4
CONNECT_TIMEOUT = 10.0  # [s] to reach a scheduler at an address


class EngineError(RuntimeError):
    """The engine cannot run the tasks (bad scheduler, cluster unreachable, Dask missing)."""


def default_workers() -> int:
    """Cores available to this process."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def check_scheduler(scheduler: str | None) -> str:
    """The scheduler name or address, validated ('auto' for None); raises EngineError."""
    name = 'auto' if scheduler is None else str(scheduler).strip()
    if name in LOCAL_SCHEDULERS or '://' in name:
        return name
    raise EngineError(f'scheduler must be one of {LOCAL_SCHEDULERS} or a Dask address like '
                      f'tcp://host:8786, got {scheduler!r}')


def _timed_call(fn: Callable[[Any], Any], item: Any) -> tuple[Any, float]:
    t0 = time.thread_time()
    out = fn(item)
    return out, time.thread_time() - t0


def timed(fn: Callable[[Any], Any]) -> Callable[[Any], tuple[Any, float]]:
    """``fn`` as a task that returns (result, CPU seconds of the thread that ran it): the CPU
    time of a distributed run is the sum over its tasks (benchmarks)."""
    return functools.partial(_timed_call, fn)


def _run_chunk(fn: Callable[[Any], Any], items: Sequence[Any]) -> list[Any]:
    return [fn(it) for it in items]


def _chunks(items: Sequence[Any], n: int) -> list[Sequence[Any]]:
    size = max(1, -(-len(items) // n))
    return [items[i:i + size] for i in range(0, len(items), size)]


def _dask_map(client: Any, fn: Callable[[Any], Any], items: Sequence[Any], workers: int
              ) -> list[Any]:
    parts = _chunks(items, workers * CHUNKS_PER_WORKER)
    futures = client.map(_run_chunk, [fn] * len(parts), parts, pure=False)
    out: list[Any] = []
    for part in client.gather(futures):
        out.extend(part)
    return out


def map_tasks(fn: Callable[[Any], Any], items: Iterable[Any], *, scheduler: str | None = None,
              workers: int | None = None) -> list[Any]:
    """``[fn(item) for item in items]`` on the chosen scheduler (see the module docstring).

    Args:
        fn: a picklable function of one item.
        items: the task inputs.
        scheduler: 'auto' (None), 'serial', 'threads', 'local' or a Dask scheduler address.
        workers: threads or local worker processes (default: the cores of this machine); for
            an address, the chunking assumes the cluster's own thread count.
    """
    name = check_scheduler(scheduler)
    tasks = list(items)
    if workers is not None and not 1 <= int(workers) <= 1024:
        raise EngineError(f'workers must be in [1, 1024], got {workers!r}')
    n = int(workers) if workers else default_workers()
    if not tasks:
        return []
    if name == 'auto':
        name = 'local' if n > 1 and len(tasks) >= AUTO_CLUSTER_TASKS else 'threads'
    if name == 'serial' or (name == 'threads' and n == 1) or len(tasks) == 1:
        return [fn(it) for it in tasks]
    if name == 'threads':
        with ThreadPoolExecutor(max_workers=n) as pool:
            return list(pool.map(fn, tasks))
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError as err:  # pragma: no cover - dask is a requirement
        raise EngineError(f'scheduler {name!r} needs dask[distributed] (pip install '
                          '"dask[distributed]")') from err
    if name == 'local':
        with LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                          host='127.0.0.1', dashboard_address='127.0.0.1:0',
                          silence_logs=logging.ERROR) as cluster, Client(cluster) as client:
            return _dask_map(client, fn, tasks, n)
    try:
        client = Client(name, timeout=CONNECT_TIMEOUT)
    except (OSError, TimeoutError) as err:
        raise EngineError(f'cannot reach the Dask scheduler at {name}: {err}') from err
    with client:
        threads = sum(client.nthreads().values()) or n
        return _dask_map(client, fn, tasks, threads)
