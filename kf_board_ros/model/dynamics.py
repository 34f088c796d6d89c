"""Equations of motion of the KF board (paper Eq. 6-19, gravity sign corrected), per contact mode.

Independent coordinates q = (x1, theta) (paper Eq. 15); state y = (x1, theta, v, omega, W_in,
W_diss) with v = x1dot, omega = thetadot, W_in the work done by the commanded torque and
W_diss the work dissipated (crank damping, motor torque-speed loss, guide friction, floor
friction) [J], so that E(t) - E(0) = W_in - W_diss is a check of the model.

The internal mass is a set of point masses on the mechanism (the slider, and optionally a part
on the connecting rod, paper Sec. 3.3): with xi_j(theta), eta_j(theta) their horizontal and
vertical positions relative to the crank axis (kinematics.rod_point), Lagrange's equations give

    M_in vdot + A omegadot = Qx + F                 (board, horizontal)
    A vdot + (I + Jm) omegadot = Qtheta             (crank)
    N = M_t g_z + G1 omegadot + G2 omega^2          (normal force, Eq. 7)

with A = sum m_j xi_j', Jm = sum m_j (xi_j'^2 + eta_j'^2), G1 = sum m_j eta_j',
G2 = sum m_j eta_j'', Qx = -sum m_j xi_j'' omega^2 - (c + c2 |v|) v - M_t g_x,
Qtheta = u_app - d_c omega - tau_guide - g_z G1 - g_x A - sum m_j (xi_j' xi_j'' + eta_j' eta_j'')
omega^2, M_t = M + m (weight), M_in = M_t + wheel_inertia, (g_x, g_z) = g (sin, cos) of the
floor slope, u_app = k u - (k_w + k u k_c) omega the motor's torque (:func:`applied_torque`: gain
k, command u, a damping k_w independent of the command and one k u k_c proportional to it).
For one slider mass this is the paper's Eq. 18 term by term, except the gravity
term of the crank row: +m r g sin(varphi) X(theta) (NOTES erratum 1; the printed sign is
available as ``gravity_sign_erratum`` to show that it breaks the energy balance).

Friction F on the board, by mode:
    STICK  v = 0, vdot = 0, F = F_req = A omegadot - Qx, valid while |F_req| <= mu_s N, N > 0
    SLIP_POS / SLIP_NEG  F = -s mu(s, v) N (s = +1 / -1), solved with the asymmetric matrix
        of Eq. 18 (the friction depends on omegadot through N); mu(s, v) = mu_k(s) + (mu_s(s)
        - mu_k(s)) exp(-(v / v_s)^2) with v_s = stribeck_velocity (0: mu_k, Coulomb)
    FLIGHT  N <= 0 (contact_loss 'free'): F = 0
"""
from __future__ import annotations

import math

import numpy as np

from kf_board_ros.model._jit import literally, njit
from kf_board_ros.model.kinematics import ellipse_point
from kf_board_ros.model.params import BoardParams

STICK = 0
SLIP_POS = 1
SLIP_NEG = 2
FLIGHT = 3
MODE_NAMES = ('stick', 'slip+', 'slip-', 'flight')

# indices into the packed parameter vector
P_M, P_MS, P_R, P_L, P_I, P_DC, P_G, P_MU, P_MUS, P_PHI = range(10)
(P_GAIN, P_SMALL, P_K, P_CONTACT, P_ERRATUM, P_VISC, P_MUBACK, P_SLOPE, P_MWHEEL,
 P_RODFRAC, P_RODK, P_MUGUIDE, P_KOMEGA, P_MECH, P_DRIVE, P_ALPHA, P_BETA, P_PHASE,
 P_TORQUE, P_SPEED) = range(10, 30)
# derived constants, computed once by pack() so that the right-hand side does not repeat them
(P_CPHI, P_SPHI, P_GX, P_GZ, P_LAM, P_MT, P_MIN, P_TGUIDE, P_DAMP, P_INVLAM) = range(30, 40)
P_VSTRIBECK = 40
P_KCMD = 41
P_QUAD = 42
N_PARAMS = 43

CONTACT_FREE = 0
CONTACT_LITERAL = 1
CONTACT_STOP = 2
GUIDE_EPS = 0.05  # [rad/s] crank-speed band over which the guide friction sign is smoothed


def pack(params: BoardParams) -> np.ndarray:
    """Pack BoardParams into the float64 vector the compiled kernels read (shape (N_PARAMS,))."""
    pv = np.zeros(N_PARAMS)
    pv[P_M] = params.M
    pv[P_MS] = params.m
    pv[P_R] = params.r
    pv[P_L] = params.l
    pv[P_I] = params.I
    pv[P_DC] = params.d_c
    pv[P_G] = params.g
    pv[P_MU] = params.mu
    pv[P_MUS] = params.mu_static
    pv[P_PHI] = params.slider_angle
    pv[P_GAIN] = params.torque_gain
    pv[P_SMALL] = 1.0 if params.kinematics == 'small_lambda' else 0.0
    pv[P_K] = params.mass_position_k
    pv[P_CONTACT] = {'free': CONTACT_FREE, 'literal': CONTACT_LITERAL,
                     'stop': CONTACT_STOP}[params.contact_loss]
    pv[P_ERRATUM] = 1.0 if params.gravity_sign_erratum else 0.0
    pv[P_VISC] = params.viscous_friction
    pv[P_MUBACK] = params.mu_backward_delta
    pv[P_SLOPE] = params.floor_slope
    pv[P_MWHEEL] = params.wheel_inertia
    pv[P_RODFRAC] = params.rod_mass_fraction
    pv[P_RODK] = params.rod_mass_k
    pv[P_MUGUIDE] = params.guide_friction
    pv[P_KOMEGA] = params.motor_torque_speed
    pv[P_MECH] = 1.0 if params.mechanism == 'ellipse' else 0.0
    pv[P_DRIVE] = 1.0 if params.crank_drive == 'speed' else 0.0
    pv[P_ALPHA] = params.ellipse_alpha
    pv[P_BETA] = params.ellipse_beta
    pv[P_PHASE] = params.ellipse_phase
    pv[P_TORQUE] = params.torque
    pv[P_SPEED] = params.crank_speed
    pv[P_CPHI] = math.cos(params.slider_angle)
    pv[P_SPHI] = math.sin(params.slider_angle)
    pv[P_GX] = params.g * math.sin(params.floor_slope)
    pv[P_GZ] = params.g * math.cos(params.floor_slope)
    pv[P_LAM] = params.r / params.l
    pv[P_INVLAM] = params.l / params.r
    pv[P_MT] = params.M + params.m
    pv[P_MIN] = params.M + params.m + params.wheel_inertia
    # guide friction torque per unit |dp/dtheta| and unit saturated sign [N]
    pv[P_TGUIDE] = (params.guide_friction * params.m * (1.0 - params.rod_mass_fraction)
                    * params.g * math.cos(params.slider_angle))
    pv[P_DAMP] = params.motor_torque_speed + params.d_c
    pv[P_VSTRIBECK] = params.stribeck_velocity
    pv[P_KCMD] = params.motor_speed_drop
    pv[P_QUAD] = params.quadratic_drag
    return pv


def is_basic(pv: np.ndarray) -> bool:
    """True when the packed parameters ``pv`` are the paper's model with every optional effect
    at its null value: the slider-crank at exact kinematics driven by a torque, no rod mass, no
    guide, viscous, quadratic or direction-dependent friction, level floor, no motor damping
    proportional to the command, Coulomb slip (no Stribeck), the gravity sign corrected.

    Decided once per run: the kernels' ``basic`` specialisation (``basic=True``) then leaves out
    those terms, which are exactly zero, and so gives the same numbers as the general code.
    """
    return bool(pv[P_MECH] == 0.0 and pv[P_SMALL] == 0.0 and pv[P_DRIVE] == 0.0
                and pv[P_ERRATUM] == 0.0 and pv[P_RODFRAC] == 0.0 and pv[P_MUGUIDE] == 0.0
                and pv[P_KCMD] == 0.0 and pv[P_VSTRIBECK] == 0.0 and pv[P_VISC] == 0.0
                and pv[P_QUAD] == 0.0 and pv[P_MUBACK] == 0.0 and pv[P_SLOPE] == 0.0)


def applied_torque(params: BoardParams, command: float, omega: float) -> float:
    """Torque the motor applies to the crank [N m] at a command [N m] and crank rate omega
    [rad/s]: torque_gain * command * (1 - motor_speed_drop * omega) - motor_torque_speed *
    omega (a damping proportional to the command, as fast-decay PWM gives, beside one
    independent of it, as back-EMF under slow-decay PWM gives)."""
    u_in = params.torque_gain * command
    return u_in - (params.motor_torque_speed + u_in * params.motor_speed_drop) * omega


@njit(nogil=True)
def _rod_terms(st, ct, s, k, small, pv):
    """(xi, dxi, ddxi, eta, deta, ddeta) of the rod point at fraction k, from sin/cos(theta) and
    s = sqrt(1 - lambda^2 sin^2 theta) (kinematics.rod_point with the slider angle's sin/cos
    precomputed; the same formulas)."""
    r = pv[P_R]
    lam = pv[P_LAM]
    if small:
        px = r * ct + k * pv[P_L]
        xk = st
        dxk = ct
    else:
        inv_s = 1.0 / s
        sc = st * ct
        px = r * (ct + k * s * pv[P_INVLAM])
        xk = st + k * lam * sc * inv_s
        dxk = ct + k * lam * ((ct * ct - st * st) * inv_s
                              + lam * lam * sc * sc * inv_s * inv_s * inv_s)
    dpx = -r * xk
    ddpx = -r * dxk
    rk = r * (1.0 - k)
    py = rk * st
    dpy = rk * ct
    ddpy = -rk * st
    c = pv[P_CPHI]
    s_ = pv[P_SPHI]
    return (c * px - s_ * py, c * dpx - s_ * dpy, c * ddpx - s_ * ddpy,
            s_ * px + c * py, s_ * dpx + c * dpy, s_ * ddpx + c * ddpy)


@njit(nogil=True)
def _trig(theta, pv):
    """(sin theta, cos theta, sqrt(1 - lambda^2 sin^2 theta)): the only transcendental calls of
    the slider-crank terms (1 for the small-lambda kinematics)."""
    return _trig_sc(math.sin(theta), math.cos(theta), pv)


@njit(nogil=True)
def _trig_sc(st, ct, pv):
    """_trig() from sin theta and cos theta given."""
    if pv[P_SMALL] > 0.5:
        return st, ct, 1.0
    return st, ct, _trig_exact(st, pv)


@njit(nogil=True)
def _trig_exact(st, pv):
    """sqrt(1 - lambda^2 sin^2 theta) of the exact kinematics."""
    lam = pv[P_LAM]
    return math.sqrt(1.0 - lam * lam * st * st)


# Taylor coefficients of sin d / d and cos d in d^2, to d^11 and d^12: for |d| <= NEAR_MAX the
# truncation is below 3e-18, far under the rounding of the angle-addition formulas (~2e-16)
NEAR_MAX = 0.25
_S1, _S2, _S3, _S4, _S5 = (-1.0 / 6.0, 1.0 / 120.0, -1.0 / 5040.0, 1.0 / 362880.0,
                           -1.0 / 39916800.0)
_C1, _C2, _C3, _C4, _C5, _C6 = (-0.5, 1.0 / 24.0, -1.0 / 720.0, 1.0 / 40320.0,
                                -1.0 / 3628800.0, 1.0 / 479001600.0)


@njit(nogil=True)
def sincos_near(theta, th0, s0, c0):
    """(sin theta, cos theta) from s0 = sin th0 and c0 = cos th0 of a nearby angle.

    By the angle-addition formulas with Taylor polynomials of sin d, cos d (d = theta - th0):
    a few multiply-adds instead of two library calls for the stages of an integrator step, whose
    angles lie within omega h of the step's start. |d| > NEAR_MAX: the library functions.
    """
    d = theta - th0
    if abs(d) > NEAR_MAX:
        return math.sin(theta), math.cos(theta)
    d2 = d * d
    sd = d + d * d2 * (_S1 + d2 * (_S2 + d2 * (_S3 + d2 * (_S4 + d2 * _S5))))
    cd = 1.0 + d2 * (_C1 + d2 * (_C2 + d2 * (_C3 + d2 * (_C4 + d2 * (_C5 + d2 * _C6)))))
    return s0 * cd + c0 * sd, c0 * cd - s0 * sd


@njit(nogil=True)
def geometry(theta, pv):
    """Mass-weighted mechanism terms at crank angle theta.

    Returns (A, B, C, G1, G2, Jm, guide_ratio): A = sum m xi' [kg m], B = sum m xi'',
    C = sum m (xi' xi'' + eta' eta''), G1 = sum m eta', G2 = sum m eta'', Jm = sum m (xi'^2 +
    eta'^2) [kg m^2], guide_ratio = |dp/dtheta| of the slider along its guide [m/rad].
    One sin, one cos and one sqrt per call (slider angle, slope, lambda precomputed by pack).
    """
    m = pv[P_MS]
    if pv[P_MECH] > 0.5:
        xi, dxi, ddxi, eta, deta, ddeta = ellipse_point(theta, pv[P_ALPHA], pv[P_BETA],
                                                        pv[P_PHASE])
        A = m * dxi
        return (A, m * ddxi, m * (dxi * ddxi + deta * ddeta), m * deta, m * ddeta,
                m * (dxi * dxi + deta * deta), 0.0)
    st, ct, s = _trig(theta, pv)
    return _geometry_trig(st, ct, s, pv, False)


@njit(nogil=True)
def _geometry_trig(st, ct, s, pv, basic):
    """geometry() of the slider-crank from the values of _trig (``basic``: see is_basic)."""
    literally(basic)
    return _geometry_rod(st, ct, s, pv, basic)[0]


@njit(nogil=True)
def _geometry_rod(st, ct, s, pv, basic):
    """(geometry(), the slider's _rod_terms): the mechanism terms and the slider's position
    terms from one evaluation, for sample_sc (``basic``: see is_basic)."""
    literally(basic)
    m = pv[P_MS]
    if basic:
        small = False
    else:
        small = pv[P_SMALL] > 0.5
    lam = pv[P_LAM]
    frac = pv[P_RODFRAC]
    ms = m * (1.0 - frac)
    rod = _rod_terms(st, ct, s, pv[P_K], small, pv)
    xi, dxi, ddxi, eta, deta, ddeta = rod
    A = ms * dxi
    B = ms * ddxi
    C = ms * (dxi * ddxi + deta * ddeta)
    G1 = ms * deta
    G2 = ms * ddeta
    Jm = ms * (dxi * dxi + deta * deta)
    guide = 0.0
    if basic:
        return (A, B, C, G1, G2, Jm, guide), rod
    if frac > 0.0:
        mr = m * frac
        xi, dxi, ddxi, eta, deta, ddeta = _rod_terms(st, ct, s, pv[P_RODK], small, pv)
        A += mr * dxi
        B += mr * ddxi
        C += mr * (dxi * ddxi + deta * ddeta)
        G1 += mr * deta
        G2 += mr * ddeta
        Jm += mr * (dxi * dxi + deta * deta)
    if pv[P_MUGUIDE] > 0.0:
        # |dp/dtheta| along the guide: the slider (k = 1) before the rotation by varphi
        if small:
            guide = abs(pv[P_R] * st)
        else:
            guide = abs(pv[P_R] * (st + lam * st * ct / s))
    return (A, B, C, G1, G2, Jm, guide), rod


@njit(nogil=True)
def friction_coefficients(s, pv):
    """(mu_k, mu_s) for motion (or impending motion) in direction s = +1 / -1."""
    if s < 0:
        return pv[P_MU] + pv[P_MUBACK], pv[P_MUS] + pv[P_MUBACK]
    return pv[P_MU], pv[P_MUS]


@njit(nogil=True)
def slip_coefficient(v, muk, mus, pv):
    """Friction coefficient of a slip at board velocity v [m/s] (Stribeck): mu_k + (mu_s -
    mu_k) exp(-(v / v_s)^2), falling from the static mu_s at rest to the kinetic mu_k; v_s = 0:
    mu_k (the Coulomb law, bit for bit)."""
    vs = pv[P_VSTRIBECK]
    if vs > 0.0:
        z = v / vs
        return muk + (mus - muk) * math.exp(-z * z)
    return muk


@njit(nogil=True)
def accelerations(mode, y, u_cmd, pv):
    """Accelerations and contact forces in a given mode.

    Args:
        mode: STICK, SLIP_POS, SLIP_NEG or FLIGHT.
        y: state, shape (>= 4,): x1 [m], theta [rad], v [m/s], omega [rad/s].
        u_cmd: commanded crank torque [N m].
        pv: packed parameters (see :func:`pack`).

    Returns:
        (vdot [m/s^2], omegadot [rad/s^2], N [N], F [N] friction on the board,
         F_req [N] friction a stick would need, p_in [W], p_diss [W]).
    """
    if pv[P_MECH] > 0.5:
        return _accelerations_geom(mode, y[2], y[3], u_cmd, pv, geometry(y[1], pv), False)
    st, ct, s = _trig(y[1], pv)
    return _accelerations_geom(mode, y[2], y[3], u_cmd, pv, _geometry_trig(st, ct, s, pv, False),
                               False)


@njit(nogil=True)
def _accelerations_geom(mode, v, w, u_cmd, pv, geom, basic):
    """accelerations() at board velocity v and crank rate w from the mechanism terms ``geom`` =
    geometry(theta, pv) (scalars only: no array reference counting in the kernel's calls).

    ``basic`` (a compile-time constant; True only when is_basic(pv)): the terms of the
    optional effects, exactly zero then, are left out (the same numbers, fewer operations).
    """
    literally(basic)
    A, B, C, G1, G2, Jm, guide = geom
    mt = pv[P_MT]
    m_in = pv[P_MIN]
    gx = pv[P_GX]
    gz = pv[P_GZ]
    ieff = pv[P_I] + Jm
    u_in = pv[P_GAIN] * u_cmd
    damp = pv[P_DAMP]
    # crank generalized forces
    if basic:
        # tau_guide, gx A, c v, M_t gx are 0 and grav_theta = -gz G1: the sums below are
        # those of the general case term by term, without the zeros
        speed_drive = False
        tau_guide = 0.0
        drag = 0.0
        q_theta = u_in - damp * w - gz * G1 - C * w * w
        q_x = -B * w * w
    else:
        speed_drive = pv[P_DRIVE] > 0.5
        sat = w * (1.0 / GUIDE_EPS)
        if sat > 1.0:
            sat = 1.0
        elif sat < -1.0:
            sat = -1.0
        tau_guide = pv[P_TGUIDE] * guide * sat
        grav_theta = -gz * G1
        if pv[P_ERRATUM] > 0.5:
            grav_theta = gz * G1
        if pv[P_KCMD] > 0.0:    # the motor's damping proportional to the command (fast decay)
            damp += u_in * pv[P_KCMD]
        q_theta = u_in - damp * w - tau_guide + grav_theta - gx * A \
            - C * w * w
        # floor drag: viscous c v and quadratic c2 v |v| (zero at rest: no effect on sticking)
        drag = (pv[P_VISC] + pv[P_QUAD] * abs(v)) * v
        q_x = -B * w * w - drag - mt * gx
    if mode == STICK:
        vdot = 0.0
        wdot = 0.0 if speed_drive else q_theta / ieff
        n = mt * gz + G1 * wdot + G2 * w * w
        f_req = A * wdot - q_x
        f = f_req
    elif mode == FLIGHT:
        if speed_drive:
            wdot = 0.0
            vdot = q_x / m_in
        else:
            det = m_in * ieff - A * A
            inv_det = 1.0 / det
            vdot = (q_x * ieff - A * q_theta) * inv_det
            wdot = (m_in * q_theta - A * q_x) * inv_det
        n = mt * gz + G1 * wdot + G2 * w * w
        f = 0.0
        f_req = A * wdot - q_x
    else:
        s = 1.0 if mode == SLIP_POS else -1.0
        if basic:
            muk = pv[P_MU]      # no direction dependence, no Stribeck
        else:
            muk, mus = friction_coefficients(s, pv)
            muk = slip_coefficient(v, muk, mus, pv)
        b1 = q_x - s * muk * (mt * gz + G2 * w * w)
        if speed_drive:
            wdot = 0.0
            vdot = b1 / m_in
        else:
            a12 = A + s * muk * G1
            det = m_in * ieff - a12 * A
            inv_det = 1.0 / det
            vdot = (b1 * ieff - a12 * q_theta) * inv_det
            wdot = (m_in * q_theta - A * b1) * inv_det
        n = mt * gz + G1 * wdot + G2 * w * w
        f = -s * muk * n
        f_req = A * wdot - q_x
    if basic:
        p_in = u_in * w
        p_diss = damp * w * w - f * v
    elif speed_drive:
        p_in = 0.0
        p_diss = drag * v - f * v
    else:
        p_in = u_in * w
        p_diss = damp * w * w + tau_guide * w + drag * v - f * v
    return vdot, wdot, n, f, f_req, p_in, p_diss


@njit(nogil=True)
def rhs(mode, y, u_cmd, pv, out):
    """Write dy/dt (shape (6,)) of the hybrid model in ``mode`` into ``out``.

    Returns (N [N], F_req [N]): the values the mode's guards need, so that the guards at a step's
    end cost no further evaluation.
    """
    return rhs_sc(mode, y, u_cmd, pv, out, math.sin(y[1]), math.cos(y[1]), False)


@njit(nogil=True)
def rhs_sc(mode, y, u_cmd, pv, out, st, ct, basic):
    """rhs() with st = sin(y[1]) and ct = cos(y[1]) given (e.g. from sincos_near); ``basic``
    True (a compile-time constant) only when is_basic(pv) (the same numbers, fewer
    operations)."""
    literally(basic)
    d = rhs_scalar(mode, y[1], y[2], y[3], u_cmd, pv, st, ct, basic)
    for i in range(6):
        out[i] = d[i]
    return d[6], d[7]


@njit(nogil=True)
def rhs_scalar(mode, theta, v, w, u_cmd, pv, st, ct, basic):
    """rhs_sc() of a state with crank angle theta (st, ct its sin and cos), board velocity v and
    crank rate w (the right-hand side does not depend on x1, W_in, W_diss), as scalars:
    (dx1, dtheta, dv, domega, dW_in, dW_diss, N, F_req). No arrays in or out but pv: the
    kernel's steps call it without reference counting."""
    literally(basic)
    if basic:
        s = _trig_exact(st, pv)
        geom = _geometry_trig(st, ct, s, pv, basic)
    elif pv[P_MECH] > 0.5:
        geom = geometry(theta, pv)
    else:
        st, ct, s = _trig_sc(st, ct, pv)
        geom = _geometry_trig(st, ct, s, pv, basic)
    vdot, wdot, n, f, f_req, p_in, p_diss = _accelerations_geom(mode, v, w, u_cmd, pv, geom,
                                                                basic)
    return v, w, vdot, wdot, p_in, p_diss, n, f_req


@njit(nogil=True)
def mechanical_energy(y, pv):
    """Kinetic + potential energy [J] of the state y (zero potential at the crank axis)."""
    theta = y[1]
    v = y[2]
    w = y[3]
    m = pv[P_MS]
    gx = pv[P_GX]
    gz = pv[P_GZ]
    kin = 0.5 * (pv[P_M] + pv[P_MWHEEL]) * v * v + 0.5 * pv[P_I] * w * w
    pot = gx * pv[P_M] * y[0]
    if pv[P_MECH] > 0.5:
        xi, dxi, ddxi, eta, deta, ddeta = ellipse_point(theta, pv[P_ALPHA], pv[P_BETA],
                                                        pv[P_PHASE])
        kin += 0.5 * m * ((v + dxi * w) ** 2 + (deta * w) ** 2)
        pot += m * (gx * (y[0] + xi) + gz * eta)
        return kin + pot
    st, ct, s = _trig(theta, pv)
    return _energy_trig(y, st, ct, s, pv)


@njit(nogil=True)
def _energy_trig(y, st, ct, s, pv):
    """mechanical_energy() of the slider-crank from the values of _trig."""
    rod = _rod_terms(st, ct, s, pv[P_K], pv[P_SMALL] > 0.5, pv)
    return _energy_rod(y[0], y[2], y[3], rod, st, ct, s, pv, False)


@njit(nogil=True)
def _point_energy(mj, x1, v, w, terms, gx, gz):
    """(kinetic, potential) energy [J] of a point mass mj moving with the board (x1, v) and the
    crank (w) at the position terms ``terms`` (_rod_terms)."""
    xi, dxi, ddxi, eta, deta, ddeta = terms
    return (0.5 * mj * ((v + dxi * w) ** 2 + (deta * w) ** 2),
            mj * (gx * (x1 + xi) + gz * eta))


@njit(nogil=True)
def _energy_rod(x1, v, w, rod, st, ct, s, pv, basic):
    """mechanical_energy() of the slider-crank at x1, v, w from the slider's _rod_terms ``rod``
    (the rod point's, if any, from the values of _trig). ``basic``: see is_basic (gx = 0 and no
    rod mass: the same sums without their zero terms)."""
    literally(basic)
    m = pv[P_MS]
    gx = pv[P_GX]
    gz = pv[P_GZ]
    frac = pv[P_RODFRAC]
    kin = 0.5 * (pv[P_M] + pv[P_MWHEEL]) * v * v + 0.5 * pv[P_I] * w * w
    ms = m * (1.0 - frac)
    k_s, p_s = _point_energy(ms, x1, v, w, rod, gx, gz)
    if basic:
        return kin + k_s + p_s
    pot = gx * pv[P_M] * x1
    if ms != 0.0:
        kin += k_s
        pot += p_s
    mr = m * frac
    if mr != 0.0:
        k_r, p_r = _point_energy(mr, x1, v, w, _rod_terms(st, ct, s, pv[P_RODK],
                                                          pv[P_SMALL] > 0.5, pv), gx, gz)
        kin += k_r
        pot += p_r
    return kin + pot


@njit(nogil=True)
def sample(mode, y, u_cmd, pv):
    """Output values at a state, with one evaluation of the mechanism terms.

    Returns (N [N], F [N], x2 [m], z2 [m], E [J]): as accelerations()[2:4], mass_positions()
    and mechanical_energy(), bit for bit (forces, positions and energy share one _trig call).
    """
    if pv[P_MECH] > 0.5:
        return _sample_ellipse(mode, y, u_cmd, pv)
    return sample_sc(mode, y, u_cmd, pv, math.sin(y[1]), math.cos(y[1]), False)


@njit(nogil=True)
def _sample_ellipse(mode, y, u_cmd, pv):
    """sample() of the ellipse mechanism."""
    acc = accelerations(mode, y, u_cmd, pv)
    x2, z2 = mass_positions(y, pv)
    return acc[2], acc[3], x2, z2, mechanical_energy(y, pv)


@njit(nogil=True)
def sample_sc(mode, y, u_cmd, pv, st, ct, basic):
    """sample() with st = sin(y[1]) and ct = cos(y[1]) given (e.g. from sincos_near); ``basic``
    as for rhs_sc."""
    literally(basic)
    if not basic and pv[P_MECH] > 0.5:
        return _sample_ellipse(mode, y, u_cmd, pv)
    return sample_crank(mode, y[0], y[2], y[3], u_cmd, pv, st, ct, basic)


@njit(nogil=True)
def sample_crank(mode, x1, v, w, u_cmd, pv, st, ct, basic):
    """sample_sc() of the slider-crank at x1, v, w (scalars: no array reference counting in the
    kernel's output loop)."""
    literally(basic)
    # one _trig call and one of the slider's _rod_terms for all of them (the outputs at 1 kHz
    # cost as much as the steps)
    if basic:
        s = _trig_exact(st, pv)
    else:
        st, ct, s = _trig_sc(st, ct, pv)
    geom, rod = _geometry_rod(st, ct, s, pv, basic)
    acc = _accelerations_geom(mode, v, w, u_cmd, pv, geom, basic)
    # mass_positions(): the slider's xi, eta
    return (acc[2], acc[3], x1 + rod[0], rod[3],
            _energy_rod(x1, v, w, rod, st, ct, s, pv, basic))


@njit(nogil=True)
def mass_positions(y, pv):
    """World position of the internal mass centre (x2, z2) [m] (board reference = crank axis)."""
    theta = y[1]
    if pv[P_MECH] > 0.5:
        xi, dxi, ddxi, eta, deta, ddeta = ellipse_point(theta, pv[P_ALPHA], pv[P_BETA],
                                                        pv[P_PHASE])
        return y[0] + xi, eta
    st, ct, s = _trig(theta, pv)
    return _positions_trig(y, st, ct, s, pv)


@njit(nogil=True)
def _positions_trig(y, st, ct, s, pv):
    """mass_positions() of the slider-crank from the values of _trig."""
    xi, dxi, ddxi, eta, deta, ddeta = _rod_terms(st, ct, s, pv[P_K], pv[P_SMALL] > 0.5, pv)
    return y[0] + xi, eta
