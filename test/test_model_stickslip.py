"""Stick-slip and loss of contact: the board sticks exactly, breaks away above mu_s N, and
contact loss is detected and handled by the chosen policy."""
import math

import numpy as np
import pytest

from kf_board_ros.model.dynamics import FLIGHT, SLIP_NEG, SLIP_POS, STICK
from kf_board_ros.model.errors import ContactLostError
from kf_board_ros.model.params import BoardParams
from kf_board_ros.model.simulator import BoardStepper, simulate

# crank held still (prescribed zero speed): only the floor slope pushes the board
HELD = dict(crank_drive='speed', crank_speed=0.0, mechanism='slider_crank')

def test_board_pushed_below_mu_s_n_does_not_move_at_all():
    mu_s = 0.3
    beta = math.atan(mu_s) * 0.999                     # push = 99.9 % of mu_s N
    traj = simulate(BoardParams(mu=0.2, mu_s=mu_s, floor_slope=-beta, **HELD), 2.0)
    assert np.all(traj.x1 == 0.0) and np.all(traj.v == 0.0)
    assert np.all(traj.mode == STICK)
    # the friction it needs is the push, below mu_s N
    assert np.all(np.abs(traj.friction) <= mu_s * traj.normal)

def test_above_mu_s_n_it_slides_with_the_kinetic_acceleration():
    mu_k, mu_s = 0.2, 0.3
    beta = math.atan(mu_s) * 1.01
    p = BoardParams(mu=mu_k, mu_s=mu_s, floor_slope=-beta, **HELD)
    traj = simulate(p, 1.0)
    a = p.g * (math.sin(beta) - mu_k * math.cos(beta))    # downhill = +x for a negative slope
    np.testing.assert_allclose(traj.x1, 0.5 * a * traj.t ** 2, rtol=1e-8, atol=1e-12)
    assert np.all(traj.mode[1:] == SLIP_POS)          # slips from the first instant

def test_static_friction_hysteresis():
    # between atan(mu_k) and atan(mu_s): at rest it stays, moving it keeps accelerating
    mu_k, mu_s = 0.2, 0.3
    beta = 0.5 * (math.atan(mu_k) + math.atan(mu_s))
    rest = simulate(BoardParams(mu=mu_k, mu_s=mu_s, floor_slope=-beta, **HELD), 1.0)
    moving = simulate(BoardParams(mu=mu_k, mu_s=mu_s, floor_slope=-beta, v_0=0.01, **HELD), 1.0)
    assert np.all(rest.x1 == 0.0)
    assert np.all(np.diff(moving.v) > 0)

def test_sliding_board_stops_and_sticks():
    # thrown uphill on a gentle slope it decelerates, stops at the analytic time and stays
    mu, beta, v0 = 0.3, 0.05, 0.5
    p = BoardParams(mu=mu, floor_slope=beta, v_0=v0, **HELD)
    traj = simulate(p, 1.0)
    decel = p.g * (math.sin(beta) + mu * math.cos(beta))
    t_stop = v0 / decel
    ev = traj.events
    assert ev.count('velocity_zero') == 1
    assert ev.t[0] == pytest.approx(t_stop, rel=1e-9)
    assert traj.x1[-1] == pytest.approx(v0 ** 2 / (2 * decel), rel=1e-9)
    assert np.all(traj.v[traj.t > t_stop + 1e-6] == 0.0)

def test_driven_board_sticks_exactly_each_cycle():
    # the paper's Sec. 3.1 case: part of each cycle at rest (NOTES), with v == 0 exactly
    traj = simulate(BoardParams(), 5.0)
    steady = traj.t > 2.0
    stick = (traj.mode == STICK) & steady
    assert 0.005 < stick.mean() < 0.1
    assert np.all(traj.v[stick] == 0.0)
    # while stuck the friction needed is within mu_s N
    assert np.all(np.abs(traj.friction[stick]) <= 0.3 * traj.normal[stick] * (1 + 1e-9))
    # never stuck with the friction law violated while slipping
    slip = ~stick & steady & (traj.mode != FLIGHT)
    np.testing.assert_allclose(np.abs(traj.friction[slip]), 0.3 * traj.normal[slip], rtol=1e-9)

def test_higher_static_friction_lengthens_the_stick_phase():
    base = simulate(BoardParams(), 6.0)
    sticky = simulate(BoardParams(mu_s=0.45), 6.0)
    sel = base.t > 3.0
    assert (sticky.mode[sel] == STICK).mean() > 1.2 * (base.mode[sel] == STICK).mean()

def test_contact_loss_is_detected_at_u_04_not_at_u_03():
    quiet = simulate(BoardParams(torque=0.3), 6.0)
    hop = simulate(BoardParams(torque=0.4), 6.0)
    assert hop.events.count('contact_lost') > 10
    steady = hop.t > 2.0
    frac = np.mean(hop.mode[steady] == FLIGHT)
    assert 0.08 < frac < 0.14                                # about a tenth of each cycle
    assert np.all(hop.friction[hop.mode == FLIGHT] == 0.0)   # 'free': no friction in the air
    assert np.all(hop.normal[hop.mode == FLIGHT] <= 1e-9)
    assert quiet.events.count('contact_lost') == 0

def test_contact_policies():
    with pytest.raises(ContactLostError, match='contact lost'):
        simulate(BoardParams(torque=0.4, contact_loss='stop'), 6.0)
    literal = simulate(BoardParams(torque=0.4, contact_loss='literal'), 6.0)
    assert literal.events.count('contact_lost') > 10          # reported, not hidden
    assert not np.any(literal.mode == FLIGHT)
    neg = literal.normal < 0
    assert neg.any()
    # the literal model keeps "friction" mu N with N < 0: it pulls along the motion
    assert np.all(literal.friction[neg] * literal.v[neg] >= 0)

def test_stepper_in_small_pieces_matches_one_run():
    p = BoardParams()
    traj = simulate(p, 2.0, rtol=1e-10)
    st = BoardStepper(p, rtol=1e-10)
    for _ in range(2000):
        st.advance(1e-3)
    assert st.t == pytest.approx(2.0)
    assert st.x1 == pytest.approx(traj.x1[-1], abs=1e-8)
    assert st.theta == pytest.approx(traj.theta[-1], abs=1e-7)
    x2, z2 = st.slider_position()
    assert x2 == pytest.approx(traj.x2[-1], abs=1e-8)
    assert st.event_counts['velocity_zero'] >= 10
    located = []
    st2 = BoardStepper(p, rtol=1e-10)
    for _ in range(20):
        st2.advance(0.1)
        located += [t for t, kind in st2.last_events if kind == 'velocity_zero']
    ref = traj.events.t[traj.events.kind == 0]
    np.testing.assert_allclose(located, ref, atol=1e-9)    # event times, not tick times

def test_stepper_rejects_garbage_and_reports_contact_loss():
    st = BoardStepper(BoardParams(torque=0.4, contact_loss='stop'))
    with pytest.raises(Exception, match='dt'):
        st.advance(float('nan'))
    with pytest.raises(Exception, match='torque'):
        st.advance(0.01, float('inf'))
    with pytest.raises(ContactLostError):
        for _ in range(1000):
            st.advance(0.01)

@pytest.mark.parametrize('seed', range(4))
@pytest.mark.parametrize('changes', [{'mu_backward_delta': 0.01}, {'mu_backward_delta': 0.02},
                                     {'motor_torque_speed': 0.003}, {'rod_mass_fraction': 0.3}])
def test_mode_always_agrees_with_the_velocity_under_a_rippled_staircase(seed, changes):
    # regression: a slip entered at v = 0 with the wrong-sign acceleration (mu_s = mu_k, the
    # input jumping at a breakpoint) was never caught and the board ran away at metres/s
    p = BoardParams.paper_experiment().replace(M=0.118, m=0.063, mu=0.092, **changes)
    t = np.arange(0, 6, 0.01)
    base = np.where(t < 2, 0.16, np.where(t < 4, 0.2, 0.13))
    u = base + np.random.default_rng(seed).uniform(-0.0015, 0.0015, t.size)
    traj = simulate(p, 6.0, torque=(t, u), dt_out=1e-3)
    assert np.all(traj.v[traj.mode == SLIP_POS] >= -1e-12)
    assert np.all(traj.v[traj.mode == SLIP_NEG] <= 1e-12)
    assert np.all(traj.v[traj.mode == STICK] == 0.0)
    assert np.max(np.abs(traj.v)) < 0.4                 # no runaway (walking is ~0.1 m/s)



def test_a_torque_step_breaks_a_stuck_stepper_away_at_once():
    """A board stuck at rest whose next torque needs more friction than mu N at once must slip
    from that instant: the stepper resuming in its stick mode agrees with a fresh run from the
    same state (which chooses its mode), and the board moves backward first (the crank's
    spin-up pushes it back). A stale stick mode held it for 0.12 s (lab truth board)."""
    p = BoardParams.paper_experiment().replace(mu=0.075, theta_0=3.26, torque=0.0)
    st = BoardStepper(p)
    for _ in range(1000):                     # 1 s at rest: the crank settles, the board sticks
        st.advance(1e-3, 0.0)
    assert st.mode == 'stick' and st.v == 0.0
    y = st.state()
    x = []
    for _ in range(200):
        st.advance(1e-3, 0.2)
        x.append(st.x1 - y[0])
    ref = simulate(p, 0.2, t_out=np.arange(1, 201) * 1e-3, y0=y, torque=0.2, rtol=1e-10)
    assert min(x[:50]) < -1e-3                # it slipped backward within 50 ms
    np.testing.assert_allclose(x, ref.x1 - y[0], atol=2e-5)
