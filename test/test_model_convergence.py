"""Convergence in tolerance and agreement with an independent integrator (scipy solve_ivp)."""
import numpy as np
import pytest

from kf_board_ros.model.gait import gait_metrics, trajectory_gait
from kf_board_ros.model.params import BoardParams
from kf_board_ros.model.reference import simulate_reference
from kf_board_ros.model.simulator import simulate


@pytest.mark.parametrize('params', [BoardParams(), BoardParams(torque=0.4),
                                    BoardParams(mu_s=0.4)])
def test_displacement_per_cycle_converges_with_tolerance(params):
    d = {}
    for rtol in (1e-5, 1e-6, 1e-7, 1e-8, 1e-11):
        d[rtol] = trajectory_gait(simulate(params, 6.0, rtol=rtol), settle=2.0)
    ref = d[1e-11].displacement_per_cycle
    errs = [abs(d[r].displacement_per_cycle - ref) for r in (1e-5, 1e-6, 1e-7, 1e-8)]
    assert errs[-1] < 1e-6 * abs(ref)
    assert errs[0] > errs[-1]                     # tighter tolerance, smaller error
    assert errs[1] < 1e-3 * abs(ref)


def test_agrees_with_scipy_solve_ivp_with_events():
    p = BoardParams()
    ref = simulate_reference(p, 4.0, rtol=1e-10, method='DOP853')
    ours = simulate(p, 4.0, rtol=1e-9)
    g_ref = gait_metrics(ref['t'], ref['x1'], ref['theta'], ref['omega'], ref['mode'], settle=1.5)
    g = trajectory_gait(ours, settle=1.5)
    assert g.displacement_per_cycle == pytest.approx(g_ref.displacement_per_cycle, rel=1e-6)
    np.testing.assert_allclose(ours.x1, np.interp(ours.t, ref['t'], ref['x1']), atol=1e-7)
    assert int(ref['n_events']) == len(ours.events.t)
