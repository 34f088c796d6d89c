"""Energy: conservation without losses, and E(t) - E(0) = input work - dissipated work.

The mechanical energy is computed from positions and velocities (kinetic + potential), the
works from the forces along the trajectory; they agree only if the equations of motion are
the Euler-Lagrange equations of that energy. The paper's printed Eq. 18 fails this.
"""
import numpy as np
import pytest

from kf_board_ros.model.params import BoardParams
from kf_board_ros.model.simulator import simulate

CONSERVATIVE = BoardParams(mu=0.0, d_c=0.0, torque=0.0, omega_0=8.0, theta_0=0.3, v_0=0.05)


def _relative_drift(traj):
    e = traj.energy
    return np.max(np.abs(e - e[0])) / np.max(np.abs(e))


@pytest.mark.parametrize('kinematics', ['exact', 'small_lambda'])
def test_energy_is_conserved_without_losses(kinematics):
    traj = simulate(CONSERVATIVE.replace(kinematics=kinematics), 2.0, rtol=1e-10)
    assert np.ptp(traj.omega) > 1.0          # it really moves
    assert _relative_drift(traj) < 1e-8


def test_printed_eq18_sign_breaks_energy_conservation():
    traj = simulate(CONSERVATIVE.replace(gravity_sign_erratum=True), 2.0, rtol=1e-10)
    assert _relative_drift(traj) > 1e-3


@pytest.mark.parametrize('changes', [
    {},
    {'torque': 0.4},                                   # with loss of contact ('free')
    {'mu_s': 0.45},
    {'viscous_friction': 0.8},
    {'mu_backward_delta': 0.1},
    {'floor_slope': 0.03},
    {'wheel_inertia': 0.05},
    {'rod_mass_fraction': 0.3},
    {'guide_friction': 0.1},
    {'motor_torque_speed': 0.003},
    {'mass_position_k': 0.6},
    {'kinematics': 'small_lambda'},
])
def test_work_energy_balance_with_friction_and_effects(changes):
    p = BoardParams().replace(**changes)
    traj = simulate(p, 3.0, rtol=1e-10)
    balance = traj.energy - traj.energy[0] - (traj.work_in - traj.work_diss)
    assert traj.work_diss[-1] > 1.0                  # a lot was dissipated ...
    assert np.max(np.abs(balance)) < 1e-6            # ... and every joule is accounted for
    assert np.all(np.diff(traj.work_diss) >= -1e-12)  # dissipation never returns energy


def test_energy_balance_holds_under_a_staircase_torque():
    p = BoardParams()
    traj = simulate(p, 3.0, torque=(np.array([0.0, 1.0, 2.0]), np.array([0.2, 0.35, 0.25])),
                    rtol=1e-10)
    balance = traj.energy - traj.energy[0] - (traj.work_in - traj.work_diss)
    assert np.max(np.abs(balance)) < 1e-6
    assert set(np.round(traj.torque, 6)) == {0.2, 0.35, 0.25}
