"""Grey-box identification of the board model by multiple shooting over the whole trajectory.

Measured channels (see :mod:`kf_board_ros.ident.data`): board marker x, slider-minus-board marker
(x, z), encoder crank angle. The model prediction of a window starting at t_w from the state
y_w = (x1, theta, v, omega) is the core simulator (events located) with

    x1      = x1(t - tau)                             (board marker; its offset is in x1_w)
    slider  = (x2, z2)(t - tau) + (slider_offset_x, slider_offset_z)     (slider marker)
    theta   = theta(t) + encoder_offset

with tau = ``sensor_latency`` (mocap stamps lag the encoder by tau). Every window has its own
initial state (nuisance parameters, started from local polynomial fits of the data); windows do
not share states, so a wrong parameter cannot accumulate phase error beyond one window.

Parameters: any subset of BoardParams fields, plus the measurement parameters
``slider_offset_x``, ``slider_offset_z``, ``encoder_offset`` (and ``sensor_latency``, a
BoardParams field that the fit treats as a time shift). Positive parameters (lower bound > 0)
are fitted in log space, the others scaled linearly. ``scipy.optimize.least_squares`` (trf,
bounds, x_scale='jac') with a grouped forward-difference Jacobian: one simulation of all windows
per global parameter plus four for all window states together, windows run on ``workers``
threads (the kernels release the GIL).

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
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from scipy.optimize import least_squares

from kf_board_ros.ident.calibration import CalibrationResult
from kf_board_ros.ident.data import CHANNELS, FitData, noise_estimate, prepare
from kf_board_ros.ident.errors import DataError, FitError
from kf_board_ros.model import registry
from kf_board_ros.model.errors import ModelError
from kf_board_ros.model.params import BoardParams, field_names
from kf_board_ros.model.simulator import simulate

MEASUREMENT_PARAMS = tuple(p.name for p in registry.MEASUREMENT_PARAMETERS)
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
STEP_SETTLE = 0.02   # [s] a window begins this long after a command step (window_edges)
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
class ChannelTrace:
    """One measured channel and the model's prediction: t [s], y, yhat (same units).

    ref: a reference subtracted from both for display and the fit % (the model board x for
    the slider x channel, so that it shows the slider relative to the board), or None.
    """

    t: np.ndarray
    y: np.ndarray
    yhat: np.ndarray
    ref: np.ndarray | None = None

    def shown(self) -> tuple[np.ndarray, np.ndarray]:
        """(y, yhat) minus the reference."""
        if self.ref is None:
            return self.y, self.yhat
        return self.y - self.ref, self.yhat - self.ref

    def nrmse_fit(self) -> float:
        """NRMSE fit percentage 100 (1 - |y - yhat| / |y - mean(y)|) (MATLAB's compare)."""
        y, _ = self.shown()
        den = float(np.linalg.norm(y - y.mean()))
        if den == 0.0 or self.y.size == 0:
            return float('nan')
        return 100.0 * (1.0 - float(np.linalg.norm(self.y - self.yhat)) / den)

    def rmse(self) -> float:
        """Root-mean-square error (units of y)."""
        return float(np.sqrt(np.mean((self.y - self.yhat) ** 2))) if self.y.size else float('nan')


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

    def bic(self) -> float:
        """Bayesian information criterion of the weighted data residuals (Gaussian, known
        weights): rss + n_params log(n_data). Compare fits only with the same ``sigma``."""
        return self.rss + self.n_params * math.log(max(self.n_data, 1))

    def fit_percent(self) -> dict[str, float]:
        """NRMSE fit % per channel on the fitted segment."""
        return {k: tr.nrmse_fit() for k, tr in self.train.items()}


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


def _start_value(name: str, params0: BoardParams, start: Mapping[str, float]) -> float:
    if name in start:
        return float(start[name])
    if name in MEASUREMENT_PARAMS:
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
        if name not in known:
            raise FitError(f'{name}: not a BoardParams field nor a measurement parameter '
                           f'{MEASUREMENT_PARAMS}')
        if bounds is None:
            if name not in DEFAULT_BOUNDS:
                raise FitError(f'{name}: no default bounds, give (lo, hi)')
            bounds = DEFAULT_BOUNDS[name]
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
            scale = LINEAR_SCALE.get(name, max(abs(value), (hi - lo) / 20.0))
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
@dataclasses.dataclass
class _Window:
    a: float          # first sample time assigned [s]
    b: float          # end of assignment [s]
    ws: float         # simulation start [s]
    we: float         # simulation end [s]
    ib: np.ndarray    # board sample indices
    is_: np.ndarray   # slider sample indices
    ie: np.ndarray    # encoder sample indices
    y_data: np.ndarray  # (x1, theta_enc, v, omega) at ws from the data


def command_steps(tu: np.ndarray, uu: np.ndarray) -> list[float]:
    """Times [s] at which the command table (tu, uu) changes its value."""
    return [float(tu[i]) for i in range(1, len(tu)) if uu[i] != uu[i - 1]]


def window_edges(t_lo: float, t_hi: float, window: float, tu: np.ndarray, uu: np.ndarray,
                 settle: float = STEP_SETTLE) -> np.ndarray:
    """Shooting window edges [s] over [t_lo, t_hi]: a window begins ``settle`` after each
    command step (:func:`command_steps`), and every span between steps is cut into equal
    windows no longer than 1.1 ``window``.

    The torque transient of a step (the driver's back-EMF compensation catching up with the
    speed jump, a motor's electrical lag) is not in the model; across a window it leaves a
    crank phase offset for the rest of the window, while a window that starts after it
    takes the offset in its fitted initial state.
    """
    cuts = [t_lo]
    for step in command_steps(tu, uu):
        t = step + settle
        if cuts[-1] + 0.25 * window < t < t_hi - 0.25 * window:
            cuts.append(t)
    cuts.append(t_hi)
    edges = [t_lo]
    for a, b in zip(cuts[:-1], cuts[1:]):
        k = max(1, math.ceil((b - a) / window - 0.1))
        edges.extend(np.linspace(a, b, k + 1)[1:])
    return np.asarray(edges)


def _local_poly(t: np.ndarray, y: np.ndarray, t0: float, half: float,
                after: float = -math.inf) -> tuple[float, float]:
    """Value and slope at t0 of a quadratic fitted to samples within t0 +- half (widened),
    using only samples from ``after`` on (a command step just before t0: the speed jumped)."""
    for h in (half, 2 * half, 4 * half, 8 * half):
        sel = (np.abs(t - t0) <= h) & (t >= after)
        if sel.sum() >= 5:
            c = np.polyfit(t[sel] - t0, y[sel], 2)
            return float(c[2]), float(c[1])
    i = int(np.argmin(np.abs(t - t0)))
    return float(y[i]), 0.0


class _Problem:
    """Residuals of the multiple-shooting fit and their grouped finite-difference Jacobian."""

    def __init__(self, data: FitData, params0: BoardParams, space: _Space, window: float,
                 sigma: dict[str, float], priors: list[tuple[str, Callable, float, float]],
                 rtol: float, executor: ThreadPoolExecutor | None, pad: float) -> None:
        self.data = data
        self.params0 = params0
        self.space = space
        self.sigma = sigma
        self.priors = priors
        self.rtol = rtol
        self.executor = executor
        self.model_names = [n for n in space.names if n not in MEASUREMENT_PARAMS
                            and n != 'sensor_latency']
        self.constant = data.constant_torque
        self.failures = 0
        t_lo = min(data.tb[0], data.ts[0] if data.ts.size else data.tb[0], data.te[0])
        t_hi = max(data.tb[-1], data.te[-1]) + 1e-9
        edges = window_edges(t_lo, t_hi, window, data.tu, data.uu)
        steps = command_steps(data.tu, data.uu)
        self.windows: list[_Window] = []
        enc_half = 0.06
        for a, b in zip(edges[:-1], edges[1:]):
            ib = np.flatnonzero((data.tb >= a) & (data.tb < b))
            is_ = np.flatnonzero((data.ts >= a) & (data.ts < b))
            ie = np.flatnonzero((data.te >= a) & (data.te < b))
            if ib.size < 3 or ie.size < 3:
                continue
            ws, we = a - pad, b + pad
            # the state estimates from the data after the last step before ws only
            after = max((t for t in steps if t <= ws), default=-math.inf)
            x0, v0 = _local_poly(data.tb, data.x1, ws, 0.05, after)
            th0, w0 = _local_poly(data.te, data.theta, ws, enc_half, after)
            self.windows.append(_Window(a, b, ws, we, ib, is_, ie,
                                        np.array([x0, th0, v0, w0])))
        if not self.windows:
            raise FitError(f'{data.source}: no usable shooting window (too few samples)')
        self.nw = len(self.windows)
        self.ng = len(space.names)
        sizes = [w.ib.size + 2 * w.is_.size + w.ie.size for w in self.windows]
        self.offsets = np.concatenate([[0], np.cumsum(sizes)])
        self.n_data = int(self.offsets[-1])
        self.n_res = self.n_data + len(priors) + 4 * self.nw
        self._cache_x: np.ndarray | None = None
        self._cache_r: np.ndarray | None = None
        if self.constant or data.tu.size == 0:
            self.table = None
        else:
            self.table = (data.tu, data.uu)

    # --- parameter vector layout: [globals (ng), window states (nw x 4)]
    def x0(self, z0: np.ndarray, states: np.ndarray | None = None) -> np.ndarray:
        zs = np.zeros((self.nw, 4)) if states is None else states
        return np.concatenate([z0, zs.ravel()])

    def split(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return x[:self.ng], x[self.ng:].reshape(self.nw, 4)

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
        if 'mu_s' in changes or self.params0.mu_s is not None:
            mu = changes.get('mu', self.params0.mu)
            mus = changes.get('mu_s', self.params0.mu_static)
            changes['mu_s'] = max(mus, mu)
        try:
            params = self.params0.replace(**changes)
        except ModelError as err:
            raise FitError(f"parameters out of the model's range: {err}") from err
        return params, meas

    def state(self, w: _Window, zs: np.ndarray, meas: Mapping[str, float]) -> np.ndarray:
        y = w.y_data + _STATE_SCALE * zs
        y6 = np.zeros(6)
        y6[0] = y[0]
        y6[1] = y[1] - meas['encoder_offset']
        y6[2] = y[2]
        y6[3] = y[3]
        return y6

    def simulate_window(self, w: _Window, params: BoardParams, meas: Mapping[str, float],
                        zs: np.ndarray, t_extra: np.ndarray | None = None):
        """Simulate one window; return the predictions of x1, slider x, slider z, theta and
        the model board x at the slider samples."""
        d = self.data
        tau = meas['sensor_latency']
        tb = d.tb[w.ib] - tau - w.ws
        ts = d.ts[w.is_] - tau - w.ws
        te = d.te[w.ie] - w.ws
        parts = [tb, ts, te] + ([t_extra - w.ws] if t_extra is not None else [])
        t_all = np.clip(np.concatenate(parts), 0.0, w.we - w.ws)
        order = np.argsort(t_all, kind='stable')
        torque = None
        if self.table is not None:
            torque = (self.table[0] - w.ws, self.table[1])
        tr = simulate(params, w.we - w.ws, t_out=t_all[order], torque=torque, interp='zoh',
                      rtol=self.rtol, y0=self.state(w, zs, meas))
        inv = np.empty_like(order)
        inv[order] = np.arange(order.size)
        x1 = tr.x1[inv]
        x2 = tr.x2[inv]
        z2 = tr.z2[inv]
        th = tr.theta[inv]
        nb, ns = tb.size, ts.size
        pb = x1[:nb]
        psx = x2[nb:nb + ns] + meas['slider_offset_x']
        psz = z2[nb:nb + ns] + meas['slider_offset_z']
        pth = th[nb + ns:nb + ns + te.size] + meas['encoder_offset']
        return pb, psx, psz, pth, x1[nb:nb + ns]

    def window_residual(self, k: int, params: BoardParams, meas: Mapping[str, float],
                        zs: np.ndarray) -> np.ndarray:
        w = self.windows[k]
        d = self.data
        n = int(self.offsets[k + 1] - self.offsets[k])
        try:
            pb, psx, psz, pth, _ = self.simulate_window(w, params, meas, zs)
        except ModelError:
            self.failures += 1
            return np.full(n, _FAIL_RESIDUAL)
        s = self.sigma
        return np.concatenate([(pb - d.x1[w.ib]) / s['x1'],
                               (psx - d.sx[w.is_]) / s['slider_x'],
                               (psz - d.sz[w.is_]) / s['slider_z'],
                               (pth - d.theta[w.ie]) / s['theta']])

    def prior_residual(self, params: BoardParams) -> np.ndarray:
        return np.array([(fn(params) - value) / se for _, fn, value, se in self.priors])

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
                           + [self.prior_residual(params), (zs / _STATE_PRIOR_Z).ravel()])
        self._cache_x = x.copy()
        self._cache_r = r
        return r

    def jacobian(self, x: np.ndarray, central: bool = False) -> np.ndarray:
        """Grouped finite-difference Jacobian (forward; central for the statistics)."""
        r0 = self.residual(x)
        lo, hi = self.zbounds_full()
        J = np.zeros((self.n_res, x.size))
        step = _CENTRAL_STEP if central else _FD_STEP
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
        self._cache_x = x.copy()
        self._cache_r = r0
        return J

    def zbounds_full(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.space.zbounds()
        n = 4 * self.nw
        return (np.concatenate([lo, np.full(n, -np.inf)]),
                np.concatenate([hi, np.full(n, np.inf)]))

    def traces(self, x: np.ndarray) -> dict[str, tuple]:
        """Per channel (t, y, yhat, ref or None) over all windows."""
        zg, zs = self.split(x)
        params, meas = self.build(self.values(zg))
        d = self.data
        acc = {c: ([], [], [], []) for c in CHANNELS}
        for k, w in enumerate(self.windows):
            try:
                pb, psx, psz, pth, ref = self.simulate_window(w, params, meas, zs[k])
            except ModelError:
                continue
            for c, t, y, p, rf in (('x1', d.tb[w.ib], d.x1[w.ib], pb, None),
                                   ('slider_x', d.ts[w.is_], d.sx[w.is_], psx, ref),
                                   ('slider_z', d.ts[w.is_], d.sz[w.is_], psz, None),
                                   ('theta', d.te[w.ie], d.theta[w.ie], pth, None)):
                acc[c][0].append(t)
                acc[c][1].append(y)
                acc[c][2].append(p)
                if rf is not None:
                    acc[c][3].append(rf)
        return {c: tuple(np.concatenate(v) if v else (None if i == 3 else np.zeros(0))
                         for i, v in enumerate(acc[c])) for c in CHANNELS}


# --------------------------------------------------------------------------- priors
def _priors(calibration: CalibrationResult | None, fixed_total_mass, use_friction: bool
            ) -> list[tuple[str, Callable, float, float]]:
    out: list[tuple[str, Callable, float, float]] = []
    if calibration is not None:
        # what Eq. 21 would report for takes of the model board: M + m + wheel_inertia and
        # mu (M + m) g cos(slope) + (M + m) g sin(slope), bent by viscous friction if any
        out.append(('calibration inertial mass M + m + wheel_inertia',
                    lambda p: calibration.model_estimate(p)[0], calibration.inertial_mass,
                    max(calibration.inertial_mass_se, 1e-9)))
        if use_friction:
            out.append(('calibration friction force mu (M + m) g cos(slope) + (M + m) g '
                        'sin(slope)',
                        lambda p: calibration.model_estimate(p)[1],
                        calibration.friction_force, max(calibration.friction_force_se, 1e-9)))
    if fixed_total_mass is not None:
        if isinstance(fixed_total_mass, (tuple, list)):
            total, se = (float(v) for v in fixed_total_mass)
        else:
            total = float(fixed_total_mass)
            se = 1e-4 * total
        if not (math.isfinite(total) and total > 0 and math.isfinite(se) and se > 0):
            raise FitError(f'total mass must be > 0 kg with se > 0, got {fixed_total_mass!r}')
        out.append(('weighed total mass M + m', lambda p: p.M + p.m, total, se))
    return out


# --------------------------------------------------------------------------- statistics
def scale_anchors(names: Sequence[str], params0: BoardParams, priors: Sequence[str],
                  constant_torque: bool = True) -> list[str]:
    """What fixes the common scale of the masses, torque, I, d_c...: priors and fixed
    non-zero members of the scale group. Empty: the scale is exactly free (a null direction).
    """
    anchors = list(priors)
    for n in ('M', 'm', 'I', 'd_c', 'wheel_inertia', 'viscous_friction', 'motor_torque_speed'):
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


# --------------------------------------------------------------------------- entry points
def fit(data: FitData | object, params0: BoardParams,
        free: Mapping[str, tuple[float, float] | None] | None = None, *,
        fixed_total_mass: float | tuple[float, float] | None = None,
        calibration: CalibrationResult | None = None,
        offsets: Sequence[str] = DEFAULT_OFFSETS, start: Mapping[str, float] | None = None,
        window: float = 1.5, warmup_window: float | None = 0.3, warmup_span: float = 4.0,
        rtol: float = 1e-9,
        workers: int = 2, max_nfev: int = 60, use_calibration_friction: bool = True,
        unidentifiable_sd: float = 0.1, sigma: Mapping[str, float] | None = None) -> FitResult:
    """Fit the model to one experiment (multiple shooting, least squares).

    Args:
        data: FitData (see :func:`kf_board_ros.ident.data.prepare`) or an Experiment.
        params0: known constants and starting values.
        free: parameter name -> (lo, hi) bounds or None (DEFAULT_BOUNDS); names are BoardParams
            fields or MEASUREMENT_PARAMS. ``mu_s`` is fitted as its excess over mu (bounds on
            mu_s - mu, default (0, 1)), so it never falls below mu. None: :func:`default_free`
            (M, m, torque or torque_gain, mu).
        fixed_total_mass: weighed M + m [kg] (or (value, se)); a prior residual.
        calibration: pulley result (prior residuals on M + m + wheel_inertia and the friction).
        offsets: measurement parameters added to ``free`` with default bounds.
        start: starting values overriding params0 (physical units).
        window: shooting window length [s]; warmup_window: a first pass with shorter windows
            over the first ``warmup_span`` [s] (robust against a far start), None to skip.
        rtol: integrator tolerance of the fit. workers: threads for the window simulations.
        max_nfev: iteration limit per pass.
        unidentifiable_sd: a direction with a larger sd (log units: relative) is reported.
        sigma: noise std per channel (CHANNELS); default: estimated, then refined from the
            residuals of the first fit.
    """
    t_wall = time.perf_counter()
    if not isinstance(data, FitData):
        data = prepare(data)
    if not (0.05 <= window <= 60):
        raise FitError(f'window must be in [0.05, 60] s, got {window!r}')
    free = dict(default_free(data, params0) if free is None else free)
    for name in offsets:
        free.setdefault(name, None)
    if not free:
        raise FitError('nothing to fit: the free parameter set is empty')
    space = _space(free, params0, start or {})
    priors = _priors(calibration, fixed_total_mass, use_calibration_friction)
    lat_bounds = free.get('sensor_latency') or DEFAULT_BOUNDS['sensor_latency']
    pad = 0.005 + (max(abs(lat_bounds[0]), abs(lat_bounds[1])) if 'sensor_latency' in free
                   else abs(params0.sensor_latency))
    if sigma is None:
        sig = {'x1': noise_estimate(data.tb, data.x1, 2e-5),
               'slider_x': noise_estimate(data.ts, data.sx, 2e-5),
               'slider_z': noise_estimate(data.ts, data.sz, 2e-5),
               'theta': noise_estimate(data.te, data.theta, 2e-3)}
        refine = True
    else:
        sig = {c: float(sigma[c]) for c in CHANNELS}
        refine = False
    executor = ThreadPoolExecutor(max_workers=workers) if workers > 1 else None
    try:
        z = space.z0.copy()
        nfev = 0
        # passes: (window, data): a warm-up with short windows on the first few seconds
        # (robust against a far start, and cheap), the full fit, a refit with the noise
        # levels re-estimated from its residuals
        passes: list[tuple[float, FitData]] = []
        if warmup_window and warmup_window < window:
            t_w = min(data.t_end, data.t_start + warmup_span)
            try:
                passes.append((warmup_window, data.segment(data.t_start, t_w + 1e-9)))
            except DataError:
                pass
        passes.append((window, data))
        if refine:
            passes.append((window, data))
        prob = None
        prob_window = None
        sol = None
        for i, (win, dat) in enumerate(passes):
            same = prob is not None and sol is not None and win == prob_window and \
                dat is prob.data
            if refine and i == len(passes) - 1 and same:
                tr = prob.traces(sol.x)
                new = {c: max(float(np.sqrt(np.mean((tr[c][1] - tr[c][2]) ** 2))),
                              2e-5 if c != 'theta' else 1e-4) for c in CHANNELS}
                close = all(0.8 < new[c] / sig[c] < 1.25 for c in CHANNELS)
                sig = new
                if close:   # the weights hardly change: keep the solution, rescale only
                    prob.sigma = sig
                    prob._cache_x = None
                    break
            states = sol.x[prob.ng:].reshape(prob.nw, 4) if same else None
            prob = _Problem(dat, params0, space, win, sig, priors, rtol, executor, pad)
            prob_window = win
            lo, hi = prob.zbounds_full()
            x0 = np.clip(prob.x0(z, states), lo, hi)
            sol = least_squares(prob.residual, x0, jac=prob.jacobian, bounds=(lo, hi),
                                method='trf', x_scale='jac', max_nfev=max_nfev,
                                xtol=1e-7, ftol=1e-6, gtol=1e-8)
            nfev += sol.nfev
            z = sol.x[:prob.ng]
        # statistics from a central-difference Jacobian at a finer integrator tolerance
        prob.rtol = min(rtol, STATS_RTOL)
        prob._cache_x = None
        J = prob.jacobian(sol.x, central=True)
        r = prob.residual(sol.x)
        prob.rtol = rtol
        prob._cache_x = None
        s2, cov, sd, corr, directions, scale = _statistics(prob, sol.x, J, r,
                                                           unidentifiable_sd)
        values = prob.values(z)
        params, meas = prob.build(values)
        traces = {c: ChannelTrace(*v) for c, v in prob.traces(sol.x).items()}
        std = dict(zip(space.names, (float(v) for v in sd)))
        intervals = {n: (values[n] - 1.96 * std[n], values[n] + 1.96 * std[n])
                     for n in space.names}
        gain = params.torque_gain
        u_cmd = data.walking_command() if (data.uu.size and not data.constant_torque) \
            else params.torque
        return FitResult(
            params=params, values={n: float(v) for n, v in values.items()}, std=std,
            intervals=intervals, names=space.names, covariance=cov, correlations=corr,
            directions=directions, scale=scale, sigma=dict(sig), train=traces,
            u=gain * u_cmd, shooting=tuple((w.ws, w.a, w.b, w.we) for w in prob.windows),
            window_states=np.array([w.y_data + _STATE_SCALE * s for w, s in
                                    zip(prob.windows, sol.x[prob.ng:].reshape(prob.nw, 4))]),
            measurement=meas, cost=float(sol.cost), nfev=nfev, success=bool(sol.success),
            message=str(sol.message), wall_time=time.perf_counter() - t_wall,
            n_residuals=prob.n_res, simulation_failures=prob.failures,
            priors=tuple(p[0] for p in priors), rtol=rtol,
            data_span=(data.t_start, data.t_end),
            rss=float(r[:prob.n_data] @ r[:prob.n_data]), n_data=prob.n_data,
            n_params=int(sol.x.size))
    finally:
        if executor is not None:
            executor.shutdown(wait=True)


def _table(data: FitData, t0: float):
    if data.constant_torque or data.tu.size == 0:
        return None
    return (data.tu - t0, data.uu)


def end_state(result: FitResult, data: FitData) -> tuple[float, np.ndarray]:
    """Time [s] and model state (x1, theta, v, omega, 0, 0) at the end of the fitted span."""
    ws, a, b, we = result.shooting[-1]
    y_w = result.window_states[-1]
    y6 = np.array([y_w[0], y_w[1] - result.measurement['encoder_offset'], y_w[2], y_w[3],
                   0.0, 0.0])
    tr = simulate(result.params, b - ws, t_out=np.array([b - ws]), torque=_table(data, ws),
                  interp='zoh', rtol=result.rtol, y0=y6)
    return b, np.array([tr.x1[-1], tr.theta[-1], tr.v[-1], tr.omega[-1], 0.0, 0.0])


def predict(result: FitResult, data: FitData, t0: float, y0: np.ndarray
            ) -> dict[str, ChannelTrace]:
    """Free-run simulation from state y0 (6,) at time t0 [s] over the samples of ``data``
    after t0 (the identified parameters and measurement offsets): one ChannelTrace per channel.
    """
    meas = result.measurement
    tau = meas['sensor_latency']
    parts = {'x1': data.tb, 'slider_x': data.ts, 'slider_z': data.ts, 'theta': data.te}
    sel = {c: (t - (tau if c != 'theta' else 0.0)) > t0 for c, t in parts.items()}
    tm = {c: parts[c][sel[c]] - (tau if c != 'theta' else 0.0) - t0 for c in parts}
    t_all = np.concatenate([tm['x1'], tm['slider_x'], tm['theta']])
    if t_all.size == 0:
        raise FitError('predict: no samples after the start time')
    t_end = float(t_all.max()) + 1e-9
    order = np.argsort(t_all, kind='stable')
    tr = simulate(result.params, t_end, t_out=t_all[order], torque=_table(data, t0),
                  interp='zoh', rtol=result.rtol, y0=y0)
    inv = np.empty_like(order)
    inv[order] = np.arange(order.size)
    x1, x2, z2, th = tr.x1[inv], tr.x2[inv], tr.z2[inv], tr.theta[inv]
    nb, ns = tm['x1'].size, tm['slider_x'].size
    out = {'x1': ChannelTrace(data.tb[sel['x1']], data.x1[sel['x1']], x1[:nb]),
           'slider_x': ChannelTrace(data.ts[sel['slider_x']], data.sx[sel['slider_x']],
                                    x2[nb:nb + ns] + meas['slider_offset_x'],
                                    x1[nb:nb + ns]),
           'slider_z': ChannelTrace(data.ts[sel['slider_z']], data.sz[sel['slider_z']],
                                    z2[nb:nb + ns] + meas['slider_offset_z']),
           'theta': ChannelTrace(data.te[sel['theta']], data.theta[sel['theta']],
                                 th[nb + ns:] + meas['encoder_offset'])}
    return out


def score(result: FitResult, data: FitData) -> dict[str, dict[str, float]]:
    """Held-out score: free run from the end of the fitted span over ``data``'s later samples.

    Returns {'fit_percent': {channel: NRMSE fit %}, 'rmse': {channel: RMSE}} and keeps the
    traces out (use :func:`predict` for them).
    """
    t0, y0 = end_state(result, data)
    traces = predict(result, data, t0, y0)
    return {'fit_percent': {c: tr.nrmse_fit() for c, tr in traces.items()},
            'rmse': {c: tr.rmse() for c, tr in traces.items()}}
