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

The compiled kernel ``_integrate_impl`` is the only implementation of the time stepping (its
specialisation ``_integrate_basic`` leaves out the zero terms of the optional effects when all
of them are at their null values, ``_integrate`` is the general one); the public
entry points are :func:`simulate` (a whole run with outputs on a time grid) and
:class:`BoardStepper` (advance step by step, for emulators and the ROS node).
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from kf_board_ros.model._jit import literally, njit
from kf_board_ros.model.dynamics import (
    accelerations, applied_torque, CONTACT_LITERAL, CONTACT_STOP, FLIGHT, friction_coefficients,
    is_basic, mass_positions, MODE_NAMES, P_CONTACT, P_DRIVE, P_SPEED, P_TORQUE, pack, rhs,
    rhs_scalar, sample_crank, sample_sc, sincos_near, SLIP_NEG, SLIP_POS, STICK)
from kf_board_ros.model.errors import ContactLostError, SimulationError
from kf_board_ros.model.params import BoardParams

NY = 6
# status codes of the kernel (KernelResult.status; plain ints: numba reads them as constants)
ST_DONE = 0                 # reached t_end
ST_EVENTS_FULL = 1          # the event buffer is full: call again from where it stopped
ST_CONTACT_STOP = 2         # the contact was lost under contact_loss 'stop'
ST_ZENO = 3                 # more than ZENO_MAX_SWITCHES switches without time advancing
ST_STEP_UNDERFLOW = 4       # the step size fell below _H_MIN, or max_steps were taken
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
# state scales for the absolute tolerance: atol_i = rtol * scale_i (model.reference too)
STATE_SCALE = np.array([1e-2, 1.0, 1e-1, 10.0, 1e-2, 1e-2])
# step sizes [s]: the first step tried (a run's start), the smallest one a rejection may leave
H_START = 1e-4
_H_MIN = 1e-14
# a step shorter than _T_EPS (1 + |t|) is no step: the input breakpoint is reached already
_T_EPS = 1e-15
# step size control: safety factor, rejection floor, PI exponents (Gustafsson; e^-alpha
# e_old^beta), error norm floor, growth bounds per accepted step
_SAFETY = 0.9
_FAC_REJECT_MIN = 0.1
_PI_ALPHA = 0.17
_PI_BETA = 0.04
_ERR_MIN = 1e-10
_ERR_OLD_START = 1e-4                   # e_old of the first step
_LOG_ERR_OLD_MIN = -9.210340371976184   # floor of log e_old: log(1e-4) (2 ulp below it)
_FAC_MIN = 0.2
_FAC_MAX = 5.0
# event location: Illinois iterations and the bracket width (relative to 1 + |t|) they stop
# at; the probe for a guard that rises and falls back within a step: evenly spaced points,
# then points 2^-k of the step after its start
_ROOT_MAX_ITER = 100
_ROOT_RTOL = 1e-14
_PROBE_POINTS = 16
_PROBE_HALVINGS = (5, 45)
# Zeno guard: more than ZENO_MAX_SWITCHES events, each after less than _ZENO_DT [s]
ZENO_MAX_SWITCHES = 50
_ZENO_DT = 1e-12
# event buffer of simulate(): capacity _EVENTS_BASE + _EVENTS_PER_S * t_end (it is refilled
# when full); BoardStepper's per call; step limits of a call
_EVENTS_BASE = 256
_EVENTS_PER_S = 200
_STEPPER_EVENTS = 64
MAX_STEPS = 50_000_000
_STEPPER_MAX_STEPS = 10_000_000
# output grid of simulate() (and model.reference): floor(t_end / dt_out + GRID_EPS) + 1
# samples; t_out may end _GRID_END_EPS [s] after t_end
GRID_EPS = 1e-9
_GRID_END_EPS = 1e-12


class TorqueTable(NamedTuple):
    """The kernel's commanded torque: times t [s] (increasing; empty: pv's constant torque),
    values u [N m], interp 0 (zero-order hold) or 1 (linear)."""

    t: np.ndarray
    u: np.ndarray
    interp: int


class Outputs(NamedTuple):
    """The kernel's output buffers on the grid t [s] (shape (n,)): state y (NY, n: one row per
    component), mode, normal force [N], friction on the board [N], slider centre x2, z2 [m],
    mechanical energy [J]."""

    t: np.ndarray
    y: np.ndarray
    mode: np.ndarray
    normal: np.ndarray
    friction: np.ndarray
    x2: np.ndarray
    z2: np.ndarray
    energy: np.ndarray


class EventBuffer(NamedTuple):
    """The kernel's event buffers (capacity len(t)): time [s], kind (EV_*), modes before and
    after, state (cap, NY)."""

    t: np.ndarray
    kind: np.ndarray
    mode_from: np.ndarray
    mode_to: np.ndarray
    y: np.ndarray


class KernelResult(NamedTuple):
    """What _integrate returns: status (ST_*), where it stopped (t, y, mode), output samples
    and events written, the step size to continue with, steps taken and rejected."""

    status: int
    t: float
    y: np.ndarray
    mode: int
    n_out: int
    n_events: int
    h: float
    n_steps: int
    n_rejected: int


def _event_buffer(cap: int) -> EventBuffer:
    return EventBuffer(np.zeros(cap), np.zeros(cap, dtype=np.int64),
                       np.zeros(cap, dtype=np.int64), np.zeros(cap, dtype=np.int64),
                       np.zeros((cap, NY)))


# rows of the output block (_output_block): the state, then these; the last, the output times
# when simulate() makes the grid
_ROW_MODE, _ROW_NORMAL, _ROW_FRICTION, _ROW_X2, _ROW_Z2, _ROW_ENERGY, _ROW_TORQUE, _ROW_T = (
    range(NY, NY + 8))


def _output_block(n: int) -> np.ndarray:
    """One uninitialised (NY + 8, n) block for all outputs of n samples (the kernel writes
    them; the Trajectory's arrays are its rows). One allocation instead of 15: freed and
    allocated again run after run, it stays in the heap, where 15 arrays were mapped afresh
    each time (~400 page faults per 10 s at 1 kHz, 1-2 ms of a 5 ms run on a VM)."""
    return np.empty((_ROW_T + 1, n))


def _outputs(t_out: np.ndarray, block: np.ndarray) -> Outputs:
    """The kernel's Outputs on the grid t_out in the rows of an _output_block."""
    return Outputs(t_out, block[:NY], block[_ROW_MODE].view(np.int64), block[_ROW_NORMAL],
                   block[_ROW_FRICTION], block[_ROW_X2], block[_ROW_Z2], block[_ROW_ENERGY])


# --------------------------------------------------------------------------- kernel pieces
@njit(nogil=True)
def _input(t, torque, pv):
    """Commanded torque at t from the TorqueTable: pv's constant (empty table), zero-order hold
    (interp 0) or linear (1)."""
    tu = torque.t
    uu = torque.u
    n = tu.shape[0]
    if n == 0:
        return pv[P_TORQUE]
    if t <= tu[0]:
        return uu[0]
    if t >= tu[n - 1]:
        return uu[n - 1]
    i = np.searchsorted(tu, t, side='right') - 1
    if torque.interp == 0:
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


# rows of the kernel's scratch array ``work`` (shape (_WORK_ROWS, NY)): 0..4 the stages k2..k6
# of the last step, 5 the stage state, then k1 = f(y), k7 = f(ynew), ynew, the error estimate
_K1, _K7, _YNEW, _ERR = range(6, 10)
_WORK_ROWS = 10


@njit(nogil=True)
def _dp_step(mode, t, y, h, u, pv, work, s0, c0, basic):
    """One Dormand-Prince 5(4) step of size h from (t, y) with k1 = f(t, y) in work[_K1]; fills
    work[_YNEW] (the new state), work[_K7] (its f), work[_ERR] (the error estimate).

    ``work``: the kernel's scratch (rows _K1.. and rows 0..4 for the stages k2..k6, row 5 for
    the stage states' theta, v, omega: the right-hand side reads no other component). s0, c0 =
    sin, cos of y[1]: the stages take theirs from them (dynamics.sincos_near). Returns (N,
    F_req) at ynew (from the FSAL stage k7), for the guards at the step's end, and sin, cos of
    ynew[1] (library calls: no drift from step to step). ``basic``: the specialisation of the
    right-hand side (dynamics.rhs_scalar).

    Everything goes through ``work`` element by element and the right-hand side takes and
    returns scalars: no array views, and two array arguments besides y (numba counts
    references of each array argument and view, two atomic operations apiece: they were a
    quarter of the step's time).
    """
    literally(basic)
    th0 = y[1]
    # the stage states' theta, v, omega in row 5 of work
    for i in range(1, 4):
        work[5, i] = y[i] + h * (1.0 / 5.0) * work[_K1, i]
    st, ct = sincos_near(work[5, 1], th0, s0, c0)
    d = rhs_scalar(mode, work[5, 1], work[5, 2], work[5, 3], u, pv, st, ct, basic)
    for i in range(NY):
        work[0, i] = d[i]
    for i in range(1, 4):
        work[5, i] = y[i] + h * (3.0 / 40.0 * work[_K1, i] + 9.0 / 40.0 * work[0, i])
    st, ct = sincos_near(work[5, 1], th0, s0, c0)
    d = rhs_scalar(mode, work[5, 1], work[5, 2], work[5, 3], u, pv, st, ct, basic)
    for i in range(NY):
        work[1, i] = d[i]
    for i in range(1, 4):
        work[5, i] = y[i] + h * (44.0 / 45.0 * work[_K1, i] - 56.0 / 15.0 * work[0, i]
                                 + 32.0 / 9.0 * work[1, i])
    st, ct = sincos_near(work[5, 1], th0, s0, c0)
    d = rhs_scalar(mode, work[5, 1], work[5, 2], work[5, 3], u, pv, st, ct, basic)
    for i in range(NY):
        work[2, i] = d[i]
    for i in range(1, 4):
        work[5, i] = y[i] + h * (19372.0 / 6561.0 * work[_K1, i] - 25360.0 / 2187.0 * work[0, i]
                                 + 64448.0 / 6561.0 * work[1, i] - 212.0 / 729.0 * work[2, i])
    st, ct = sincos_near(work[5, 1], th0, s0, c0)
    d = rhs_scalar(mode, work[5, 1], work[5, 2], work[5, 3], u, pv, st, ct, basic)
    for i in range(NY):
        work[3, i] = d[i]
    for i in range(1, 4):
        work[5, i] = y[i] + h * (9017.0 / 3168.0 * work[_K1, i] - 355.0 / 33.0 * work[0, i]
                                 + 46732.0 / 5247.0 * work[1, i] + 49.0 / 176.0 * work[2, i]
                                 - 5103.0 / 18656.0 * work[3, i])
    st, ct = sincos_near(work[5, 1], th0, s0, c0)
    d = rhs_scalar(mode, work[5, 1], work[5, 2], work[5, 3], u, pv, st, ct, basic)
    for i in range(NY):
        work[4, i] = d[i]
    # the 5th-order solution and its stage (FSAL)
    for i in range(NY):
        work[_YNEW, i] = y[i] + h * (35.0 / 384.0 * work[_K1, i] + 500.0 / 1113.0 * work[1, i]
                              + 125.0 / 192.0 * work[2, i] - 2187.0 / 6784.0 * work[3, i]
                              + 11.0 / 84.0 * work[4, i])
    s7 = math.sin(work[_YNEW, 1])
    c7 = math.cos(work[_YNEW, 1])
    d = rhs_scalar(mode, work[_YNEW, 1], work[_YNEW, 2], work[_YNEW, 3], u, pv, s7, c7, basic)
    for i in range(NY):
        work[_K7, i] = d[i]
    for i in range(NY):
        work[_ERR, i] = h * (71.0 / 57600.0 * work[_K1, i] - 71.0 / 16695.0 * work[1, i]
                          + 71.0 / 1920.0 * work[2, i] - 17253.0 / 339200.0 * work[3, i]
                          + 22.0 / 525.0 * work[4, i] - 1.0 / 40.0 * work[_K7, i])
    return d[6], d[7], s7, c7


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
    if which == 0 and mode == SLIP_POS:     # a slip's g_a is its velocity: no forces needed
        return ytmp[2]
    if which == 0 and mode == SLIP_NEG:
        return -ytmp[2]
    ga, gb = _guards(mode, ytmp, u, pv)
    return ga if which == 0 else gb


@njit(nogil=True)
def _probe_positive(which, mode, t0, y0, f0, t1, y1, f1, u, pv, ytmp, work):
    """An interior point of a step where guard ``which`` is > 0: (t, g), or (-1, 0) if none.

    Used when a mode was entered on its guard's boundary (g = 0, not armed): a guard that
    rises and falls back within the first step has a real root inside it.
    """
    for k in range(1, _PROBE_POINTS):
        tk = t0 + (t1 - t0) * k / float(_PROBE_POINTS)
        gk = _guard_at(which, mode, t0, y0, f0, t1, y1, f1, tk, u, pv, ytmp, work)
        if gk > 0.0:
            return tk, gk
    # a short rise right after the start (positive initial slope): look ever closer to t0
    for k in range(_PROBE_HALVINGS[0], _PROBE_HALVINGS[1]):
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
    for _ in range(_ROOT_MAX_ITER):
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
        if b - a <= _ROOT_RTOL * (1.0 + abs(b)):
            break
    return b


_STOP = -2      # a mode chooser's answer: the contact is lost under CONTACT_STOP


@njit(nogil=True, inline='always')
def _breakaway_mode(y, u, pv):
    """The slip a stick breaks into: the way the needed friction pushes (-sign F_req)."""
    vdot, wdot, nn, ff, freq, pin, pdis = accelerations(STICK, y, u, pv)
    return SLIP_NEG if freq > 0.0 else SLIP_POS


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
        return _breakaway_mode(y, u, pv)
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
def _record(ev, n_ev, t, kind, old, new, y):
    """Append one switching event to the EventBuffer ``ev`` if there is room; return the new
    event count."""
    if n_ev >= ev.t.shape[0]:
        return n_ev
    ev.t[n_ev] = t
    ev.kind[n_ev] = kind
    ev.mode_from[n_ev] = old
    ev.mode_to[n_ev] = new
    for i in range(NY):
        ev.y[n_ev, i] = y[i]
    return n_ev + 1


@njit(nogil=True, inline='always')
def _apply_jump(mode, y, u, pv, t, ev, n_ev):
    """A jump of the input to ``u`` at time t in ``mode``: (the mode from here on, or _STOP;
    the event count, a mode change recorded as an event)."""
    new = _mode_after_jump(mode, y, u, pv)
    if new != mode and new != _STOP:
        n_ev = _record(ev, n_ev, t, _jump_kind(mode, new), mode, new, y)
    return new, n_ev


@njit(nogil=True, inline='always')
def _mode_after_event(kind, mode, y, u, pv):
    """The mode after a located event of ``kind`` in ``mode`` at state y (the board at rest:
    v set to 0), or _STOP for a contact lost under CONTACT_STOP."""
    if kind == EV_VELOCITY_ZERO:
        y[2] = 0.0
        return _choose_mode(y, u, pv)
    if kind == EV_BREAKAWAY:
        y[2] = 0.0
        return _breakaway_mode(y, u, pv)
    if kind == EV_CONTACT_LOST:
        if pv[P_CONTACT] == CONTACT_STOP:
            return _STOP
        if pv[P_CONTACT] != CONTACT_LITERAL:
            return FLIGHT
        return mode
    return _contact_mode(y, u, pv)


@njit(nogil=True, inline='always')
def _enter(mode, y, u, pv, k1):
    """Start integrating ``mode`` at y: k1 = f(y), and the guards (g_a, g_b) there (a guard
    arms once it is positive)."""
    n, f_req = rhs(mode, y, u, pv, k1)
    return _guards_nf(mode, y, n, f_req, pv)


@njit(nogil=True, inline='always')
def _leaves(armed, g0, g1, check_unarmed):
    """Does a guard going from g0 (step start) to g1 (step end) leave its mode in the step?

    An armed guard leaves where it reaches 0. A mode entered on its guard's boundary (g = 0,
    not yet armed) whose guard goes negative has left its valid set too: either within the
    step (a root after an interior positive stretch) or at once (the switch happens at the
    step's start). Without this a slip started at v = 0 that decelerates the wrong way would
    never be caught. ``check_unarmed`` False: that check is skipped (the contact guard under
    'literal', which only reports).
    """
    if armed:
        return g1 <= 0.0
    return check_unarmed and g1 < 0.0 and g1 < g0


@njit(nogil=True, inline='always')
def _crossing_time(which, armed, g0, g1, mode, t, y, k1, t_new, ynew, k7, u, pv, ytmp, work):
    """Where guard ``which`` (0: g_a, 1: g_b), which _leaves() the mode, reaches 0 in the step
    (t, y, k1) to (t_new, ynew, k7) (its stages in ``work``, _dp_step; ytmp: scratch): from
    the step's start for an armed guard, else after its positive stretch (t itself when
    there is none)."""
    if armed:
        return _locate_from(which, mode, t, y, k1, t_new, ynew, k7, t, g0, t_new, g1, u, pv,
                            ytmp, work)
    tp, gp = _probe_positive(which, mode, t, y, k1, t_new, ynew, k7, u, pv, ytmp, work)
    if tp < 0.0:
        return t
    return _locate_from(which, mode, t, y, k1, t_new, ynew, k7, tp, gp, t_new, g1, u, pv, ytmp,
                        work)


@njit(nogil=True, inline='always')
def _first_event(mode, cross_a, ta, cross_b, tb, t_new):
    """The first guard crossing of a step: (event kind, its time), (-1, t_new) if none."""
    if not (cross_a or cross_b):
        return -1, t_new
    which_a = cross_a and (not cross_b or ta <= tb)
    if mode == FLIGHT:
        kind = EV_TOUCHDOWN
    elif which_a:
        kind = EV_BREAKAWAY if mode == STICK else EV_VELOCITY_ZERO
    else:
        kind = EV_CONTACT_LOST
    return kind, (ta if which_a else tb)


@njit(nogil=True, inline='always')
def _step_to(mode, t, y, k1, hs, u, pv, ynew, k7, work, sy, cy, basic):
    """Redo the step from (t, y) with size hs >= 0 (to an event): fills ynew and k7 (views of
    work's rows, as _dp_step); returns sin, cos of ynew[1]."""
    if hs > 0.0:
        n7, fr7, s7, c7 = _dp_step(mode, t, y, hs, u, pv, work, sy, cy, basic)
        return s7, c7
    for i in range(NY):
        ynew[i] = y[i]
        k7[i] = k1[i]
    return sy, cy


@njit(nogil=True, inline='always')
def _error_norm(err, y, ynew, atol, rtol):
    """RMS of the step's error estimate in units of atol_i + rtol max(|y_i|, |ynew_i|)."""
    e = 0.0
    for i in range(NY):
        sc = atol[i] + rtol * max(abs(y[i]), abs(ynew[i]))
        e += (err[i] / sc) ** 2
    return math.sqrt(e / NY)


@njit(nogil=True, inline='always')
def _h_rejected(h_use, e):
    """The step size after rejecting a step of size h_use with error norm e (> 1 or NaN)."""
    fac = _SAFETY * e ** -0.2 if math.isfinite(e) else _FAC_REJECT_MIN
    return h_use * max(_FAC_REJECT_MIN, fac)


@njit(nogil=True, inline='always')
def _h_accepted(h_use, e, log_e_old):
    """The next step size after an accepted step of size h_use with error norm e: PI control
    (Gustafsson; beta 0.04 as in Hairer's dopri5), which rejects 411 instead of 681 of ~3700
    steps in 10 s of Sec. 3.1 (0.9 e^-0.17 e_old^0.04 by one log and one exp instead of two
    pow calls). Returns (h_next, log e for the next call)."""
    log_e = math.log(max(e, _ERR_MIN))
    fac = _SAFETY * math.exp(-_PI_ALPHA * log_e + _PI_BETA * log_e_old)
    h_next = h_use * min(_FAC_MAX, max(_FAC_MIN, fac))
    return h_next, max(log_e, _LOG_ERR_OLD_MIN)


@njit(nogil=True, inline='always')
def _next_stop(t, t_end, tu):
    """Where the step from t must stop: t_end or the next input breakpoint before it."""
    t_stop = t_end
    nu = tu.shape[0]
    if nu > 0:
        j = np.searchsorted(tu, t, side='right')
        if j < nu and tu[j] < t_stop:
            t_stop = tu[j]
    return t_stop


@njit(nogil=True)
def _integrate(y0, mode0, t0, t_end, h_init, input_jumped, pv, torque, rtol, max_steps, out,
               i_out, ev):
    """_integrate_impl() of the general model (any pv)."""
    return _integrate_impl(y0, mode0, t0, t_end, h_init, input_jumped, pv, torque, rtol,
                           max_steps, out, i_out, ev, False)


@njit(nogil=True)
def _integrate_basic(y0, mode0, t0, t_end, h_init, input_jumped, pv, torque, rtol, max_steps,
                     out, i_out, ev):
    """_integrate_impl() specialised to the basic model (dynamics.is_basic(pv) must hold): the
    same numbers as _integrate, without the terms of the optional effects."""
    return _integrate_impl(y0, mode0, t0, t_end, h_init, input_jumped, pv, torque, rtol,
                           max_steps, out, i_out, ev, True)


def _kernel(pv: np.ndarray) -> Callable[..., KernelResult]:
    """The kernel for the packed parameters pv: _integrate_basic when dynamics.is_basic(pv)."""
    return _integrate_basic if is_basic(pv) else _integrate


@njit(nogil=True)
def _integrate_impl(y0, mode0, t0, t_end, h_init, input_jumped, pv, torque, rtol, max_steps,
                    out, i_out, ev, basic):
    """Integrate the hybrid model from t0 to t_end.

    y0: state at t0; mode0: the mode at t0 (-1: chosen from the state); h_init: the first
    step size to try (<= 0: H_START); ``input_jumped``: the input changed at t0 (a stepper's
    new torque), so mode0 is re-checked as at a table breakpoint. pv: dynamics.pack();
    torque: the TorqueTable; max_steps: limit of the steps of this call.
    Outputs on the grid out.t (increasing; those from index i_out on within [t0, t_end]) go to
    ``out`` (Outputs) from index i_out on (KernelResult.n_out: how many were written), the
    events to ``ev`` (EventBuffer; the call returns ST_EVENTS_FULL when it is full).
    torque, out and ev come as plain tuples of their fields (tuple(table)): numba dispatches
    a call with plain tuples in ~2 us less than one with named tuples (BoardStepper calls
    this once per advance). ``basic``: a compile-time constant (literally), True only when
    dynamics.is_basic(pv): the right-hand side of the steps and outputs leaves out the terms
    of the optional effects (zero then; the events keep the general code).
    Returns a KernelResult.
    """
    literally(basic)
    torque = TorqueTable(*torque)
    ev = EventBuffer(*ev)
    atol = np.empty(NY)
    for i in range(NY):
        atol[i] = rtol * STATE_SCALE[i]
    speed_drive = pv[P_DRIVE] > 0.5
    y = y0.copy()
    if speed_drive:
        y[3] = pv[P_SPEED]
    t = t0
    u = _input(t, torque, pv)
    mode = mode0
    if mode < 0:
        mode = _choose_mode(y, u, pv)
    if mode == STICK:
        y[2] = 0.0
    work = np.empty((_WORK_ROWS, NY))     # scratch of the steps (_dp_step; views of its rows:)
    k1 = work[_K1]
    k7 = work[_K7]
    ynew = work[_YNEW]
    err = work[_ERR]
    ytmp = np.empty(NY)
    rc = np.empty((4, NY))          # dense output coefficients (_dense_coeffs)
    tu = torque.t
    t_out, out_y, out_mode, out_n, out_f, out_x2, out_z2, out_e = out    # Outputs' fields
    n_ev = 0
    if mode0 >= 0 and input_jumped:
        # resumed in a given mode (a stepper's next advance) with a new input: the jump of the
        # input may leave that mode invalid, as at a table breakpoint (a board stuck at rest
        # must break away when a torque step makes the needed friction exceed mu N at once)
        new, n_ev = _apply_jump(mode, y, u, pv, t, ev, n_ev)
        if new == _STOP:
            return KernelResult(ST_CONTACT_STOP, t, y, mode, 0, 0, h_init, 0, 0)
        mode = new
    ga, gb = _enter(mode, y, u, pv, k1)
    arm_a = ga > 0.0
    arm_b = gb > 0.0
    h = h_init
    if h <= 0.0:
        h = H_START
    # sin, cos of y[1], kept with y (the only places y[1] changes are accepted steps)
    sy = math.sin(y[1])
    cy = math.cos(y[1])
    n_steps = 0
    n_rej = 0
    log_e_old = math.log(_ERR_OLD_START)
    zeno = 0
    n_out = i_out       # the next output sample to write
    while t < t_end:
        if n_steps >= max_steps:
            return KernelResult(ST_STEP_UNDERFLOW, t, y, mode, n_out - i_out, n_ev, h, n_steps,
                                n_rej)
        # the step must not cross the end nor an input breakpoint
        t_stop = _next_stop(t, t_end, tu)
        hit_stop = False
        h_use = h
        if t + h_use >= t_stop:
            h_use = t_stop - t
            hit_stop = True
        if h_use < _T_EPS * (1.0 + abs(t)):
            # at a breakpoint already: move on without a step
            t = t_stop
            u = _input(t, torque, pv)
            rhs(mode, y, u, pv, k1)
            continue
        n7, fr7, s7, c7 = _dp_step(mode, t, y, h_use, u, pv, work, sy, cy, basic)
        n_steps += 1
        e = _error_norm(err, y, ynew, atol, rtol)
        if e > 1.0 or not math.isfinite(e):
            n_rej += 1
            h = _h_rejected(h_use, e)
            if h < _H_MIN:
                return KernelResult(ST_STEP_UNDERFLOW, t, y, mode, n_out - i_out, n_ev, h, n_steps,
                                    n_rej)
            continue
        t_new = t + h_use
        # guards at the step end; a crossing ends the step at the first event
        ga_new, gb_new = _guards_nf(mode, ynew, n7, fr7, pv)
        cross_a = _leaves(arm_a, ga, ga_new, True)
        ta = t_new
        if cross_a:
            ta = _crossing_time(0, arm_a, ga, ga_new, mode, t, y, k1, t_new, ynew, k7, u, pv,
                                ytmp, work)
        # (under 'literal' the contact guard only reports: N < 0 is integrated through)
        cross_b = _leaves(arm_b, gb, gb_new, pv[P_CONTACT] != CONTACT_LITERAL)
        tb = t_new
        if cross_b:
            tb = _crossing_time(1, arm_b, gb, gb_new, mode, t, y, k1, t_new, ynew, k7, u, pv,
                                ytmp, work)
        kind, t_ev = _first_event(mode, cross_a, ta, cross_b, tb, t_new)
        if kind >= 0:
            # redo the step exactly to the event
            s7, c7 = _step_to(mode, t, y, k1, t_ev - t, u, pv, ynew, k7, work, sy, cy, basic)
            t_new = t_ev
            hit_stop = False
        # outputs within (t, t_new] (here, not in a helper: one taking these 14 arrays made a
        # run 7 % slower inlined, 17 % as a call)
        have_rc = False
        while n_out < t_out.shape[0] and t_out[n_out] <= t_new:
            if t_out[n_out] >= t_new:
                for i in range(NY):
                    ytmp[i] = ynew[i]
            elif t_out[n_out] > t:
                if not have_rc:
                    _dense_coeffs(t, y, k1, t_new, ynew, k7, work, rc)
                    have_rc = True
                _dense_rc(t, t_new - t, y, rc, t_out[n_out], ytmp)
            else:
                for i in range(NY):
                    ytmp[i] = y[i]
            if mode == STICK:
                ytmp[2] = 0.0
            st, ct = sincos_near(ytmp[1], y[1], sy, cy)
            if basic:       # the slider-crank: scalars in (no array reference counting)
                nn, ff, x2, z2, en = sample_crank(mode, ytmp[0], ytmp[2], ytmp[3], u, pv, st,
                                                  ct, basic)
            else:
                nn, ff, x2, z2, en = sample_sc(mode, ytmp, u, pv, st, ct, basic)
            for i in range(NY):
                out_y[i, n_out] = ytmp[i]
            out_mode[n_out] = mode
            out_n[n_out] = nn
            out_f[n_out] = ff
            out_x2[n_out] = x2
            out_z2[n_out] = z2
            out_e[n_out] = en
            n_out += 1
        if t_new - t > _ZENO_DT:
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
            u = _input(t, torque, pv)
            mode = _mode_after_event(kind, old, y, u, pv)
            if mode == _STOP:
                n_ev = _record(ev, n_ev, t, kind, old, old, y)
                return KernelResult(ST_CONTACT_STOP, t, y, old, n_out - i_out, n_ev, h, n_steps,
                                    n_rej)
            if mode == STICK:
                y[2] = 0.0
            n_ev = _record(ev, n_ev, t, kind, old, mode, y)
            zeno += 1
            if zeno > ZENO_MAX_SWITCHES:
                return KernelResult(ST_ZENO, t, y, mode, n_out - i_out, n_ev, h, n_steps, n_rej)
            ga, gb = _enter(mode, y, u, pv, k1)
            arm_a = ga > 0.0
            arm_b = gb > 0.0
            if n_ev >= ev.t.shape[0]:
                return KernelResult(ST_EVENTS_FULL, t, y, mode, n_out - i_out, n_ev, h, n_steps,
                                    n_rej)
        else:
            ga = ga_new
            gb = gb_new
            if ga > 0.0:
                arm_a = True
            if gb > 0.0:
                arm_b = True
            if hit_stop and tu.shape[0] > 0:
                u_next = _input(t, torque, pv)
                if u_next != u:
                    u = u_next
                    # a jump of the input may leave the mode invalid: re-choose
                    new, n_ev = _apply_jump(mode, y, u, pv, t, ev, n_ev)
                    if new == _STOP:
                        return KernelResult(ST_CONTACT_STOP, t, y, mode, n_out - i_out, n_ev, h,
                                            n_steps, n_rej)
                    mode = new
                    ga, gb = _enter(mode, y, u, pv, k1)
                    arm_a = ga > 0.0
                    arm_b = gb > 0.0
            h_next, log_e_old = _h_accepted(h_use, e, log_e_old)
            h = max(h, h_next) if hit_stop else h_next
        if speed_drive:
            y[3] = pv[P_SPEED]
    return KernelResult(ST_DONE, t, y, mode, n_out - i_out, n_ev, h, n_steps, n_rej)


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


def _torque_table(torque: TorqueInput, t0: float, t_end: float, interp: str) -> TorqueTable:
    """Convert a torque input to the kernel's table (empty: use params.torque)."""
    empty = np.zeros(0)
    if torque is None:
        return TorqueTable(empty, empty, 0)
    if isinstance(torque, (int, float)):
        return TorqueTable(np.array([t0]), np.array([float(torque)]), 0)
    if callable(torque):
        tu = np.linspace(t0, t_end, max(2, int(math.ceil((t_end - t0) * 1000.0)) + 1))
        uu = np.array([float(torque(float(ti))) for ti in tu])
        if not np.all(np.isfinite(uu)):
            raise SimulationError('torque(t) returned a non-finite value')
        return TorqueTable(tu, uu, 1)
    tu, uu = (np.asarray(a, dtype=float) for a in torque)
    if tu.ndim != 1 or tu.shape != uu.shape or tu.size == 0:
        raise SimulationError('torque table: times and values must be 1-D of equal length')
    if not (np.all(np.isfinite(tu)) and np.all(np.isfinite(uu))):
        raise SimulationError('torque table: non-finite entries')
    if np.any(np.diff(tu) <= 0):
        raise SimulationError('torque table: times must increase strictly')
    return TorqueTable(tu, uu, 0 if interp == 'zoh' else 1)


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
             max_steps: int = MAX_STEPS) -> Trajectory:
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
    table = _torque_table(torque, 0.0, t_end, interp)
    if t_out is None:
        n = int(math.floor(t_end / dt_out + GRID_EPS)) + 1
        block = _output_block(n)
        t_out = np.multiply(np.arange(n), dt_out, out=block[_ROW_T])
    else:
        t_out = np.ascontiguousarray(t_out, dtype=float)
        block = _output_block(t_out.shape[0])
    if t_out.size and (t_out[0] < 0 or t_out[-1] > t_end + _GRID_END_EPS
                       or np.any(np.diff(t_out) < 0)):
        raise SimulationError('t_out must be increasing within [0, t_end]')
    y = _initial_state(params) if y0 is None else np.asarray(y0, dtype=float).copy()
    out = _outputs(t_out, block)
    cap = _EVENTS_BASE + int(_EVENTS_PER_S * t_end)
    kernel = _kernel(pv)
    evs: list[EventBuffer] = []
    t = 0.0
    mode = -1
    h = H_START
    done = 0
    steps = 0
    rejected = 0
    # the first output (t = 0) is the initial state
    while True:
        ev = _event_buffer(cap)
        res = kernel(y, mode, t, float(t_end), h, False, pv, tuple(table), rtol, max_steps,
                     tuple(out), done, tuple(ev))
        t, y, mode, h = res.t, res.y, res.mode, res.h
        done += res.n_out
        steps += res.n_steps
        rejected += res.n_rejected
        evs.append(EventBuffer(*(a[:res.n_events] for a in ev)))
        if res.status == ST_EVENTS_FULL:
            continue
        if res.status == ST_CONTACT_STOP:
            n_val = accelerations(mode, y, float(_input(t, table, pv)), pv)[2]
            raise ContactLostError(t, n_val)
        if res.status == ST_ZENO:
            raise SimulationError(f'more than {ZENO_MAX_SWITCHES} mode switches without time '
                                  f'advancing at t = {t:.9f} s (Zeno behaviour); state {y[:4]}')
        if res.status == ST_STEP_UNDERFLOW:
            raise SimulationError(f'step size underflow or step limit at t = {t:.9f} s')
        break
    events = Events(*(np.concatenate([e[i] for e in evs]) for i in range(5)))
    ys = out.y[:, :done]
    torques = block[_ROW_TORQUE, :done]
    _torques(t_out[:done], table, pv, torques)
    return Trajectory(t=t_out[:done], x1=ys[0], v=ys[2], theta=ys[1], omega=ys[3],
                      x2=out.x2[:done], z2=out.z2[:done], normal=out.normal[:done],
                      friction=out.friction[:done], mode=out.mode[:done], torque=torques,
                      work_in=ys[4], work_diss=ys[5], energy=out.energy[:done], events=events,
                      params=params, n_steps=steps, n_rejected=rejected)


@njit(nogil=True)
def _torques(t, table, pv, torque):
    """Commanded torque on the output grid t (from the TorqueTable) into ``torque``."""
    for i in range(t.shape[0]):
        torque[i] = _input(t[i], table, pv)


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
        self._kernel = _kernel(self._pv)
        self._rtol = rtol
        self._y = _initial_state(params) if y0 is None else np.asarray(y0, float).copy()
        self._t = 0.0
        self._mode = -1
        self._h = H_START
        self._no_outputs = _outputs(np.zeros(0), _output_block(0))
        self._ev = _event_buffer(_STEPPER_EVENTS)
        self._table = TorqueTable(np.zeros(1), np.zeros(1), 0)     # the held torque from _t
        # the kernel's buffers as it takes them (plain tuples of the same arrays)
        self._buffers = (tuple(self._table), tuple(self._no_outputs), tuple(self._ev))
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
        table = self._table
        jumped = self._torque != table.u[0]
        table.t[0] = self._t
        table.u[0] = self._torque
        t_end = self._t + dt
        while True:
            torque, out, ev = self._buffers
            res = self._kernel(self._y, self._mode, self._t, t_end, self._h, jumped,
                               self._pv, torque, self._rtol, _STEPPER_MAX_STEPS, out, 0, ev)
            jumped = False        # a resume after a full event buffer: the same input
            self._t, self._y, self._mode, self._h = (float(res.t), res.y, int(res.mode),
                                                     float(res.h))
            for k, te in zip(self._ev.kind[:res.n_events], self._ev.t[:res.n_events]):
                self.event_counts[EVENT_NAMES[k]] += 1
                self.last_events.append((float(te), EVENT_NAMES[k]))
            if res.status == ST_EVENTS_FULL:
                continue
            if res.status == ST_CONTACT_STOP:
                raise ContactLostError(self._t, self.normal_force)
            if res.status != ST_DONE:
                raise SimulationError(f'integration failed (status {res.status}) at '
                                      f't = {res.t}')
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
