"""Pulley calibration takes (paper Sec. 3.2, Eq. 20-21): the board's inertial mass and friction.

A take: the crank is locked, a mass W hangs from a string over a pulley and pulls the board
along +x. With M_c the inertial mass the string accelerates (what a pulley measures: M + m plus
the wheels' equivalent mass ``wheel_inertia``), F the friction force on the board:

    (M_c + W) a = W g - F                                            (Eq. 20)

so two takes with different W give M_c and F (Eq. 21); with more, a least-squares fit of
W_i (g - a_i) = M_c a_i + F. The acceleration of each take is the least-squares fit of the
board position to a parabola starting at rest at the release instant
x(t) = x0 + a/2 max(0, t - t_r)^2 (a general parabola if the release precedes the take).

:func:`pulley_take` generates a take from the model (the friction mu (M + m) g cos(slope) plus
the slope's weight component, viscous friction c v and quadratic drag c2 v |v|, static friction
mu_s to break away), sampled
like the motion capture of :mod:`kf_board_ros.ident.synthetic`.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import least_squares

from kf_board_ros.bag.experiment import Experiment, PoseSeries
from kf_board_ros.ident.errors import CalibrationError
from kf_board_ros.ident.synthetic import SensorModel
from kf_board_ros.model.params import BoardParams

# a take: at least MIN_SAMPLES samples in the pull, moving at least MIN_PULL [m] and less
# than MAX_DISPLACEMENT [m]
MIN_SAMPLES = 10
MIN_PULL = 5e-3
MAX_DISPLACEMENT = 100.0
# the end of the accelerated part: the peak of the speed smoothed over SPEED_SMOOTHING [s],
# unless the speed at the end is still above SPEED_FALL of it (then the whole take)
SPEED_SMOOTHING = 0.05
SPEED_FALL = 0.9
# the release guess: where the displacement first exceeds this part of its final value
RELEASE_FRACTION = 0.05
# floor of an acceleration's standard error in the Eq. 21 weights [m/s^2]
MIN_ACCELERATION_SE = 1e-12


@dataclasses.dataclass(frozen=True)
class TakeFit:
    """One take: hanging_mass W [kg], acceleration a [m/s^2] and its standard error,
    t_release [s] (relative to the first stamp), rms residual [m], n samples used, source,
    t_end [s]: the last sample used (relative to the first stamp; NaN if unknown)."""

    hanging_mass: float
    acceleration: float
    acceleration_se: float
    t_release: float
    rms: float
    n: int
    source: str = ''
    t_end: float = math.nan

    def model_acceleration(self, params: BoardParams) -> float:
        """The acceleration this take's parabola fit would report for the board ``params``
        [m/s^2]: the same fit applied to the model's noise-free pull (pulley_motion) over the
        same span. Without viscous friction the pull is a parabola and this is exactly
        (W g - F) / (M + m + wheel_inertia + W); with it, the speed-dependent friction bends
        the pull and the fit sees a smaller mean acceleration -- what the recording shows too.
        0 when W cannot break the static friction in ``params``."""
        w, g = self.hanging_mass, params.g
        if w * g <= pull_friction(params, static=True):
            return 0.0
        exact = (w * g - pull_friction(params)) / (params.M + params.m + params.wheel_inertia + w)
        if (params.viscous_friction == 0.0 and params.quadratic_drag == 0.0) \
                or not math.isfinite(self.t_end):
            return exact
        t = np.linspace(0.0, self.t_end, max(self.n, 10))
        x = pulley_motion(params, w, t - self.t_release)
        a, _ = _parabola(t, x, exact, self.t_release)
        return a


@dataclasses.dataclass(frozen=True)
class CalibrationResult:
    """Eq. 21 estimate from two or more takes.

    inertial_mass M_c [kg] and friction_force F [N], each with its standard error; cov is
    their 2x2 covariance [(kg^2, kg N), (kg N, N^2)]; g [m/s^2] used; takes: per-take fits;
    chi2: weighted residual sum of squares of Eq. 21 (0 for two takes).
    """

    inertial_mass: float
    inertial_mass_se: float
    friction_force: float
    friction_force_se: float
    cov: np.ndarray
    g: float
    takes: tuple[TakeFit, ...]
    chi2: float = 0.0

    def model_estimate(self, params: BoardParams) -> tuple[float, float]:
        """(M_c [kg], F [N]) that Eq. 21 would give from takes of the board ``params``: each
        take's acceleration as its parabola fit would see the model's pull
        (TakeFit.model_acceleration), combined with the same weights as the recording. Equal to
        (M + m + wheel_inertia, mu (M + m) g cos(slope) + (M + m) g sin(slope)) without viscous
        friction; the calibration priors compare this with the recording's estimate."""
        w = np.array([t.hanging_mass for t in self.takes])
        a = np.array([t.model_acceleration(params) for t in self.takes])
        sa = np.array([max(t.acceleration_se, MIN_ACCELERATION_SE) for t in self.takes])
        sig = (w + max(self.inertial_mass, 0.0)) * sa
        A = np.column_stack([a, np.ones_like(a)]) / sig[:, None]
        coef = np.linalg.lstsq(A, w * (params.g - a) / sig, rcond=None)[0]
        return float(coef[0]), float(coef[1])

    def friction_coefficient(self, gravitational_mass: float) -> float:
        """Equivalent mu = F / (m_grav g) for a weighed (gravitational) mass [kg]."""
        return self.friction_force / (gravitational_mass * self.g)

    def to_dict(self) -> dict:
        """JSON-ready summary."""
        return {'inertial_mass': self.inertial_mass, 'inertial_mass_se': self.inertial_mass_se,
                'friction_force': self.friction_force,
                'friction_force_se': self.friction_force_se, 'g': self.g, 'chi2': self.chi2,
                'takes': [dataclasses.asdict(t) for t in self.takes]}


# --------------------------------------------------------------------------- generation
def pull_friction(params: BoardParams, static: bool = False) -> float:
    """The force a pull along +x must overcome [N] (Eq. 20's F): the board's Coulomb friction
    mu (M + m) g cos(slope) plus the slope's weight component (M + m) g sin(slope); with
    ``static`` the breakaway value, mu_s instead of mu."""
    weight = (params.M + params.m) * params.g
    mu = params.mu_static if static else params.mu
    return weight * (mu * math.cos(params.floor_slope) + math.sin(params.floor_slope))


def pulley_motion(params: BoardParams, hanging_mass: float, t: np.ndarray) -> np.ndarray:
    """Board displacement [m] at times t [s] after release from rest (t < 0: at rest).

    (M + m + wheel_inertia + W) xdd = W g - (M + m) g (mu cos(slope) + sin(slope)) - c xd
    - c2 xd^2 (xd >= 0 throughout: the pull never reverses). Closed form without the quadratic
    drag, integrated (rtol 1e-10) with it.
    Raises CalibrationError if W cannot break the static friction.
    """
    if not (math.isfinite(hanging_mass) and hanging_mass > 0):
        raise CalibrationError(f'hanging mass must be > 0 kg, got {hanging_mass!r}')
    g = params.g
    c = params.viscous_friction
    need = pull_friction(params, static=True)
    if hanging_mass * g <= need:
        raise CalibrationError(f'hanging mass {hanging_mass} kg does not overcome the static '
                               f'friction ({need / g:.4g} kg needed)')
    m_tot = params.M + params.m + params.wheel_inertia + hanging_mass
    f0 = hanging_mass * g - pull_friction(params)
    tt = np.maximum(np.asarray(t, dtype=float), 0.0)
    c2 = params.quadratic_drag
    if c2 > 0.0:
        t_hi = float(np.max(tt)) if tt.size else 0.0
        if t_hi == 0.0:
            return np.zeros_like(tt)
        sol = solve_ivp(lambda _t, y: (y[1], (f0 - (c + c2 * y[1]) * y[1]) / m_tot),
                        (0.0, t_hi), (0.0, 0.0), rtol=1e-10, atol=1e-12, dense_output=True)
        return sol.sol(tt.ravel())[0].reshape(tt.shape)
    if c == 0.0:
        return 0.5 * f0 / m_tot * tt * tt
    tau = m_tot / c
    v_inf = f0 / c
    return v_inf * (tt - tau * (1.0 - np.exp(-tt / tau)))


def pulley_take(params: BoardParams, hanging_mass: float, rng: np.random.Generator, *,
                duration: float = 0.8, release: float = 0.2,
                sensors: SensorModel | None = None, t0: float = 100.0,
                namespace: str = '/kf_board') -> Experiment:
    """A synthetic calibration take: board/pose only, at rest for ``release`` [s], then pulled.

    Sampled at the mocap rate with its noise, jitter, drops and board marker offset.
    """
    sensors = SensorModel() if sensors is None else sensors
    if not (math.isfinite(duration) and duration > release >= 0):
        raise CalibrationError(f'duration must exceed release >= 0, got {duration!r}, '
                               f'{release!r}')
    phase = rng.uniform(0.0, 1.0 / sensors.mocap_rate)
    t = phase + np.arange(int((duration - phase) * sensors.mocap_rate) + 1) / sensors.mocap_rate
    keep = np.ones(t.size, dtype=bool)
    n_drop = int(round(sensors.mocap_drop_fraction * t.size))
    if n_drop:
        keep[rng.choice(np.arange(1, t.size - 1), size=n_drop, replace=False)] = False
    t = t[keep]
    x = params.x1_0 + pulley_motion(params, hanging_mass, t - release)
    pos = np.column_stack([x, np.zeros(t.size), np.zeros(t.size)])
    pos += np.asarray(sensors.board_marker_offset, dtype=float)
    pos += sensors.mocap_noise * rng.standard_normal(pos.shape)
    stamp = t0 + t + sensors.mocap_jitter * rng.standard_normal(t.size)
    board = PoseSeries.from_arrays(stamp, pos, recv=stamp + sensors.transport_delay)
    return Experiment.calibration(board, namespace)


# --------------------------------------------------------------------------- estimation
def _take_arrays(take: Experiment | tuple[np.ndarray, np.ndarray], label: str
                 ) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(take, tuple):
        t, x = (np.asarray(a, dtype=float) for a in take)
    else:
        board = take.board
        if len(board) == 0:
            raise CalibrationError(f'calibration take {label}: board/pose is empty')
        t, x = board.stamp, board.position[:, 0]
    if t.ndim != 1 or t.shape != x.shape:
        raise CalibrationError(f'calibration take {label}: times and positions must be 1-D of '
                               'equal length')
    good = np.isfinite(t) & np.isfinite(x)
    t, x = t[good], x[good]
    if t.size < MIN_SAMPLES:
        raise CalibrationError(f'calibration take {label}: {t.size} usable samples (need >= '
                               f'{MIN_SAMPLES})')
    if np.any(np.diff(t) <= 0):
        raise CalibrationError(f'calibration take {label}: stamps are not strictly increasing')
    return t - t[0], x


def _acceleration_end(t: np.ndarray, x: np.ndarray) -> float:
    """Time of the peak of the smoothed speed [s] (the end of the take if it never falls)."""
    if t.size < 20:
        return float(t[-1])
    dt = float(np.median(np.diff(t)))
    k = max(3, int(round(SPEED_SMOOTHING / max(dt, 1e-6))))
    kernel = np.ones(k) / k
    xs = np.convolve(x, kernel, mode='valid')
    ts = np.convolve(t, kernel, mode='valid')
    if xs.size < 5:
        return float(t[-1])
    v = np.abs(np.gradient(xs, ts))
    i = int(np.argmax(v))
    # keep the whole take unless the speed clearly falls after its peak
    if i >= v.size - 3 or v[-1] > SPEED_FALL * v[i]:
        return float(t[-1])
    return float(ts[i])


def _parabola(t: np.ndarray, x: np.ndarray, a0: float, tr0: float, x0: float | None = None):
    """Least squares of x(t) = x0 + a/2 max(0, t - t_r)^2 from a start (a0, tr0): (a, result)."""
    def resid(z: np.ndarray) -> np.ndarray:
        return z[0] + 0.5 * z[1] * np.maximum(0.0, t - z[2]) ** 2 - x

    z0 = np.array([x[0] if x0 is None else x0, a0, tr0])
    sol = least_squares(resid, z0, method='lm',
                        x_scale=np.array([1e-3, max(abs(a0), 1e-6), 0.05]))
    return float(sol.x[1]), sol


def fit_take(take: Experiment | tuple[np.ndarray, np.ndarray], hanging_mass: float, *,
             end: float | None = None, label: str = '', max_rms: float = 1e-3) -> TakeFit:
    """Acceleration of one take by least squares of x(t) = x0 + a/2 max(0, t - t_r)^2.

    Args:
        take: an Experiment (board/pose x used) or (stamps [s], x [m]).
        hanging_mass: W [kg].
        end: use samples up to this time [s] after the first one (before the mass lands);
            None: up to where the speed (smoothed over ~50 ms) peaks, i.e. the end of the
            accelerated part (the mass landed or the string went slack after it).
        label: name of the take in error messages.
        max_rms: largest rms residual of the parabola [m]; more means the recording is not a
            uniformly accelerated pull (the mass landed, the string went slack, not a take).
    """
    label = label or (getattr(take, 'source', '') or 'take')
    if not (math.isfinite(hanging_mass) and hanging_mass > 0):
        raise CalibrationError(f'calibration take {label}: hanging mass must be > 0 kg, got '
                               f'{hanging_mass!r}')
    t, x = _take_arrays(take, label)
    moved = float(np.max(np.abs(x - x[0])))
    if moved < MIN_PULL:
        raise CalibrationError(f'calibration take {label}: the board moves {moved * 1e3:.2f} mm '
                               '(no pull recorded)')
    if end is None:
        end = _acceleration_end(t, x)
    sel = t <= end
    t, x = t[sel], x[sel]
    if t.size < MIN_SAMPLES:
        raise CalibrationError(f'calibration take {label}: {t.size} samples before the end of '
                               f'the pull (need >= {MIN_SAMPLES})')
    disp = np.abs(x - x[0])
    span = float(disp.max())
    if not span < MAX_DISPLACEMENT:
        raise CalibrationError(f'calibration take {label}: implausible board displacement '
                               f'{span:.3g} m (a take is under a few metres)')
    if span < MIN_PULL:
        raise CalibrationError(f'calibration take {label}: the board moves {span * 1e3:.2f} mm '
                               '(no pull recorded)')
    tr0 = float(t[np.argmax(disp > RELEASE_FRACTION * span)])
    # a guess from the second half: x ~ a/2 (t - tr)^2
    late = t > tr0
    a0 = 2.0 * span / max((t[-1] - tr0) ** 2, 1e-6)
    sign = 1.0 if x[-1] >= x[0] else -1.0

    x0_guess = float(np.median(x[~late])) if np.any(~late) else x[0]
    try:
        _, sol = _parabola(t, x, sign * a0, tr0, x0_guess)
    except ValueError as err:
        raise CalibrationError(f'calibration take {label}: parabola fit failed: {err}') from err
    if not sol.success or not np.all(np.isfinite(sol.x)):
        raise CalibrationError(f'calibration take {label}: parabola fit failed: {sol.message}')
    n = t.size
    r = sol.fun
    s2 = float(r @ r) / max(n - 3, 1)
    try:
        cov = s2 * np.linalg.inv(sol.jac.T @ sol.jac)
    except np.linalg.LinAlgError as err:
        raise CalibrationError(f'calibration take {label}: singular parabola fit: {err}') from err
    a = float(sol.x[1])
    if math.sqrt(s2) > max_rms:
        raise CalibrationError(f'calibration take {label}: not a uniformly accelerated pull '
                               f'(parabola residual {math.sqrt(s2) * 1e3:.2f} mm rms > '
                               f'{max_rms * 1e3:.2f} mm; trim the take before the mass lands)')
    if a * sign <= 0:
        raise CalibrationError(f'calibration take {label}: no acceleration found')
    return TakeFit(hanging_mass=float(hanging_mass), acceleration=abs(a),
                   acceleration_se=float(math.sqrt(max(cov[1, 1], 0.0))),
                   t_release=float(sol.x[2]), rms=float(math.sqrt(s2)), n=n, source=label,
                   t_end=float(t[-1]))


def estimate(takes: Sequence[TakeFit], g: float = 9.81) -> CalibrationResult:
    """Eq. 21 from two or more take fits: M_c [kg] and F [N] with standard errors.

    Weighted least squares of W_i (g - a_i) = M_c a_i + F with the residual's standard error
    (W_i + M_c) se(a_i); for more than two takes the covariance is scaled by max(1, chi2/dof).
    """
    if len(takes) < 2:
        raise CalibrationError(f'{len(takes)} calibration take(s): Eq. 21 needs at least two '
                               'takes with different hanging masses')
    w = np.array([t.hanging_mass for t in takes])
    a = np.array([t.acceleration for t in takes])
    sa = np.array([max(t.acceleration_se, MIN_ACCELERATION_SE) for t in takes])
    if np.ptp(w) <= 1e-6 * w.max():
        raise CalibrationError('calibration takes: the hanging masses must differ (Eq. 21)')
    if not (math.isfinite(g) and g > 0):
        raise CalibrationError(f'g must be > 0, got {g!r}')
    y = w * (g - a)
    A = np.column_stack([a, np.ones_like(a)])
    m_c = float(np.linalg.lstsq(A, y, rcond=None)[0][0])
    for _ in range(3):  # weights depend on M_c
        sig = (w + max(m_c, 0.0)) * sa
        Aw = A / sig[:, None]
        yw = y / sig
        coef = np.linalg.lstsq(Aw, yw, rcond=None)[0]
        m_c = float(coef[0])
    info = Aw.T @ Aw
    try:
        cov = np.linalg.inv(info)
    except np.linalg.LinAlgError as err:
        raise CalibrationError(f'calibration takes: Eq. 21 is singular ({err}); the '
                               'accelerations must differ') from err
    res = yw - Aw @ coef
    chi2 = float(res @ res)
    dof = len(takes) - 2
    if dof > 0:
        cov = cov * max(1.0, chi2 / dof)
    if m_c <= 0:
        raise CalibrationError(f'calibration takes give a non-positive mass M_c = {m_c:.4g} kg: '
                               'check the hanging masses and the takes')
    return CalibrationResult(inertial_mass=m_c, inertial_mass_se=float(math.sqrt(cov[0, 0])),
                             friction_force=float(coef[1]),
                             friction_force_se=float(math.sqrt(cov[1, 1])), cov=cov, g=g,
                             takes=tuple(takes), chi2=chi2)


def calibrate(takes: Sequence[tuple[Experiment | tuple[np.ndarray, np.ndarray], float]],
              g: float = 9.81, *, end: float | None = None) -> CalibrationResult:
    """Fit every (take, hanging mass [kg]) pair and combine them with Eq. 21."""
    fits = [fit_take(take, mass, end=end, label=getattr(take, 'source', '') or f'#{i + 1}')
            for i, (take, mass) in enumerate(takes)]
    return estimate(fits, g)
