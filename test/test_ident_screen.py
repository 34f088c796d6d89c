"""Data screening for identify and doctor: spikes and jumps beyond what the board can do are
named (channel, time, sample) and stop the tool unless --drop-outliers; conflicting mass
information is an error or a loud warning; clean data gives no warning at all."""
import dataclasses
import json

import numpy as np
import pytest

from kf_board_ros.bag import writer
from kf_board_ros.ident.calibration import calibrate, pulley_take
from kf_board_ros.ident.cli import main as identify_main
from kf_board_ros.ident.errors import DataError, FitError
from kf_board_ros.ident.pipeline import check, identify, mass_checks
from kf_board_ros.ident.report import report_dict
from kf_board_ros.ident.screen import drop, screen
from kf_board_ros.ident.synthetic import SensorModel, staircase, synthesize
from kf_board_ros.model.params import BoardParams

START = BoardParams.paper_experiment()
TRUTH = START.replace(M=0.118, m=0.056, torque=0.19, mu=0.085)
T0 = 1_765_000_000.0


def _with_board_x(exp, change):
    pos = exp.board.position.copy()
    change(pos[:, 0])
    return dataclasses.replace(exp, board=dataclasses.replace(exp.board, position=pos))


def _step(x):
    x[300:] += 10.0


def _spike(x):
    x[300] += 10.0


@pytest.fixture(scope='module')
def bags(tmp_path_factory):
    root = tmp_path_factory.mktemp('ident_screen')
    run = synthesize(TRUTH, 8.0, np.random.default_rng(41), t0=T0)
    writer.write_experiment(root / 'clean', run.experiment, 'mcap')
    writer.write_experiment(root / 'step', _with_board_x(run.experiment, _step), 'mcap')
    writer.write_experiment(root / 'spike', _with_board_x(run.experiment, _spike), 'mcap')
    return root, run


def test_clean_takes_give_no_warning_at_all():
    """20 s takes with the full sensor model (noise, whole-degree encoder, jitter, dropped
    frames, latency), constant, with a rest, staircases, stick-slip: no issue, no anomaly."""
    cases = [(START, None), (TRUTH, (np.array([0.0, 0.5]), np.array([0.0, 0.17]))),
             (TRUTH.replace(mu=0.2, torque=0.14), None),            # stick-slip walking
             (TRUTH, staircase([0.12, 0.22, 0.16, 0.25], 5.0)),
             (TRUTH.replace(sensor_latency=0.006), None),
             (TRUTH.replace(torque=0.5, d_c=0.008), None)]      # fast crank: ~60 rad/s
    for seed, (params, torque) in enumerate(cases):
        for sensors in (SensorModel(), SensorModel(mocap_drop_fraction=0.01, encoder_jitter=3e-4)):
            run = synthesize(params, 20.0, np.random.default_rng(seed), torque=torque,
                             sensors=sensors)
            exp, summary = check(run.experiment)
            assert exp is run.experiment
            assert summary['ok'] and summary['issues'] == [], (seed, summary['issues'])
            assert summary['screening']['anomalies'] == []


def test_clean_fit_reports_no_warning(bags):
    _, run = bags
    report = report_dict(identify(run.experiment, START, total_mass=TRUTH.M + TRUTH.m))
    assert report['warnings'] == [] and report['data_checks']['issues'] == []
    assert report['data_checks']['ok'] is True


def test_step_and_spike_are_named_with_channel_time_and_sample(bags):
    _, run = bags
    t300 = run.experiment.board.stamp[300] - min(run.experiment.board.stamp[0],
                                                 run.experiment.slider.stamp[0],
                                                 run.experiment.crank.stamp[0])
    for change, kind in ((_step, 'jump'), (_spike, 'spike')):
        exp = _with_board_x(run.experiment, change)
        s = screen(exp)
        assert [(a.channel, a.kind, a.index) for a in s.anomalies] == [('x1', kind, 300)]
        assert s.anomalies[0].time == pytest.approx(t300)
        with pytest.raises(DataError, match=f'board/pose .* at t = {t300:.3f} s '
                           f'\\(sample 300.*{kind} of \\+(9\\.99|10)'):
            check(exp)
    theta = run.experiment.crank.position.copy()
    theta[200] += 5.0
    exp = dataclasses.replace(run.experiment,
                              crank=dataclasses.replace(run.experiment.crank, position=theta))
    assert [(a.channel, a.kind, a.index) for a in screen(exp).anomalies] == [
        ('theta', 'spike', 200)]


def test_identify_exits_nonzero_in_one_line_on_a_step_or_a_spike(bags, tmp_path, capsys):
    root, _ = bags
    for name, kind in (('step', 'jump'), ('spike', 'spike')):
        rc = identify_main([str(root / name), '--total-mass', str(TRUTH.M + TRUTH.m),
                            '--out', str(tmp_path / name), '--no-plots'])
        err = capsys.readouterr().err.strip()
        assert rc == 1 and err.count('\n') == 0, err
        assert err.startswith('identify: error:') and f'{kind} of +' in err
        assert 'sample 300' in err and '/kf_board/board/pose' in err
        assert '--drop-outliers' in err
        assert not (tmp_path / name / 'report.json').exists()


def test_drop_outliers_fits_robustly_and_lists_what_it_dropped(bags, tmp_path, capsys):
    root, run = bags
    for name in ('spike', 'step'):
        out = tmp_path / name
        rc = identify_main([str(root / name), '--total-mass', str(TRUTH.M + TRUTH.m),
                            '--out', str(out), '--no-plots', '--drop-outliers'])
        captured = capsys.readouterr()
        assert rc == 0, captured.err
        assert 'dropped' in captured.err
        report = json.loads((out / 'report.json').read_text())
        for p in ('M', 'm', 'u', 'mu'):
            true = TRUTH.torque if p == 'u' else getattr(TRUTH, p)
            # the step leaves 2.5 s (1.75 s fitted): looser there
            tol = 0.03 if name == 'spike' else 0.08
            assert report['params'][p] == pytest.approx(true, rel=tol), (name, p)
        checks = report['data_checks']
        assert checks['ok'] is False            # the recording had a problem ...
        dropped = checks['screening']['dropped']  # ... and the report says what was dropped
        if name == 'spike':
            stamp = float(run.experiment.board.stamp[300])
            assert dropped['samples'] == {'/kf_board/board/pose': [[300, stamp]]}
            assert dropped['span'] is None
        else:       # cut to the side where board and slider markers agree: before it
            assert dropped['samples'] == {}
            assert dropped['span'] == [None, pytest.approx(run.experiment.board.stamp[300])]
            assert dropped['cut']['/kf_board/board/pose'] == len(run.experiment.board) - 300
        assert any(i['severity'] == 'dropped' for i in checks['issues'])
        assert 'dropped from' in (out / 'report.md').read_text() or name == 'step'


def test_drop_refuses_to_cut_most_of_the_take(bags):
    _, run = bags
    def middle(x):
        x[400:] += 10.0
        x[500:] -= 10.0          # 10 m away from 3.3 s to 4.2 s: two jumps
    exp = _with_board_x(run.experiment, middle)
    s = screen(exp)
    assert [a.kind for a in s.anomalies] == ['jump', 'jump']
    cleaned, dropped = drop(exp, s)            # keeps the longest span: 4.2 s .. end
    assert dropped['span'] == [pytest.approx(run.experiment.board.stamp[500]), None]
    assert np.all(cleaned.board.stamp >= run.experiment.board.stamp[500])
    def early(x):
        x[100:] += 10.0
        x[900:] -= 10.0
    with pytest.raises(DataError, match='too little'):
        s = screen(_with_board_x(run.experiment, early))
        drop(_with_board_x(run.experiment, early), s)


def test_conflicting_mass_information_is_an_error_or_a_loud_warning(bags, tmp_path, capsys):
    root, _ = bags
    free = {'M': None, 'm': None, 'torque': None, 'mu': None}
    with pytest.raises(FitError, match='--total-mass 1e\\+09 kg is outside'):
        mass_checks(START, free, None, 1e9)
    with pytest.raises(FitError, match='outside'):     # M and m fixed by the params file
        mass_checks(START, {'torque': None, 'mu': None}, None, 0.3)
    rng = np.random.default_rng(5)
    cal = calibrate([(pulley_take(TRUTH, w, rng), w) for w in (0.03, 0.06)], TRUTH.g)
    with pytest.raises(FitError, match='conflicts with the pulley calibration'):
        mass_checks(START, free, cal, 0.5)
    notes = mass_checks(START, free, cal, 0.9 * (TRUTH.M + TRUTH.m))
    assert any('wheel_inertia' in n for n in notes)
    assert mass_checks(START, {**free, 'wheel_inertia': None}, cal, 0.9 * (TRUTH.M + TRUTH.m)
                       ) == []
    assert any('above the pulley' in n for n in mass_checks(START, free, cal,
                                                            1.1 * (TRUTH.M + TRUTH.m)))
    assert mass_checks(START, free, cal, TRUTH.M + TRUTH.m) == []
    assert any('far from the params file' in n for n in mass_checks(START, free, None, 2.0))
    rc = identify_main([str(root / 'clean'), '--total-mass', '1e9', '--out',
                        str(tmp_path / 'o'), '--no-plots'])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and err.count('\n') == 0 and 'outside what M + m can be' in err, err


def test_doctor_names_the_spike_and_reports_its_data_checks(bags, tmp_path, capsys):
    from kf_board_ros.doctor.cli import main as doctor_main
    root, run = bags
    rc = doctor_main([str(root / 'spike'), '--total-mass', str(TRUTH.M + TRUTH.m), '--quiet',
                      '--no-plots', '--out', str(tmp_path / 'refused')])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.count('\n') == 0 and 'spike of +' in err and 'sample 300' in err
    rc = doctor_main([str(root / 'spike'), '--total-mass', str(TRUTH.M + TRUTH.m), '--quiet',
                      '--no-plots', '--drop-outliers', '--out', str(tmp_path / 'dropped')])
    assert rc == 0, capsys.readouterr().err
    report = json.loads((tmp_path / 'dropped' / 'report.json').read_text())
    checks = report['data_checks']
    assert checks['ok'] is False
    assert checks['screening']['dropped']['samples'] == {
        '/kf_board/board/pose': [[300, float(run.experiment.board.stamp[300])]]}
    assert report['baseline']['params']['mu'] == pytest.approx(TRUTH.mu, rel=0.05)
    assert 'Data checks' in (tmp_path / 'dropped' / 'report.md').read_text()


def test_extreme_values_are_named_not_crashed_on(bags):
    _, run = bags
    for value in (1e300, -1e308, 1e30):
        def garbage(x, value=value):
            x[100] = value
            x[700:] = value
        exp = _with_board_x(run.experiment, garbage)
        with np.errstate(all='raise'):                 # no overflow inside the screening
            s = screen(exp)
        assert [(a.kind, a.index) for a in s.anomalies] == [('spike', 100), ('jump', 700)]
        with pytest.raises(DataError, match='sample 100.*sample 700') as err:
            check(exp)
        assert '\n' not in str(err.value)
        cleaned, dropped = drop(exp, s)
        assert np.all(np.abs(cleaned.board.position[:, 0]) < 10)
