"""Pulley calibration (paper Eq. 20-21) and the synthetic sensor model."""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from kf_board_ros.ident.calibration import (
    calibrate, estimate, fit_take, pulley_motion, pulley_take, TakeFit)
from kf_board_ros.ident.errors import CalibrationError, IdentError
from kf_board_ros.ident.report import encoder_resolution
from kf_board_ros.ident.synthetic import SensorModel, staircase, synthesize
from kf_board_ros.model.params import BoardParams

TRUTH = BoardParams.paper_experiment().replace(M=0.127, m=0.064, mu=0.095)


def test_pulley_takes_alone_give_total_mass_and_friction_within_2_percent():
    rng = np.random.default_rng(11)
    takes = [(pulley_take(TRUTH, w, rng), w) for w in (0.03, 0.05, 0.08)]
    cal = calibrate(takes, TRUTH.g)
    total = TRUTH.M + TRUTH.m
    friction = TRUTH.mu * total * TRUTH.g
    assert abs(cal.inertial_mass / total - 1) < 0.02
    assert abs(cal.friction_force / friction - 1) < 0.02
    # the standard errors are honest: the truth is within 4 of them
    assert abs(cal.inertial_mass - total) < 4 * cal.inertial_mass_se
    assert abs(cal.friction_force - friction) < 4 * cal.friction_force_se
    assert cal.friction_coefficient(total) == pytest.approx(TRUTH.mu, rel=0.02)
    assert len(cal.takes) == 3 and all(t.n > 50 for t in cal.takes)


def test_two_takes_solve_eq21_exactly_without_noise():
    rng = np.random.default_rng(0)
    takes = [(pulley_take(TRUTH, w, rng, sensors=SensorModel.ideal()), w) for w in (0.03, 0.07)]
    cal = calibrate(takes, TRUTH.g)
    assert cal.inertial_mass == pytest.approx(TRUTH.M + TRUTH.m, rel=1e-6)
    assert cal.friction_force == pytest.approx(TRUTH.mu * (TRUTH.M + TRUTH.m) * TRUTH.g,
                                               rel=1e-5)
    assert cal.inertial_mass_se < 1e-6 * cal.inertial_mass


def test_a_pulley_measures_the_inertial_mass_wheels_included():
    board = TRUTH.replace(wheel_inertia=0.02)
    rng = np.random.default_rng(3)
    cal = calibrate([(pulley_take(board, w, rng), w) for w in (0.03, 0.06)], board.g)
    assert cal.inertial_mass == pytest.approx(board.M + board.m + 0.02, rel=0.02)
    assert abs(cal.inertial_mass - (board.M + board.m)) > 0.01


def test_take_acceleration_matches_the_model():
    t = np.linspace(0, 0.6, 73)
    x = pulley_motion(TRUTH, 0.05, t - 0.1)
    fit = fit_take((t + 50.0, x), 0.05)
    m_tot = TRUTH.M + TRUTH.m + 0.05
    a = (0.05 * TRUTH.g - TRUTH.mu * (TRUTH.M + TRUTH.m) * TRUTH.g) / m_tot
    assert fit.acceleration == pytest.approx(a, rel=1e-6)
    assert fit.t_release == pytest.approx(0.1, abs=1e-4)


@pytest.mark.parametrize('takes, match', [
    ([TakeFit(0.05, 1.0, 0.01, 0.0, 1e-4, 100)], 'at least two'),
    ([TakeFit(0.05, 1.0, 0.01, 0.0, 1e-4, 100), TakeFit(0.05, 1.1, 0.01, 0.0, 1e-4, 100)],
     'must differ'),
])
def test_eq21_bad_take_sets(takes, match):
    with pytest.raises(CalibrationError, match=match):
        estimate(takes)


def test_bad_takes_are_named_errors():
    with pytest.raises(CalibrationError, match='does not overcome'):
        pulley_motion(TRUTH, 0.005, np.linspace(0, 1, 10))
    t = np.linspace(0, 1, 100)
    with pytest.raises(CalibrationError, match='no pull recorded'):
        fit_take((t, np.zeros(100)), 0.05, label='still')
    with pytest.raises(CalibrationError, match='not strictly increasing'):
        fit_take((t[::-1], t ** 2), 0.05)
    with pytest.raises(CalibrationError, match='usable samples'):
        fit_take((t[:5], t[:5]), 0.05)
    with pytest.raises(CalibrationError, match='hanging mass'):
        fit_take((t, t ** 2), -1.0)
    with pytest.raises(CalibrationError, match='hanging mass'):
        fit_take((t, t ** 2), float('nan'))
    # a walking experiment is not a pulley take
    walk = synthesize(TRUTH, 2.0, np.random.default_rng(0)).experiment
    with pytest.raises(CalibrationError, match='not a uniformly accelerated pull'):
        fit_take(walk, 0.05)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=0,
                max_size=60), st.floats(min_value=-1, max_value=1))
def test_garbage_takes_give_a_take_fit_or_a_clear_error(values, mass):
    x = np.array(values, dtype=float)
    t = np.arange(x.size) / 120.0
    try:
        fit = fit_take((t, x), mass)
    except CalibrationError:
        return
    assert math.isfinite(fit.acceleration) and fit.acceleration > 0


# --------------------------------------------------------------------------- sensor model
def test_synthetic_sensors_look_like_the_real_ones():
    params = BoardParams.paper_experiment().replace(sensor_latency=0.008)
    sensors = SensorModel()
    run = synthesize(params, 3.0, np.random.default_rng(5), sensors=sensors, t0=1000.0)
    exp = run.experiment
    d = np.diff(exp.board.stamp)
    assert np.median(d) == pytest.approx(1 / 120, rel=0.01)
    n_full = int(3.0 * 120)
    assert 0 < n_full - len(exp.board) <= 0.01 * n_full + 1          # a few dropped frames
    assert 1e-4 < np.std(d[d < 0.012] - 1 / 120) < 6e-4                # stamp jitter ~0.3 ms
    # board y is marker offset + noise only: 0.2 mm noise
    assert np.std(exp.board.position[:, 1]) == pytest.approx(2e-4, rel=0.15)
    assert np.mean(exp.board.position[:, 2]) == pytest.approx(0.06, abs=1e-4)
    # encoder: 100 Hz, whole degrees
    assert np.median(np.diff(exp.crank.stamp)) == pytest.approx(0.01, rel=1e-6)
    deg = np.degrees(exp.crank.position)
    assert np.allclose(deg, np.round(deg), atol=1e-9)
    assert encoder_resolution(exp.crank.position) == pytest.approx(math.radians(1.0))
    assert encoder_resolution(exp.crank.position + 1e-4 * np.arange(len(exp.crank))) == 0.0
    # the mocap stamps lag the truth by the latency: compare with the truth at the stamp
    i = np.searchsorted(run.truth.t, exp.board.stamp - 1000.0 - 0.008)
    ok = i < run.truth.t.size
    lagged = np.abs(run.truth.t[i[ok]] - (exp.board.stamp[ok] - 1000.0 - 0.008))
    assert np.median(lagged) < 1e-3
    # torque command log: constant at params.torque
    assert np.all(exp.torque_command.value == params.torque)


def test_staircase_command_and_bad_sensor_models():
    tu, uu = staircase([0.15, 0.2, 0.17], 2.0)
    run = synthesize(BoardParams.paper_experiment(), 5.0, np.random.default_rng(1),
                     torque=(tu, uu))
    cmd = run.experiment.torque_command
    assert set(np.round(cmd.value, 6)) == {0.15, 0.2, 0.17}
    assert run.truth.torque[-1] == pytest.approx(0.17)
    with pytest.raises(IdentError, match='mocap_rate'):
        SensorModel(mocap_rate=0.0)
    with pytest.raises(IdentError, match='drop'):
        SensorModel(mocap_drop_fraction=0.9)
    with pytest.raises(IdentError, match='duration'):
        synthesize(BoardParams(), -1.0, np.random.default_rng(0))
    with pytest.raises(IdentError, match='torque profile'):
        synthesize(BoardParams(), 1.0, np.random.default_rng(0), torque=([0.5, 0.1], [1, 2]))


def test_take_end_found_when_the_mass_lands():
    # accelerate for 0.6 s after release at 0.1 s, then the mass lands: friction stops the board
    t = np.arange(0.0, 1.4, 1 / 120)
    a = 0.8
    t_land = 0.7
    v_land = a * (t_land - 0.1)
    decel = TRUTH.mu * TRUTH.g * 1.5
    x = np.where(t < t_land, 0.5 * a * np.maximum(t - 0.1, 0) ** 2, 0.0)
    after = t >= t_land
    tau = np.minimum(t[after] - t_land, v_land / decel)
    x[after] = 0.5 * a * (t_land - 0.1) ** 2 + v_land * tau - 0.5 * decel * tau ** 2
    x += 2e-4 * np.random.default_rng(0).standard_normal(t.size)
    fit = fit_take((t + 10.0, x), 0.05)
    assert fit.acceleration == pytest.approx(a, rel=0.02)
    with pytest.raises(CalibrationError, match='not a uniformly accelerated pull|parabola'):
        fit_take((t + 10.0, x), 0.05, end=1.4)


def test_calibration_priors_see_the_takes_as_the_parabola_fit_does():
    """Viscous friction bends a pull: Eq. 21 on parabola fits then reports a biased M_c and F.
    The priors compare the recording with the same estimator applied to the model's pulls."""
    rng = np.random.default_rng(12)
    still = TRUTH.replace(wheel_inertia=0.02)
    cal = calibrate([(pulley_take(still, w, rng), w) for w in (0.05, 0.08)], still.g)
    m_c, force = cal.model_estimate(still)               # no viscous friction: exactly Eq. 20
    assert m_c == pytest.approx(still.M + still.m + 0.02, rel=1e-9)
    assert force == pytest.approx(still.mu * (still.M + still.m) * still.g, rel=1e-9)
    sticky = TRUTH.replace(viscous_friction=0.45)
    cal = calibrate([(pulley_take(sticky, w, rng, duration=0.6), w) for w in (0.05, 0.08)],
                    sticky.g)
    naive = sticky.M + sticky.m
    assert abs(cal.inertial_mass - naive) > 10 * cal.inertial_mass_se   # biased by the drag
    m_c, force = cal.model_estimate(sticky)
    assert abs(m_c - cal.inertial_mass) < 4 * cal.inertial_mass_se
    assert abs(force - cal.friction_force) < 4 * cal.friction_force_se
    # a take the board cannot make in the model (static friction too high) gives no pull
    assert cal.takes[0].model_acceleration(sticky.replace(mu_s=2.0)) == 0.0
