"""Grey-box identification on synthetic experiments (truth at rtol 1e-11, full sensor model)."""
import dataclasses
import json

import numpy as np
import pytest

from kf_board_ros.ident.calibration import calibrate, pulley_take
from kf_board_ros.ident.data import prepare
from kf_board_ros.ident.errors import DataError, FitError
from kf_board_ros.ident.fit import fit
from kf_board_ros.ident.pipeline import identify
from kf_board_ros.ident.report import report_dict, write
from kf_board_ros.ident.synthetic import staircase, synthesize
from kf_board_ros.model.params import BoardParams, load_params
from kf_board_ros.model.simulator import simulate

START = BoardParams.paper_experiment()          # the starting values of every fit
BASE = ('M', 'm', 'u', 'mu')


def _truth_value(truth: BoardParams, name: str) -> float:
    return truth.torque_gain * truth.torque if name == 'u' else getattr(truth, name)


def _check_recovery(report: dict, truth: BoardParams, names=BASE, tol=0.02):
    for name in names:
        value = report['params'][name]
        true = _truth_value(truth, name)
        assert abs(value / true - 1) < tol, f'{name}: {value} vs truth {true}'
        lo, hi = report['intervals'][name]
        assert lo <= true <= hi, f'{name}: 95 % interval [{lo}, {hi}] misses truth {true}'


@pytest.fixture(scope='module')
def calibrated():
    """Truth drawn away from the start (+12 %, -10 %, +8 %, +15 %), pulley calibration."""
    truth = START.replace(M=START.M * 1.12, m=START.m * 0.90, torque=START.torque * 1.08,
                          mu=START.mu * 1.15)
    rng = np.random.default_rng(21)
    run = synthesize(truth, 7.0, rng)
    cal = calibrate([(pulley_take(truth, w, rng), w) for w in (0.03, 0.06)], truth.g)
    ident = identify(run.experiment, START, calibration=cal)
    return truth, ident, report_dict(ident)


def test_calibrated_fit_recovers_m_m_u_mu_within_2_percent_and_intervals_cover(calibrated):
    truth, ident, report = calibrated
    _check_recovery(report, truth)
    assert report['warnings'] == []
    for name in BASE:       # the start really was away from the truth
        assert abs(_truth_value(START, name) / _truth_value(truth, name) - 1) > 0.05
    assert report['scale']['identifiable'] is True
    assert not [d for d in report['unidentifiable'] if d['kind'] == 'scale']
    assert ident.fit.simulation_failures == 0


def test_calibrated_fit_measures_offsets_and_scores_held_out(calibrated):
    truth, ident, report = calibrated
    meas = report['measurement']
    # default SensorModel: slider marker x relative to the board marker 0.006 - 0.04 m,
    # slider marker 0.012 m above the slider centre (the crank axis is at z = 0)
    assert meas['slider_offset_x'] == pytest.approx(0.006 - 0.04, abs=2e-4)
    assert meas['slider_offset_z'] == pytest.approx(0.012, abs=2e-4)
    assert report['sigma']['slider_x'] == pytest.approx(2e-4, rel=0.25)
    for channel in ('x1', 'slider_x', 'theta'):
        assert report['fit_percent']['heldout'][channel] > 90.0
        assert report['fit_percent']['train'][channel] > 90.0
    assert report['heldout_rmse_m'] < 2e-3
    # residual noise estimates are the sensor noise: 0.2 mm board, 1 deg / sqrt(12) encoder
    assert report['sigma']['x1'] == pytest.approx(2e-4, rel=0.25)
    assert report['sigma']['theta'] == pytest.approx(np.radians(1) / np.sqrt(12), rel=0.25)
    json.dumps(report, allow_nan=False)
    corr = np.array(report['correlations']['matrix'])
    assert np.allclose(np.diag(corr), 1.0)


def test_written_outputs_load_and_run_in_the_simulator(calibrated, tmp_path):
    truth, ident, _ = calibrated
    report = write(ident, tmp_path / 'out')
    params = load_params(tmp_path / 'out' / 'identified.yaml')
    assert params.M == pytest.approx(report['params']['M'])
    assert params.mu == pytest.approx(report['params']['mu'])
    tr = simulate(params, 2.0)
    tt = simulate(truth, 2.0)
    assert tr.x1[-1] == pytest.approx(tt.x1[-1], rel=0.05)
    on_disk = json.loads((tmp_path / 'out' / 'report.json').read_text())
    assert set(BASE) <= set(on_disk['params']) and set(BASE) <= set(on_disk['intervals'])
    assert (tmp_path / 'out' / 'fit.png').stat().st_size > 1000
    assert 'Identifiability' in (tmp_path / 'out' / 'report.md').read_text()


def test_staircase_torque_with_known_total_mass_recovers_the_gain():
    truth = START.replace(M=0.102, m=0.066, mu=0.07, torque_gain=0.9)
    tu, uu = staircase([0.17, 0.21, 0.19], 2.0)
    rng = np.random.default_rng(4)
    run = synthesize(truth, 6.0, rng, torque=(tu, uu))
    ident = identify(run.experiment, START, total_mass=truth.M + truth.m)
    report = report_dict(ident)
    assert 'torque_gain' in report['free'] and 'torque' not in report['free']
    assert report['params']['torque_gain'] == pytest.approx(0.9, rel=0.02)
    lo, hi = report['intervals']['torque_gain']
    assert lo <= 0.9 <= hi
    _check_recovery(report, truth, names=('M', 'm', 'mu'))
    # u = gain x the take's walking level: the time-weighted mean of the three levels over the
    # whole take (interfaces.md), one applied torque per level in u_levels
    mean_cmd = (0.17 + 0.21 + 0.19) / 3
    assert report['params']['u'] == pytest.approx(report['params']['torque_gain'] * mean_cmd,
                                                  rel=0.01)
    assert report['u_levels'] == pytest.approx(
        [report['params']['torque_gain'] * c for c in (0.17, 0.21, 0.19)])


def test_without_calibration_or_mass_the_scale_is_flagged_unidentifiable():
    truth = START.replace(M=0.1, m=0.065, torque=0.2)
    run = synthesize(truth, 4.0, np.random.default_rng(8))
    free = {'M': None, 'm': None, 'torque': None, 'mu': None, 'd_c': None, 'I': None}
    ident = identify(run.experiment, START, free=free, window=1.0, warmup_window=None,
                     max_nfev=15)
    res = ident.fit
    assert res.scale['identifiable'] is False and res.scale['anchored_by'] == []
    scale_dirs = [d for d in res.directions if d.kind == 'scale']
    assert scale_dirs, [d.text for d in res.directions]
    comps = scale_dirs[0].components
    assert {'M', 'm', 'torque', 'd_c', 'I'} <= set(comps)
    assert np.allclose(list(comps.values()), comps['M'], atol=0.05)  # a common scaling
    assert res.std['M'] == float('inf') and res.std['torque'] == float('inf')
    assert np.isfinite(res.std['mu'])   # mu is dimensionless: still determined
    # and the JSON report says it with nulls, not infinities
    report = report_dict(ident)
    json.dumps(report, allow_nan=False)
    assert report['intervals']['M'] == [None, None]
    assert any(d['kind'] == 'scale' and d['sd'] is None for d in report['unidentifiable'])


def test_fit_specification_errors_are_clear():
    run = synthesize(START, 2.0, np.random.default_rng(1))
    data = prepare(run.experiment)
    with pytest.raises(FitError, match='nonsense'):
        fit(data, START, {'nonsense': None})
    with pytest.raises(FitError, match='lo < hi'):
        fit(data, START, {'mu': (0.5, 0.1)})
    with pytest.raises(FitError, match='no default bounds'):
        fit(data, START, {'x1_0': None})
    with pytest.raises(FitError, match='window'):
        fit(data, START, window=0.0)
    with pytest.raises(FitError, match='total mass'):
        fit(data, START, fixed_total_mass=-1.0)
    with pytest.raises(FitError, match='empty'):
        fit(data, START, {}, offsets=())


def _broken(exp, **changes):
    return dataclasses.replace(exp, **changes)


def test_bad_experiments_give_errors_naming_the_stream():
    exp = synthesize(START, 2.0, np.random.default_rng(2)).experiment
    b = exp.board
    nan_stamps = b.stamp.copy()
    nan_stamps[10] = np.nan
    with pytest.raises(DataError, match='board/pose.*non-finite'):
        prepare(_broken(exp, board=dataclasses.replace(b, stamp=nan_stamps)))
    unsorted = b.stamp.copy()
    unsorted[[20, 21]] = unsorted[[21, 20]]
    with pytest.raises(DataError, match='board/pose.*not sorted'):
        prepare(_broken(exp, board=dataclasses.replace(b, stamp=unsorted)))
    pos = exp.slider.position.copy()
    pos[5, 0] = np.inf
    with pytest.raises(DataError, match='slider/pose.*NaN'):
        prepare(_broken(exp, slider=dataclasses.replace(exp.slider, position=pos)))
    empty = type(exp.crank).empty()
    with pytest.raises(DataError, match='joint_states is empty'):
        prepare(_broken(exp, crank=empty))
    dup = exp.crank.stamp.copy()
    dup[7] = dup[6]
    with pytest.raises(DataError, match='joint_states.*duplicate'):
        prepare(_broken(exp, crank=dataclasses.replace(exp.crank, stamp=dup)))
    short = synthesize(START, 0.5, np.random.default_rng(2)).experiment
    with pytest.raises(DataError, match='lasts'):
        identify(short, START, total_mass=0.17)


def test_optional_time_offset_and_crank_damping():
    truth = START.replace(M=0.12, m=0.05, torque=0.19, mu=0.09, d_c=0.012,
                          sensor_latency=0.006)
    rng = np.random.default_rng(5)
    run = synthesize(truth, 5.0, rng)
    cal = calibrate([(pulley_take(truth, w, rng), w) for w in (0.03, 0.06)], truth.g)
    free = {'M': None, 'm': None, 'torque': None, 'mu': None, 'd_c': None,
            'sensor_latency': None}
    ident = identify(run.experiment, START, calibration=cal, free=free)
    report = report_dict(ident)
    _check_recovery(report, truth, names=('M', 'm', 'mu'))
    # u and d_c freed together rest on the crank's small speed ripple, which a 1-degree
    # encoder resolves badly (its error is structured at the cycle scale): a few % and
    # intervals too narrow by 2-3x (measured on synthetic data; docs/identification.md)
    for name in ('u', 'd_c'):
        assert report['params'][name] == pytest.approx(_truth_value(truth, name), rel=0.05)
    assert report['correlations']['matrix'][report['free'].index('torque')][
        report['free'].index('d_c')] > 0.9
    assert any('encoder resolution' in w and 'd_c' in w for w in report['warnings'])
    assert report['params']['sensor_latency'] == pytest.approx(0.006, abs=1.5e-3)
    lo, hi = report['intervals']['sensor_latency']
    assert lo <= 0.006 <= hi
    # at a steady crank speed a time shift looks like an encoder offset: said, not hidden
    texts = ' '.join(d['combination'] for d in report['unidentifiable'])
    assert 'sensor_latency' in texts and 'encoder_offset' in texts
    assert ident.fit.bic() > ident.fit.rss


def test_shooting_windows_begin_after_each_command_step():
    from kf_board_ros.ident.fit import STEP_SETTLE, window_edges
    tu, uu = np.array([0.0, 2.1, 4.0, 4.2, 7.0]), np.array([0.1, 0.2, 0.2, 0.15, 0.1])
    edges = window_edges(0.0, 9.0, 1.5, tu, uu)
    assert edges[0] == 0.0 and edges[-1] == 9.0 and np.all(np.diff(edges) > 0)
    # a window begins STEP_SETTLE after every change (4.0 repeats the level: no change), except
    # where that window would be shorter than a quarter window (4.2 is 0.1 s after 4.0: kept)
    for t in (2.1, 4.2, 7.0):
        assert np.min(np.abs(edges - (t + STEP_SETTLE))) < 1e-12
    assert np.min(np.abs(edges - (4.0 + STEP_SETTLE))) > 0.1
    assert np.all(np.diff(edges) < 1.5 * 1.5) and np.all(np.diff(edges) > 0.25 * 1.5)
    # a constant command: uniform windows
    np.testing.assert_allclose(window_edges(0.0, 6.0, 1.5, tu[:1], uu[:1]),
                               np.linspace(0.0, 6.0, 5))


def test_an_unmodelled_torque_transient_at_steps_costs_no_misfit(monkeypatch):
    """The applied torque lags each command step (half the step for 20 ms, as a driver's
    back-EMF compensation catching up); the command log shows clean steps. With the truth's
    parameters held, windows that begin after each step fit the data to the noise; uniform
    windows carry each step's crank phase offset to the window's end (a false misfit)."""
    import kf_board_ros.ident.measurement as measurement_mod
    from kf_board_ros.bag.experiment import ScalarSeries
    truth = START.replace(M=0.11, m=0.06, mu=0.09, torque_gain=1.0)
    tu, uu = staircase([0.16, 0.21, 0.13, 0.18], 2.5)
    lag = 0.02
    t_true = np.sort(np.concatenate([tu, tu[1:] + lag]))
    u_true = np.concatenate([[uu[0]], *[[0.5 * (uu[i - 1] + uu[i]), uu[i]]
                                        for i in range(1, uu.size)]])
    run = synthesize(truth, 10.0, np.random.default_rng(8), torque=(t_true, u_true))
    t_log = np.unique(np.round(np.concatenate([np.arange(0.0, 10.0, 0.02), tu]), 9))
    clean = ScalarSeries.from_arrays(run.t0 + t_log,
                                     uu[np.searchsorted(tu, t_log, side='right') - 1])
    data = prepare(dataclasses.replace(run.experiment, torque_command=clean))
    assert data.tu.size == uu.size      # the log shows the clean staircase only

    noise = {'x1': 2e-4, 'slider_x': 2e-4, 'slider_z': 2e-4,
             'theta': np.radians(1.0) / np.sqrt(12.0)}

    def rss_per_sample():
        res = fit(data, truth, free={}, warmup_window=None, rtol=1e-8, max_nfev=30,
                  sigma=noise)     # the sensors' noise: held, not re-estimated
        return 2.0 * res.cost / res.n_residuals

    assert rss_per_sample() < 1.3
    monkeypatch.setattr(measurement_mod, 'window_edges', lambda lo, hi, w, *_: np.linspace(
        lo, hi, max(1, int(round((hi - lo) / w))) + 1))
    assert rss_per_sample() > 2.0
