"""The compiled equations of motion against the paper's three formulations (Eq. 14, 17, 18)."""
import numpy as np
import pytest

from kf_board_ros.model.dynamics import accelerations, pack, SLIP_NEG, SLIP_POS, STICK
from kf_board_ros.model.params import BoardParams
from kf_board_ros.model.projection import (
    explicit_accelerations, kkt_accelerations, projected_accelerations)

RNG = np.random.default_rng(7)
STATES = [(RNG.uniform(-7, 7), RNG.uniform(-0.5, 0.5), RNG.uniform(-40, 40), RNG.uniform(-1, 1))
          for _ in range(40)]


@pytest.mark.parametrize('params', [BoardParams(), BoardParams.paper_experiment(),
                                    BoardParams(slider_angle=-0.4, mu=0.6, torque=-0.2)])
@pytest.mark.parametrize('small', [False, True])
def test_kernel_equals_projection_and_eq18(params, small):
    p = params.replace(kinematics='small_lambda' if small else 'exact')
    pv = pack(p)
    for theta, v, w, u in STATES:
        for mode, s in ((SLIP_POS, 1.0), (SLIP_NEG, -1.0)):
            q, qd = np.array([0.0, theta]), np.array([v, w])
            xdd, lam = kkt_accelerations(q, qd, u, p, s, small)
            qdd17 = projected_accelerations(q, qd, u, p, s, small)
            qdd18 = explicit_accelerations(q, qd, u, p, s, small)
            vdot, wdot, n, f, _fr, _pi, _pd = accelerations(mode, np.array([0, theta, v, w]),
                                                            u, pv)
            np.testing.assert_allclose([vdot, wdot], xdd[[0, 3]], rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(qdd17, xdd[[0, 3]], rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(qdd18, xdd[[0, 3]], rtol=1e-9, atol=1e-9)
            # Eq. 7: N = (M + m) g + m y2dd; friction is -s mu N
            assert n == pytest.approx((p.M + p.m) * p.g + p.m * xdd[2], rel=1e-9, abs=1e-9)
            assert f == pytest.approx(-s * p.mu * n, rel=1e-12, abs=1e-12)


def test_printed_eq18_differs_exactly_by_the_gravity_sign():
    p = BoardParams()
    q, qd = np.array([0.0, 1.0]), np.array([0.1, 20.0])
    good = explicit_accelerations(q, qd, 0.3, p, 1.0)
    bad = explicit_accelerations(q, qd, 0.3, p, 1.0, printed_sign=True)
    assert not np.allclose(good, bad)
    vdot, wdot, *_ = accelerations(SLIP_POS, np.array([0.0, 1.0, 0.1, 20.0]), 0.3,
                                   pack(p.replace(gravity_sign_erratum=True)))
    np.testing.assert_allclose([vdot, wdot], bad, rtol=1e-10)


def test_stick_mode_needs_the_friction_of_the_momentum_change():
    # at rest the floor must supply the rate of change of the system's horizontal momentum
    p = BoardParams()
    pv = pack(p)
    y = np.array([0.0, 0.7, 0.0, 25.0])
    vdot, wdot, n, f, f_req, *_ = accelerations(STICK, y, 0.3, pv)
    h = 1e-7
    # horizontal momentum P(theta, omega) = m xi'(theta) omega with v = 0
    from kf_board_ros.model.kinematics import rod_point
    def momentum(th, om):
        return p.m * rod_point(th, p.r, p.l, 1.0, p.slider_angle, False)[1] * om
    dpdt = (momentum(0.7 + y[3] * h, 25.0 + wdot * h) - momentum(0.7 - y[3] * h, 25.0 - wdot * h)
            ) / (2 * h)
    assert vdot == 0.0
    assert f_req == pytest.approx(dpdt, rel=1e-6)
    assert f == f_req
