"""The paper's stated trends, measured by the code (Sec. 3.1 Fig. 10-11, Sec. 3.3 Fig. 20).

Where the corrected model (gravity sign fixed, stick-slip, contact loss) departs from the
paper, the test pins what it does; README 'Physics notes' says where and why.
"""
import math

import numpy as np
import pytest

from kf_board_ros.model.params import BoardParams
from kf_board_ros.model.sweep import metrics_table, sweep

TORQUES = np.array([0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.5, 0.6, 0.8, 1.0])


@pytest.fixture(scope='module')
def torque_sweeps():
    return {policy: metrics_table(sweep(BoardParams(contact_loss=policy), 'torque', TORQUES,
                                        t_end=8.0, settle=3.0), 'torque')
            for policy in ('free', 'literal')}


def test_gait_frequency_grows_in_proportion_to_torque(torque_sweeps):
    f = torque_sweeps['free']['gait_frequency']
    assert np.all(np.diff(f) > 0)
    slope, icpt = np.polyfit(TORQUES, f, 1)
    resid = f - (slope * TORQUES + icpt)
    assert np.max(np.abs(resid)) < 0.02 * f.max()        # nearly proportional
    assert 13.0 < slope < 17.0                            # ~15 Hz per N m (d_c-dominated)


def test_board_does_not_move_at_low_torque():
    tab = metrics_table(sweep(BoardParams(), 'torque', [0.1, 0.12], t_end=6.0, settle=3.0),
                        'torque')
    assert np.all(np.abs(tab['displacement_per_cycle']) < 1e-9)
    assert np.all(tab['stick_fraction'] == 1.0)


def test_displacement_per_cycle_rises_then_falls(torque_sweeps):
    for policy, max_drop in (('literal', 0.15), ('free', 1.0)):
        d = torque_sweeps[policy]['displacement_per_cycle']
        k = int(np.argmax(d))
        assert 0 < k < len(d) - 1, policy                 # an interior maximum
        assert 0.3 <= TORQUES[k] <= 0.45
        assert np.all(np.diff(d[:k + 1]) > 0)             # rises up to it
        drop = 1 - d[-1] / d[k]
        assert 0.0 < drop < max_drop, (policy, drop)
    # 'literal' (friction acting with N < 0) falls slightly, as the paper says; without
    # friction in the air ('free', the default) it falls steeply: the departure is physical
    drop_free = 1 - torque_sweeps['free']['displacement_per_cycle'][-1] / np.max(
        torque_sweeps['free']['displacement_per_cycle'])
    assert drop_free > 0.4


def test_average_velocity_rises_with_torque(torque_sweeps):
    for policy in ('free', 'literal'):
        assert np.all(np.diff(torque_sweeps[policy]['average_velocity']) > 0), policy


def test_best_slider_angle_exists_and_grows_with_torque():
    angles = np.radians(np.arange(15.0, 76.0, 2.5))
    best = []
    for u in (0.3, 0.4, 0.5):
        tab = metrics_table(sweep(BoardParams(torque=u), 'slider_angle', angles, t_end=8.0,
                                  settle=3.0), 'slider_angle')
        k = int(np.argmax(tab['average_velocity']))
        assert 0 < k < len(angles) - 1
        best.append(math.degrees(angles[k]))
    assert best[0] < best[1] < best[2]
    assert 27 < best[0] < 38 and 35 < best[1] < 46 and 47 < best[2] < 60


def test_simplified_model_best_phase_is_about_minus_0_6():
    phases = np.linspace(-math.pi, math.pi, 73)
    tab = metrics_table(sweep(BoardParams.paper_simplified(), 'ellipse_phase', phases,
                              t_end=6.0, settle=2.0), 'ellipse_phase')
    d = tab['displacement_per_cycle']
    best = phases[int(np.argmax(d))]
    assert -0.8 < best < -0.4
    d0 = d[np.argmin(np.abs(phases))]
    assert np.max(d) > 1.2 * d0                          # 29.3 vs 22.7 mm
    # symmetry: shifting the vertical motion by pi mirrors the gait: d(p + pi) = -d(p)
    half = len(phases) // 2
    np.testing.assert_allclose(d[:half], -d[half:-1], rtol=1e-4, atol=3e-6)


def test_horizontal_harmonic_motion_gives_no_net_locomotion():
    # beta = 0: the normal force is constant and the motion mirror-symmetric in time
    p = BoardParams.paper_simplified().replace(ellipse_beta=0.0)
    tab = metrics_table(sweep(p, 'ellipse_phase', [0.0], t_end=6.0, settle=2.0),
                        'ellipse_phase')
    assert abs(tab['displacement_per_cycle'][0]) < 1e-6      # vs ~23 mm with beta > 0
