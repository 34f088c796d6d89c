"""Hybrid stick-slip simulation of the KF board with located switching instants.

An adaptive Dormand-Prince 5(4) integrator runs the equations of one contact mode
(dynamics.accelerations) at a time. After every accepted step the mode's guard functions are
checked; a sign change is located on the step's 4th-order dense output (Illinois method),
the step is redone exactly to the switching instant, and the new mode is chosen there:

    SLIP s   -> v reaches 0: STICK if |F_req| <= mu_s N, else slip the other way
             -> N reaches 0: FLIGHT (contact_loss 'free'), error ('stop')
    STICK    -> |F_req| reaches mu_s N: SLIP in the direction of the net force (-sign F_req)
             -> N reaches 0: FLIGHT / error
    FLIGHT   -> N rises above 0: contact again (SLIP sign(v), or STICK / SLIP at v = 0)

No smoothing (tanh) and no chattering: the board is exactly at rest while it sticks. Loss of
contact is always recorded as an event; what happens then is the ``contact_loss`` policy.

The compiled kernel ``_integrate`` is the only implementation of the time stepping; the public
entry points are :func:`simulate` (a whole run with outputs on a time grid) and
:class:`BoardStepper` (advance step by step, for emulators and the ROS node).
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np

from kf_board_ros.model._jit import njit
from kf_board_ros.model.dynamics import (
    accelerations, applied_torque, CONTACT_LITERAL, CONTACT_STOP, FLIGHT, friction_coefficients,
    mass_positions, MODE_NAMES, P_CONTACT, P_DRIVE, P_SPEED, P_TORQUE, pack, rhs, rhs_sc,
    sample_sc, sincos_near, SLIP_NEG, SLIP_POS, STICK)
from kf_board_ros.model.errors import ContactLostError, SimulationError
from kf_board_ros.model.params import BoardParams

NY = 6
# status codes of the kernel
ST_DONE = 0
ST_EVENTS_FULL = 1
ST_CONTACT_STOP = 2
ST_ZENO = 3
ST_STEP_UNDERFLOW = 4
# event kinds
EV_VELOCITY_ZERO = 0
EV_BREAKAWAY = 1
EV_CONTACT_LOST = 2
EV_TOUCHDOWN = 3
EVENT_NAMES = ('velocity_zero', 'breakaway', 'contact_lost', 'touchdown')
# Default relative tolerance of simulate(): x1 after 10 s of the Sec. 3.1 case within 0.07 um of
# a rtol 1e-12 run (benchmarks/bench_sim.py prints it; 0.41 um at u = 0.4, 0.16 um with
# mu_s = 0.4), >= 200x below the mocap's 0.2 mm resolution and under the 1 um the twin is held
# to (issue 14). The fits (ident, doctor) pass their own rtol; BoardStepper (sim_node,
# emulators, the lab's truth board) keeps 1e-8.
DEFAULT_RTOL = 1e-6
# state scales for the absolute tolerance: atol_i = rtol * scale_i
_SCALE = np.array([1e-2, 1.0, 1e-1, 10.0, 1e-2, 1e-2])


# --------------------------------------------------------------------------- kernel pieces
@njit(nogil=True)
def _input(t, tu, uu, interp, pv):
    """Commanded torque at t: constant (no table), zero-order hold (interp 0) or linear (1)."""
    n = tu.shape[0]
    if n == 0:
        return pv[P_TORQUE]
    if t <= tu[0]:
        return uu[0]
    if t >= tu[n - 1]:
        return uu[n - 1]
    i = np.searchsorted(tu, t, side='right') - 1
    if interp == 0:
        return uu[i]
    w = (t - tu[i]) / (tu[i + 1] - tu[i])
    return uu[i] + w * (uu[i + 1] - uu[i])


@njit(nogil=True)
def _guards_nf(mode, y, n, f_req, pv):
    """Guard values of ``mode`` (positive inside the mode) from the state, N and F_req."""
    ga = np.inf
    if mode == SLIP_POS:
        ga = y[2]
    elif mode == SLIP_NEG:
        ga = -y[2]
    elif mode == STICK:
        s = -1.0 if f_req > 0.0 else 1.0
        muk, mus = friction_coefficients(s, pv)
        ga = mus * n - abs(f_req)
    # contact guard: active in every policy, so that a loss of contact is always recorded
    gb = -n if mode == FLIGHT else n
    return ga, gb


@njit(nogil=True)
def _guards(mode, y, u, pv):
    """Guard values of ``mode`` (positive inside the mode): (g_a, g_b) and their event kinds."""
    vdot, wdot, n, f, f_req, p_in, p_diss = accelerations(mode, y, u, pv)
    return _guards_nf(mode, y, n, f_req, pv)


@njit(nogil=True)
def _contact_mode(y, u, pv):
    """Contact mode for a state in contact: slip with v, or at v == 0 stick / breakaway."""
    if y[2] > 0.0:
        return SLIP_POS
    if y[2] < 0.0:
        return SLIP_NEG
    vdot, wdot, n, f, f_req, p_in, p_diss = accelerations(STICK, y, u, pv)
    s = -1.0 if f_req > 0.0 else 1.0
    muk, mus = friction_coefficients(s, pv)
    if abs(f_req) <= mus * n:
        return STICK
    # breakaway in the direction of the net force, if that slip is consistent (it moves the
    # board that way); otherwise (mu_k ~ mu_s at the boundary, or a Painleve-type case) hold
    slip = SLIP_NEG if f_req > 0.0 else SLIP_POS
    vdot_s = accelerations(slip, y, u, pv)[0]
    if s * vdot_s > 0.0:
        return slip
    return STICK


@njit(nogil=True)
def _choose_mode(y, u, pv):
    """Mode for a state at a switching instant or at the start (contact checked)."""
    mode = _contact_mode(y, u, pv)
    if pv[P_CONTACT] == CONTACT_LITERAL:
        return mode
    vdot, wdot, n, f, f_req, p_in, p_diss = accelerations(mode, y, u, pv)
    if n <= 0.0:
        return FLIGHT
    return mode


@njit(nogil=True)
def _dp_step(mode, t, y, k1, h, u, pv, ynew, k7, err_vec, work, s0, c0):
    """One Dormand-Prince 5(4) step of size h from (t, y) with k1 = f(t, y); fills ynew, k7.

    ``work`` is scratch space of shape (6, NY); s0, c0 = sin, cos of y[1]: the stages take
    theirs from them (dynamics.sincos_near). Returns (N, F_req) at ynew (from the FSAL stage
    k7), for the guards at the step's end, and sin, cos of ynew[1] (library calls: no drift
    from step to step).
    """
    th0 = y[1]
    k2 = work[0]
    k3 = work[1]
    k4 = work[2]
    k5 = work[3]
    k6 = work[4]
    yt = work[5]
    for i in range(NY):
        yt[i] = y[i] + h * (1.0 / 5.0) * k1[i]
    st, ct = sincos_near(yt[1], th0, s0, c0)
    rhs_sc(mode, yt, u, pv, k2, st, ct)
    for i in range(NY):
        yt[i] = y[i] + h * (3.0 / 40.0 * k1[i] + 9.0 / 40.0 * k2[i])
    st, ct = sincos_near(yt[1], th0, s0, c0)
    rhs_sc(mode, yt, u, pv, k3, st, ct)
    for i in range(NY):
        yt[i] = y[i] + h * (44.0 / 45.0 * k1[i] - 56.0 / 15.0 * k2[i] + 32.0 / 9.0 * k3[i])
    st, ct = sincos_near(yt[1], th0, s0, c0)
    rhs_sc(mode, yt, u, pv, k4, st, ct)
    for i in range(NY):
        yt[i] = y[i] + h * (19372.0 / 6561.0 * k1[i] - 25360.0 / 2187.0 * k2[i]
                            + 64448.0 / 6561.0 * k3[i] - 212.0 / 729.0 * k4[i])
    st, ct = sincos_near(yt[1], th0, s0, c0)
    rhs_sc(mode, yt, u, pv, k5, st, ct)
    for i in range(NY):
        yt[i] = y[i] + h * (9017.0 / 3168.0 * k1[i] - 355.0 / 33.0 * k2[i]
                            + 46732.0 / 5247.0 * k3[i] + 49.0 / 176.0 * k4[i]
                            - 5103.0 / 18656.0 * k5[i])
    st, ct = sincos_near(yt[1], th0, s0, c0)
    rhs_sc(mode, yt, u, pv, k6, st, ct)
    for i in range(NY):
        ynew[i] = y[i] + h * (35.0 / 384.0 * k1[i] + 500.0 / 1113.0 * k3[i]
                              + 125.0 / 192.0 * k4[i] - 2187.0 / 6784.0 * k5[i]
                              + 11.0 / 84.0 * k6[i])
    s7 = math.sin(ynew[1])
    c7 = math.cos(ynew[1])
    n7, fr7 = rhs_sc(mode, ynew, u, pv, k7, s7, c7)
    for i in range(NY):
        err_vec[i] = h * (71.0 / 57600.0 * k1[i] - 71.0 / 16695.0 * k3[i]
                          + 71.0 / 1920.0 * k4[i] - 17253.0 / 339200.0 * k5[i]
                          + 22.0 / 525.0 * k6[i] - 1.0 / 40.0 * k7[i])
    return n7, fr7, s7, c7


@njit(nogil=True)
def _dense(t0, y0, k1, t1, y1, k7, work, t, out):
    """Dormand-Prince 4th-order continuous extension (Hairer's contd5) inside a step.

    ``work`` holds the step's stages k2..k6 in rows 0..4 (as left by _dp_step).
    """
    h = t1 - t0
    th = (t - t0) / h
    th1 = 1.0 - th
    for i in range(NY):
        r2 = y1[i] - y0[i]
        r3 = h * k1[i] - r2
        r4 = r2 - h * k7[i] - r3
        r5 = h * (-12715105075.0 / 11282082432.0 * k1[i]
                  + 87487479700.0 / 32700410799.0 * work[1, i]
                  - 10690763975.0 / 1880347072.0 * work[2, i]
                  + 701980252875.0 / 199316789632.0 * work[3, i]
                  - 1453857185.0 / 822651844.0 * work[4, i]
                  + 69997945.0 / 29380423.0 * k7[i])
        out[i] = y0[i] + th * (r2 + th1 * (r3 + th * (r4 + th1 * r5)))


@njit(nogil=True)
def _dense_coeffs(t0, y0, k1, t1, y1, k7, work, rc):
    """The coefficients of _dense() (rows r2..r5 of ``rc``, shape (4, NY)), once per step for
    the output samples inside it."""
    h = t1 - t0
    for i in range(NY):
        r2 = y1[i] - y0[i]
        r3 = h * k1[i] - r2
        rc[0, i] = r2
        rc[1, i] = r3
        rc[2, i] = r2 - h * k7[i] - r3
        rc[3, i] = h * (-12715105075.0 / 11282082432.0 * k1[i]
                        + 87487479700.0 / 32700410799.0 * work[1, i]
                        - 10690763975.0 / 1880347072.0 * work[2, i]
                        + 701980252875.0 / 199316789632.0 * work[3, i]
                        - 1453857185.0 / 822651844.0 * work[4, i]
                        + 69997945.0 / 29380423.0 * k7[i])


@njit(nogil=True)
def _dense_rc(t0, h, y0, rc, t, out):
    """_dense() at time t from the coefficients of _dense_coeffs (Horner)."""
    th = (t - t0) / h
    th1 = 1.0 - th
    for i in range(NY):
        out[i] = y0[i] + th * (rc[0, i] + th1 * (rc[1, i] + th * (rc[2, i] + th1 * rc[3, i])))


@njit(nogil=True)
def _guard_at(which, mode, t0, y0, f0, t1, y1, f1, t, u, pv, ytmp, work):
    """Guard ``which`` (0: g_a, 1: g_b) on the step's dense output at time t."""
    _dense(t0, y0, f0, t1, y1, f1, work, t, ytmp)
    ga, gb = _guards(mode, ytmp, u, pv)
    return ga if which == 0 else gb


@njit(nogil=True)
def _probe_positive(which, mode, t0, y0, f0, t1, y1, f1, u, pv, ytmp, work):
    """An interior point of a step where guard ``which`` is > 0: (t, g), or (-1, 0) if none.

    Used when a mode was entered on its guard's boundary (g = 0, not armed): a guard that
    rises and falls back within the first step has a real root inside it.
    """
    for k in range(1, 16):
        tk = t0 + (t1 - t0) * k / 16.0
        gk = _guard_at(which, mode, t0, y0, f0, t1, y1, f1, tk, u, pv, ytmp, work)
        if gk > 0.0:
            return tk, gk
    # a short rise right after the start (positive initial slope): look ever closer to t0
    for k in range(5, 45):
        tk = t0 + (t1 - t0) * 0.5 ** k
        if tk <= t0:
            break
        gk = _guard_at(which, mode, t0, y0, f0, t1, y1, f1, tk, u, pv, ytmp, work)
        if gk > 0.0:
            return tk, gk
    return -1.0, 0.0


@njit(nogil=True)
def _locate_from(which, mode, t0, y0, f0, t1, y1, f1, a, fa, b, fb, u, pv, ytmp, work):
    """Illinois root of guard ``which`` on the step's interpolant, in the bracket [a, b] with
    g(a) = fa > 0 >= g(b) = fb (a is the step start, or a later point from _probe_positive)."""
    side = 0
    tm = b
    for _ in range(100):
        tm = (a * fb - b * fa) / (fb - fa)
        if not (tm > a and tm < b):
            tm = 0.5 * (a + b)
        fm = _guard_at(which, mode, t0, y0, f0, t1, y1, f1, tm, u, pv, ytmp, work)
        if fm > 0.0:
            a = tm
            fa = fm
            if side == -1:
                fb *= 0.5
            side = -1
        else:
            b = tm
            fb = fm
            if side == 1:
                fa *= 0.5
            side = 1
        if b - a <= 1e-14 * (1.0 + abs(b)):
            break
    return b


_STOP = -2      # _mode_after_jump: the contact is lost under CONTACT_STOP


@njit(nogil=True)
def _mode_after_jump(mode, y, u, pv):
    """The mode after a jump of the input to ``u`` at state y, valid in ``mode`` before it:
    ``mode`` while its guards stay positive; a stick whose friction limit is exceeded slips
    the way the needed friction pushes; a flight re-checks contact; a lost contact is FLIGHT
    (or _STOP under CONTACT_STOP; CONTACT_LITERAL integrates through)."""
    ga, gb = _guards(mode, y, u, pv)
    if ga > 0.0 and gb > 0.0:
        return mode
    if mode == STICK and ga <= 0.0:
        vdot, wdot, nn, ff, freq, pin, pdis = accelerations(STICK, y, u, pv)
        return SLIP_NEG if freq > 0.0 else SLIP_POS
    if mode == FLIGHT:
        return _contact_mode(y, u, pv)
    if gb <= 0.0 and pv[P_CONTACT] == CONTACT_STOP:
        return _STOP
    if gb <= 0.0 and pv[P_CONTACT] != CONTACT_LITERAL:
        return FLIGHT
    return mode


@njit(nogil=True)
def _jump_kind(old, new):
    """Event kind of a mode change at an input jump."""
    if old == STICK:
        return EV_BREAKAWAY
    return EV_CONTACT_LOST if new == FLIGHT else EV_TOUCHDOWN


@njit(nogil=True)
def _record(n_ev, t, kind, old, new, y, ev_t, ev_kind, ev_from, ev_to, ev_y):
    """Append one switching event if there is room; return the new event count."""
    if n_ev >= ev_t.shape[0]:
        return n_ev
    ev_t[n_ev] = t
    ev_kind[n_ev] = kind
    ev_from[n_ev] = old
    ev_to[n_ev] = new
    for i in range(NY):
        ev_y[n_ev, i] = y[i]
    return n_ev + 1


@njit(nogil=True)
def _integrate(y0, mode0, t0, t_end, pv, tu, uu, interp, t_out, rtol, h_init, out_y,
               out_mode, out_n, out_f, out_x2, out_z2, out_e, ev_t, ev_kind, ev_from, ev_to,
               ev_y, max_steps, input_jumped):
    """Integrate the hybrid model from t0 to t_end.

    mode0: the mode at t0 (-1: chosen from the state); ``input_jumped``: the input changed at
    t0 (a stepper's new torque), so mode0 is re-checked as at a table breakpoint.

    Outputs on the grid t_out (increasing, within (t0, t_end]) go to out_y (n, 6), out_mode,
    out_n (normal force), out_f (friction), out_x2, out_z2 (mass position), out_e (mechanical
    energy); events go to ev_* (capacity len(ev_t)).
    Returns (status, t, y, mode, n_out, n_events, h, n_steps, n_rejected).
    """
    atol = np.empty(NY)
    for i in range(NY):
        atol[i] = rtol * _SCALE[i]
    speed_drive = pv[P_DRIVE] > 0.5
    y = y0.copy()
    if speed_drive:
        y[3] = pv[P_SPEED]
    t = t0
    u = _input(t, tu, uu, interp, pv)
    mode = mode0
    if mode < 0:
        mode = _choose_mode(y, u, pv)
    if mode == STICK:
        y[2] = 0.0
    k1 = np.empty(NY)
    k7 = np.empty(NY)
    ynew = np.empty(NY)
    err = np.empty(NY)
    ytmp = np.empty(NY)
    work = np.empty((6, NY))
    rc = np.empty((4, NY))
    n_out = 0
    n_ev = 0
    if mode0 >= 0 and input_jumped:
        # resumed in a given mode (a stepper's next advance) with a new input: the jump of the
        # input may leave that mode invalid, as at a table breakpoint (a board stuck at rest
        # must break away when a torque step makes the needed friction exceed mu N at once)
        new = _mode_after_jump(mode, y, u, pv)
        if new == _STOP:
            return ST_CONTACT_STOP, t, y, mode, 0, 0, h_init, 0, 0
        if new != mode:
            n_ev = _record(n_ev, t, _jump_kind(mode, new), mode, new, y, ev_t, ev_kind,
                           ev_from, ev_to, ev_y)
            mode = new
    rhs(mode, y, u, pv, k1)
    ga, gb = _guards(mode, y, u, pv)
    arm_a = ga > 0.0
    arm_b = gb > 0.0
    h = h_init
    if h <= 0.0:
        h = 1e-4
    # sin, cos of y[1], kept with y (the only places y[1] changes are accepted steps)
    sy = math.sin(y[1])
    cy = math.cos(y[1])
    n_steps = 0
    n_rej = 0
    log_e_old = math.log(1e-4)
    zeno = 0
    cap = ev_t.shape[0]
    i_out = 0
    nt = t_out.shape[0]
    nu = tu.shape[0]
    while t < t_end:
        if n_steps >= max_steps:
            return ST_STEP_UNDERFLOW, t, y, mode, n_out, n_ev, h, n_steps, n_rej
        # the step must not cross the end nor an input breakpoint
        t_stop = t_end
        if nu > 0:
            j = np.searchsorted(tu, t, side='right')
            if j < nu and tu[j] < t_stop:
                t_stop = tu[j]
        hit_stop = False
        h_use = h
        if t + h_use >= t_stop:
            h_use = t_stop - t
            hit_stop = True
        if h_use < 1e-15 * (1.0 + abs(t)):
            # at a breakpoint already: move on without a step
            t = t_stop
            u = _input(t, tu, uu, interp, pv)
            rhs(mode, y, u, pv, k1)
            continue
        n7, fr7, s7, c7 = _dp_step(mode, t, y, k1, h_use, u, pv, ynew, k7, err, work, sy, cy)
        n_steps += 1
        e = 0.0
        for i in range(NY):
            sc = atol[i] + rtol * max(abs(y[i]), abs(ynew[i]))
            e += (err[i] / sc) ** 2
        e = math.sqrt(e / NY)
        if e > 1.0 or not math.isfinite(e):
            n_rej += 1
            fac = 0.9 * e ** -0.2 if math.isfinite(e) else 0.1
            h = h_use * max(0.1, fac)
            if h < 1e-14:
                return ST_STEP_UNDERFLOW, t, y, mode, n_out, n_ev, h, n_steps, n_rej
            continue
        t_new = t + h_use
        # guards at the step end
        ga_new, gb_new = _guards_nf(mode, ynew, n7, fr7, pv)
        cross_a = arm_a and ga_new <= 0.0
        cross_b = arm_b and gb_new <= 0.0
        # A mode entered on its guard's boundary (g = 0, not yet armed) whose guard goes
        # negative has left its valid set: either within the step (a root after an interior
        # positive stretch) or at once (the switch happens at the step's start). Without this a
        # slip started at v = 0 that decelerates the wrong way would never be caught.
        ta = t_new
        tb = t_new
        if not arm_a and ga_new < 0.0 and ga_new < ga:
            tp, gp = _probe_positive(0, mode, t, y, k1, t_new, ynew, k7, u, pv, ytmp, work)
            ta = t if tp < 0.0 else _locate_from(0, mode, t, y, k1, t_new, ynew, k7, tp, gp,
                                                 t_new, ga_new, u, pv, ytmp, work)
            cross_a = True
        elif cross_a:
            ta = _locate_from(0, mode, t, y, k1, t_new, ynew, k7, t, ga, t_new, ga_new, u, pv,
                              ytmp, work)
        # (under 'literal' the contact guard only reports: N < 0 is integrated through)
        if not arm_b and gb_new < 0.0 and gb_new < gb and pv[P_CONTACT] != CONTACT_LITERAL:
            tp, gp = _probe_positive(1, mode, t, y, k1, t_new, ynew, k7, u, pv, ytmp, work)
            tb = t if tp < 0.0 else _locate_from(1, mode, t, y, k1, t_new, ynew, k7, tp, gp,
                                                 t_new, gb_new, u, pv, ytmp, work)
            cross_b = True
        elif cross_b:
            tb = _locate_from(1, mode, t, y, k1, t_new, ynew, k7, t, gb, t_new, gb_new, u, pv,
                              ytmp, work)
        kind = -1
        if cross_a or cross_b:
            which_a = cross_a and (not cross_b or ta <= tb)
            t_ev = ta if which_a else tb
            if mode == FLIGHT:
                kind = EV_TOUCHDOWN
            elif which_a:
                kind = EV_BREAKAWAY if mode == STICK else EV_VELOCITY_ZERO
            else:
                kind = EV_CONTACT_LOST
            # redo the step exactly to the event
            hs = t_ev - t
            if hs > 0.0:
                n7, fr7, s7, c7 = _dp_step(mode, t, y, k1, hs, u, pv, ynew, k7, err, work, sy,
                                           cy)
            else:
                s7 = sy
                c7 = cy
                for i in range(NY):
                    ynew[i] = y[i]
                    k7[i] = k1[i]
            t_new = t_ev
            hit_stop = False
        # outputs within (t, t_new]
        have_rc = False
        while i_out < nt and t_out[i_out] <= t_new:
            if t_out[i_out] >= t_new:
                for i in range(NY):
                    ytmp[i] = ynew[i]
            elif t_out[i_out] > t:
                if not have_rc:
                    _dense_coeffs(t, y, k1, t_new, ynew, k7, work, rc)
                    have_rc = True
                _dense_rc(t, t_new - t, y, rc, t_out[i_out], ytmp)
            else:
                for i in range(NY):
                    ytmp[i] = y[i]
            if mode == STICK:
                ytmp[2] = 0.0
            st, ct = sincos_near(ytmp[1], y[1], sy, cy)
            nn, ff, x2, z2, en = sample_sc(mode, ytmp, u, pv, st, ct)
            for i in range(NY):
                out_y[i_out, i] = ytmp[i]
            out_mode[i_out] = mode
            out_n[i_out] = nn
            out_f[i_out] = ff
            out_x2[i_out] = x2
            out_z2[i_out] = z2
            out_e[i_out] = en
            i_out += 1
            n_out += 1
        if t_new - t > 1e-12:
            zeno = 0
        t = t_new
        for i in range(NY):
            y[i] = ynew[i]
            k1[i] = k7[i]
        sy = s7
        cy = c7
        if kind >= 0:
            # switching (at an input breakpoint the new input applies from here on)
            old = mode
            u = _input(t, tu, uu, interp, pv)
            if kind == EV_VELOCITY_ZERO:
                y[2] = 0.0
                mode = _choose_mode(y, u, pv)
            elif kind == EV_BREAKAWAY:
                y[2] = 0.0
                vdot, wdot, nn, ff, freq, pin, pdis = accelerations(STICK, y, u, pv)
                mode = SLIP_NEG if freq > 0.0 else SLIP_POS
            elif kind == EV_CONTACT_LOST:
                if pv[P_CONTACT] == CONTACT_STOP:
                    n_ev = _record(n_ev, t, kind, old, old, y, ev_t, ev_kind, ev_from, ev_to,
                                   ev_y)
                    return ST_CONTACT_STOP, t, y, mode, n_out, n_ev, h, n_steps, n_rej
                if pv[P_CONTACT] != CONTACT_LITERAL:
                    mode = FLIGHT
            else:
                mode = _contact_mode(y, u, pv)
            if mode == STICK:
                y[2] = 0.0
            n_ev = _record(n_ev, t, kind, old, mode, y, ev_t, ev_kind, ev_from, ev_to, ev_y)
            zeno += 1
            if zeno > 50:
                return ST_ZENO, t, y, mode, n_out, n_ev, h, n_steps, n_rej
            rhs(mode, y, u, pv, k1)
            ga, gb = _guards(mode, y, u, pv)
            arm_a = ga > 0.0
            arm_b = gb > 0.0
            if n_ev >= cap:
                return ST_EVENTS_FULL, t, y, mode, n_out, n_ev, h, n_steps, n_rej
        else:
            ga = ga_new
            gb = gb_new
            if ga > 0.0:
                arm_a = True
            if gb > 0.0:
                arm_b = True
            if hit_stop and nu > 0:
                u_next = _input(t, tu, uu, interp, pv)
                if u_next != u:
                    u = u_next
                    rhs(mode, y, u, pv, k1)
                    # a jump of the input may leave the mode invalid: re-choose
                    new = _mode_after_jump(mode, y, u, pv)
                    if new == _STOP:
                        return ST_CONTACT_STOP, t, y, mode, n_out, n_ev, h, n_steps, n_rej
                    if new != mode:
                        n_ev = _record(n_ev, t, _jump_kind(mode, new), mode, new, y, ev_t,
                                       ev_kind, ev_from, ev_to, ev_y)
                        mode = new
                        rhs(mode, y, u, pv, k1)
                    ga, gb = _guards(mode, y, u, pv)
                    arm_a = ga > 0.0
                    arm_b = gb > 0.0
            # next step size: PI control (Gustafsson; beta 0.04 as in Hairer's dopri5), which
            # rejects 411 instead of 681 of ~3700 steps in 10 s of Sec. 3.1
            # (0.9 e^-0.17 e_old^0.04 by one log and one exp instead of two pow calls)
            log_e = math.log(max(e, 1e-10))
            fac = 0.9 * math.exp(-0.17 * log_e + 0.04 * log_e_old)
            log_e_old = max(log_e, -9.210340371976184)     # log(1e-4)
            h_next = h_use * min(5.0, max(0.2, fac))
            h = max(h, h_next) if hit_stop else h_next
        if speed_drive:
            y[3] = pv[P_SPEED]
    return ST_DONE, t, y, mode, n_out, n_ev, h, n_steps, n_rej


# --------------------------------------------------------------------------- results
@dataclasses.dataclass(frozen=True)
class Events:
    """Switching events of a run: time [s], kind (EVENT_NAMES), modes before/after, state."""

    t: np.ndarray
    kind: np.ndarray
    mode_from: np.ndarray
    mode_to: np.ndarray
    y: np.ndarray

    def count(self, name: str) -> int:
        """Number of events of one kind ('velocity_zero', 'breakaway', ...)."""
        return int(np.sum(self.kind == EVENT_NAMES.index(name)))


@dataclasses.dataclass(frozen=True)
class Trajectory:
    """A simulated run sampled on a time grid (all SI; arrays of shape (n,)).

    t, x1 (board), v (board velocity), theta, omega (crank), x2, z2 (slider centre in world),
    normal (normal force N), friction (friction on the board), mode (dynamics.MODE_NAMES),
    torque (commanded), work_in, work_diss (cumulative work), energy (mechanical energy),
    plus the switching events and integrator statistics.
    """

    t: np.ndarray
    x1: np.ndarray
    v: np.ndarray
    theta: np.ndarray
    omega: np.ndarray
    x2: np.ndarray
    z2: np.ndarray
    normal: np.ndarray
    friction: np.ndarray
    mode: np.ndarray
    torque: np.ndarray
    work_in: np.ndarray
    work_diss: np.ndarray
    energy: np.ndarray
    events: Events
    params: BoardParams
    n_steps: int
    n_rejected: int

    @property
    def contact_lost(self) -> bool:
        """True when the normal force reached zero at least once."""
        return self.events.count('contact_lost') > 0

    @property
    def flight_fraction(self) -> float:
        """Fraction of samples without contact (N <= 0; in FLIGHT, N is the would-be force)."""
        return float(np.mean((self.mode == FLIGHT) | (self.normal <= 0.0)))


TorqueInput = float | Callable[[float], float] | tuple[np.ndarray, np.ndarray] | None


def _torque_table(torque: TorqueInput, t0: float, t_end: float, interp: str
                  ) -> tuple[np.ndarray, np.ndarray, int]:
    """Convert a torque input to the kernel's table (empty: use params.torque)."""
    empty = np.zeros(0)
    if torque is None:
        return empty, empty, 0
    if isinstance(torque, (int, float)):
        return np.array([t0]), np.array([float(torque)]), 0
    if callable(torque):
        tu = np.linspace(t0, t_end, max(2, int(math.ceil((t_end - t0) * 1000.0)) + 1))
        uu = np.array([float(torque(float(ti))) for ti in tu])
        if not np.all(np.isfinite(uu)):
            raise SimulationError('torque(t) returned a non-finite value')
        return tu, uu, 1
    tu, uu = (np.asarray(a, dtype=float) for a in torque)
    if tu.ndim != 1 or tu.shape != uu.shape or tu.size == 0:
        raise SimulationError('torque table: times and values must be 1-D of equal length')
    if not (np.all(np.isfinite(tu)) and np.all(np.isfinite(uu))):
        raise SimulationError('torque table: non-finite entries')
    if np.any(np.diff(tu) <= 0):
        raise SimulationError('torque table: times must increase strictly')
    return tu, uu, (0 if interp == 'zoh' else 1)


def _initial_state(params: BoardParams) -> np.ndarray:
    y0 = np.zeros(NY)
    y0[0] = params.x1_0
    y0[1] = params.theta_0
    y0[2] = params.v_0
    y0[3] = params.crank_speed if params.crank_drive == 'speed' else params.omega_0
    return y0


def simulate(params: BoardParams, t_end: float, *, dt_out: float = 1e-3,
             torque: TorqueInput = None, interp: str = 'zoh', rtol: float = DEFAULT_RTOL,
             y0: np.ndarray | None = None, t_out: np.ndarray | None = None,
             max_steps: int = 50_000_000) -> Trajectory:
    """Simulate the board from t = 0 to t_end [s].

    Args:
        params: the model.
        t_end: duration [s].
        dt_out: output sample period [s] (ignored when t_out is given).
        torque: commanded crank torque: None (params.torque), a constant [N m], a callable
            u(t) (sampled at 1 kHz, linear), or a table (times [s], values [N m]).
        interp: 'zoh' (steps, e.g. a staircase) or 'linear' for a table.
        rtol: relative tolerance of the integrator (absolute: rtol times state scales);
            default DEFAULT_RTOL (1e-6).
        y0: initial state (x1, theta, v, omega, 0, 0); default from params.
        t_out: explicit output times in [0, t_end], increasing.
    """
    if not (math.isfinite(t_end) and t_end > 0):
        raise SimulationError(f't_end must be positive and finite, got {t_end!r}')
    if not (0 < rtol < 1e-2):
        raise SimulationError(f'rtol must be in (0, 1e-2), got {rtol!r}')
    pv = pack(params)
    tu, uu, kind = _torque_table(torque, 0.0, t_end, interp)
    if t_out is None:
        n = int(math.floor(t_end / dt_out + 1e-9)) + 1
        t_out = np.arange(n) * dt_out
    t_out = np.ascontiguousarray(t_out, dtype=float)
    if t_out.size and (t_out[0] < 0 or t_out[-1] > t_end + 1e-12 or np.any(np.diff(t_out) < 0)):
        raise SimulationError('t_out must be increasing within [0, t_end]')
    y = _initial_state(params) if y0 is None else np.asarray(y0, dtype=float).copy()
    n_out = t_out.size
    out_y = np.zeros((n_out, NY))
    out_mode = np.zeros(n_out, dtype=np.int64)
    out_n = np.zeros(n_out)
    out_f = np.zeros(n_out)
    out_x2 = np.zeros(n_out)
    out_z2 = np.zeros(n_out)
    out_e = np.zeros(n_out)
    cap = 256 + int(200 * t_end)
    evs: list[tuple[np.ndarray, ...]] = []
    t = 0.0
    mode = -1
    h = 1e-4
    done = 0
    steps = 0
    rejected = 0
    # the first output (t = 0) is the initial state
    while True:
        ev_t = np.zeros(cap)
        ev_kind = np.zeros(cap, dtype=np.int64)
        ev_from = np.zeros(cap, dtype=np.int64)
        ev_to = np.zeros(cap, dtype=np.int64)
        ev_y = np.zeros((cap, NY))
        (status, t, y, mode, n_o, n_e, h, n_s, n_r) = _integrate(
            y, mode, t, float(t_end), pv, tu, uu, kind, t_out[done:], rtol, h,
            out_y[done:], out_mode[done:], out_n[done:], out_f[done:], out_x2[done:],
            out_z2[done:], out_e[done:], ev_t, ev_kind, ev_from, ev_to, ev_y, max_steps, False)
        done += n_o
        steps += n_s
        rejected += n_r
        evs.append((ev_t[:n_e], ev_kind[:n_e], ev_from[:n_e], ev_to[:n_e], ev_y[:n_e]))
        if status == ST_EVENTS_FULL:
            continue
        if status == ST_CONTACT_STOP:
            n_val = accelerations(mode, y, float(_input(t, tu, uu, kind, pv)), pv)[2]
            raise ContactLostError(t, n_val)
        if status == ST_ZENO:
            raise SimulationError(f'more than 50 mode switches without time advancing at '
                                  f't = {t:.9f} s (Zeno behaviour); state {y[:4]}')
        if status == ST_STEP_UNDERFLOW:
            raise SimulationError(f'step size underflow or step limit at t = {t:.9f} s')
        break
    events = Events(*(np.concatenate([e[i] for e in evs]) for i in range(5)))
    ys = out_y[:done]
    return Trajectory(t=t_out[:done], x1=ys[:, 0].copy(), v=ys[:, 2].copy(),
                      theta=ys[:, 1].copy(), omega=ys[:, 3].copy(), x2=out_x2[:done],
                      z2=out_z2[:done], normal=out_n[:done], friction=out_f[:done],
                      mode=out_mode[:done], torque=_torques(t_out[:done], tu, uu, kind, pv),
                      work_in=ys[:, 4].copy(), work_diss=ys[:, 5].copy(), energy=out_e[:done],
                      events=events, params=params, n_steps=steps, n_rejected=rejected)


@njit(nogil=True)
def _torques(t, tu, uu, kind, pv):
    """Commanded torque on the output grid."""
    if tu.shape[0] == 0:
        return np.full(t.shape[0], pv[P_TORQUE])
    torque = np.empty(t.shape[0])
    for i in range(t.shape[0]):
        torque[i] = _input(t[i], tu, uu, kind, pv)
    return torque


class BoardStepper:
    """The board advanced piecewise at a held torque (for emulators and the ROS twin).

    Keeps the continuous state, the contact mode and the step size between calls, so that
    advancing in many small pieces gives the same trajectory as one long run (to the
    integrator tolerance). Counts contact losses; with contact_loss 'stop' raises
    ContactLostError.
    """

    def __init__(self, params: BoardParams, *, rtol: float = 1e-8,
                 y0: np.ndarray | None = None) -> None:
        self._params = params
        self._pv = pack(params)
        self._rtol = rtol
        self._y = _initial_state(params) if y0 is None else np.asarray(y0, float).copy()
        self._t = 0.0
        self._mode = -1
        self._h = 1e-4
        self._empty = np.zeros(0)
        self._out_y = np.zeros((0, NY))
        self._out_i = np.zeros(0, dtype=np.int64)
        self._cap = 64
        self._ev_t = np.zeros(self._cap)
        self._ev_kind = np.zeros(self._cap, dtype=np.int64)
        self._ev_from = np.zeros(self._cap, dtype=np.int64)
        self._ev_to = np.zeros(self._cap, dtype=np.int64)
        self._ev_y = np.zeros((self._cap, NY))
        self._tu = np.zeros(1)
        self._uu = np.zeros(1)
        self.event_counts = dict.fromkeys(EVENT_NAMES, 0)
        # switching events (time [s], kind) located during the last advance() call
        self.last_events: list[tuple[float, str]] = []
        self._torque = float(params.torque)
        self._refresh_outputs()

    @property
    def params(self) -> BoardParams:
        """The model parameters."""
        return self._params

    def advance(self, dt: float, torque: float | None = None) -> None:
        """Integrate dt [s] holding the commanded crank torque [N m] (None: params.torque)."""
        if not (math.isfinite(dt) and dt >= 0):
            raise SimulationError(f'dt must be finite and >= 0, got {dt!r}')
        if torque is not None:
            if not math.isfinite(torque):
                raise SimulationError(f'torque must be finite, got {torque!r}')
            self._torque = float(torque)
        if dt == 0:
            return
        self.last_events = []
        jumped = self._torque != self._uu[0]
        self._tu[0] = self._t
        self._uu[0] = self._torque
        t_end = self._t + dt
        while True:
            (status, t, y, mode, n_o, n_e, h, n_s, n_r) = _integrate(
                self._y, self._mode, self._t, t_end, self._pv, self._tu, self._uu, 0,
                self._empty, self._rtol, self._h, self._out_y, self._out_i, self._empty,
                self._empty, self._empty, self._empty, self._empty, self._ev_t, self._ev_kind,
                self._ev_from, self._ev_to, self._ev_y, 10_000_000, jumped)
            jumped = False        # a resume after a full event buffer: the same input
            self._t, self._y, self._mode, self._h = float(t), y, int(mode), float(h)
            for k, te in zip(self._ev_kind[:n_e], self._ev_t[:n_e]):
                self.event_counts[EVENT_NAMES[k]] += 1
                self.last_events.append((float(te), EVENT_NAMES[k]))
            if status == ST_EVENTS_FULL:
                continue
            if status == ST_CONTACT_STOP:
                raise ContactLostError(self._t, self.normal_force)
            if status != ST_DONE:
                raise SimulationError(f'integration failed (status {status}) at t = {t}')
            break
        self._refresh_outputs()

    def _refresh_outputs(self) -> None:
        mode = self._mode if self._mode >= 0 else int(_choose_mode(self._y, self._torque,
                                                                   self._pv))
        acc = accelerations(mode, self._y, self._torque, self._pv)
        self._normal = float(acc[2])
        self._friction = float(acc[3])
        self._cur_mode = mode

    def reset(self) -> None:
        """Back to the initial state at t = 0."""
        self.__init__(self._params, rtol=self._rtol)

    t = property(lambda self: self._t, doc='simulated time [s]')
    x1 = property(lambda self: float(self._y[0]), doc='board position x1 [m]')
    theta = property(lambda self: float(self._y[1]), doc='crank angle [rad], unwrapped')
    v = property(lambda self: float(self._y[2]), doc='board velocity [m/s]')
    omega = property(lambda self: float(self._y[3]), doc='crank rate [rad/s]')
    normal_force = property(lambda self: self._normal, doc='normal force N [N]')
    friction_force = property(lambda self: self._friction, doc='floor friction on board [N]')
    mode = property(lambda self: MODE_NAMES[self._cur_mode], doc='contact mode name')
    torque = property(lambda self: self._torque, doc='commanded torque held [N m]')
    work_in = property(lambda self: float(self._y[4]), doc='input work [J]')

    @property
    def applied_torque(self) -> float:
        """Torque acting on the crank (the motor law, dynamics.applied_torque) [N m]."""
        return applied_torque(self._params, self._torque, self.omega)

    def slider_position(self) -> tuple[float, float]:
        """(x2, z2): slider centre in world [m] (REP-103: x forward, z up)."""
        x2, z2 = mass_positions(self._y, self._pv)
        return float(x2), float(z2)

    def state(self) -> np.ndarray:
        """Copy of the state (x1, theta, v, omega, W_in, W_diss)."""
        return self._y.copy()


def mode_name(code: int) -> str:
    """Name of a mode code."""
    return MODE_NAMES[int(code)]
