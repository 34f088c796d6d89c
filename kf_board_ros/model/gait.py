"""Gait analysis of a simulated (or measured) run: the quantities of the paper's Fig. 7-11.

A gait cycle is one crank revolution (theta advances by 2 pi). Steady state is taken after a
settling time; every metric is an average over the whole steady cycles.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from kf_board_ros.model.dynamics import FLIGHT, STICK
from kf_board_ros.model.errors import SimulationError

# the steady window starts after SETTLE_FRACTION of the run, at least SETTLE_MIN [s] and at
# most SETTLE_MAX_FRACTION of it
SETTLE_FRACTION = 0.4
SETTLE_MIN = 1.0
SETTLE_MAX_FRACTION = 0.8
MIN_SAMPLES = 10
# without contact modes, a sample step of |dx1| below this [m] counts as stuck
REST_STEP = 1e-9


@dataclasses.dataclass(frozen=True)
class GaitMetrics:
    """Steady-state gait of the board (SI units).

    crank_speed [rad/s] mean; gait_frequency [Hz]; displacement_per_cycle [m];
    backward_per_cycle [m] (backward travel within a cycle, >= 0); average_velocity [m/s];
    stick_fraction, flight_fraction [-] of the time; speed_ripple [-] (max - min) / mean of
    the crank speed; n_cycles used.
    """

    crank_speed: float
    gait_frequency: float
    displacement_per_cycle: float
    backward_per_cycle: float
    average_velocity: float
    stick_fraction: float
    flight_fraction: float
    speed_ripple: float
    n_cycles: int

    def as_dict(self) -> dict[str, float]:
        """Plain dict (for CSV / JSON)."""
        return dataclasses.asdict(self)


def cycle_times(t: np.ndarray, theta: np.ndarray, t_start: float) -> np.ndarray:
    """Times at which theta (unwrapped, monotone on average) passes whole turns after t_start."""
    sel = t >= t_start
    if np.count_nonzero(sel) < 3:
        return np.zeros(0)
    ts = t[sel]
    th = theta[sel]
    direction = 1.0 if th[-1] >= th[0] else -1.0
    turns = direction * (th - th[0]) / (2.0 * math.pi)
    k_max = int(math.floor(np.max(turns)))
    if k_max < 1:
        return np.zeros(0)
    # first passage of each whole turn (robust to the small backward ripple of the crank)
    run_max = np.maximum.accumulate(turns)
    out = np.empty(k_max + 1)
    out[0] = ts[0]
    for k in range(1, k_max + 1):
        i = int(np.searchsorted(run_max, k))
        if i == 0:
            out[k] = ts[0]
            continue
        f = (k - run_max[i - 1]) / (turns[i] - turns[i - 1]) if turns[i] != turns[i - 1] else 0
        out[k] = ts[i - 1] + min(max(f, 0.0), 1.0) * (ts[i] - ts[i - 1])
    return out


def gait_metrics(t: np.ndarray, x1: np.ndarray, theta: np.ndarray, omega: np.ndarray,
                 mode: np.ndarray | None = None, *, settle: float | None = None,
                 normal: np.ndarray | None = None) -> GaitMetrics:
    """Gait metrics from sampled signals of shape (n,).

    Args:
        t: times [s]; x1: board position [m]; theta: crank angle [rad] (unwrapped);
        omega: crank rate [rad/s]; mode: contact mode codes (None: stick from x1 at rest).
        settle: start of the steady window [s] (default: 40 % of the run, at least 1 s).
        normal: normal force [N]; when given, the flight fraction counts N <= 0 too (the
            'literal' contact policy integrates through such phases without a mode change).
    """
    t = np.asarray(t, float)
    if t.size < MIN_SAMPLES:
        raise SimulationError(f'gait_metrics: need at least {MIN_SAMPLES} samples')
    if settle is None:
        span = t[-1] - t[0]
        settle = min(max(SETTLE_MIN, SETTLE_FRACTION * span), SETTLE_MAX_FRACTION * span) + t[0]
    tc = cycle_times(t, theta, settle)
    if tc.size < 3:
        raise SimulationError('gait_metrics: fewer than two whole crank turns in the steady '
                              'window (the crank does not turn, or the run is too short)')
    xc = np.interp(tc, t, x1)
    disp = np.diff(xc)
    sel = (t >= tc[0]) & (t <= tc[-1])
    dx = np.diff(x1[sel])
    backward = float(np.sum(np.clip(-dx, 0.0, None))) / (tc.size - 1)
    period = (tc[-1] - tc[0]) / (tc.size - 1)
    w = omega[sel]
    mean_w = float(np.mean(w))
    if mode is not None:
        ms = np.asarray(mode)[sel]
        stick = float(np.mean(ms == STICK))
        no_contact = ms == FLIGHT
        if normal is not None:
            no_contact |= np.asarray(normal)[sel] <= 0.0
        flight = float(np.mean(no_contact))
    else:
        stick = float(np.mean(np.abs(dx) < REST_STEP))
        flight = float('nan')
    return GaitMetrics(
        crank_speed=mean_w, gait_frequency=1.0 / period,
        displacement_per_cycle=float(np.mean(disp)), backward_per_cycle=backward,
        average_velocity=float((xc[-1] - xc[0]) / (tc[-1] - tc[0])),
        stick_fraction=stick, flight_fraction=flight,
        speed_ripple=float((np.max(w) - np.min(w)) / abs(mean_w)) if mean_w else float('nan'),
        n_cycles=int(tc.size - 1))


def trajectory_gait(traj, *, settle: float | None = None) -> GaitMetrics:
    """Gait metrics of a simulator Trajectory."""
    return gait_metrics(traj.t, traj.x1, traj.theta, traj.omega, traj.mode, settle=settle,
                        normal=traj.normal)
