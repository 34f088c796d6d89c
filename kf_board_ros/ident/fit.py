"""Grey-box identification of the board model by multiple shooting over the whole trajectory.

The measurement model (channels, shooting windows, window states, offsets, latency, priors,
the residual layout) is :mod:`kf_board_ros.ident.measurement`: a window starting at t_w from
the state y_w = (x1 marker, theta encoder, v, omega) predicts the board marker x1(t - tau),
the slider marker (x2, z2)(t - tau) + (slider_offset_x, slider_offset_z) and the encoder
theta(t) + encoder_offset, tau = ``sensor_latency``. Every window has its own initial state
(nuisance parameters, started from local polynomial fits of the data); windows do not share
states, so a wrong parameter cannot accumulate phase error beyond one window.

Parameters: any subset of BoardParams fields, plus the measurement parameters
``slider_offset_x``, ``slider_offset_z``, ``encoder_offset`` (and ``sensor_latency``, a
BoardParams field that the fit treats as a time shift). Positive parameters (lower bound > 0)
are fitted in log space, the others scaled linearly. ``scipy.optimize.least_squares`` (trf,
bounds, x_scale='jac') with a grouped forward-difference Jacobian: one simulation of all windows
per global parameter plus four for all window states together, windows run on ``workers``
threads (the kernels release the GIL). Options: :class:`FitOptions`; stages of :func:`fit`:
set-up (data, parameter space, priors, noise levels), the passes of the solver, the
linearisation at the solution (residual and Jacobian, exposed by :class:`FitResult`), the
statistics.

Identifiability: the equations are unchanged when M, m, the torque, I, d_c (and wheel_inertia,
viscous_friction, motor_torque_speed) are scaled together. Motion alone fixes only ratios; a
calibration take (M_c = M + m + wheel_inertia, F = mu (M + m) g, as prior residuals with their
standard errors) or a weighed total mass fixes the scale. The covariance s^2 (J^T J)^-1 of the
global parameters (window states marginalised) is eigen-decomposed; directions whose standard
deviation exceeds ``unidentifiable_sd`` (in log units: relative) are reported as parameter
combinations.
"""
from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from scipy.optimize import least_squares

from kf_board_ros.ident import measurement as mm
from kf_board_ros.ident.calibration import CalibrationResult
from kf_board_ros.ident.data import CHANNELS, FitData, noise_estimate, prepare
from kf_board_ros.ident.errors import DataError, FitError
from kf_board_ros.ident.measurement import (ChannelTrace, command_steps, Layout,
                                            MEASUREMENT_PARAMS, Prior, STATE_NAMES,
                                            STEP_SETTLE, window_edges)
from kf_board_ros.model import registry
from kf_board_ros.model.errors import ModelError
from kf_board_ros.model.params import BoardParams, field_names
from kf_board_ros.model.simulator import simulate

__all__ = ['ChannelTrace', 'command_steps', 'default_free', 'DEFAULT_BOUNDS', 'Direction',
           'end_state', 'fit', 'FitOptions', 'FitResult', 'heldout_traces', 'join_traces',
           'LINEAR_SCALE', 'MEASUREMENT_PARAMS', 'predict', 'SCALE_GROUP', 'scale_anchors',
           'score', 'STEP_SETTLE', 'window_edges']

DEFAULT_OFFSETS = MEASUREMENT_PARAMS
#: parameters that scale together with the masses (the equations are homogeneous in them)
SCALE_GROUP = tuple(p.name for p in registry.PARAMETERS if p.scale_group)
#: default bounds (physical units; mu_s: of its excess over mu), from the registry
DEFAULT_BOUNDS: Mapping[str, tuple[float, float]] = {
    name: p.fit_bounds for name, p in registry.PARAMETER.items() if p.fit_bounds is not None}
#: typical scale of linearly scaled parameters
LINEAR_SCALE: Mapping[str, float] = {
    name: p.linear_scale for name, p in registry.PARAMETER.items()
    if p.linear_scale is not None}
_STATE_SCALE = np.array([1e-3, 1e-2, 1e-2, 0.1])  # nuisance units: x1, theta, v, omega
# weak prior of the window states around the data estimates, sd in nuisance units (5 mm,
# 0.2 rad, 0.1 m/s, 3 rad/s): the crank speed relaxes within I / d_c (~2 ms), so omega_w is
# nearly unobservable and would otherwise be a null direction of the problem
_STATE_PRIOR_Z = np.array([5.0, 20.0, 10.0, 30.0])
_FD_STEP = 1e-5
_CENTRAL_STEP = 1e-4
STATS_RTOL = 1e-11  # integrator tolerance of the Jacobian used for the statistics
_FAIL_RESIDUAL = 1e3


# --------------------------------------------------------------------------- results
@dataclasses.dataclass(frozen=True)
class Direction:
    """A poorly determined direction of the global parameters.

    components: parameter name -> coefficient of the unit eigenvector (in log units for log
    parameters, in units of LINEAR_SCALE otherwise); sd: standard deviation along it (inf:
    not determined at all); kind: 'scale' (the common scaling of SCALE_GROUP) or 'other';
    text: the combination as a readable string.
    """

    components: dict[str, float]
    sd: float
    kind: str
    text: str


@dataclasses.dataclass(frozen=True)
class FitResult:
    """Outcome of :func:`fit`.

    params: the identified BoardParams (free values set, the rest from params0).
    values, std, intervals: every free parameter (BoardParams and measurement ones) -> value,
        standard error and 95 % confidence interval (inf when not determined).
    names, covariance, correlations: global free parameters in order, their covariance
        (physical units) and correlation matrix.
    directions: poorly determined directions (empty when all are fixed by the data).
    scale: summary of the scale direction (members, sd of the common log-scale, anchored_by).
    sigma: noise std per channel used as weights; train: ChannelTrace per channel of the
        fitted segment (multiple-shooting predictions); u: applied torque [N m] (gain x
        the walking command level); shooting: (sim start, first sample, end, sim end) [s]
        per window; window_states: fitted (x1 marker, theta encoder, v, omega) at each sim
        start; measurement: slider_offset_x/z [m], encoder_offset [rad], sensor_latency [s];
        cost, nfev, success, message, wall_time [s], n_residuals, simulation_failures;
        priors: the prior residual terms used; rtol: integrator tolerance of the fit;
        data_span: (first, last) sample time of the fitted data [s]; rss: sum of squared
        weighted data residuals (priors excluded); n_data: number of data residuals;
        n_params: free parameters including the window states.
    residual, layout: the whitened residual vector at the solution (n_residuals,) and what
        each row is (:class:`kf_board_ros.ident.measurement.Layout`: data rows window by
        window, then the priors, then the weak priors of the window states), at the
        integrator tolerance ``stats_rtol``.
    jacobian, columns, relative: d residual / d column (n_residuals, n_params) at the solution
        (central differences at ``stats_rtol``); columns: the global free parameters
        (``names``), then ``window<k>.<x1|theta|v|omega>``; relative: per column, True where
        it is per relative change (d r / d ln p: the parameters fitted in log space), else
        per physical unit (mu_s: per unit of its excess over mu, the mu column then holds the
        excess; window states: m, rad, m/s, rad/s).
    """

    params: BoardParams
    values: dict[str, float]
    std: dict[str, float]
    intervals: dict[str, tuple[float, float]]
    names: tuple[str, ...]
    covariance: np.ndarray
    correlations: np.ndarray
    directions: tuple[Direction, ...]
    scale: dict
    sigma: dict[str, float]
    train: dict[str, ChannelTrace]
    u: float
    shooting: tuple[tuple[float, float, float, float], ...]
    window_states: np.ndarray
    measurement: dict[str, float]
    cost: float
    nfev: int
    success: bool
    message: str
    wall_time: float
    n_residuals: int
    simulation_failures: int
    priors: tuple[str, ...]
    rtol: float
    data_span: tuple[float, float]
    rss: float = float('nan')
    n_data: int = 0
    n_params: int = 0
    residual: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    layout: Layout | None = None
    jacobian: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 0)))
    columns: tuple[str, ...] = ()
    relative: tuple[bool, ...] = ()
    stats_rtol: float = float('nan')

    def bic(self) -> float:
        """Bayesian information criterion of the weighted data residuals (Gaussian, known
        weights): rss + n_params log(n_data). Compare fits only with the same ``sigma``."""
        return self.rss + self.n_params * math.log(max(self.n_data, 1))

    def fit_percent(self) -> dict[str, float]:
        """NRMSE fit % per channel on the fitted segment."""
        return {k: tr.nrmse_fit() for k, tr in self.train.items()}


@dataclasses.dataclass(frozen=True)
class FitOptions:
    """Settings of :func:`fit`.

    fixed_total_mass: weighed M + m [kg] (or (value, se)); a prior residual.
    calibration: pulley result (prior residuals on M + m + wheel_inertia and, with
        ``use_calibration_friction``, the friction).
    offsets: measurement parameters added to ``free`` with default bounds.
    start: starting values overriding params0 (physical units).
    window: shooting window length [s], in [0.05, 60]; warmup_window: a first pass with shorter
        windows over the first ``warmup_span`` [s] (robust against a far start), None to skip.
    rtol: integrator tolerance of the fit. workers: threads for the window simulations.
    max_nfev: iteration limit per pass.
    unidentifiable_sd: a direction with a larger sd (log units: relative) is reported.
    sigma: noise std per channel (CHANNELS); default: estimated, then refined from the
        residuals of the first fit.
    """

    fixed_total_mass: float | tuple[float, float] | None = None
    calibration: CalibrationResult | None = None
    offsets: Sequence[str] = DEFAULT_OFFSETS
    start: Mapping[str, float] | None = None
    window: float = 1.5
    warmup_window: float | None = 0.3
    warmup_span: float = 4.0
    rtol: float = 1e-9
    workers: int = 2
    max_nfev: int = 60
    use_calibration_friction: bool = True
    unidentifiable_sd: float = 0.1
    sigma: Mapping[str, float] | None = None

    def __post_init__(self) -> None:
        if not (0.05 <= self.window <= 60):
            raise FitError(f'window must be in [0.05, 60] s, got {self.window!r}')


# --------------------------------------------------------------------------- parameter space
@dataclasses.dataclass(frozen=True)
class _Space:
    names: tuple[str, ...]
    log: np.ndarray
    scale: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    z0: np.ndarray

    def phys(self, z: np.ndarray) -> np.ndarray:
        return np.where(self.log, np.exp(np.where(self.log, z, 0.0)), z * self.scale)

    def dphys(self, z: np.ndarray) -> np.ndarray:
        """d phys / d z (diagonal)."""
        return np.where(self.log, self.phys(z), self.scale)

    def zbounds(self) -> tuple[np.ndarray, np.ndarray]:
        with np.errstate(divide='ignore'):
            lo = np.where(self.log, np.log(np.maximum(self.lo, 1e-300)), self.lo / self.scale)
            hi = np.where(self.log, np.log(np.maximum(self.hi, 1e-300)), self.hi / self.scale)
        return lo, hi


def _base_name(name: str) -> str:
    """A take's own measurement offset (``<offset>@<k>``) -> the offset's name."""
    base, sep, _ = name.partition('@')
    return base if sep and base in MEASUREMENT_PARAMS else name


def _start_value(name: str, params0: BoardParams, start: Mapping[str, float]) -> float:
    if name in start:
        return float(start[name])
    if _base_name(name) in MEASUREMENT_PARAMS:
        return 0.0
    if name == 'mu_s':
        return params0.mu_static
    value = getattr(params0, name)
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        raise FitError(f'{name}: not a numeric model parameter, cannot be fitted')
    return float(value)


def _space(free: Mapping[str, tuple[float, float] | None], params0: BoardParams,
           start: Mapping[str, float]) -> _Space:
    known = set(field_names()) | set(MEASUREMENT_PARAMS)
    names, logs, scales, los, his, z0 = [], [], [], [], [], []
    for name, bounds in free.items():
        if _base_name(name) not in known:
            raise FitError(f'{name}: not a BoardParams field nor a measurement parameter '
                           f'{MEASUREMENT_PARAMS}')
        if bounds is None:
            if _base_name(name) not in DEFAULT_BOUNDS:
                raise FitError(f'{name}: no default bounds, give (lo, hi)')
            bounds = DEFAULT_BOUNDS[_base_name(name)]
        try:
            lo, hi = (float(b) for b in bounds)
        except (TypeError, ValueError) as err:
            raise FitError(f'{name}: bounds must be (lo, hi), got {bounds!r}: {err}') from err
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise FitError(f'{name}: bounds must be finite with lo < hi, got ({lo}, {hi})')
        value = _start_value(name, params0, start)
        use_log = lo > 0
        if name == 'mu_s':   # fitted as the excess mu_s - mu >= 0 (the bounds apply to it)
            value -= float(start.get('mu', params0.mu))
            use_log = False
        value = min(max(value, lo + 1e-6 * (hi - lo)), hi - 1e-6 * (hi - lo))
        if use_log:
            scale = 1.0
            z = math.log(value)
        else:
            scale = LINEAR_SCALE.get(_base_name(name), max(abs(value), (hi - lo) / 20.0))
            z = value / scale
        names.append(name)
        logs.append(use_log)
        scales.append(scale)
        los.append(lo)
        his.append(hi)
        z0.append(z)
    return _Space(tuple(names), np.array(logs, dtype=bool), np.array(scales), np.array(los),
                  np.array(his), np.array(z0))


def default_free(data: FitData, params0: BoardParams) -> dict[str, tuple[float, float] | None]:
    """M, m, the torque (``torque`` for a constant command, else ``torque_gain``), mu."""
    torque = 'torque' if data.constant_torque else 'torque_gain'
    return {'M': None, 'm': None, torque: None, 'mu': None}


# --------------------------------------------------------------------------- the problem
class _Problem:
    """Residuals of the multiple-shooting fit and their grouped finite-difference Jacobian.

    Parameter vector layout: [globals in fit coordinates (ng), window states (nw x 4) in
    nuisance units around the data estimates]; residual layout: :class:`Layout`.
    """

    def __init__(self, data: FitData, params0: BoardParams, space: _Space, window: float,
                 sigma: dict[str, float], priors: Sequence[Prior], rtol: float,
                 executor: ThreadPoolExecutor | None, pad: float) -> None:
        self.data = data
        self.params0 = params0
        self.space = space
        self.sigma = sigma
        self.priors = tuple(priors)
        self.rtol = rtol
        self.executor = executor
        self.model_names = [n for n in space.names if _base_name(n) not in MEASUREMENT_PARAMS
                            and n != 'sensor_latency']
        self.constant = data.constant_torque
        self.failures = 0
        self.windows, self.y_data = mm.shooting_windows(data, window, pad)
        self.nw = len(self.windows)
        self.ng = len(space.names)
        sizes = [w.samples.n_rows for w in self.windows]
        self.offsets = np.concatenate([[0], np.cumsum(sizes)])
        self.n_data = int(self.offsets[-1])
        self.n_res = self.n_data + len(self.priors) + 4 * self.nw
        self._cache_x: np.ndarray | None = None
        self._cache_r: np.ndarray | None = None

    def configure(self, *, rtol: float | None = None,
                  sigma: dict[str, float] | None = None) -> None:
        """Change the integrator tolerance or the weights (the cached residual is dropped)."""
        if rtol is not None:
            self.rtol = rtol
        if sigma is not None:
            self.sigma = sigma
        self._cache_x = None

    def layout(self) -> Layout:
        """What each residual row is."""
        return Layout.of_windows(self.data, self.windows, len(self.priors), 4 * self.nw)

    # --- parameter vector layout: [globals (ng), window states (nw x 4)]
    def x0(self, z0: np.ndarray, states: np.ndarray | None = None) -> np.ndarray:
        zs = np.zeros((self.nw, 4)) if states is None else states
        return np.concatenate([z0, zs.ravel()])

    def split(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return x[:self.ng], x[self.ng:].reshape(self.nw, 4)

    def window_states(self, zs: np.ndarray) -> np.ndarray:
        """Physical window states (nw, 4) of the nuisance coordinates (nw, 4)."""
        return self.y_data + _STATE_SCALE * zs

    def column_scale(self) -> np.ndarray:
        """d (physical, or ln for log parameters) / d (fit coordinate) per column."""
        glob = np.where(self.space.log, 1.0, self.space.scale)
        return np.concatenate([glob, np.tile(_STATE_SCALE, self.nw)])

    def column_names(self) -> tuple[str, ...]:
        return self.space.names + tuple(f'window{k}.{s}' for k in range(self.nw)
                                        for s in STATE_NAMES)

    def values(self, zg: np.ndarray) -> dict[str, float]:
        vals = dict(zip(self.space.names, (float(v) for v in self.space.phys(zg))))
        if 'mu_s' in vals:   # the excess over mu
            vals['mu_s'] += vals.get('mu', self.params0.mu)
        return vals

    def build(self, values: Mapping[str, float]) -> tuple[BoardParams, dict[str, float]]:
        changes = {n: values[n] for n in self.model_names}
        meas = {n: float(values.get(n, 0.0)) for n in MEASUREMENT_PARAMS}
        meas['sensor_latency'] = float(values.get('sensor_latency',
                                                  self.params0.sensor_latency))
        meas.update({n: float(v) for n, v in values.items() if '@' in n})
        if 'mu_s' in changes or self.params0.mu_s is not None:
            mu = changes.get('mu', self.params0.mu)
            mus = changes.get('mu_s', self.params0.mu_static)
            changes['mu_s'] = max(mus, mu)
        try:
            params = self.params0.replace(**changes)
        except ModelError as err:
            raise FitError(f"parameters out of the model's range: {err}") from err
        return params, meas

    def predict(self, k: int, params: BoardParams, meas: Mapping[str, float],
                zs: np.ndarray) -> mm.SpanPrediction:
        """Window k from its nuisance state zs (4,). Raises ModelError."""
        return mm.predict_window(self.data, params, meas, self.windows[k],
                                 self.y_data[k] + _STATE_SCALE * zs, self.rtol)

    def window_residual(self, k: int, params: BoardParams, meas: Mapping[str, float],
                        zs: np.ndarray) -> np.ndarray:
        try:
            return self.predict(k, params, meas, zs).residual(self.sigma)
        except ModelError:
            self.failures += 1
            n = int(self.offsets[k + 1] - self.offsets[k])
            return np.full(n, _FAIL_RESIDUAL)

    def _blocks(self, params, meas, zs_all: np.ndarray, which: Sequence[int] | None = None
                ) -> list[np.ndarray]:
        ks = range(self.nw) if which is None else which

        def one(k: int) -> np.ndarray:
            return self.window_residual(k, params, meas, zs_all[k])
        if self.executor is None:
            return [one(k) for k in ks]
        return list(self.executor.map(one, ks))

    def residual(self, x: np.ndarray) -> np.ndarray:
        if self._cache_x is not None and np.array_equal(x, self._cache_x):
            return self._cache_r
        zg, zs = self.split(x)
        try:
            params, meas = self.build(self.values(zg))
        except FitError:
            self.failures += 1
            return np.full(self.n_res, _FAIL_RESIDUAL)
        r = np.concatenate(self._blocks(params, meas, zs)
                           + [mm.prior_residual(self.priors, params),
                              (zs / _STATE_PRIOR_Z).ravel()])
        self._cache_x = x.copy()
        self._cache_r = r
        return r

    def jacobian(self, x: np.ndarray, central: bool = False) -> np.ndarray:
        """Grouped finite-difference Jacobian (forward; central for the statistics)."""
        r0 = self.residual(x)
        J = np.zeros((self.n_res, x.size))
        step = _CENTRAL_STEP if central else _FD_STEP
        self._global_columns(J, x, r0, step, central)
        self._state_columns(J, x, r0, step, central)
        self._cache_x = x.copy()
        self._cache_r = r0
        return J

    def _global_columns(self, J: np.ndarray, x: np.ndarray, r0: np.ndarray, step: float,
                        central: bool) -> None:
        """One residual per global parameter (two for central differences inside bounds)."""
        lo, hi = self.zbounds_full()
        for j in range(self.ng):
            h = step * (1.0 if central else max(1.0, abs(x[j])))
            xp = x.copy()
            xm = x.copy()
            two_sided = central and x[j] - h >= lo[j] and x[j] + h <= hi[j]
            if not two_sided and x[j] + h > hi[j]:
                h = -h
            xp[j] += h
            self._cache_x = None
            rp = self.residual(xp)
            if two_sided:
                xm[j] -= h
                self._cache_x = None
                J[:, j] = (rp - self.residual(xm)) / (2 * h)
            else:
                J[:, j] = (rp - r0) / h

    def _state_columns(self, J: np.ndarray, x: np.ndarray, r0: np.ndarray, step: float,
                       central: bool) -> None:
        """All windows' state component i moved together (windows are independent), and the
        state priors' diagonal."""
        zg, zs = self.split(x)
        params, meas = self.build(self.values(zg))
        n0 = self.n_data + len(self.priors)
        for k in range(self.nw):
            for i in range(4):
                J[n0 + 4 * k + i, self.ng + 4 * k + i] = 1.0 / _STATE_PRIOR_Z[i]
        for i in range(4):
            h = step * (1.0 if central else max(1.0, float(np.max(np.abs(zs[:, i])))))
            zp = zs.copy()
            zp[:, i] += h
            blocks = self._blocks(params, meas, zp)
            if central:
                zm = zs.copy()
                zm[:, i] -= h
                minus = self._blocks(params, meas, zm)
            for k, blk in enumerate(blocks):
                a, b = self.offsets[k], self.offsets[k + 1]
                if central:
                    J[a:b, self.ng + 4 * k + i] = (blk - minus[k]) / (2 * h)
                else:
                    J[a:b, self.ng + 4 * k + i] = (blk - r0[a:b]) / h

    def zbounds_full(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.space.zbounds()
        n = 4 * self.nw
        return (np.concatenate([lo, np.full(n, -np.inf)]),
                np.concatenate([hi, np.full(n, np.inf)]))

    def traces(self, x: np.ndarray) -> dict[str, tuple]:
        """Per channel (t, y, yhat, ref or None) over all windows (failing windows left out)."""
        zg, zs = self.split(x)
        params, meas = self.build(self.values(zg))
        acc = {c: ([], [], [], []) for c in CHANNELS}
        for k in range(self.nw):
            try:
                sp = self.predict(k, params, meas, zs[k])
            except ModelError:
                continue
            for c in CHANNELS:
                acc[c][0].append(sp.t[c])
                acc[c][1].append(sp.y[c])
                acc[c][2].append(sp.yhat[c])
                if c == 'slider_x':
                    acc[c][3].append(sp.ref)
        return {c: tuple(np.concatenate(v) if v else (None if i == 3 else np.zeros(0))
                         for i, v in enumerate(acc[c])) for c in CHANNELS}


# --------------------------------------------------------------------------- statistics
def scale_anchors(names: Sequence[str], params0: BoardParams, priors: Sequence[str],
                  constant_torque: bool = True) -> list[str]:
    """What fixes the common scale of the masses, torque, I, d_c...: priors and fixed
    non-zero members of the scale group. Empty: the scale is exactly free (a null direction).
    """
    anchors = list(priors)
    for n in SCALE_GROUP:
        if n in ('torque', 'torque_gain'):     # the applied torque: below
            continue
        if n not in names and getattr(params0, n) > 0:
            anchors.append(f'assumed {n} = {getattr(params0, n):g}')
    torque_free = 'torque_gain' in names or ('torque' in names and constant_torque)
    applied = params0.torque_gain * params0.torque
    if not torque_free and (applied != 0 or not constant_torque):
        anchors.append('assumed applied torque (torque, torque_gain)')
    return anchors


def _statistics(prob: _Problem, x: np.ndarray, J: np.ndarray, r: np.ndarray,
                unidentifiable_sd: float) -> tuple:
    ng = prob.ng
    dof = max(prob.n_res - x.size, 1)
    s2 = float(r[:prob.n_data] @ r[:prob.n_data]) / dof
    info = J.T @ J
    # marginalise the window states (block diagonal 4x4) -> Schur complement on the globals
    igg = info[:ng, :ng].copy()
    for k in range(prob.nw):
        sl = slice(ng + 4 * k, ng + 4 * k + 4)
        inn = info[sl, sl]
        ign = info[:ng, sl]
        try:
            igg -= ign @ np.linalg.solve(inn, ign.T)
        except np.linalg.LinAlgError:
            igg -= ign @ np.linalg.pinv(inn) @ ign.T
        # cross-window terms are zero except through the priors (which do not depend on states)
    igg = 0.5 * (igg + igg.T)
    names = prob.space.names
    members = [n for n in names if n in SCALE_GROUP and prob.space.log[names.index(n)]]
    anchors = scale_anchors(names, prob.params0, [p[0] for p in prob.priors],
                            prob.constant)
    u_scale = None
    if members:
        u_scale = np.array([1.0 if n in members else 0.0 for n in names]) / math.sqrt(
            len(members))
        proj_scale = float(u_scale @ igg @ u_scale)
    if members and not anchors:
        # the equations are exactly invariant under the common scaling: remove what finite
        # differences leave of its curvature, so that it shows as a null direction
        proj = np.eye(ng) - np.outer(u_scale, u_scale)
        igg = proj @ igg @ proj
    lam, vec = np.linalg.eigh(igg)
    lam_max = max(float(lam.max()), 1e-300)
    null = lam <= 1e-10 * lam_max
    with np.errstate(divide='ignore'):
        sd_dir = np.where(null, np.inf, np.sqrt(s2 / np.maximum(lam, 1e-300)))
    inv_lam = np.where(null, 0.0, 1.0 / np.maximum(lam, 1e-300))
    cov_z = s2 * (vec * inv_lam) @ vec.T
    # a parameter touching a null direction is not determined
    undetermined = (np.abs(vec[:, null]) > 1e-3).any(axis=1) if null.any() else np.zeros(
        ng, dtype=bool)
    zg = x[:ng]
    dp = prob.space.dphys(zg)
    dmat = np.diag(dp)
    if 'mu_s' in names and 'mu' in names:   # mu_s = mu + excess
        dmat[names.index('mu_s'), names.index('mu')] = dp[names.index('mu')]
    cov_p = dmat @ cov_z @ dmat.T
    sd = np.sqrt(np.maximum(np.diag(cov_p), 0.0))
    sd = np.where(undetermined, np.inf, sd)
    with np.errstate(invalid='ignore', divide='ignore'):
        corr = cov_p / np.outer(np.sqrt(np.diag(cov_p)), np.sqrt(np.diag(cov_p)))
    corr = np.where(np.isfinite(corr), corr, 0.0)
    directions = []
    for i in np.argsort(-sd_dir):
        if not (sd_dir[i] > unidentifiable_sd):
            continue
        v = vec[:, i] * (1.0 if vec[np.argmax(np.abs(vec[:, i])), i] > 0 else -1.0)
        comps = {n: float(c) for n, c in zip(names, v) if abs(c) >= 0.1}
        members = [n for n in comps if n in SCALE_GROUP and prob.space.log[names.index(n)]]
        kind = 'scale' if len(members) >= 2 and len({np.sign(comps[n]) for n in members}) == 1 \
            else 'other'
        text = ' '.join(f'{c:+.2f} {"log " if prob.space.log[names.index(n)] else ""}{n}'
                        for n, c in comps.items())
        directions.append(Direction(comps, float(sd_dir[i]), kind, text))
    # the exact scale direction: common log-scaling of the free scale-group members
    scale = {'members': members, 'sd_log': None, 'identifiable': None,
             'anchored_by': anchors}
    if members:
        exact = not anchors or proj_scale <= 1e-10 * lam_max
        scale['sd_log'] = float('inf') if exact else math.sqrt(s2 / proj_scale)
        scale['identifiable'] = bool(scale['sd_log'] <= unidentifiable_sd)
    return s2, cov_p, sd, corr, tuple(directions), scale


# --------------------------------------------------------------------------- the stages of fit
@dataclasses.dataclass(frozen=True)
class _Setup:
    """What the passes of the solver share: the data, the parameter space, the priors, the
    simulation pad of the windows [s], the noise levels and whether to refine them."""

    data: FitData
    params0: BoardParams
    space: _Space
    priors: tuple[Prior, ...]
    pad: float
    sigma: dict[str, float]
    refine: bool


@dataclasses.dataclass(frozen=True)
class _Solution:
    """The last pass: its problem (windows, weights), the solution vector and the solver's
    outcome; nfev summed over the passes."""

    prob: _Problem
    x: np.ndarray
    cost: float
    success: bool
    message: str
    nfev: int


def _setup(data: FitData, params0: BoardParams,
           free: Mapping[str, tuple[float, float] | None] | None, opts: FitOptions) -> _Setup:
    """The free parameters (with the offsets), their space, the priors, the pad the sensor
    latency needs and the noise levels (given, or estimated from the data and refined)."""
    free = dict(default_free(data, params0) if free is None else free)
    for name in opts.offsets:
        free.setdefault(name, None)
    for name in mm.take_offset_names(data):   # every later take has its own offsets
        if _base_name(name) in opts.offsets:
            free.setdefault(name, None)
    if not free:
        raise FitError('nothing to fit: the free parameter set is empty')
    space = _space(free, params0, opts.start or {})
    terms = mm.priors(opts.calibration, opts.fixed_total_mass, opts.use_calibration_friction)
    lat_bounds = free.get('sensor_latency') or DEFAULT_BOUNDS['sensor_latency']
    pad = 0.005 + (max(abs(lat_bounds[0]), abs(lat_bounds[1])) if 'sensor_latency' in free
                   else abs(params0.sensor_latency))
    if opts.sigma is None:
        sig = {'x1': noise_estimate(data.tb, data.x1, 2e-5),
               'slider_x': noise_estimate(data.ts, data.sx, 2e-5),
               'slider_z': noise_estimate(data.ts, data.sz, 2e-5),
               'theta': noise_estimate(data.te, data.theta, 2e-3)}
        refine = True
    else:
        sig = {c: float(opts.sigma[c]) for c in CHANNELS}
        refine = False
    return _Setup(data, params0, space, terms, pad, sig, refine)


def _passes(data: FitData, opts: FitOptions, refine: bool) -> list[tuple[float, FitData]]:
    """(window, data) per pass: a warm-up with short windows on the first few seconds (robust
    against a far start, and cheap), the full fit, a refit with the noise levels re-estimated
    from its residuals."""
    passes: list[tuple[float, FitData]] = []
    if opts.warmup_window and opts.warmup_window < opts.window:
        t_w = min(data.t_end, data.t_start + opts.warmup_span)
        try:
            passes.append((opts.warmup_window, data.segment(data.t_start, t_w + 1e-9)))
        except DataError:
            pass
    passes.append((opts.window, data))
    if refine:
        passes.append((opts.window, data))
    return passes


def _refined_sigma(prob: _Problem, x: np.ndarray) -> dict[str, float]:
    """Noise levels re-estimated from the residuals of a fit (RMS per channel, floored)."""
    tr = prob.traces(x)
    return {c: max(float(np.sqrt(np.mean((tr[c][1] - tr[c][2]) ** 2))),
                   2e-5 if c != 'theta' else 1e-4) for c in CHANNELS}


def _solve(setup: _Setup, opts: FitOptions, executor: ThreadPoolExecutor | None
           ) -> tuple[_Solution, dict[str, float]]:
    """Run the passes (each from the previous one's globals, the same windows' states when
    the windows are the same). Returns the last pass and the noise levels it used."""
    passes = _passes(setup.data, opts, setup.refine)
    sig = dict(setup.sigma)
    z = setup.space.z0.copy()
    nfev = 0
    prob = prob_window = sol = None
    for i, (win, dat) in enumerate(passes):
        same = prob is not None and sol is not None and win == prob_window and \
            dat is prob.data
        if setup.refine and i == len(passes) - 1 and same:
            new = _refined_sigma(prob, sol.x)
            close = all(0.8 < new[c] / sig[c] < 1.25 for c in CHANNELS)
            sig = new
            if close:   # the weights hardly change: keep the solution, rescale only
                prob.configure(sigma=sig)
                break
        states = sol.x[prob.ng:].reshape(prob.nw, 4) if same else None
        prob = _Problem(dat, setup.params0, setup.space, win, sig, setup.priors, opts.rtol,
                        executor, setup.pad)
        prob_window = win
        lo, hi = prob.zbounds_full()
        x0 = np.clip(prob.x0(z, states), lo, hi)
        sol = least_squares(prob.residual, x0, jac=prob.jacobian, bounds=(lo, hi),
                            method='trf', x_scale='jac', max_nfev=opts.max_nfev,
                            xtol=1e-7, ftol=1e-6, gtol=1e-8)
        nfev += sol.nfev
        z = sol.x[:prob.ng]
    return _Solution(prob, sol.x, float(sol.cost), bool(sol.success), str(sol.message),
                     nfev), sig


def _linearize(prob: _Problem, x: np.ndarray, rtol: float) -> tuple[np.ndarray, np.ndarray]:
    """Residual and central-difference Jacobian (fit coordinates) at x, at the integrator
    tolerance ``rtol`` (the fit's own tolerance restored afterwards)."""
    fit_rtol = prob.rtol
    prob.configure(rtol=rtol)
    J = prob.jacobian(x, central=True)
    r = prob.residual(x)
    prob.configure(rtol=fit_rtol)
    return r, J


def _result(setup: _Setup, opts: FitOptions, sol: _Solution, sig: dict[str, float],
            r: np.ndarray, J: np.ndarray, stats_rtol: float, t_wall: float) -> FitResult:
    """The statistics and everything a FitResult holds."""
    prob, data, space = sol.prob, setup.data, setup.space
    s2, cov, sd, corr, directions, scale = _statistics(prob, sol.x, J, r,
                                                       opts.unidentifiable_sd)
    z, zs = prob.split(sol.x)
    values = prob.values(z)
    params, meas = prob.build(values)
    traces = {c: ChannelTrace(*v) for c, v in prob.traces(sol.x).items()}
    std = dict(zip(space.names, (float(v) for v in sd)))
    intervals = {n: (values[n] - 1.96 * std[n], values[n] + 1.96 * std[n])
                 for n in space.names}
    u_cmd = data.walking_command() if (data.uu.size and not data.constant_torque) \
        else params.torque
    return FitResult(
        params=params, values={n: float(v) for n, v in values.items()}, std=std,
        intervals=intervals, names=space.names, covariance=cov, correlations=corr,
        directions=directions, scale=scale, sigma=dict(sig), train=traces,
        u=params.torque_gain * u_cmd, shooting=tuple(w.span for w in prob.windows),
        window_states=prob.window_states(zs), measurement=meas, cost=sol.cost,
        nfev=sol.nfev, success=sol.success, message=sol.message,
        wall_time=time.perf_counter() - t_wall, n_residuals=prob.n_res,
        simulation_failures=prob.failures, priors=tuple(p.name for p in setup.priors),
        rtol=opts.rtol, data_span=(data.t_start, data.t_end),
        rss=float(r[:prob.n_data] @ r[:prob.n_data]), n_data=prob.n_data,
        n_params=int(sol.x.size), residual=r, layout=prob.layout(),
        jacobian=J / prob.column_scale(), columns=prob.column_names(),
        relative=tuple(bool(v) for v in space.log) + (False,) * (4 * prob.nw),
        stats_rtol=stats_rtol)


# --------------------------------------------------------------------------- entry points
def fit(data: FitData | object, params0: BoardParams,
        free: Mapping[str, tuple[float, float] | None] | None = None,
        options: FitOptions | None = None, **changes) -> FitResult:
    """Fit the model to one experiment (multiple shooting, least squares).

    Args:
        data: FitData (see :func:`kf_board_ros.ident.data.prepare`) or an Experiment.
        params0: known constants and starting values.
        free: parameter name -> (lo, hi) bounds or None (DEFAULT_BOUNDS); names are BoardParams
            fields or MEASUREMENT_PARAMS. ``mu_s`` is fitted as its excess over mu (bounds on
            mu_s - mu, default (0, 1)), so it never falls below mu. None: :func:`default_free`
            (M, m, torque or torque_gain, mu).
        options: :class:`FitOptions` (default: its defaults).
        changes: FitOptions fields overriding ``options`` (e.g. ``window=1.0``).
    """
    t_wall = time.perf_counter()
    opts = dataclasses.replace(options or FitOptions(), **changes)
    if not isinstance(data, FitData):
        data = prepare(data)
    setup = _setup(data, params0, free, opts)
    executor = ThreadPoolExecutor(max_workers=opts.workers) if opts.workers > 1 else None
    try:
        sol, sig = _solve(setup, opts, executor)
        # statistics from a central-difference Jacobian at a finer integrator tolerance
        stats_rtol = min(opts.rtol, STATS_RTOL)
        r, J = _linearize(sol.prob, sol.x, stats_rtol)
        return _result(setup, opts, sol, sig, r, J, stats_rtol, t_wall)
    finally:
        if executor is not None:
            executor.shutdown(wait=True)


def end_state(result: FitResult, data: FitData, take: int | None = None
              ) -> tuple[float, np.ndarray]:
    """Time [s] and model state (x1, theta, v, omega, 0, 0) at the end of the fitted span (of
    take ``take``'s fitted span in a joint recording; None: the last window's)."""
    k = len(result.shooting) - 1
    if take is not None:
        mine = [i for i, sp in enumerate(result.shooting) if mm.take_index(data, sp[1]) == take]
        if not mine:
            raise FitError(f'take {take}: no fitted window')
        k = mine[-1]
    ws, a, b, we = result.shooting[k]
    kt = mm.take_index(data, a)
    meas = mm.take_measurement(result.measurement, kt)
    y6 = mm.model_state(result.window_states[k], meas)
    tr = simulate(mm.take_params(data, result.params, a), b - ws, t_out=np.array([b - ws]),
                  torque=mm.torque_table(data, ws), interp='zoh', rtol=result.rtol, y0=y6)
    return b, np.array([tr.x1[-1], tr.theta[-1], tr.v[-1], tr.omega[-1], 0.0, 0.0])


def predict(result: FitResult, data: FitData, t0: float, y0: np.ndarray,
            t_hi: float = math.inf) -> dict[str, ChannelTrace]:
    """Free-run simulation from state y0 (6,) at time t0 [s] over the samples of ``data``
    after t0 (and before t_hi [s]; the identified parameters and measurement offsets): one
    ChannelTrace per channel.
    """
    return mm.free_run(data, result.params, result.measurement, t0, y0, result.rtol, t_hi)


def heldout_traces(result: FitResult, data: FitData) -> list[dict[str, ChannelTrace]]:
    """The free runs from the end of the fitted span over ``data``'s later samples: one per
    take of a joint recording (each from the end of its own fitted span, over its own later
    samples), one for a single recording."""
    if len(data.takes) < 2:
        t0, y0 = end_state(result, data)
        return [predict(result, data, t0, y0)]
    out = []
    for k, (lo, hi) in enumerate(mm.take_spans(data)):
        t0, y0 = end_state(result, data, mm.take_index(data, lo))
        out.append(predict(result, data, t0, y0, hi + 1e-9))
    return out


def join_traces(traces: Sequence[dict[str, ChannelTrace]]) -> dict[str, ChannelTrace]:
    """Per-take traces (:func:`heldout_traces`) as one trace per channel."""
    if len(traces) == 1:
        return traces[0]
    return {c: ChannelTrace(np.concatenate([tr[c].t for tr in traces]),
                            np.concatenate([tr[c].y for tr in traces]),
                            np.concatenate([tr[c].yhat for tr in traces]),
                            None if traces[0][c].ref is None else
                            np.concatenate([tr[c].ref for tr in traces]))
            for c in CHANNELS}


def score(result: FitResult, data: FitData) -> dict[str, dict[str, float]]:
    """Held-out score: free run from the end of the fitted span over ``data``'s later samples.

    Returns {'fit_percent': {channel: NRMSE fit %}, 'rmse': {channel: RMSE}} and keeps the
    traces out (use :func:`predict` for them). A joint recording (several takes): each take
    is predicted from the end of its own fitted span, the scores pool every take's samples,
    and ``'takes'`` holds the per-take scores in take order.
    """
    per_take = heldout_traces(result, data)
    traces = join_traces(per_take)
    out = {'fit_percent': {c: tr.nrmse_fit() for c, tr in traces.items()},
           'rmse': {c: tr.rmse() for c, tr in traces.items()}}
    if len(per_take) > 1:
        out['takes'] = [{'fit_percent': {c: tr.nrmse_fit() for c, tr in t.items()},
                         'rmse': {c: tr.rmse() for c, tr in t.items()}} for t in per_take]
    return out
