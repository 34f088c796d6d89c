"""The Stribeck transition from static to kinetic friction (stribeck_velocity v_s), checked
against physics: its limits (v_s -> 0 is the Coulomb model, v_s -> infinity the Coulomb model
with mu = mu_s), the energy balance, friction continuous at breakaway, the stick trend."""
import numpy as np
import pytest

from kf_board_ros.model.params import BoardParams
from kf_board_ros.model.simulator import simulate

RTOL = 1e-10
T = 4.0
# the paper's Sec. 3.2 board (mu = 0.08) with strong static friction: it sticks ~43 % of the
# time; and with a mild one: it slips through its velocity reversals
STUCK = BoardParams.paper_experiment().replace(mu_s=0.08 * 2.8)
SLIPPING = BoardParams.paper_experiment().replace(mu_s=0.08 * 1.6)


@pytest.mark.parametrize('p', [STUCK, SLIPPING], ids=['stuck', 'slipping'])
def test_small_stribeck_velocity_converges_to_the_coulomb_model(p):
    coulomb = simulate(p, T, rtol=RTOL)
    errors = [np.max(np.abs(simulate(p.replace(stribeck_velocity=vs), T, rtol=RTOL).x1
                            - coulomb.x1)) for vs in (1e-2, 1e-3, 1e-4, 1e-6)]
    assert all(b < a for a, b in zip(errors, errors[1:])), errors
    assert errors[-1] < 0.05 * errors[0] and errors[-1] < 2e-4     # below mocap resolution
    assert errors[0] > 1e-3                                        # and v_s does act


@pytest.mark.parametrize('p', [STUCK, SLIPPING], ids=['stuck', 'slipping'])
def test_large_stribeck_velocity_is_coulomb_friction_at_the_static_coefficient(p):
    """v_s far above the board's speeds (~5 cm/s): the slip friction stays at mu_s."""
    wide = simulate(p.replace(stribeck_velocity=1.0), T, rtol=RTOL)
    at_static = simulate(p.replace(mu=p.mu_static), T, rtol=RTOL)
    kinetic = simulate(p, T, rtol=RTOL)
    gap = np.max(np.abs(at_static.x1 - kinetic.x1))
    assert np.max(np.abs(wide.x1 - at_static.x1)) < 0.06 * gap


@pytest.mark.parametrize('vs', [0.002, 0.01])
def test_work_energy_balance_holds_with_the_stribeck_law(vs):
    r = simulate(STUCK.replace(stribeck_velocity=vs), T, rtol=RTOL)
    balance = r.energy - r.energy[0] - (r.work_in - r.work_diss)
    assert np.max(np.abs(balance)) < 1e-9 * max(1.0, float(r.work_in[-1]))
    assert np.all(np.diff(r.work_diss) >= -1e-12)          # friction only dissipates


def test_friction_falls_from_static_at_breakaway_instead_of_jumping():
    vs = 0.01
    r = simulate(STUCK.replace(stribeck_velocity=vs), T, rtol=RTOL)
    c = simulate(STUCK, T, rtol=RTOL)
    for run, first in ((r, 'stribeck'), (c, 'coulomb')):
        slip = (run.mode == 1) | (run.mode == 2)
        ratio = np.abs(run.friction[slip]) / run.normal[slip]
        assert np.all(ratio >= STUCK.mu - 1e-9) and np.all(ratio <= STUCK.mu_static + 1e-9)
        # the first output sample after each stick phase: just broken away (v ~ 0)
        starts = np.flatnonzero(slip[1:] & (run.mode[:-1] == 0)) + 1
        assert starts.size >= 10, first
        after = np.abs(run.friction[starts]) / run.normal[starts]
        expected = STUCK.mu_static if first == 'stribeck' else STUCK.mu
        np.testing.assert_allclose(after, expected, rtol=0.05 if first == 'stribeck' else 1e-9)


def test_a_slower_transition_lengthens_the_stick_phases():
    """More friction at low speed stops the board sooner: the stick fraction grows with v_s."""
    fractions = [np.mean(simulate(STUCK.replace(stribeck_velocity=vs), T, rtol=RTOL).mode == 0)
                 for vs in (0.0, 0.001, 0.003, 0.01)]
    assert all(b > a for a, b in zip(fractions, fractions[1:])), fractions
