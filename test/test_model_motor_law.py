"""The two torque-speed laws of a DC motor under PWM: a damping independent of the command
(motor_torque_speed k_w, slow decay) and one proportional to it (motor_speed_drop k_c, fast
decay: applied = k u (1 - k_c omega)). Checked against physics: at one command level the laws
are the same damping (k_w = k u k_c), under a staircase they differ as the laws say, the energy
balance holds, and the null value is the paper's motor."""
import numpy as np
import pytest

from kf_board_ros.model.dynamics import applied_torque
from kf_board_ros.model.params import BoardParams
from kf_board_ros.model.simulator import simulate
from kf_board_ros.ros._twin import Twin

RTOL = 1e-10
BOARD = BoardParams.paper_experiment().replace(torque_gain=1.3)   # k = 1.3, u = 0.182 N m
K_C = 1.0 / 47.0                      # omega0 = 47 rad/s (issue 11)
STAIRCASE = (np.array([0.0, 1.5, 3.0]), np.array([0.15, 0.19, 0.23]))


def test_at_one_command_level_the_proportional_law_is_a_damping_k_u_k_c():
    prop = simulate(BOARD.replace(motor_speed_drop=K_C), 3.0, rtol=RTOL)
    indep = simulate(BOARD.replace(motor_torque_speed=BOARD.torque_gain * BOARD.torque * K_C),
                     3.0, rtol=RTOL)
    np.testing.assert_allclose(prop.x1, indep.x1, atol=1e-9)
    np.testing.assert_allclose(prop.theta, indep.theta, atol=1e-7)
    base = simulate(BOARD, 3.0, rtol=RTOL)
    # and it is a real loss: the crank turns slower (~ k u / (d_c + k u k_c) rate scale)
    assert prop.theta[-1] < 0.9 * base.theta[-1]


def test_under_a_staircase_the_laws_part_the_way_the_laws_say():
    """Matched at the first level, the proportional law damps more at the higher levels: the
    crank-speed ratio to the independent law falls below 1 as the command rises."""
    u0 = STAIRCASE[1][0]
    prop = simulate(BOARD.replace(motor_speed_drop=K_C), 4.5, torque=STAIRCASE, rtol=RTOL)
    indep = simulate(BOARD.replace(motor_torque_speed=BOARD.torque_gain * u0 * K_C), 4.5,
                     torque=STAIRCASE, rtol=RTOL)
    ratios = []
    for a, b in ((0.5, 1.5), (2.0, 3.0), (3.5, 4.5)):
        sel = (prop.t >= a) & (prop.t <= b)
        ratios.append(np.mean(prop.omega[sel]) / np.mean(indep.omega[sel]))
    assert ratios[0] == pytest.approx(1.0, abs=0.01)
    assert ratios[2] < ratios[1] < ratios[0] and ratios[2] < 0.97, ratios


def test_energy_balance_holds_with_the_proportional_law_under_a_staircase():
    traj = simulate(BOARD.replace(motor_speed_drop=K_C, mu_s=0.12), 4.5, torque=STAIRCASE,
                    rtol=RTOL)
    balance = traj.energy - traj.energy[0] - (traj.work_in - traj.work_diss)
    assert traj.work_diss[-1] > 0.5
    assert np.max(np.abs(balance)) < 1e-6
    assert np.all(np.diff(traj.work_diss) >= -1e-12)


def test_null_value_is_the_paper_motor_and_the_twin_reports_the_applied_torque():
    base = simulate(BOARD, 2.0)
    same = simulate(BOARD.replace(motor_speed_drop=0.0), 2.0)
    np.testing.assert_array_equal(same.x1, base.x1)
    p = BOARD.replace(motor_speed_drop=K_C, motor_torque_speed=0.001)
    assert applied_torque(p, 0.2, 10.0) == pytest.approx(1.3 * 0.2 * (1 - 10 * K_C) - 0.01)
    twin = Twin(p)
    twin.advance_to(0.5)
    s = twin.sample()
    assert s.applied_torque == pytest.approx(
        1.3 * p.torque * (1 - K_C * s.omega) - 0.001 * s.omega)
