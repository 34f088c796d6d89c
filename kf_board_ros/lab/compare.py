"""Score a twin against a recorded experiment: open-loop prediction of the board's motion.

The twin (BoardParams) is simulated from rest at the recorded crank angle, driven by the
recorded torque command log (zero-order hold, as the driver received it), from the first
non-zero command on. Its board displacement x1(t) is compared with the measured board marker's
x displacement (the marker sits at a constant offset from the model's point: displacements
remove it). A twin with ``sensor_latency`` is sampled at t - latency (its mocap lags).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from kf_board_ros.lab.errors import StageError


@dataclasses.dataclass(frozen=True)
class RunData:
    """A recorded run, relative to its start ``t0`` (first non-zero command, absolute [s]).

    t_board [s], x_board [m] (displacement from rest); t_cmd [s], u_cmd [N m];
    t_crank [s], theta [rad], omega [rad/s]; duration [s] (last board sample).
    """

    t0: float
    t_board: np.ndarray
    x_board: np.ndarray
    t_cmd: np.ndarray
    u_cmd: np.ndarray
    t_crank: np.ndarray
    theta: np.ndarray
    omega: np.ndarray
    duration: float


def run_data(experiment: Any, what: str = 'recording') -> RunData:
    """Extract a RunData from a ``kf_board_ros.bag`` Experiment; StageError if a topic is empty."""
    for name, series in (('board/pose', experiment.board), ('joint_states', experiment.crank),
                         ('motor/torque_command', experiment.torque_command)):
        if len(series) == 0:
            raise StageError(f'{what}: no {experiment.namespace}/{name} messages')
    cmd_t = np.asarray(experiment.torque_command.stamp, dtype=float)
    cmd_u = np.asarray(experiment.torque_command.value, dtype=float)
    order = np.argsort(cmd_t, kind='stable')
    cmd_t, cmd_u = cmd_t[order], cmd_u[order]
    moving = np.flatnonzero(np.abs(cmd_u) > 0)
    if moving.size == 0:
        raise StageError(f'{what}: every torque command is 0 (the experiment never ran)')
    t0 = float(cmd_t[moving[0]])
    bt = np.asarray(experiment.board.stamp, dtype=float) - t0
    bx = np.asarray(experiment.board.position[:, 0], dtype=float)
    order = np.argsort(bt, kind='stable')
    bt, bx = bt[order], bx[order]
    rest = (bt <= 0.0) & (bt > -0.5)
    x_rest = float(np.median(bx[rest])) if rest.any() else float(bx[np.argmin(np.abs(bt))])
    ct = np.asarray(experiment.crank.stamp, dtype=float) - t0
    order = np.argsort(ct, kind='stable')
    keep = cmd_t >= t0
    return RunData(t0, bt, bx - x_rest, cmd_t[keep] - t0, cmd_u[keep], ct[order],
                   np.asarray(experiment.crank.position, dtype=float)[order],
                   np.asarray(experiment.crank.velocity, dtype=float)[order],
                   float(bt[-1]))


@dataclasses.dataclass(frozen=True)
class Prediction:
    """A twin's open-loop prediction on a run's board sample times (t >= 0 only)."""

    t: np.ndarray          # [s] since the run's start
    x_twin: np.ndarray     # [m] twin board displacement
    x_meas: np.ndarray     # [m] measured board displacement
    omega_twin: np.ndarray  # [rad/s]
    rmse: float            # [m] RMSE of x over t
    final_error: float     # [m] twin - measured at the end
    rmse_cycle: float = float('nan')   # [m] RMSE of the crank-cycle averaged x (the walking
    #                                    progress, insensitive to the phase within a cycle)


def predict(params: Any, data: RunData, rtol: float = 1e-8) -> Prediction:
    """Simulate ``params`` (BoardParams) over ``data`` and compare (see module doc)."""
    from kf_board_ros.model.errors import ModelError
    from kf_board_ros.model.simulator import simulate
    mask = data.t_board >= 0.0
    t = data.t_board[mask]
    if t.size < 10:
        raise StageError(f'run too short to score: {t.size} board samples after the start')
    theta0 = float(np.interp(0.0, data.t_crank, data.theta)) if data.t_crank.size else 0.0
    if not math.isfinite(theta0):
        theta0 = 0.0
    latency = float(getattr(params, 'sensor_latency', 0.0))
    t_end = float(t[-1]) + abs(latency) + 0.01
    twin = params.replace(x1_0=0.0, v_0=0.0, omega_0=0.0, theta_0=theta0, torque=0.0)
    times, values = data.t_cmd.copy(), data.u_cmd.copy()
    keep = np.concatenate(([True], np.diff(times) > 0))
    times, values = times[keep], values[keep]
    # change points only: the command log repeats each step at 100 Hz, and every table
    # breakpoint is a place where the integrator restarts (fewer is faster and safer)
    change = np.concatenate(([True], np.diff(values) != 0))
    times, values = times[change], values[change]
    times[0] = 0.0
    t_eval = np.clip(t - latency, 0.0, t_end)
    order = np.argsort(t_eval, kind='stable')
    try:
        traj = simulate(twin, t_end, t_out=np.maximum.accumulate(t_eval[order]),
                        torque=(times, values), interp='zoh', rtol=rtol)
    except ModelError as err:
        raise StageError(f'the twin cannot be simulated over the run: {err}') from err
    x = np.empty_like(t)
    w = np.empty_like(t)
    n = len(traj.x1)
    x[order[:n]] = traj.x1
    w[order[:n]] = traj.omega
    if n < t.size:
        raise StageError(f'the twin simulation stopped at t = {traj.t[-1]:.3f} s')
    meas = data.x_board[mask]
    err = x - meas
    return Prediction(t, x, meas, w, float(np.sqrt(np.mean(err ** 2))), float(err[-1]),
                      cycle_rmse(t, x, meas, data))


def cycle_rmse(t: np.ndarray, x_twin: np.ndarray, x_meas: np.ndarray, data: RunData) -> float:
    """RMSE [m] of twin vs measured displacement, each averaged over one crank revolution
    (2 pi / the mean measured crank speed while driven), on a uniform 10 ms grid."""
    driven = (data.t_crank >= 0) & (data.t_crank <= data.t_cmd[-1] if data.t_cmd.size else True)
    speeds = data.omega[driven] if np.any(driven) else data.omega
    speed = float(np.nanmean(np.abs(speeds))) if speeds.size else 0.0
    if not (math.isfinite(speed) and speed > 0.5):
        return float('nan')
    period = 2 * math.pi / speed
    grid = np.arange(t[0], t[-1], 0.01)
    n = int(round(period / 0.01))
    if grid.size <= n or n < 2:
        return float('nan')
    kernel = np.ones(n) / n
    a = np.convolve(np.interp(grid, t, x_twin), kernel, mode='valid')
    b = np.convolve(np.interp(grid, t, x_meas), kernel, mode='valid')
    return float(np.sqrt(np.mean((a - b) ** 2)))


def gain(before: float, after: float) -> float:
    """1 - after / before (the fraction of the RMSE removed)."""
    return 1.0 - after / before if before > 0 else float('nan')
