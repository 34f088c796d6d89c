"""The quadratic floor drag (quadratic_drag c2: force -c2 v |v| beside the viscous -c v),
checked against physics: at one speed it is a viscous drag c = c2 |v| (in both directions),
the energy balance holds and the drag only dissipates, more drag slows the board, the null
value is the paper's model, and the pulley take's pull tends to its terminal speed."""
import math

import numpy as np
import pytest

from kf_board_ros.ident.calibration import pull_friction, pulley_motion
from kf_board_ros.model.dynamics import SLIP_NEG, SLIP_POS, accelerations, is_basic, pack
from kf_board_ros.model.params import BoardParams
from kf_board_ros.model.simulator import simulate

RTOL = 1e-10
T = 4.0
BOARD = BoardParams.paper_experiment()


@pytest.mark.parametrize('v, mode', [(0.05, SLIP_POS), (-0.03, SLIP_NEG)])
def test_at_one_speed_the_quadratic_drag_is_a_viscous_drag_of_c2_times_the_speed(v, mode):
    y = np.array([0.01, 0.7, v, 12.0])
    c2 = 4.0
    quad = accelerations(mode, y, 0.18, pack(BOARD.replace(quadratic_drag=c2)))
    lin = accelerations(mode, y, 0.18, pack(BOARD.replace(viscous_friction=c2 * abs(v))))
    none = accelerations(mode, y, 0.18, pack(BOARD))
    np.testing.assert_allclose(quad, lin, rtol=1e-12, atol=1e-15)
    assert quad[0] < none[0] if v > 0 else quad[0] > none[0]   # it opposes the motion


@pytest.mark.parametrize('c2', [2.0, 8.0])
def test_work_energy_balance_holds_with_the_quadratic_drag(c2):
    r = simulate(BOARD.replace(quadratic_drag=c2), T, rtol=RTOL)
    balance = r.energy - r.energy[0] - (r.work_in - r.work_diss)
    assert np.max(np.abs(balance)) < 1e-9 * max(1.0, float(r.work_in[-1]))
    assert np.all(np.diff(r.work_diss) >= -1e-12)          # the drag only dissipates
    base = simulate(BOARD, T, rtol=RTOL)
    assert r.work_diss[-1] != base.work_diss[-1]


def test_more_quadratic_drag_slows_the_board():
    ends = [simulate(BOARD.replace(quadratic_drag=c2), T, rtol=RTOL).x1[-1]
            for c2 in (0.0, 2.0, 5.0, 10.0)]
    assert all(b < a for a, b in zip(ends, ends[1:])), ends
    assert ends[0] - ends[-1] > 1e-3        # beyond the mocap's resolution


def test_no_quadratic_drag_is_the_papers_model():
    assert is_basic(pack(BOARD))
    assert not is_basic(pack(BOARD.replace(quadratic_drag=1e-6)))
    np.testing.assert_allclose(simulate(BOARD.replace(quadratic_drag=1e-12), T, rtol=RTOL).x1,
                               simulate(BOARD, T, rtol=RTOL).x1, atol=1e-9)


def test_quadratic_drag_out_of_range_is_refused():
    with pytest.raises(ValueError):
        BOARD.replace(quadratic_drag=-1.0)
    with pytest.raises(ValueError):
        BOARD.replace(quadratic_drag=math.nan)


def test_the_pulley_pull_tends_to_the_terminal_speed_of_the_quadratic_drag():
    p = BOARD.replace(mu=0.15, quadratic_drag=20.0)
    w = 0.1
    f0 = w * p.g - pull_friction(p)
    v_inf = math.sqrt(f0 / p.quadratic_drag)                 # c2 v^2 = f0
    t = np.array([-0.2, 0.0, 2.0, 2.1])
    x = pulley_motion(p, w, t)
    assert x[0] == 0.0 and x[1] == 0.0
    assert (x[3] - x[2]) / 0.1 == pytest.approx(v_inf, rel=1e-3)
    # a vanishing quadratic drag: the closed form of the viscous (here none) pull
    small = pulley_motion(p.replace(quadratic_drag=1e-9), w, np.array([0.5]))
    m_tot = p.M + p.m + p.wheel_inertia + w
    assert small[0] == pytest.approx(0.5 * f0 / m_tot * 0.25, rel=1e-6)
