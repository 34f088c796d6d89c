"""Synthetic experiments: the model's truth sampled like the real sensors.

Shared by identification (tests, benchmarks), the model doctor and the virtual lab, so that
every tool is checked against the same realistic data:

* the truth is :func:`kf_board_ros.model.simulator.simulate` at ``rtol = 1e-11`` (much finer than
  any fit uses), under a constant torque or a staircase (zero-order hold);
* motion capture (``board/pose``, ``slider/pose``) at ``mocap_rate`` (120 Hz): Gaussian noise
  (0.2 mm per axis) on positions of markers that sit at constant offsets from the model's
  points (board marker not at the crank axis, slider marker not at the slider centre), stamp
  jitter (0.3 ms), a few dropped frames, and the mocap latency ``params.sensor_latency``
  (a sample captured at true time t is stamped t + sensor_latency);
* encoder (``joint_states``, joint ``crank``) at ``encoder_rate`` (100 Hz), theta quantised to
  ``encoder_resolution`` (1 degree) after an optional constant ``encoder_offset``, velocity in
  whole deg/s, effort = applied torque;
* the torque command log (``motor/torque_command``) at ``command_rate`` and at every step.

Randomness comes only from the numpy Generator passed in. Stamps start at ``t0`` (> 0: a zero
stamp means "unset" in a bag).
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from kf_board_ros.bag.experiment import Experiment, JointSeries, PoseSeries, ScalarSeries
from kf_board_ros.ident.errors import IdentError
from kf_board_ros.model.dynamics import applied_torque
from kf_board_ros.model.params import BoardParams
from kf_board_ros.model.simulator import simulate, Trajectory

TRUTH_RTOL = 1e-11


@dataclasses.dataclass(frozen=True)
class SensorModel:
    """How the real sensors see the board (all SI).

    mocap_rate [Hz], mocap_noise [m] (std per axis), mocap_jitter [s] (std of stamp error),
    mocap_drop_fraction [-] (frames lost, both bodies), board_marker_offset and
    slider_marker_offset [m] (x, y, z of the marker relative to the crank axis / slider centre),
    encoder_rate [Hz], encoder_resolution [rad], encoder_offset [rad] (reading - true angle),
    encoder_jitter [s], command_rate [Hz], transport_delay [s] (stamp -> bag receive time).
    """

    mocap_rate: float = 120.0
    mocap_noise: float = 2.0e-4
    mocap_jitter: float = 3.0e-4
    mocap_drop_fraction: float = 0.005
    board_marker_offset: tuple[float, float, float] = (0.04, 0.0, 0.06)
    slider_marker_offset: tuple[float, float, float] = (0.006, 0.0, 0.012)
    encoder_rate: float = 100.0
    encoder_resolution: float = math.radians(1.0)
    encoder_offset: float = 0.0
    encoder_jitter: float = 0.0
    command_rate: float = 50.0
    transport_delay: float = 2.0e-3

    def __post_init__(self) -> None:
        for name in ('mocap_rate', 'encoder_rate', 'command_rate'):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0 < value <= 1e4):
                raise IdentError(f'SensorModel.{name}: must be in (0, 1e4] Hz, got {value!r}')
        for name in ('mocap_noise', 'mocap_jitter', 'encoder_resolution', 'encoder_jitter',
                     'transport_delay'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise IdentError(f'SensorModel.{name}: must be finite and >= 0, got {value!r}')
        if not 0 <= self.mocap_drop_fraction < 0.5:
            raise IdentError(f'SensorModel.mocap_drop_fraction: must be in [0, 0.5), got '
                             f'{self.mocap_drop_fraction!r}')

    @classmethod
    def ideal(cls) -> SensorModel:
        """Noise-free, jitter-free, no drops, markers at the model points, no quantisation."""
        return cls(mocap_noise=0.0, mocap_jitter=0.0, mocap_drop_fraction=0.0,
                   board_marker_offset=(0.0, 0.0, 0.0), slider_marker_offset=(0.0, 0.0, 0.0),
                   encoder_resolution=0.0, transport_delay=0.0)


@dataclasses.dataclass(frozen=True)
class SyntheticRun:
    """A synthetic experiment and the truth behind it.

    experiment: the sampled topics (Experiment). truth: the fine trajectory on the union of
    the true capture times (relative time, 0 = start). params, sensors: what generated it.
    t0: stamp of relative time 0 [s]. torque: the commanded profile (times [s] relative,
    values [N m]).
    """

    experiment: Experiment
    truth: Trajectory
    params: BoardParams
    sensors: SensorModel
    t0: float
    torque: tuple[np.ndarray, np.ndarray]


def staircase(levels: Sequence[float], step_duration: float, t_start: float = 0.0
              ) -> tuple[np.ndarray, np.ndarray]:
    """A torque staircase: ``levels[i]`` [N m] from t_start + i step_duration [s] on (ZOH)."""
    levels = np.asarray(levels, dtype=float)
    if levels.ndim != 1 or levels.size == 0 or not np.all(np.isfinite(levels)):
        raise IdentError('staircase: levels must be a non-empty 1-D list of finite torques')
    if not (math.isfinite(step_duration) and step_duration > 0):
        raise IdentError(f'staircase: step_duration must be > 0, got {step_duration!r}')
    return t_start + step_duration * np.arange(levels.size), levels


def _torque_profile(params: BoardParams, torque, duration: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    if torque is None:
        return np.array([0.0]), np.array([params.torque])
    if isinstance(torque, (int, float)):
        if not math.isfinite(torque):
            raise IdentError(f'torque must be finite, got {torque!r}')
        return np.array([0.0]), np.array([float(torque)])
    times, values = (np.asarray(a, dtype=float) for a in torque)
    if times.ndim != 1 or times.shape != values.shape or times.size == 0:
        raise IdentError('torque profile: times and values must be 1-D of equal length')
    if not (np.all(np.isfinite(times)) and np.all(np.isfinite(values))):
        raise IdentError('torque profile: non-finite entries')
    if np.any(np.diff(times) <= 0) or times[0] < 0 or times[0] >= duration:
        raise IdentError('torque profile: times must increase strictly, starting in [0, duration)')
    if times[0] > 0:  # hold the first value from 0
        times = np.concatenate([[0.0], times])
        values = np.concatenate([[values[0]], values])
    return times, values


def _capture_times(rate: float, duration: float, rng: np.random.Generator) -> np.ndarray:
    phase = rng.uniform(0.0, 1.0 / rate)
    n = int(math.floor((duration - phase) * rate)) + 1
    return phase + np.arange(n) / rate


def synthesize(params: BoardParams, duration: float, rng: np.random.Generator, *,
               torque: float | tuple[Sequence[float], Sequence[float]] | None = None,
               sensors: SensorModel | None = None, t0: float = 100.0,
               rtol: float = TRUTH_RTOL, namespace: str = '/kf_board') -> SyntheticRun:
    """Simulate the board for ``duration`` [s] and sample it like the real sensors.

    Args:
        params: the truth (its x1_0, theta_0, v_0, omega_0 give the initial state).
        duration: length of the experiment [s].
        rng: numpy Generator (the only source of randomness).
        torque: commanded crank torque: None (params.torque), a constant [N m], or a staircase
            (times [s] from the start, values [N m]), held (ZOH).
        sensors: the sensor model (default :class:`SensorModel`).
        t0: stamp of the start [s] (> 0).
        rtol: integrator tolerance of the truth.
        namespace: namespace recorded in the Experiment.

    Returns:
        SyntheticRun with the Experiment (board/pose, slider/pose, joint_states,
        motor/torque_command) and the truth.
    """
    if not (math.isfinite(duration) and 0 < duration <= 3600):
        raise IdentError(f'duration must be in (0, 3600] s, got {duration!r}')
    if not (math.isfinite(t0) and t0 > 1.0):
        raise IdentError(f't0 must be finite and > 1 s (stamps must be > 0), got {t0!r}')
    sensors = SensorModel() if sensors is None else sensors
    tu, uu = _torque_profile(params, torque, duration)
    tm = _capture_times(sensors.mocap_rate, duration, rng)
    te = _capture_times(sensors.encoder_rate, duration, rng)
    t_out = np.union1d(tm, te)
    truth = simulate(params, duration, t_out=t_out, torque=(tu, uu), interp='zoh', rtol=rtol)
    im = np.searchsorted(t_out, tm)
    ie = np.searchsorted(t_out, te)

    # motion capture: the same frames for both bodies; a few frames dropped
    keep = np.ones(tm.size, dtype=bool)
    n_drop = int(round(sensors.mocap_drop_fraction * tm.size))
    if n_drop:
        keep[rng.choice(np.arange(1, tm.size - 1), size=n_drop, replace=False)] = False
    im = im[keep]
    n = im.size
    stamp_m = (t0 + t_out[im] + params.sensor_latency
               + sensors.mocap_jitter * rng.standard_normal(n))
    ob = np.asarray(sensors.board_marker_offset, dtype=float)
    osl = np.asarray(sensors.slider_marker_offset, dtype=float)
    board_pos = np.column_stack([truth.x1[im], np.zeros(n), np.zeros(n)]) + ob
    slider_pos = np.column_stack([truth.x2[im], np.zeros(n), truth.z2[im]]) + osl
    board_pos += sensors.mocap_noise * rng.standard_normal((n, 3))
    slider_pos += sensors.mocap_noise * rng.standard_normal((n, 3))
    recv_m = stamp_m + sensors.transport_delay
    board = PoseSeries.from_arrays(stamp_m, board_pos, recv=recv_m)
    slider = PoseSeries.from_arrays(stamp_m, slider_pos, recv=recv_m)

    # encoder
    theta = truth.theta[ie] + sensors.encoder_offset
    q = sensors.encoder_resolution
    if q > 0:
        theta = q * np.round(theta / q)
    dq = math.radians(1.0)
    omega = dq * np.round(truth.omega[ie] / dq)
    applied = applied_torque(params, truth.torque[ie], truth.omega[ie])
    stamp_e = t0 + t_out[ie] + sensors.encoder_jitter * rng.standard_normal(ie.size)
    crank = JointSeries.from_arrays(stamp_e, theta, omega, applied,
                                    recv=stamp_e + sensors.transport_delay)

    # command log: periodic, plus every step of the staircase
    tc = np.union1d(np.arange(0.0, duration, 1.0 / sensors.command_rate), tu)
    uc = uu[np.searchsorted(tu, tc, side='right') - 1]
    command = ScalarSeries.from_arrays(t0 + tc, uc)
    experiment = Experiment(board=board, slider=slider, crank=crank, torque_command=command,
                            namespace=namespace, source='synthetic')
    return SyntheticRun(experiment=experiment, truth=truth, params=params, sensors=sensors,
                        t0=t0, torque=(tu, uu))
