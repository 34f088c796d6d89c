"""Residuals and Jacobian columns at a fit (adapter on kf_board_ros.ident.fit.FitResult).

The identification fit (multiple shooting: every window has its own initial state) returns the
parameters, the windows and their fitted states, the measurement offsets and the noise levels,
but not its residual vector nor its Jacobian. The doctor needs both at the base fit: the score
test of a candidate effect regresses the residual on the effect's Jacobian column next to the
base parameters' columns. This module rebuilds them with the same prediction the fit uses:

    board     x1(t - tau)                          (tau = sensor_latency; marker offset in x1_w)
    slider    (x2, z2)(t - tau) + (slider_offset_x, slider_offset_z)   (slider marker)
    theta     theta(t) + encoder_offset

with each window simulated from its state at its start ws (``FitResult.shooting``,
``FitResult.window_states``), residuals (prediction - data) / sigma per channel, plus the prior
residuals (calibration inertial mass and friction, weighed total mass) as in the fit. (The
fit's weak priors on the window states are left out: the projection lets the states move
freely, which is the conservative choice for the score test.)
"""
from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import numpy as np

from kf_board_ros.doctor.errors import DiagnosisError
from kf_board_ros.ident.calibration import pull_friction
from kf_board_ros.model.errors import ModelError
from kf_board_ros.model.params import BoardParams
from kf_board_ros.model.simulator import simulate

CHANNELS = ('x1', 'slider_x', 'slider_z', 'theta')
PRIOR = -1
_STATE_STEP = np.array([2e-6, 2e-5, 2e-5, 2e-4])  # FD steps of (x1, theta, v, omega)


@dataclasses.dataclass(frozen=True)
class Priors:
    """Independent information besides the motion: pulley result and weighed mass.

    inertial_mass, inertial_mass_se [kg]: M + m + wheel_inertia from pulley takes (or None);
    friction_force, friction_force_se [N]: the pulley friction (or None);
    total_mass, total_mass_se [kg]: weighed M + m (or None).
    """

    inertial_mass: float | None = None
    inertial_mass_se: float = 0.0
    friction_force: float | None = None
    friction_force_se: float = 0.0
    total_mass: float | None = None
    total_mass_se: float = 0.0
    calibration: object = None      # the ident CalibrationResult (its model_estimate)

    @classmethod
    def from_inputs(cls, calibration, total_mass: float | None) -> Priors:
        """From an ident CalibrationResult (or None) and a weighed mass [kg] (or None)."""
        kw: dict = {}
        if calibration is not None:
            kw.update(calibration=calibration, inertial_mass=calibration.inertial_mass,
                      inertial_mass_se=max(calibration.inertial_mass_se, 1e-9),
                      friction_force=calibration.friction_force,
                      friction_force_se=max(calibration.friction_force_se, 1e-9))
        if total_mass is not None:
            kw.update(total_mass=float(total_mass), total_mass_se=1e-4 * float(total_mass))
        return cls(**kw)

    def residual(self, p: BoardParams) -> np.ndarray:
        """Prior residuals (model - measured) / se, in the fit's order."""
        out = []
        if self.inertial_mass is not None:
            if self.calibration is not None:    # as Eq. 21 would see takes of the model board
                m_c, force = self.calibration.model_estimate(p)
            else:
                m_c, force = p.M + p.m + p.wheel_inertia, pull_friction(p)
            out.append((m_c - self.inertial_mass) / self.inertial_mass_se)
            out.append((force - self.friction_force) / self.friction_force_se)
        if self.total_mass is not None:
            out.append((p.M + p.m - self.total_mass) / self.total_mass_se)
        return np.array(out, dtype=float)

    @property
    def count(self) -> int:
        """Number of prior residuals."""
        return (2 if self.inertial_mass is not None else 0) + (self.total_mass is not None)


@dataclasses.dataclass(frozen=True)
class WindowSet:
    """The shooting windows of a fit: (ws, a, b, we) [s] each, states (nw, 4) physical
    (x1 marker [m], theta encoder [rad], v [m/s], omega [rad/s]) at ws, measurement offsets."""

    windows: tuple[tuple[float, float, float, float], ...]
    states: np.ndarray
    measurement: Mapping[str, float]
    sigma: Mapping[str, float]

    @classmethod
    def from_fit(cls, result) -> WindowSet:
        """From an ident FitResult."""
        return cls(tuple(tuple(float(v) for v in w) for w in result.shooting),
                   np.asarray(result.window_states, float).copy(), dict(result.measurement),
                   dict(result.sigma))


@dataclasses.dataclass
class Prediction:
    """Model prediction at the data samples inside the windows (rows in the residual order).

    Per channel: t (times [s]), y (data), yhat (model), and the model states at those times:
    x1 [m] (model board, no marker offset removed), v [m/s], theta [rad], omega [rad/s],
    mode (dynamics codes), normal [N]; window index per sample.
    """

    t: dict[str, np.ndarray]
    y: dict[str, np.ndarray]
    yhat: dict[str, np.ndarray]
    states: dict[str, dict[str, np.ndarray]]
    window: dict[str, np.ndarray]


def _window_samples(data, w) -> dict[str, np.ndarray]:
    ws, a, b, we = w
    return {'x1': np.flatnonzero((data.tb >= a) & (data.tb < b)),
            'slider': np.flatnonzero((data.ts >= a) & (data.ts < b)),
            'theta': np.flatnonzero((data.te >= a) & (data.te < b))}


def _table(data, t0: float):
    if data.constant_torque or data.tu.size == 0:
        return None
    return (data.tu - t0, data.uu)


def predict_windows(data, params: BoardParams, wset: WindowSet, *,
                    states: np.ndarray | None = None, meas: Mapping[str, float] | None = None,
                    rtol: float = 1e-9, with_states: bool = False) -> Prediction:
    """Simulate every window and predict its samples (see the module docstring)."""
    meas = dict(wset.measurement if meas is None else meas)
    states = wset.states if states is None else states
    tau = params.sensor_latency if 'sensor_latency' not in meas else meas['sensor_latency']
    acc = {c: {'t': [], 'y': [], 'yhat': [], 'w': []} for c in CHANNELS}
    st = {c: {k: [] for k in ('x1', 'v', 'theta', 'omega', 'mode', 'normal')} for c in CHANNELS}
    for k, w in enumerate(wset.windows):
        ws, a, b, we = w
        idx = _window_samples(data, w)
        tb = data.tb[idx['x1']] - tau - ws
        tsl = data.ts[idx['slider']] - tau - ws
        te = data.te[idx['theta']] - ws
        t_all = np.clip(np.concatenate([tb, tsl, te]), 0.0, we - ws)
        order = np.argsort(t_all, kind='stable')
        y = states[k]
        y6 = np.array([y[0], y[1] - meas.get('encoder_offset', 0.0), y[2], y[3], 0.0, 0.0])
        try:
            tr = simulate(params, we - ws, t_out=t_all[order], torque=_table(data, ws),
                          interp='zoh', rtol=rtol, y0=y6)
        except ModelError as err:
            raise DiagnosisError(f'window {k} [{ws:.3f}, {we:.3f}] s: simulation failed: {err}'
                                 ) from err
        inv = np.empty_like(order)
        inv[order] = np.arange(order.size)
        nb, ns = tb.size, tsl.size
        x1, x2, z2, th = tr.x1[inv], tr.x2[inv], tr.z2[inv], tr.theta[inv]
        parts = {'x1': (slice(0, nb), data.tb[idx['x1']], data.x1[idx['x1']], x1[:nb]),
                 'slider_x': (slice(nb, nb + ns), data.ts[idx['slider']], data.sx[idx['slider']],
                              x2[nb:nb + ns] + meas.get('slider_offset_x', 0.0)),
                 'slider_z': (slice(nb, nb + ns), data.ts[idx['slider']], data.sz[idx['slider']],
                              z2[nb:nb + ns] + meas.get('slider_offset_z', 0.0)),
                 'theta': (slice(nb + ns, nb + ns + te.size), data.te[idx['theta']],
                           data.theta[idx['theta']],
                           th[nb + ns:] + meas.get('encoder_offset', 0.0))}
        for c, (sl, t, yd, yh) in parts.items():
            acc[c]['t'].append(t)
            acc[c]['y'].append(yd)
            acc[c]['yhat'].append(yh)
            acc[c]['w'].append(np.full(t.size, k))
            if with_states:
                st[c]['x1'].append(tr.x1[inv][sl])
                st[c]['v'].append(tr.v[inv][sl])
                st[c]['theta'].append(tr.theta[inv][sl])
                st[c]['omega'].append(tr.omega[inv][sl])
                st[c]['mode'].append(tr.mode[inv][sl])
                st[c]['normal'].append(tr.normal[inv][sl])

    def cat(lst, dtype=float):
        return np.concatenate(lst) if lst else np.zeros(0, dtype=dtype)
    return Prediction(
        t={c: cat(acc[c]['t']) for c in CHANNELS}, y={c: cat(acc[c]['y']) for c in CHANNELS},
        yhat={c: cat(acc[c]['yhat']) for c in CHANNELS},
        states={c: {k: cat(v) for k, v in st[c].items()} for c in CHANNELS} if with_states
        else {}, window={c: cat(acc[c]['w'], int) for c in CHANNELS})


def residual_vector(pred: Prediction, sigma: Mapping[str, float], params: BoardParams,
                    priors: Priors) -> np.ndarray:
    """Whitened residual vector: channels in CHANNELS order, then the priors."""
    parts = [(pred.yhat[c] - pred.y[c]) / sigma[c] for c in CHANNELS]
    return np.concatenate(parts + [priors.residual(params)])


@dataclasses.dataclass
class Linearization:
    """The base fit linearised: whitened residual r (n,), base Jacobian J (n, nb) with column
    names, effect columns (n,) per effect id with their probe steps, channel code per row
    (index into CHANNELS, PRIOR for prior rows), time per row, base prediction."""

    r: np.ndarray
    J: np.ndarray
    names: tuple[str, ...]
    effect_columns: dict[str, np.ndarray]
    effect_steps: dict[str, float]
    channel: np.ndarray
    t: np.ndarray
    prediction: Prediction
    n_params: int

    @property
    def n(self) -> int:
        """Number of residuals."""
        return int(self.r.size)


def linearize(data, params: BoardParams, wset: WindowSet, priors: Priors,
              base_free: Sequence[str], effects: Mapping[str, tuple[str, float]], *,
              rtol: float = 1e-9) -> Linearization:
    """Residual and forward-difference Jacobian at a fit.

    Args:
        data: ident FitData (the fitted span).
        params: the fitted parameters; wset: its windows, states, offsets, sigma.
        priors: prior information used by the fit.
        base_free: BoardParams fields free in the base fit (measurement offsets are added).
        effects: effect id -> (BoardParams field, FD step [physical units]).
        rtol: integrator tolerance of the Jacobian simulations.
    """
    sigma = wset.sigma

    def res(p=params, states=None, meas=None, with_states=False):
        pred = predict_windows(data, p, wset, states=states, meas=meas, rtol=rtol,
                               with_states=with_states)
        return residual_vector(pred, sigma, p, priors), pred

    r0, pred0 = res(with_states=True)
    cols, names = [], []
    for name in base_free:
        value = params.mu_static if name == 'mu_s' else float(getattr(params, name))
        h = 1e-4 * max(abs(value), 1e-3)
        changes = {name: value + h}
        if name == 'mu' and params.mu_s is not None:
            changes['mu_s'] = max(params.mu_static, value + h)
        cols.append((res(params.replace(**changes))[0] - r0) / (h / max(abs(value), 1e-3)))
        names.append(name)
    meas0 = dict(wset.measurement)
    for name, h in (('slider_offset_x', 1e-4), ('slider_offset_z', 1e-4),
                    ('encoder_offset', 1e-3)):
        m = dict(meas0)
        m[name] = m.get(name, 0.0) + h
        cols.append((res(meas=m)[0] - r0) / h)
        names.append(name)
    # window states: all windows at once per component (windows are independent)
    nw = len(wset.windows)
    rows_w = np.concatenate([pred0.window[c] for c in CHANNELS]
                            + [np.full(priors.count, -1)])
    for i in range(4):
        st = wset.states.copy()
        st[:, i] += _STATE_STEP[i]
        dr = (res(states=st)[0] - r0) / _STATE_STEP[i]
        for k in range(nw):
            col = np.where(rows_w == k, dr, 0.0)
            cols.append(col)
            names.append(f'window{k}.{("x1", "theta", "v", "omega")[i]}')
    J = np.column_stack(cols)
    eff_cols, eff_steps = {}, {}
    for eid, (field, h) in effects.items():
        if field == 'sensor_latency':
            m = dict(meas0)
            m['sensor_latency'] = params.sensor_latency + h
            p2 = params
            col = (res(p2, meas=m)[0] - r0) / h
        else:
            col = None
            base = params.mu_static if field == 'mu_s' else float(getattr(params, field))
            # a probe the simulator cannot integrate (e.g. a step size underflow in a chattering
            # stick-slip) is tried the other way; failing both, the effect gets no column
            # (screened as not identifiable here) instead of stopping the whole diagnosis
            for step in (h, -h):
                try:
                    p2 = params.replace(**{field: base + step})
                    col = (res(p2)[0] - r0) / step
                    break
                except (ModelError, DiagnosisError):
                    continue
            if col is None:
                col = np.zeros_like(r0)
        eff_cols[eid] = col
        eff_steps[eid] = h
    channel = np.concatenate([np.full(pred0.t[c].size, i) for i, c in enumerate(CHANNELS)]
                             + [np.full(priors.count, PRIOR)])
    t = np.concatenate([pred0.t[c] for c in CHANNELS] + [np.full(priors.count, np.nan)])
    return Linearization(r=r0, J=J, names=tuple(names), effect_columns=eff_cols,
                         effect_steps=eff_steps, channel=channel, t=t, prediction=pred0,
                         n_params=len(base_free) + 3 + 4 * nw)
