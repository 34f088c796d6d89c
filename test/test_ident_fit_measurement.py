"""The measurement model and what FitResult exposes of the fit: residual, layout, Jacobian.

Checked against what the physics says without the code's help: a marker offset adds to its
channel only (its Jacobian column is 1 / sigma there and 0 elsewhere); the board position is a
translation symmetry (a window's x1 state moves its board and slider x samples one to one and
nothing else); a latency shifts the mocap samples in time; the free run from a window's start
state over that window is the window's own prediction.
"""
import dataclasses

import numpy as np
import pytest

from kf_board_ros.ident import measurement as mm
from kf_board_ros.ident.data import CHANNELS, prepare
from kf_board_ros.ident.errors import FitError
from kf_board_ros.ident.fit import fit, FitOptions
from kf_board_ros.ident.synthetic import synthesize
from kf_board_ros.model.params import BoardParams

TRUTH = BoardParams.paper_experiment()
NOISE = {'x1': 2e-4, 'slider_x': 2e-4, 'slider_z': 2e-4, 'theta': np.radians(1.0) / np.sqrt(12)}


@pytest.fixture(scope='module')
def fitted():
    run = synthesize(TRUTH, 4.0, np.random.default_rng(3))
    data = prepare(run.experiment)
    res = fit(data, TRUTH.replace(mu=TRUTH.mu * 1.05), free={'mu': None, 'M': None},
              fixed_total_mass=TRUTH.M + TRUTH.m, warmup_window=None, window=1.0,
              max_nfev=8, sigma=NOISE, workers=1)
    return data, res


def test_residual_and_layout_describe_every_row(fitted):
    data, res = fitted
    lay = res.layout
    assert res.residual.shape == (res.n_residuals,) and lay.n == res.n_residuals
    assert res.jacobian.shape == (res.n_residuals, res.n_params) == (lay.n, len(res.columns))
    nw = len(res.shooting)
    assert np.count_nonzero(lay.channel == mm.STATE_PRIOR) == 4 * nw
    assert np.count_nonzero(lay.channel == mm.PRIOR) == 1 == len(res.priors)
    data_rows = lay.channel >= 0
    assert np.count_nonzero(data_rows) == res.n_data
    assert np.isclose(float(res.residual[data_rows] @ res.residual[data_rows]), res.rss)
    # the rows of a channel are its training trace, in order: times and whitened residuals
    for i, c in enumerate(CHANNELS):
        tr = res.train[c]
        np.testing.assert_array_equal(lay.t[lay.channel == i], tr.t)
        np.testing.assert_allclose(res.residual[lay.channel == i] * res.sigma[c],
                                   tr.yhat - tr.y, atol=2e-6 if c != 'theta' else 2e-5)
    # window indices rise through the data rows, each window's samples inside [a, b)
    assert np.all(np.diff(lay.window[data_rows]) >= 0)
    for k, (ws, a, b, we) in enumerate(res.shooting):
        tk = lay.t[data_rows & (lay.window == k)]
        assert tk.min() >= a and tk.max() < b
    # the prior row: (M + m - weighed) / se, se = 1e-4 of the weighed mass
    total = TRUTH.M + TRUTH.m
    p = res.params
    assert np.isclose(res.residual[lay.channel == mm.PRIOR][0],
                      (p.M + p.m - total) / (1e-4 * total))


def test_jacobian_of_an_offset_and_of_the_board_position_is_what_the_physics_says(fitted):
    data, res = fitted
    lay, J = res.layout, res.jacobian
    col = J[:, res.columns.index('slider_offset_x')]
    sx = lay.channel == CHANNELS.index('slider_x')
    np.testing.assert_allclose(col[sx], 1.0 / res.sigma['slider_x'], rtol=1e-5)
    np.testing.assert_allclose(col[~sx], 0.0, atol=1e-6 / res.sigma['slider_x'])
    assert not res.relative[res.columns.index('slider_offset_x')]
    assert res.relative[res.columns.index('mu')] and res.relative[res.columns.index('M')]
    k = len(res.shooting) // 2
    col = J[:, res.columns.index(f'window{k}.x1')]
    moved = (lay.window == k) & ((lay.channel == 0) | sx)
    np.testing.assert_allclose(col[moved] * np.where(sx, res.sigma['slider_x'],
                                                     res.sigma['x1'])[moved], 1.0, rtol=1e-4)
    others = (lay.channel >= 0) & ~moved
    assert np.max(np.abs(col[others])) < 1e-3


def test_jacobian_column_of_a_parameter_matches_the_measurement_model(fitted):
    """d r / d ln mu from the exposed Jacobian vs a difference of the measurement model's own
    predictions at the fitted window states."""
    data, res = fitted
    windows = mm.windows_from_spans(data, res.shooting)
    terms = mm.priors(None, TRUTH.M + TRUTH.m)

    def r_at(p):
        pred = mm.predict_windows(data, p, windows, res.window_states, res.measurement,
                                  rtol=res.stats_rtol)
        return mm.residual(pred, res.sigma, p, terms)
    r0 = r_at(res.params)
    keep = res.layout.channel != mm.STATE_PRIOR
    np.testing.assert_allclose(r0, res.residual[keep], atol=1e-3)
    h = 1e-4
    col = (r_at(res.params.replace(mu=res.params.mu * np.exp(h))) - r0) / h
    ref = res.jacobian[keep, res.columns.index('mu')]
    assert np.linalg.norm(col - ref) < 0.02 * np.linalg.norm(ref)


def test_free_run_over_a_window_is_the_window_prediction(fitted):
    data, res = fitted
    windows = mm.windows_from_spans(data, res.shooting)
    pred = mm.predict_windows(data, res.params, windows, res.window_states, res.measurement,
                              rtol=res.rtol)
    k = 1
    w = windows[k]
    y0 = mm.model_state(res.window_states[k], res.measurement)
    run = mm.free_run(data.segment(data.t_start, w.b), res.params, res.measurement, w.ws, y0,
                      res.rtol)
    sp = pred.spans[k]
    for c in CHANNELS:
        sel = run[c].t >= w.a
        np.testing.assert_array_equal(run[c].t[sel], sp.t[c])
        np.testing.assert_allclose(run[c].yhat[sel], sp.yhat[c], atol=1e-7)


def test_latency_shifts_the_mocap_samples_only():
    """A mocap sample stamped t sees the board at t - tau (the trajectory on a fine grid,
    interpolated); the encoder is not shifted."""
    from kf_board_ros.model.simulator import simulate
    run = synthesize(TRUTH, 2.0, np.random.default_rng(4))
    data = prepare(run.experiment)
    windows, states = mm.shooting_windows(data, 1.0, 0.02)
    base = mm.predict_windows(data, TRUTH, windows, states, {})
    tau = 0.01
    late = mm.predict_windows(data, TRUTH, windows, states, {'sensor_latency': tau})
    np.testing.assert_array_equal(late.yhat['theta'], base.yhat['theta'])
    w = windows[0]
    grid = np.linspace(0.0, w.we - w.ws, 20001)
    tr = simulate(TRUTH, w.we - w.ws, t_out=grid, rtol=1e-9,
                  y0=mm.model_state(states[0], mm.measurement({}, TRUTH)))
    sel = late.window['x1'] == 0
    t_seen = np.clip(late.t['x1'][sel] - tau - w.ws, 0.0, None)
    np.testing.assert_allclose(late.yhat['x1'][sel], np.interp(t_seen, grid, tr.x1), atol=2e-7)
    assert np.max(np.abs(late.yhat['x1'] - base.yhat['x1'])) > 1e-4


def test_fit_options_are_one_typed_object():
    with pytest.raises(FitError, match='window'):
        FitOptions(window=0.01)
    opts = FitOptions(window=2.0, max_nfev=3)
    assert dataclasses.replace(opts, rtol=1e-8).window == 2.0
    run = synthesize(TRUTH, 2.0, np.random.default_rng(5))
    with pytest.raises(TypeError):
        fit(prepare(run.experiment), TRUTH, free={}, options=opts, no_such_option=1)
    with pytest.raises(FitError, match='total mass'):
        mm.priors(None, -1.0)


def test_the_synthetic_effort_follows_the_motor_law():
    """joint effort = k u (1 - k_c omega) - k_w omega: at one command level a line in the
    crank rate with intercept k u and slope -(k_w + k u k_c) (fast-decay PWM and back-EMF)."""
    k, k_c, k_w = 1.2, 0.01, 0.002
    p = TRUTH.replace(torque_gain=k, motor_speed_drop=k_c, motor_torque_speed=k_w)
    crank = synthesize(p, 2.0, np.random.default_rng(6)).experiment.crank
    slope, intercept = np.polyfit(crank.velocity, crank.effort, 1)
    u = k * p.torque
    assert abs(intercept / u - 1) < 1e-3
    assert abs(slope / -(k_w + u * k_c) - 1) < 2e-2
    # the stepper the lab's truth board and the emulators report from: the same law
    from kf_board_ros.model.simulator import BoardStepper
    w = 12.0
    stepper = BoardStepper(p, y0=np.array([0.0, 0.0, 0.0, w, 0.0, 0.0]))
    assert stepper.applied_torque == pytest.approx(u * (1 - k_c * w) - k_w * w, rel=1e-12)
