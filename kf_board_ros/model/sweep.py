"""Batch gait analysis over many parameter sets (the paper's Fig. 10, 11 and 20 sweeps).

Each parameter set is one task of :func:`kf_board_ros.engine.map_tasks`: on threads (the
compiled integrator releases the GIL; no start-up), on a local Dask cluster of worker processes
(large batches, no GIL between tasks) or on a Dask cluster at an address. The results are the
same whichever runs them (each simulation is deterministic), in input order.
"""
from __future__ import annotations

import dataclasses
import functools
from collections.abc import Iterable, Sequence

import numpy as np

from kf_board_ros.engine import check_scheduler, map_tasks
from kf_board_ros.model.errors import ModelError
from kf_board_ros.model.gait import GaitMetrics, trajectory_gait
from kf_board_ros.model.params import BoardParams
from kf_board_ros.model.simulator import DEFAULT_RTOL, simulate


@dataclasses.dataclass(frozen=True)
class SweepResult:
    """One parameter set of a sweep: the params, its metrics (None if it failed), an error."""

    params: BoardParams
    metrics: GaitMetrics | None
    error: str | None = None


def run_one(params: BoardParams, t_end: float, settle: float | None, rtol: float,
            dt_out: float) -> SweepResult:
    """Simulate one parameter set and measure its gait; failures are returned, not raised."""
    try:
        traj = simulate(params, t_end, rtol=rtol, dt_out=dt_out)
        return SweepResult(params, trajectory_gait(traj, settle=settle))
    except ModelError as err:
        return SweepResult(params, None, str(err))


def run_batch(param_sets: Iterable[BoardParams], *, t_end: float = 10.0,
              settle: float | None = None, rtol: float = DEFAULT_RTOL, dt_out: float = 2e-3,
              workers: int | None = None, scheduler: str | None = 'threads'
              ) -> list[SweepResult]:
    """Gait metrics of every parameter set, in order.

    ``scheduler``/``workers``: see :func:`kf_board_ros.engine.map_tasks`. Default 'threads': a
    sweep task holds the GIL for ~5 % of its time, so on one machine threads beat processes
    (1000 x 10 s on 2 cores: 4.4 s on threads, 9.9 s on a local cluster including its start-up,
    6.8 s serial; benchmarks/bench_sim.py); 'local' or an address for more cores than that.
    """
    sets = list(param_sets)
    if not sets:
        return []
    if check_scheduler(scheduler) in ('auto', 'threads'):
        # compile (or load the cache) once here, before threads start
        simulate(sets[0].replace(), 0.01, rtol=rtol, dt_out=dt_out)
    task = functools.partial(run_one, t_end=t_end, settle=settle, rtol=rtol, dt_out=dt_out)
    return map_tasks(task, sets, scheduler=scheduler, workers=workers)


def sweep(base: BoardParams, name: str, values: Sequence[float], **kwargs) -> list[SweepResult]:
    """Vary one parameter ``name`` over ``values`` around ``base``."""
    return run_batch((base.replace(**{name: float(v)}) for v in values), **kwargs)


def metrics_table(results: Sequence[SweepResult], name: str) -> dict[str, np.ndarray]:
    """Columns for CSV/plots: the swept value and every metric (NaN where a run failed)."""
    cols: dict[str, list[float]] = {name: []}
    fields = [f.name for f in dataclasses.fields(GaitMetrics)]
    for f in fields:
        cols[f] = []
    for res in results:
        cols[name].append(getattr(res.params, name))
        for f in fields:
            cols[f].append(getattr(res.metrics, f) if res.metrics else np.nan)
    return {k: np.asarray(v, dtype=float) for k, v in cols.items()}
