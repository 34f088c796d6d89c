"""The doctor's linearisation of a base fit: the fit's own residual and Jacobian, plus effects.

Checked against physics, not against the code: a latency tau shifts the mocap samples in time,
so its column is -(d prediction / d t) / sigma on the mocap rows and zero on the encoder rows;
a latency hidden in the data is found by the score test (its column explains the residual);
the effect columns are zero where a probe cannot change anything.
"""
import numpy as np
import pytest

from kf_board_ros.doctor.effects import EFFECTS
from kf_board_ros.doctor.shooting import CHANNELS, linearize, PRIOR
from kf_board_ros.ident import measurement as mm
from kf_board_ros.ident.data import prepare
from kf_board_ros.ident.fit import default_free, fit
from kf_board_ros.ident.synthetic import synthesize
from kf_board_ros.model.params import BoardParams

TRUTH = BoardParams.paper_experiment()
NOISE = {'x1': 2e-4, 'slider_x': 2e-4, 'slider_z': 2e-4, 'theta': np.radians(1.0) / np.sqrt(12)}


@pytest.fixture(scope='module')
def linearized():
    run = synthesize(TRUTH.replace(sensor_latency=0.012), 4.0, np.random.default_rng(11))
    data = prepare(run.experiment)
    free = default_free(data, TRUTH)
    base = fit(data, TRUTH, free=free, fixed_total_mass=TRUTH.M + TRUTH.m, warmup_window=None,
               window=1.0, max_nfev=10, sigma=NOISE, workers=1)
    priors = mm.priors(None, TRUTH.M + TRUTH.m)
    effects = {k: (EFFECTS[k].param, EFFECTS[k].probe(base.params))
               for k in ('sensor_latency', 'viscous_friction')}
    return data, base, linearize(data, base, priors, list(free), effects)


def test_the_rows_are_the_fit_residual_without_the_state_priors(linearized):
    data, base, lin = linearized
    keep = base.layout.channel != mm.STATE_PRIOR
    np.testing.assert_array_equal(lin.r, base.residual[keep])
    np.testing.assert_array_equal(lin.J, base.jacobian[keep])
    assert lin.names == base.columns and lin.n == base.n_data + 1
    assert np.count_nonzero(lin.channel == PRIOR) == 1
    # the prediction with states is the same data, row for row within a channel
    for i, c in enumerate(CHANNELS):
        np.testing.assert_array_equal(lin.t[lin.channel == i], lin.prediction.t[c])
        r_c = (lin.prediction.yhat[c] - lin.prediction.y[c]) / base.sigma[c]
        np.testing.assert_allclose(r_c, lin.r[lin.channel == i], atol=1e-3)
        assert lin.prediction.states[c]['mode'].size == r_c.size
    assert lin.n_params == 4 + 3 + 4 * len(base.shooting)


def test_the_latency_column_is_minus_the_time_derivative_on_the_mocap_rows(linearized):
    data, base, lin = linearized
    col = lin.effect_columns['sensor_latency']
    th = lin.channel == CHANNELS.index('theta')
    assert np.max(np.abs(col[th])) == 0.0 and np.max(np.abs(col[lin.channel == PRIOR])) == 0.0
    pred = lin.prediction
    i = CHANNELS.index('x1')
    rows = lin.channel == i
    for k in range(len(base.shooting)):
        sel = pred.window['x1'] == k
        t, y = pred.t['x1'][sel], pred.yhat['x1'][sel]
        dydt = np.gradient(y, t)
        ref = -dydt / base.sigma['x1']
        got = col[rows][sel]
        inner = slice(2, -2)
        assert np.linalg.norm(got[inner] - ref[inner]) < 0.1 * np.linalg.norm(ref[inner])


def test_a_hidden_latency_stands_out_in_the_score_test(linearized):
    """12 ms of latency the base model does not have: beyond the span of the base columns its
    column correlates with the residual far beyond noise (the score statistic, chi-square with
    one degree of freedom under no latency); viscous friction (absent) much less."""
    data, base, lin = linearized
    q, _ = np.linalg.qr(lin.J)
    rperp = lin.r - q @ (q.T @ lin.r)
    s2 = float(rperp @ rperp) / (lin.n - lin.J.shape[1])

    def score(eid):
        j = lin.effect_columns[eid]
        jp = j - q @ (q.T @ j)
        return float(jp @ rperp) ** 2 / float(jp @ jp) / s2
    lm_latency, lm_viscous = score('sensor_latency'), score('viscous_friction')
    assert lm_latency > 100.0
    assert lm_viscous < 0.2 * lm_latency
