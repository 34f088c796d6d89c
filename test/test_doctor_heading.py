"""Several takes jointly, one with the board turned around (issue 11, "Several takes").

A floor slope turns with the floor (its sign flips in the board frame of a turned board), a
direction-dependent friction turns with the board: one heading cannot tell them apart (a
reported tie at best), two can. The joint measurement model (kf_board_ros.ident.measurement:
takes on one time axis, offsets and window states per take, the heading from the board yaw,
the floor slope's sign per take) is tested on its own, then the ``doctor`` executable runs
blind on bags of the alternative truth (kf_board_ros.doctor.alt_truth: its own equations, a
fixed-step RK4 at 20 us, its own sensor model: no inverse crime) with two 5 s takes, the
second turned around, and must name the truth's effect, never the other.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from kf_board_ros.doctor.alt_truth import HEADING_TRUTHS, make_alt_takes, turned_around, \
    verdict, write_trial
from kf_board_ros.doctor.cli import main
from kf_board_ros.doctor.doctor import prepare_takes, separating_experiment
from kf_board_ros.doctor.trials import START
from kf_board_ros.ident import measurement as mm
from kf_board_ros.ident.errors import DataError
from kf_board_ros.ident.synthetic import SensorModel, synthesize
from kf_board_ros.model.params import to_ros_yaml

TAKE_S = 5.0


def _yaw_quat(yaw: float, n: int) -> np.ndarray:
    return np.tile([0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)], (n, 1))


def test_board_yaw_and_headings():
    assert mm.board_yaw(_yaw_quat(0.3, 5)) == pytest.approx(0.3)
    assert mm.board_yaw(_yaw_quat(math.pi - 0.01, 5)) == pytest.approx(math.pi - 0.01)
    assert math.isnan(mm.board_yaw(np.zeros((4, 4))))        # no valid quaternion
    h = mm.headings([0.2, 0.2 + math.pi, 0.1, math.nan])
    assert h == [(1, 'yaw'), (-1, 'yaw'), (1, 'yaw'), (1, 'assumed')]
    assert mm.headings([0.0, 0.0], given=[None, -1])[1] == (-1, 'given')
    with pytest.raises(DataError, match='sideways|neither'):
        mm.headings([0.0, math.pi / 2])
    with pytest.raises(DataError, match='heading must be'):
        mm.headings([0.0], given=[2])


def test_joined_takes_mirror_the_turned_board_and_keep_windows_apart():
    p = START.replace(floor_slope=0.02)
    exp = synthesize(p, 4.0, np.random.default_rng(5)).experiment
    data = prepare_takes([exp, turned_around(exp)])
    a, b = data.takes
    assert (a.heading, b.heading) == (1, -1) and b.heading_from == 'yaw'
    assert abs(math.degrees(b.yaw)) == pytest.approx(180.0)
    assert b.t_lo - a.t_hi == pytest.approx(mm.TAKE_GAP)
    # the turned take, mirrored back into the board frame, is the same board motion
    n = exp.board.stamp.size
    np.testing.assert_allclose(data.x1[n:], data.x1[:n])
    np.testing.assert_allclose(data.sx[n:], data.sx[:n])
    # the floor turns with the floor: the slope's sign flips in the turned take only
    assert mm.take_params(data, p, a.t_lo + 1).floor_slope == pytest.approx(0.02)
    assert mm.take_params(data, p, b.t_lo + 1).floor_slope == pytest.approx(-0.02)
    assert mm.take_params(data, p.replace(floor_slope=0.0), b.t_lo + 1) \
        .replace(mu_backward_delta=0.03).mu_backward_delta == 0.03
    # offsets per take
    meas = {'slider_offset_x': 1.0, 'slider_offset_z': 2.0, 'encoder_offset': 3.0,
            'sensor_latency': 0.0, 'encoder_offset@1': 4.0}
    assert mm.take_measurement(meas, 1)['encoder_offset'] == 4.0
    assert mm.take_measurement(meas, 1)['slider_offset_x'] == 1.0
    assert mm.take_offset_names(data) == [f'{n}@1' for n in mm.MEASUREMENT_PARAMS]
    # no shooting window spans two takes
    windows, _ = mm.shooting_windows(data, 1.5, 0.005)
    for w in windows:
        k = mm.take_indices(data, data.tb[w.samples.board])
        assert k.min() == k.max()
    assert {mm.take_index(data, w.a) for w in windows} == {0, 1}
    # one recording stays one recording
    assert prepare_takes([exp]).takes == ()


def test_joint_prediction_uses_the_take_slope():
    """The one measurement model predicts each take with its own slope sign: the truth's
    parameters predict both takes of a sloped floor to the noise, the slope's sign per take
    flipped they do not."""
    p = START.replace(floor_slope=0.02)
    rng = np.random.default_rng(9)
    ideal = SensorModel.ideal()
    exp_a = synthesize(p, 3.0, rng, sensors=ideal).experiment
    exp_b = synthesize(p.replace(floor_slope=-0.02), 3.0, rng, sensors=ideal).experiment
    data = prepare_takes([exp_a, turned_around(exp_b)])
    windows, states = mm.shooting_windows(data, 1.5, 0.005)
    sigma = {'x1': 2e-4, 'slider_x': 2e-4, 'slider_z': 2e-4, 'theta': math.radians(1) / 3.5}
    meas = {'slider_offset_x': 0.0, 'slider_offset_z': 0.0, 'encoder_offset': 0.0,
            'sensor_latency': 0.0}

    def rss(params):
        pred = mm.predict_windows(data, params, windows, states, meas, rtol=1e-8)
        return float(np.mean(pred.residual(sigma) ** 2))
    # window states from local fits of the data: near, not at, the truth's
    good = rss(p)
    assert good < 20.0
    assert rss(p.replace(floor_slope=0.0)) > 10 * good
    assert rss(p.replace(floor_slope=-0.02)) > 10 * good


def test_cli_heading_count_must_match(capsys):
    assert main(['a_bag', 'b_bag', '--heading', '+1', '--quiet']) == 2
    assert 'heading' in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(['a_bag', '--heading', 'sideways'])


def test_advice_for_the_tie_knows_the_turned_take():
    pair = ['floor_slope', 'direction_dependent_friction']
    assert 'turned around' in separating_experiment(pair, {})
    assert 'turned around' not in separating_experiment(pair, {'turned_around': True})


def run_two_headings(tmp_path, name: str, seed: int) -> tuple[dict, list]:
    """Two takes of one drawn truth, the second turned around, as bags; the doctor run blind
    on both bags (the heading from the board poses only)."""
    takes = make_alt_takes(name, np.random.default_rng(seed), duration=TAKE_S)
    argv = []
    for k, trial in enumerate(takes):
        argv += write_trial(trial, tmp_path, f'{name}{k}')
    params = tmp_path / 'start.yaml'
    params.write_text(to_ros_yaml(START))
    out = tmp_path / f'{name}_out'
    assert main(argv + ['--params', str(params), '--out', str(out), '--quiet',
                        '--no-plots']) == 0
    assert '## Takes (fitted jointly)' in (out / 'report.md').read_text()
    return json.loads((out / 'report.json').read_text()), takes


@pytest.mark.slow
@pytest.mark.parametrize('name,seed', [('floor_slope', 2), ('direction_dependent', 2)])
def test_two_headings_name_slope_and_asymmetry_apart(tmp_path, name, seed):
    rep, takes = run_two_headings(tmp_path, name, seed)
    spec = HEADING_TRUTHS[name]
    info = (f'{name} {takes[0].drawn}: cause {rep["cause"]}, ties '
            f'{rep["equally_explained_by"]}, ranking '
            f'{[(r["effect"], round(r["delta_bic"])) for r in rep["ranking"]]}, '
            f'reasons {rep["reasons"]}')
    # the rule: the right cause, a reported tie, or unexplained; never the wrong one
    assert verdict(spec, rep) in ('right', 'unexplained', 'none'), info
    # and the turned take resolves the pair: the truth's effect, the other not tied to it
    right = spec.right[0]
    other = ({'floor_slope', 'direction_dependent_friction'} - {right}).pop()
    assert rep['cause'] == right, info
    assert other not in rep['equally_explained_by'], info
    assert rep['extended']['heldout_rmse_m'] < rep['baseline']['heldout_rmse_m']
    # which takes, their headings from the board poses, per take fit and held-out RMSE
    assert [t['heading'] for t in rep['takes']] == [1, -1]
    assert {t['heading_from'] for t in rep['takes']} == {'yaw'}
    for t in rep['takes']:
        assert t['source'].endswith('_bag')
        for part in ('baseline', 'extended'):
            assert t['fit_rmse'][part]['x1'] > 0
            assert t['heldout_rmse'][part]['x1'] > 0
