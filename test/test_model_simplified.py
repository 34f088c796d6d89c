"""Sec. 3.3: the simulator's ellipse/speed-drive kernel obeys the paper's Eq. 26-34 (Eq. 27
corrected), and the printed Eq. 27 would not."""
import numpy as np

from kf_board_ros.model.dynamics import SLIP_NEG, SLIP_POS
from kf_board_ros.model.params import BoardParams
from kf_board_ros.model import simplified as S
from kf_board_ros.model.simulator import simulate


def test_kernel_reproduces_eq26_to_34_in_slip():
    for phase in (0.0, -0.6, 1.3):
        p = BoardParams.paper_simplified(phase)
        traj = simulate(p, 1.0, dt_out=1e-4, rtol=1e-11)
        slip = np.isin(traj.mode, (SLIP_POS, SLIP_NEG))
        assert slip.mean() > 0.5
        sgn = np.where(traj.mode == SLIP_POS, 1.0, -1.0)[slip]
        t = traj.t[slip]
        np.testing.assert_allclose(traj.normal[slip], S.normal_force(t, p), rtol=1e-9)
        acc = np.gradient(traj.v, traj.t)[slip]
        switch = np.r_[False, traj.mode[1:] != traj.mode[:-1]]
        near = np.convolve(switch, np.ones(5), 'same') > 0          # drop switch neighbours
        near[[0, -1]] = True                                         # and one-sided ends
        keep = ~near[slip]
        np.testing.assert_allclose(acc[keep], S.frame_acceleration(t, sgn, p)[keep],
                                   rtol=1e-4, atol=1e-3)
        # the relative motion is the prescribed one (Eq. 29-30)
        np.testing.assert_allclose(traj.x2 - traj.x1, p.ellipse_alpha * np.cos(30.0 * traj.t),
                                   atol=1e-12)
        np.testing.assert_allclose(traj.z2, p.ellipse_beta * np.cos(30.0 * traj.t + phase),
                                   atol=1e-12)


def test_printed_eq27_is_inconsistent_with_eq33():
    # with m2 x2dd = -u2 (printed), u1 of Eq. 33 would not give the frame acceleration
    p = BoardParams.paper_simplified(0.0)
    t = np.linspace(0, 0.2, 50)
    sgn = np.ones_like(t)
    u2 = S.input_u2(t, p)
    x2dd_printed = -u2 / p.m
    x2dd_path = S.frame_acceleration(t, sgn, p) - p.ellipse_alpha * 900.0 * np.cos(30.0 * t)
    assert np.max(np.abs(x2dd_printed - x2dd_path)) > 1.0
    x2dd_corrected = -S.input_u1(t, sgn, p) / p.m
    np.testing.assert_allclose(x2dd_corrected, x2dd_path, rtol=1e-9, atol=1e-9)
