"""An independent integrator of the same hybrid model: scipy's solve_ivp with terminal events.

Used as the accuracy reference in the tests and as the speed baseline of the benchmark. The
physics (accelerations, guards, mode choice) is the simulator's own; only the time stepping and
the event location differ (scipy's RK45 / DOP853 / Radau and its root finder), so agreement
between the two checks the integrator, not the model.
"""
from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp

from kf_board_ros.model.dynamics import (
    accelerations, CONTACT_STOP, FLIGHT, P_CONTACT, pack, SLIP_NEG, SLIP_POS, STICK)
from kf_board_ros.model.errors import ContactLostError, SimulationError
from kf_board_ros.model.params import BoardParams
from kf_board_ros.model.simulator import (
    _choose_mode, _contact_mode, _guards, _initial_state, GRID_EPS, STATE_SCALE)


def simulate_reference(params: BoardParams, t_end: float, *, dt_out: float = 1e-3,
                       rtol: float = 1e-9, atol: float | None = None, method: str = 'RK45',
                       max_events: int = 100_000) -> dict[str, np.ndarray]:
    """Integrate with solve_ivp segment by segment between switching events.

    Returns a dict with 't', 'x1', 'theta', 'v', 'omega', 'mode' sampled every dt_out and
    'n_events'. Constant torque params.torque only (it is a reference, not a tool).
    """
    pv = pack(params)
    u = float(params.torque)
    y = _initial_state(params)
    mode = int(_choose_mode(y, u, pv))
    if mode == STICK:
        y[2] = 0.0
    atol_v = STATE_SCALE * (rtol if atol is None else atol)
    n = int(np.floor(t_end / dt_out + GRID_EPS)) + 1
    t_grid = np.arange(n) * dt_out
    ts: list[np.ndarray] = []
    ys: list[np.ndarray] = []
    modes: list[np.ndarray] = []
    t = 0.0
    n_events = 0

    def make(mode_now: int):
        def f(_t, yy):
            vdot, wdot, _n, _f, _fr, p_in, p_diss = accelerations(mode_now, yy, u, pv)
            return np.array([yy[2], yy[3], vdot, wdot, p_in, p_diss])

        def ev_a(_t, yy):
            return _guards(mode_now, yy, u, pv)[0]

        def ev_b(_t, yy):
            return _guards(mode_now, yy, u, pv)[1]

        for ev in (ev_a, ev_b):
            ev.terminal = True
            ev.direction = -1
        return f, ev_a, ev_b

    while t < t_end:
        f, ev_a, ev_b = make(mode)
        ga, gb = _guards(mode, y, u, pv)
        events = [e for e, g in ((ev_a, ga), (ev_b, gb)) if np.isfinite(g)]
        sel = (t_grid >= t) & (t_grid <= t_end)
        sol = solve_ivp(f, (t, t_end), y, method=method, rtol=rtol, atol=atol_v,
                        events=events or None, dense_output=True)
        if not sol.success:
            raise SimulationError(f'solve_ivp failed at t = {t}: {sol.message}')
        t_seg_end = sol.t[-1]
        grid = t_grid[sel & (t_grid <= t_seg_end)]
        if grid.size:
            ts.append(grid)
            ys.append(sol.sol(grid).T)
            modes.append(np.full(grid.size, mode))
        t_grid = t_grid[t_grid > t_seg_end]
        t = float(t_seg_end)
        y = sol.y[:, -1].copy()
        if sol.status != 1:
            break
        n_events += 1
        if n_events > max_events:
            raise SimulationError('too many events')
        fired = [i for i, te in enumerate(sol.t_events) if te.size]
        which = events[fired[0]]
        if mode == FLIGHT:
            mode = int(_contact_mode(y, u, pv))
        elif which is ev_a:
            y[2] = 0.0
            if mode == STICK:
                fr = accelerations(STICK, y, u, pv)[4]
                mode = SLIP_NEG if fr > 0 else SLIP_POS
            else:
                mode = int(_choose_mode(y, u, pv))
        else:
            if pv[P_CONTACT] == CONTACT_STOP:
                raise ContactLostError(t, 0.0)
            mode = FLIGHT
        if mode == STICK:
            y[2] = 0.0
    t_all = np.concatenate(ts)
    y_all = np.concatenate(ys)
    return {'t': t_all, 'x1': y_all[:, 0], 'theta': y_all[:, 1], 'v': y_all[:, 2],
            'omega': y_all[:, 3], 'mode': np.concatenate(modes), 'n_events': np.array(n_events)}
