"""A second truth generator for the doctor's tests: other laws, another integrator, own sensors.

The doctor's tests and benchmark used to draw their truths from the model core the doctor fits
(kf_board_ros.model), so every hidden effect had exactly the form the doctor parameterises. This
module is written apart from that core (no import of kf_board_ros.model): its own Lagrangian
of the board (point masses on the crank mechanism), its own friction and motor laws, its own
fixed-step integrator with in-step zero-velocity crossing (RK4, h = 20 us: finer than any fit,
and not the core's event-located adaptive scheme: no inverse crime) and its own sensor model.

Board (REP-103: x forward, z up). Generalised coordinates x1 (board) and theta (crank). The
internal masses are point masses at guide-frame coordinates (a(theta), b(theta)) rotated by
the guide angle phi: the slider at (p, 0) with p = r cos theta + sqrt(l^2 - r^2 sin^2 theta),
optionally a uniform connecting rod (3-point Gauss quadrature between crank pin and slider)
and an eccentric mass on the crank. With xi, eta the world offsets of a point from the crank
axis, A = sum m xi', B = sum m xi'', C = sum m (xi' xi'' + eta' eta''), G1 = sum m eta',
G2 = sum m eta'', J = sum m (xi'^2 + eta'^2), the equations are

    m_t v' + A theta'' = -B w^2 - f_visc(v) - m_t g sin(beta(x1)) + F
    A v' + (I + J) theta'' = tau_motor(c, w) - d_c w - tau_guide - C w^2 - g cos(beta) G1
                             - g sin(beta) A
    N = m_t g cos(beta) + G1 theta'' + G2 w^2

with the floor friction F as a law of the velocity:

* ``coulomb``: |F| = mu N in slip, stick (v = 0) while |F_required| <= mu_s N;
* ``stribeck``: mu(v) = mu_k + (mu_s - mu_k) exp(-(|v| / v_s)^2), stick as above;
* ``smooth``: F = -mu_k N tanh(v / eps): no stick phase at all (a regularised Coulomb law).

Motor laws: ``independent`` tau = k c - k_w w (slow-decay PWM: damping independent of the
command), ``proportional`` tau = k c (1 - w / omega0) (fast-decay PWM: damping k c / omega0).
Guide friction with a crank-angle-dependent coefficient mu_g (1 + a cos theta). Floor slope
beta(x1) = beta0 + beta1 x1 (changing along the path). Measurement-side laws: latency with a
per-frame jitter, gear backlash between the motor-side encoder and the crank, a board marker
that slips on the board, dropped frames and a dropout burst.

Truths are described by :class:`AltSpec` entries of :data:`ALT_TRUTHS` (with the causes the
doctor may name for them), drawn by :func:`draw_truth` and written as bags by
:func:`write_trial`.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from numba import njit

from kf_board_ros.bag.experiment import Experiment, JointSeries, PoseSeries, ScalarSeries
from kf_board_ros.doctor.errors import DoctorError

FRICTION_LAWS = {'coulomb': 0, 'stribeck': 1, 'smooth': 2}
MOTOR_LAWS = {'independent': 0, 'proportional': 1}
STEP = 2.0e-5                     # [s] integrator step of the truth
STAIRCASE_COMMANDS = (0.15, 0.19, 0.23, 0.17)   # [N m] commanded levels of the staircase
CONSTANT_COMMAND = 0.18           # [N m]
HANGING_MASSES = (0.06, 0.10)     # [kg] pulley takes


class AltTruthError(DoctorError):
    """The alternative truth could not be generated (bad parameters, contact lost)."""


@dataclasses.dataclass(frozen=True)
class AltBoard:
    """The board of the alternative truth (SI units; defaults: the paper's Sec. 3.2 board on a
    floor with mu = 0.15, as the doctor's own trials).

    M: board mass without the internal masses [kg]; m: slider [kg]; m_rod: uniform rod [kg];
    m_ecc, r_ecc, psi_ecc: eccentric crank mass [kg], its radius [m] and phase [rad];
    r, l: crank radius and rod length [m]; phi: guide angle [rad]; I: crank inertia [kg m^2];
    d_c: crank damping [N m s/rad]; gain: applied torque per command k [-];
    motor_law, k_w [N m s/rad], omega0 [rad/s]; friction_law, mu_k, mu_s, mu_back (added to
    both coefficients backward), v_s [m/s] (Stribeck), eps [m/s] (smooth law), c_visc [N s/m],
    c_quad [N s^2/m^2]; beta0 [rad], beta1 [rad/m]: floor slope along x; mu_g, a_g: guide
    friction and its crank-angle modulation; g [m/s^2].
    """

    M: float = 0.111
    m: float = 0.059
    m_rod: float = 0.0
    m_ecc: float = 0.0
    r_ecc: float = 0.0
    psi_ecc: float = 0.0
    r: float = 0.025
    l: float = 0.085  # noqa: E741
    phi: float = math.pi / 9
    I: float = 2.0e-5  # noqa: E741
    d_c: float = 0.01
    gain: float = 1.0
    motor_law: str = 'independent'
    k_w: float = 0.0
    omega0: float = math.inf
    friction_law: str = 'coulomb'
    mu_k: float = 0.15
    mu_s: float = 0.15
    mu_back: float = 0.0
    v_s: float = 0.005
    eps: float = 0.002
    c_visc: float = 0.0
    c_quad: float = 0.0
    beta0: float = 0.0
    beta1: float = 0.0
    mu_g: float = 0.0
    a_g: float = 0.0
    g: float = 9.81

    def __post_init__(self) -> None:
        if self.friction_law not in FRICTION_LAWS:
            raise AltTruthError(f'friction_law must be one of {sorted(FRICTION_LAWS)}')
        if self.motor_law not in MOTOR_LAWS:
            raise AltTruthError(f'motor_law must be one of {sorted(MOTOR_LAWS)}')
        if not (self.M > 0 and self.m > 0 and 0 < self.r < self.l and self.I > 0):
            raise AltTruthError('M, m, I must be > 0 and 0 < r < l')
        if self.mu_s < self.mu_k or self.mu_k < 0:
            raise AltTruthError(f'need 0 <= mu_k <= mu_s, got {self.mu_k}, {self.mu_s}')
        if not self.omega0 > 0:
            raise AltTruthError('omega0 must be > 0')

    @property
    def total_mass(self) -> float:
        """Gravitational mass of the whole board [kg] (what a scale reads)."""
        return self.M + self.m + self.m_rod + self.m_ecc

    def pack(self) -> np.ndarray:
        """Float vector for the compiled kernel."""
        return np.array([self.M, self.m, self.m_rod, self.m_ecc, self.r_ecc, self.psi_ecc,
                         self.r, self.l, self.phi, self.I, self.d_c, self.gain,
                         MOTOR_LAWS[self.motor_law], self.k_w,
                         1.0 / self.omega0 if math.isfinite(self.omega0) else 0.0,
                         FRICTION_LAWS[self.friction_law], self.mu_k, self.mu_s, self.mu_back,
                         self.v_s, self.eps, self.c_visc, self.c_quad, self.beta0, self.beta1,
                         self.mu_g, self.a_g, self.g], dtype=float)


@dataclasses.dataclass(frozen=True)
class AltSensors:
    """The alternative sensor model. mocap: rate [Hz], noise [m], stamp jitter [s], latency
    [s] and latency jitter (uniform +- [s] per frame), dropped-frame fraction, one dropout
    burst [s] (0: none), marker offsets [m], board marker slip (size [m], time [s] after the
    start, or nan). Encoder: rate, quantum [rad], stamp jitter, backlash [rad] (gear play
    between the motor-side encoder and the crank), offset [rad]."""

    mocap_rate: float = 120.0
    mocap_noise: float = 2.0e-4
    mocap_jitter: float = 2.0e-4
    latency: float = 0.0
    latency_jitter: float = 0.0
    drop_fraction: float = 0.01
    burst: float = 0.05
    board_marker: tuple[float, float, float] = (-0.03, 0.01, 0.05)
    slider_marker: tuple[float, float, float] = (0.004, -0.01, 0.009)
    marker_slip: float = 0.0
    marker_slip_time: float = math.nan
    encoder_rate: float = 100.0
    encoder_quantum: float = math.radians(1.0)
    encoder_jitter: float = 2.0e-4
    backlash: float = 0.0
    encoder_offset: float = 0.3


# --------------------------------------------------------------------------- the kernel
_M, _MS, _MROD, _MECC, _RECC, _PSI, _R, _L, _PHI, _I, _DC, _GAIN, _MLAW, _KW, _IW0, _FLAW, \
    _MUK, _MUS, _MUB, _VS, _EPS, _CV, _CQ, _B0, _B1, _MUG, _AG, _G = range(28)


@njit(cache=True, nogil=True)
def _terms(theta, pv):
    """(A, B, C, G1, G2, J, |p'|) of the point masses at crank angle theta."""
    r, rod, phi = pv[_R], pv[_L], pv[_PHI]
    st, ct = math.sin(theta), math.cos(theta)
    s = math.sqrt(rod * rod - r * r * st * st)
    dp = -r * st - r * r * st * ct / s
    ddp = -r * ct - r * r * (ct * ct - st * st) / s - r ** 4 * st * st * ct * ct / s ** 3
    cphi, sphi = math.cos(phi), math.sin(phi)
    A = B = C = G1 = G2 = J = 0.0
    # points: mass and the theta-derivatives (a', a'', b', b'') of their guide-frame
    # coordinates (a along the guide, b across it)
    for k in range(5):
        if k == 0:        # the slider at (p, 0)
            mk, da, dda, db, ddb = pv[_MS], dp, ddp, 0.0, 0.0
        elif k <= 3:      # the rod between the crank pin and the slider (3-point Gauss)
            if pv[_MROD] <= 0.0:
                continue
            sg = 0.5 - 0.5 * math.sqrt(0.6) if k == 1 else (0.5 if k == 2 else
                                                             0.5 + 0.5 * math.sqrt(0.6))
            wg = 5.0 / 18.0 if k != 2 else 8.0 / 18.0
            mk = pv[_MROD] * wg
            da = -(1 - sg) * r * st + sg * dp
            dda = -(1 - sg) * r * ct + sg * ddp
            db = (1 - sg) * r * ct
            ddb = -(1 - sg) * r * st
        else:             # the eccentric crank mass
            if pv[_MECC] <= 0.0:
                continue
            re, ps = pv[_RECC], pv[_PSI]
            mk = pv[_MECC]
            da, dda = -re * math.sin(theta + ps), -re * math.cos(theta + ps)
            db, ddb = re * math.cos(theta + ps), -re * math.sin(theta + ps)
        dxi, ddxi = cphi * da - sphi * db, cphi * dda - sphi * ddb
        deta, ddeta = sphi * da + cphi * db, sphi * dda + cphi * ddb
        A += mk * dxi
        B += mk * ddxi
        C += mk * (dxi * ddxi + deta * ddeta)
        G1 += mk * deta
        G2 += mk * ddeta
        J += mk * (dxi * dxi + deta * deta)
    return A, B, C, G1, G2, J, abs(dp)


@njit(cache=True, nogil=True)
def _forces(x1, theta, v, w, c, pv):
    """(A, ieff, m_t, q_x, q_theta, gz, G1, G2, tau_motor) at a state."""
    A, B, C, G1, G2, J, adp = _terms(theta, pv)
    mt = pv[_M] + pv[_MS] + pv[_MROD] + pv[_MECC]
    beta = pv[_B0] + pv[_B1] * x1
    gx = pv[_G] * math.sin(beta)
    gz = pv[_G] * math.cos(beta)
    if pv[_MLAW] > 0.5:
        tau_m = pv[_GAIN] * c * (1.0 - w * pv[_IW0])
    else:
        tau_m = pv[_GAIN] * c - pv[_KW] * w
    tau_g = pv[_MUG] * (1.0 + pv[_AG] * math.cos(theta)) * pv[_MS] * pv[_G] * \
        math.cos(pv[_PHI]) * adp * math.tanh(w / 0.05)
    q_th = tau_m - pv[_DC] * w - tau_g - C * w * w - gz * G1 - gx * A
    q_x = -B * w * w - pv[_CV] * v - pv[_CQ] * v * abs(v) - mt * gx
    return A, pv[_I] + J, mt, q_x, q_th, gz, G1, G2, tau_m


@njit(cache=True, nogil=True)
def _mu(v, sgn, pv):
    """Kinetic coefficient at velocity v moving in direction sgn (Stribeck where chosen)."""
    back = pv[_MUB] if sgn < 0 else 0.0
    muk = pv[_MUK] + back
    if pv[_FLAW] == 1.0:
        mus = pv[_MUS] + back
        return muk + (mus - muk) * math.exp(-(v / pv[_VS]) ** 2)
    return muk


@njit(cache=True, nogil=True)
def _deriv(state, c, mode, pv):
    """(x1', theta', v', w', N, F, F_req, tau_m). mode 0 stick, +-1 slip, 2 smooth law."""
    x1, th, v, w = state[0], state[1], state[2], state[3]
    A, ieff, mt, q_x, q_th, gz, G1, G2, tau_m = _forces(x1, th, v, w, c, pv)
    if mode == 0:
        wd = q_th / ieff
        n = mt * gz + G1 * wd + G2 * w * w
        f_req = A * wd - q_x
        return 0.0, w, 0.0, wd, n, f_req, f_req, tau_m
    if mode == 2:
        back = pv[_MUB] if v < 0 else 0.0
        sg = (pv[_MUK] + back) * math.tanh(v / pv[_EPS])
        mu = 1.0
    else:
        sg = float(mode)
        mu = _mu(v, sg, pv)
    smu = sg * mu
    b1 = q_x - smu * (mt * gz + G2 * w * w)
    a12 = A + smu * G1
    det = mt * ieff - a12 * A
    vd = (b1 * ieff - a12 * q_th) / det
    wd = (mt * q_th - A * b1) / det
    n = mt * gz + G1 * wd + G2 * w * w
    return v, w, vd, wd, n, -smu * n, A * wd - q_x, tau_m


@njit(cache=True, nogil=True)
def _rk4(state, c, mode, h, pv, out):
    k1 = _deriv(state, c, mode, pv)
    s2 = np.empty(4)
    for i in range(4):
        s2[i] = state[i] + 0.5 * h * k1[i]
    k2 = _deriv(s2, c, mode, pv)
    for i in range(4):
        s2[i] = state[i] + 0.5 * h * k2[i]
    k3 = _deriv(s2, c, mode, pv)
    for i in range(4):
        s2[i] = state[i] + h * k3[i]
    k4 = _deriv(s2, c, mode, pv)
    for i in range(4):
        out[i] = state[i] + h / 6.0 * (k1[i] + 2 * k2[i] + 2 * k3[i] + k4[i])
    if mode == 0:
        out[0] = state[0]
        out[2] = 0.0


@njit(cache=True, nogil=True)
def _stick_or_slip(state, c, pv):
    """Mode at v = 0: stick if the static friction holds, else the slip direction."""
    d = _deriv(state, c, 0, pv)
    n, f_req = d[4], d[6]
    sgn = -1.0 if f_req > 0 else 1.0     # the board moves against the friction it would need
    back = pv[_MUB] if sgn < 0 else 0.0
    if abs(f_req) <= (pv[_MUS] + back) * n:
        return 0
    return int(sgn)


@njit(cache=True, nogil=True)
def _integrate(pv, duration, h, tc, uc, t_out, y0):
    """Integrate over [0, duration] with step h under the ZOH command (tc, uc); sample at the
    sorted t_out. Returns (x1, theta, v, w, wdot, N, mode, tau_m) at t_out, and a status
    (0 ok, 1 contact lost)."""
    n_out = t_out.size
    res = np.zeros((8, n_out))
    state = y0.copy()
    new = np.empty(4)
    smooth = pv[_FLAW] == 2.0
    if smooth:
        mode = 2
    else:
        mode = _stick_or_slip(state, uc[0], pv) if state[2] == 0.0 else \
            (1 if state[2] > 0 else -1)
    t = 0.0
    j = 0
    ic = 0
    nsteps = int(math.ceil(duration / h))
    for _ in range(nsteps + 1):
        while ic + 1 < tc.size and tc[ic + 1] <= t + 1e-12:
            ic += 1
        c = uc[ic]
        _rk4(state, c, mode, h, pv, new)
        t_new = t + h
        rest = 0.0
        if mode == 1 or mode == -1:
            if new[2] * mode <= 0.0:          # the velocity reached zero within the step
                f = state[2] / (state[2] - new[2]) if state[2] != new[2] else 1.0
                _rk4(state, c, mode, f * h, pv, new)
                new[2] = 0.0
                mode = _stick_or_slip(new, c, pv)
                rest = (1.0 - f) * h
        elif mode == 0:
            mode = _stick_or_slip(new, c, pv)
        if rest > 0.0:
            tmp = new.copy()
            _rk4(tmp, c, mode, rest, pv, new)
            if mode != 0 and new[2] * mode < 0.0:   # a reversal within the rest: stick
                new[2] = 0.0
                mode = _stick_or_slip(new, c, pv)
        # samples in (t, t_new]: cubic Hermite in x1 and theta, linear in the rest
        while j < n_out and t_out[j] <= t_new:
            s = (t_out[j] - t) / h
            d0 = _deriv(new, c, mode, pv)
            h00 = 2 * s ** 3 - 3 * s ** 2 + 1
            h10 = s ** 3 - 2 * s ** 2 + s
            h01 = -2 * s ** 3 + 3 * s ** 2
            h11 = s ** 3 - s ** 2
            res[0, j] = h00 * state[0] + h10 * h * state[2] + h01 * new[0] + h11 * h * new[2]
            res[1, j] = h00 * state[1] + h10 * h * state[3] + h01 * new[1] + h11 * h * new[3]
            res[2, j] = (1 - s) * state[2] + s * new[2]
            res[3, j] = (1 - s) * state[3] + s * new[3]
            res[4, j] = d0[3]
            res[5, j] = d0[4]
            res[6, j] = mode
            res[7, j] = d0[7]
            if d0[4] <= 0.0:
                return res, 1
            j += 1
        for i in range(4):
            state[i] = new[i]
        t = t_new
        if j >= n_out:
            break
    return res, 0


def simulate_alt(board: AltBoard, duration: float, t_out: np.ndarray,
                 command: tuple[np.ndarray, np.ndarray], *, step: float = STEP,
                 x1_0: float = 0.0, theta_0: float = 0.0) -> dict[str, np.ndarray]:
    """Simulate the alternative board from rest; sample at sorted t_out [s] (relative).

    command: (times [s], values [N m]) held (ZOH), times[0] = 0. Returns arrays x1, theta, v,
    omega, omegadot, normal, mode (0 stick, +-1 slip, 2 smooth law), tau_motor and x2, z2
    (slider centre, world, relative to the crank axis height).
    """
    t_out = np.asarray(t_out, float)
    if t_out.ndim != 1 or np.any(np.diff(t_out) < 0) or t_out.size == 0:
        raise AltTruthError('t_out must be a sorted non-empty 1-D array')
    tc, uc = (np.asarray(a, float) for a in command)
    if tc[0] != 0.0:
        raise AltTruthError('the command table must start at t = 0')
    pv = board.pack()
    res, status = _integrate(pv, float(duration), float(step), tc, uc, t_out,
                             np.array([x1_0, theta_0, 0.0, 0.0]))
    if status:
        raise AltTruthError('the normal force vanished: the board lost contact')
    x1, th = res[0], res[1]
    st = np.sin(th)
    p = board.r * np.cos(th) + np.sqrt(board.l ** 2 - board.r ** 2 * st ** 2)
    return {'x1': x1, 'theta': th, 'v': res[2], 'omega': res[3], 'omegadot': res[4],
            'normal': res[5], 'mode': res[6], 'tau_motor': res[7],
            'x2': x1 + p * math.cos(board.phi), 'z2': p * math.sin(board.phi)}


# --------------------------------------------------------------------------- sensors
def _times(rate: float, duration: float, rng: np.random.Generator) -> np.ndarray:
    t0 = rng.uniform(0.0, 1.0 / rate)
    return t0 + np.arange(int((duration - t0) * rate)) / rate


def _drops(n: int, fraction: float, burst_frames: int, rng: np.random.Generator) -> np.ndarray:
    keep = np.ones(n, dtype=bool)
    k = int(round(fraction * n))
    if k:
        keep[rng.choice(np.arange(1, n - 1), size=k, replace=False)] = False
    if burst_frames > 0 and n > 4 * burst_frames:
        i = int(rng.integers(n // 4, 3 * n // 4))
        keep[i:i + burst_frames] = False
    return keep


def sample(board: AltBoard, sensors: AltSensors, duration: float,
           command: tuple[np.ndarray, np.ndarray], rng: np.random.Generator, *,
           t0: float = 100.0, step: float = STEP) -> tuple[Experiment, dict]:
    """Simulate and sample like the sensors; returns (Experiment, truth samples)."""
    tm = _times(sensors.mocap_rate, duration, rng)
    te = _times(sensors.encoder_rate, duration, rng)
    t_all = np.union1d(tm, te)
    tr = simulate_alt(board, duration, t_all, command, step=step)
    im, ie = np.searchsorted(t_all, tm), np.searchsorted(t_all, te)
    keep = _drops(tm.size, sensors.drop_fraction,
                  int(round(sensors.burst * sensors.mocap_rate)), rng)
    im, tmk = im[keep], tm[keep]
    n = im.size
    lat = sensors.latency + sensors.latency_jitter * rng.uniform(-1.0, 1.0, n)
    stamp = t0 + tmk + lat + sensors.mocap_jitter * rng.standard_normal(n)
    ob = np.tile(np.asarray(sensors.board_marker, float), (n, 1))
    if sensors.marker_slip and math.isfinite(sensors.marker_slip_time):
        s = np.clip((tmk - sensors.marker_slip_time) / 0.05, 0.0, 1.0)
        ob[:, 0] += sensors.marker_slip * s * s * (3 - 2 * s)
    board_pos = np.column_stack([tr['x1'][im], np.zeros(n), np.zeros(n)]) + ob
    slider_pos = np.column_stack([tr['x2'][im], np.zeros(n), tr['z2'][im]]) + \
        np.asarray(sensors.slider_marker, float)
    board_pos += sensors.mocap_noise * rng.standard_normal((n, 3))
    slider_pos += sensors.mocap_noise * rng.standard_normal((n, 3))
    order = np.argsort(stamp)
    recv = stamp[order] + 1.5e-3
    board_s = PoseSeries.from_arrays(stamp[order], board_pos[order], recv=recv)
    slider_s = PoseSeries.from_arrays(stamp[order], slider_pos[order], recv=recv)
    # encoder on the motor side: the gear play shows as +- backlash / 2 depending on the sign
    # of the torque the gears pass to the crank (motor torque minus the motor rotor's share)
    theta = tr['theta'][ie] + sensors.encoder_offset
    if sensors.backlash > 0:
        passed = tr['tau_motor'][ie] - 0.5 * board.I * tr['omegadot'][ie]
        theta = theta + 0.5 * sensors.backlash * np.tanh(passed / 0.005)
    q = sensors.encoder_quantum
    if q > 0:
        theta = q * np.floor(theta / q)
    omega = math.radians(1.0) * np.round(tr['omega'][ie] / math.radians(1.0))
    se = t0 + te + sensors.encoder_jitter * rng.standard_normal(te.size)
    order = np.argsort(se)
    crank = JointSeries.from_arrays(se[order], theta[order], omega[order],
                                    tr['tau_motor'][ie][order], recv=se[order] + 1e-3)
    tc, uc = command
    tcl = np.union1d(np.arange(0.0, duration, 0.02), tc)
    ucl = np.asarray(uc)[np.searchsorted(tc, tcl, side='right') - 1]
    cmd = ScalarSeries.from_arrays(t0 + tcl, ucl)
    exp = Experiment(board=board_s, slider=slider_s, crank=crank, torque_command=cmd,
                     namespace='/kf_board', source='alt_truth')
    return exp, tr


def pulley(board: AltBoard, hanging_mass: float, rng: np.random.Generator,
           sensors: AltSensors | None = None, *, duration: float = 0.8, release: float = 0.2,
           t0: float = 100.0) -> Experiment:
    """A pulley take (paper Eq. 20-21) of the alternative board: the crank held, the board
    pulled by a hanging mass over a frictionless pulley from rest at ``release`` [s]."""
    sensors = sensors or AltSensors()
    mt = board.total_mass
    g = board.g
    if hanging_mass * g <= board.mu_s * mt * g:
        raise AltTruthError(f'a hanging mass of {hanging_mass} kg does not break the board '
                            'away')
    acc = (hanging_mass * g - board.mu_k * mt * g - board.c_visc * 0.0) / (mt + hanging_mass)
    t = _times(sensors.mocap_rate, duration, rng)
    t = t[_drops(t.size, sensors.drop_fraction, 0, rng)]
    tt = np.clip(t - release, 0.0, None)
    x = 0.5 * acc * tt ** 2
    pos = np.column_stack([x, np.zeros(t.size), np.zeros(t.size)]) + \
        np.asarray(sensors.board_marker, float)
    pos += sensors.mocap_noise * rng.standard_normal(pos.shape)
    stamp = t0 + t + sensors.mocap_jitter * rng.standard_normal(t.size)
    return Experiment.calibration(PoseSeries.from_arrays(stamp, pos, recv=stamp + 1.5e-3))


# --------------------------------------------------------------------------- the catalogue
@dataclasses.dataclass(frozen=True)
class AltSpec:
    """One kind of alternative truth: how to draw it (``board``/``sensors``: field -> (lo, hi)
    drawn uniformly; a two-element 'sign' list draws a random sign), which doctor causes are
    right for it (``right``: empty for an effect outside the vocabulary: then only ``none``,
    ``unexplained`` or a cause with remaining_discrepancy is acceptable), whether the effect
    is present at all (``hidden``), and the protocol (staircase, pulley takes + weighed mass).
    """

    name: str
    board: Mapping[str, tuple[float, float]]
    sensors: Mapping[str, tuple[float, float]]
    right: tuple[str, ...]
    staircase: bool = True
    pulley: bool = False
    signed: tuple[str, ...] = ()
    note: str = ''

    @property
    def in_vocabulary(self) -> bool:
        """True when a doctor effect id describes the hidden law (possibly in another form)."""
        return bool(self.right)


ALT_TRUTHS: dict[str, AltSpec] = {s.name: s for s in (
    AltSpec('none', {}, {}, (), note='Coulomb floor, no effect'),
    AltSpec('stribeck', {'friction_law_stribeck': (1, 1), 'mu_s_ratio': (1.4, 1.7),
                         'v_s': (0.003, 0.01)}, {}, ('static_friction',),
            note='exponential static-to-kinetic transition'),
    AltSpec('strong_static', {'mu_k_base': (0.08, 0.08), 'mu_s_ratio': (2.8, 2.8)}, {},
            ('static_friction',),
            note='mu_s = 2.8 mu_k on the paper floor (mu_k ~ 0.08): stuck ~43 % of each cycle, '
                 'no backward slip'),
    AltSpec('smooth_coulomb', {'friction_law_smooth': (1, 1), 'eps': (0.002, 0.006)}, {},
            (), note='F = -mu N tanh(v / eps): no stick at all'),
    AltSpec('quadratic_drag', {'c_quad': (3.0, 6.0)}, {}, ('viscous_friction',),
            note='floor drag c v|v|'),
    AltSpec('direction_dependent', {'mu_back': (0.02, 0.04)}, {},
            ('direction_dependent_friction', 'floor_slope'), signed=('mu_back',),
            note='mu backward = mu + delta (first-order equivalent to a slope)'),
    AltSpec('varying_slope', {'beta0': (0.012, 0.025), 'beta1': (0.1, 0.3)}, {},
            ('floor_slope', 'direction_dependent_friction'), signed=('beta0',),
            note='beta = beta0 + beta1 x1'),
    AltSpec('motor_independent', {'k_w': (0.003, 0.005)}, {}, ('motor_torque_speed',),
            pulley=True, note='tau = k c - k_w w'),
    AltSpec('motor_proportional', {'omega0': (40.0, 55.0)}, {}, ('motor_torque_speed',),
            pulley=True, note='tau = k c (1 - w / omega0)'),
    AltSpec('latency_jitter', {}, {'latency': (0.006, 0.012), 'latency_jitter': (0.001, 0.002)},
            ('sensor_latency',), signed=('latency',), note='mocap late by tau +- jitter'),
    AltSpec('static_and_slope', {'mu_s_ratio': (1.4, 1.7), 'beta0': (0.015, 0.025)}, {},
            ('static_friction', 'floor_slope', 'direction_dependent_friction'),
            signed=('beta0',), note='two effects at once'),
    AltSpec('guide_by_angle', {'mu_g': (0.3, 0.5), 'a_g': (0.6, 0.9)}, {},
            ('slider_guide_friction',), note='mu_g (1 + a cos theta)'),
    AltSpec('rod_distributed', {'rod_share': (0.3, 0.5)}, {}, ('rod_mass',),
            note='uniform connecting rod (mass spread, not a point)'),
    AltSpec('backlash', {}, {'backlash': (math.radians(3), math.radians(5))}, (),
            note='gear play between encoder and crank'),
    AltSpec('marker_slip', {}, {'marker_slip': (0.0015, 0.003), 'marker_slip_time': (2.0, 6.0)},
            (), signed=('marker_slip',), note='the board marker slips once'),
    AltSpec('eccentric_crank', {'m_ecc': (0.008, 0.015), 'r_ecc': (0.012, 0.02),
                                'psi_ecc': (0.0, 2 * math.pi)}, {}, (),
            note='an eccentric mass on the crank'),
)}


@dataclasses.dataclass(frozen=True)
class AltTrial:
    """A drawn alternative truth and its recordings."""

    spec: AltSpec
    board: AltBoard
    sensors: AltSensors
    experiment: Experiment
    takes: list
    total_mass: float | None
    drawn: dict


def draw_truth(spec: AltSpec, rng: np.random.Generator) -> tuple[AltBoard, AltSensors, dict]:
    """Board and sensors of one truth of ``spec``: M, m, the torque gain and mu_k 4-10 % off
    the doctor's start (paper Sec. 3.2 board on mu = 0.15), the spec's quantities drawn."""
    def off(v):
        return v * (1.0 + rng.uniform(0.04, 0.10) * (1 if rng.random() < 0.5 else -1))
    base = AltBoard()
    drawn = {}
    for key, (lo, hi) in spec.board.items():
        v = float(rng.uniform(lo, hi))
        if key in spec.signed and rng.random() < 0.5:
            v = -v
        drawn[key] = v
    kw = {'M': off(base.M), 'm': off(base.m), 'gain': off(1.0),
          'mu_k': off(drawn.get('mu_k_base', base.mu_k))}
    if 'friction_law_stribeck' in drawn:
        kw['friction_law'] = 'stribeck'
    if 'friction_law_smooth' in drawn:
        kw['friction_law'] = 'smooth'
    kw['mu_s'] = kw['mu_k'] * drawn.get('mu_s_ratio', 1.0)
    for key in ('v_s', 'eps', 'c_quad', 'mu_back', 'beta0', 'beta1', 'k_w', 'omega0', 'mu_g',
                'a_g', 'm_ecc', 'r_ecc', 'psi_ecc'):
        if key in drawn:
            kw[key] = drawn[key]
    if 'omega0' in drawn:
        kw['motor_law'] = 'proportional'
        # a motor whose torque falls with speed is stronger at stall: keep the speed
        kw['gain'] = kw['gain'] / (1.0 - 18.0 / drawn['omega0'])
    if 'k_w' in drawn:
        kw['gain'] = kw['gain'] + drawn['k_w'] * 18.0 / CONSTANT_COMMAND
    if 'rod_share' in drawn:   # part of the internal mass is the rod: the total stays
        kw['m_rod'] = kw['m'] * drawn['rod_share']
        kw['m'] = kw['m'] * (1.0 - drawn['rod_share'])
    if 'm_ecc' in drawn:       # the eccentric mass is part of the board's mass
        kw['M'] = kw['M'] - drawn['m_ecc']
    sk = {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in spec.sensors.items()}
    for k in spec.signed:
        if k in sk and rng.random() < 0.5:
            sk[k] = -sk[k]
    drawn.update(sk)
    return AltBoard(**kw), AltSensors(**sk), drawn


def _command(spec: AltSpec, duration: float, staircase: bool | None
             ) -> tuple[np.ndarray, np.ndarray]:
    """The take's command table (times [s], torque [N m]): the staircase over ``duration``
    or the constant command, as ``staircase`` says (None: as the spec's protocol says)."""
    if spec.staircase if staircase is None else staircase:
        levels = np.asarray(STAIRCASE_COMMANDS)
        return duration / levels.size * np.arange(levels.size), levels
    return np.array([0.0]), np.array([CONSTANT_COMMAND])


def make_alt_trial(spec: AltSpec | str, rng: np.random.Generator, *, duration: float = 10.0,
                   staircase: bool | None = None) -> AltTrial:
    """Draw a truth of ``spec`` and record it (pulley takes and the weighed mass where the
    spec's protocol has them)."""
    spec = ALT_TRUTHS[spec] if isinstance(spec, str) else spec
    board, sensors, drawn = draw_truth(spec, rng)
    command = _command(spec, duration, staircase)
    t0 = 100.0 + 10.0 * rng.random()
    exp, _ = sample(board, sensors, duration, command, rng, t0=t0)
    takes, total = [], None
    if spec.pulley:
        takes = [(pulley(board, w, rng, sensors), w) for w in HANGING_MASSES]
        total = float(round(board.total_mass, 3))
    return AltTrial(spec, board, sensors, exp, takes, total, drawn)


#: truths whose pair the heading-reversed take separates: with both headings only the truth's
#: own effect is right (a tie between them is what one heading leaves)
HEADING_TRUTHS: dict[str, AltSpec] = {s.name: s for s in (
    AltSpec('floor_slope', {'beta0': (0.012, 0.025)}, {}, ('floor_slope',), signed=('beta0',),
            note='a constant floor slope: it turns with the floor'),
    AltSpec('direction_dependent', {'mu_back': (0.02, 0.04)}, {},
            ('direction_dependent_friction',), signed=('mu_back',),
            note='mu backward = mu + delta: it turns with the board'),
)}


def turned_around(experiment: Experiment) -> Experiment:
    """The experiment as the mocap sees a board turned around (rotated by pi about z): board
    and slider x, y mirrored, their orientations turned by pi about z (yaw + pi)."""
    def turn(series: PoseSeries) -> PoseSeries:
        pos = series.position * np.array([-1.0, -1.0, 1.0])
        x, y, z, w = np.asarray(series.orientation, dtype=float).T
        quat = np.column_stack([-y, x, w, -z])     # (0, 0, 1, 0) * q
        return dataclasses.replace(series, position=pos, orientation=quat)
    return dataclasses.replace(experiment, board=turn(experiment.board),
                               slider=turn(experiment.slider))


def make_alt_takes(spec: AltSpec | str, rng: np.random.Generator, *, duration: float = 10.0,
                   turned: Sequence[bool] = (False, True),
                   staircase: bool | None = None) -> list[AltTrial]:
    """Takes of one drawn board (:func:`draw_truth`), the k-th turned around where
    ``turned[k]``: on the same floor, so the floor slope the turned board meets is the
    opposite one (beta(x) = beta0 + beta1 x along the mocap x; the turned board walks
    along -x from its start, in its own frame beta0 -> -beta0), a friction asymmetry is the
    board's own. Each take has its own sensor draws and start stamp; pulley takes and the
    weighed mass (if the spec has them) come with the first."""
    spec = HEADING_TRUTHS.get(spec, ALT_TRUTHS.get(spec)) if isinstance(spec, str) else spec
    board, sensors, drawn = draw_truth(spec, rng)
    command = _command(spec, duration, staircase)
    out = []
    for k, turn in enumerate(turned):
        b = dataclasses.replace(board, beta0=-board.beta0) if turn else board
        exp, _ = sample(b, sensors, duration, command, rng, t0=100.0 + 10.0 * rng.random())
        takes, total = [], None
        if spec.pulley and k == 0:
            takes = [(pulley(board, w, rng, sensors), w) for w in HANGING_MASSES]
            total = float(round(board.total_mass, 3))
        out.append(AltTrial(spec, b, sensors, turned_around(exp) if turn else exp, takes,
                            total, dict(drawn, turned=bool(turn))))
    return out


def write_trial(trial: AltTrial, folder: str | Path, name: str = 'take') -> list[str]:
    """Write the trial's bags into folder; returns the doctor arguments (bag, --calibration,
    --total-mass)."""
    from kf_board_ros.bag.writer import write_calibration_take, write_experiment  # noqa: PLC0415
    folder = Path(folder)
    bag = write_experiment(folder / f'{name}_bag', trial.experiment)
    argv = [str(bag)]
    for i, (take, mass) in enumerate(trial.takes):
        path = write_calibration_take(folder / f'{name}_pulley{i}', take.board)
        argv += ['--calibration', f'{path}:{mass}']
    if trial.total_mass is not None:
        argv += ['--total-mass', str(trial.total_mass)]
    return argv


def verdict(spec: AltSpec, report: Mapping) -> str:
    """Classify a doctor report against the truth: 'right' (a right cause named, or a tie
    including one), 'none' (no discrepancy), 'unexplained', 'partial' (a cause that is not
    there, with remaining_discrepancy said), or 'false' (a cause that is not there, presented
    as the whole story)."""
    if not report.get('discrepancy_detected'):
        return 'none'
    cause = report.get('cause')
    if cause in (None, 'unexplained'):
        return 'unexplained'
    ties = set(report.get('equally_explained_by') or [])
    second = report.get('second_cause')
    if cause in spec.right or ties & set(spec.right):
        if second and second not in spec.right and not report.get('remaining_discrepancy'):
            return 'false'      # a second effect that is not there, as the whole story
        return 'right'
    if report.get('remaining_discrepancy'):
        return 'partial'
    return 'false'


def alt_trial_task(key: tuple) -> dict:
    """:func:`run_alt_trial` of one key (name, seed, row, k, duration): the task an engine
    (kf_board_ros.doctor.trials.run_trials) maps over a confusion table's trials."""
    return run_alt_trial(*key)


def run_alt_trial(name: str, seed: int, row: int, k: int, duration: float = 10.0,
                  config=None) -> dict:
    """One blind trial of the confusion table (a plain, picklable function: an engine may
    map it over (name, seed, row, k)): draw truth ``name`` with the generator
    default_rng([seed, row, k]), diagnose it with the doctor's defaults from the doctor's
    start values, return the verdict and the report's key fields (or the error)."""
    import time  # noqa: PLC0415

    from kf_board_ros.doctor.doctor import diagnose  # noqa: PLC0415
    from kf_board_ros.doctor.trials import START  # noqa: PLC0415
    from kf_board_ros.ident.calibration import calibrate  # noqa: PLC0415
    spec = ALT_TRUTHS[name]
    rng = np.random.default_rng([seed, row, k])
    out = {'truth': name, 'seed': [seed, row, k]}
    try:
        trial = make_alt_trial(spec, rng, duration=duration)
    except AltTruthError as err:
        out.update(verdict='skipped', error=str(err))
        return out
    cal = calibrate(trial.takes) if trial.takes else None
    t_cpu = time.process_time()
    t_wall = time.perf_counter()
    try:
        d = diagnose(trial.experiment, START, calibration=cal, total_mass=trial.total_mass,
                     config=config)
    except DoctorError as err:
        out.update(verdict='error', error=str(err))
        return out
    rep = d.report()
    out.update(verdict=verdict(spec, rep), cause=rep['cause'] if rep['discrepancy_detected']
               else 'none', remaining=rep.get('remaining_discrepancy'),
               ties=rep.get('equally_explained_by'), gain=rep.get('gain'),
               channel_gains=rep.get('channel_gains'), drawn=trial.drawn,
               cpu_s=time.process_time() - t_cpu, wall_s=time.perf_counter() - t_wall)
    return out
