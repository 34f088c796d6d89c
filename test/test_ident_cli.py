"""identify executable: synthetic experiment -> bag -> identify -> identified.yaml/report.json."""
import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from kf_board_ros.bag import writer
from kf_board_ros.ident.calibration import pulley_take
from kf_board_ros.ident.cli import main
from kf_board_ros.ident.synthetic import synthesize
from kf_board_ros.model.params import BoardParams, load_params, to_ros_yaml


START = BoardParams.paper_experiment()
TRUTH = START.replace(M=0.121, m=0.054, torque=0.197, mu=0.09)
T0 = 1_765_000_000.0


@pytest.fixture(scope='module')
def bags(tmp_path_factory):
    root = tmp_path_factory.mktemp('ident_cli')
    rng = np.random.default_rng(31)
    run = synthesize(TRUTH, 6.0, rng, t0=T0)
    writer.write_experiment(root / 'exp', run.experiment, 'mcap')
    writer.write_experiment(root / 'exp_sqlite', run.experiment, 'sqlite3')
    for w in (0.03, 0.06):
        take = pulley_take(TRUTH, w, rng, t0=T0 + 100)
        writer.write_calibration_take(root / f'pull{int(w * 1000)}', take.board, 'mcap')
    return root, run


def test_identify_from_bags_with_calibration_takes(bags, tmp_path, capsys):
    root, _ = bags
    out = tmp_path / 'out'
    rc = main([str(root / 'exp'), '--calibration', f'{root / "pull30"}:0.03',
               '--calibration', f'{root / "pull60"}:0.06', '--out', str(out)])
    assert rc == 0, capsys.readouterr().err
    report = json.loads((out / 'report.json').read_text())
    for name, true in (('M', TRUTH.M), ('m', TRUTH.m), ('u', TRUTH.torque), ('mu', TRUTH.mu)):
        assert report['params'][name] == pytest.approx(true, rel=0.02), name
        lo, hi = report['intervals'][name]
        assert lo <= true <= hi, (name, lo, hi, true)
    assert report['calibration']['inertial_mass'] == pytest.approx(TRUTH.M + TRUTH.m, rel=0.02)
    assert report['data_checks']['ok'] is True
    params = load_params(out / 'identified.yaml')
    assert params.M == pytest.approx(report['params']['M'])
    for name in ('report.md', 'fit.png', 'residuals.png'):
        assert (out / name).exists()
    assert 'identify: M =' in capsys.readouterr().out


def test_identify_sqlite3_bag_with_total_mass_and_params_file(bags, tmp_path, capsys):
    root, _ = bags
    params_file = tmp_path / 'start.yaml'
    params_file.write_text(to_ros_yaml(TRUTH.replace(mu=0.1)))
    out = tmp_path / 'out'
    rc = main([str(root / 'exp_sqlite'), '--total-mass', str(TRUTH.M + TRUTH.m), '--params',
               str(params_file), '--out', str(out), '--no-plots', '--train-fraction', '0.8',
               '--free', 'mu=0.01:0.5', '--free', 'torque'])
    assert rc == 0, capsys.readouterr().err
    report = json.loads((out / 'report.json').read_text())
    assert report['params']['mu'] == pytest.approx(TRUTH.mu, rel=0.02)
    assert report['params']['u'] == pytest.approx(TRUTH.torque, rel=0.02)
    assert report['free'] == ['mu', 'torque', 'slider_offset_x', 'slider_offset_z',
                              'encoder_offset']
    assert report['total_mass'] == pytest.approx(TRUTH.M + TRUTH.m)
    assert not (out / 'fit.png').exists()


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith('identify: error:') and '\n' not in err, err
    return err


def test_bad_bags_give_one_line_errors(bags, tmp_path, capsys):
    root, run = bags
    assert main([str(tmp_path / 'nope'), '--total-mass', '0.17']) == 1
    assert 'no such bag' in _error_line(capsys)
    (tmp_path / 'empty').mkdir()
    assert main([str(tmp_path / 'empty'), '--total-mass', '0.17']) == 1
    assert 'empty' in _error_line(capsys)
    # a calibration take is not an experiment: slider/joint topics missing, named
    assert main([str(root / 'pull30'), '--total-mass', '0.17']) == 1
    err = _error_line(capsys)
    assert 'slider/pose' in err and 'joint_states' in err and 'missing' in err
    # NaN positions and unsorted stamps
    exp = run.experiment
    pos = exp.slider.position.copy()
    pos[40:45, 0] = np.nan
    writer.write_experiment(tmp_path / 'nan', dataclasses.replace(
        exp, slider=dataclasses.replace(exp.slider, position=pos)), 'mcap')
    assert main([str(tmp_path / 'nan'), '--total-mass', '0.17']) == 1
    assert 'nan_value' in _error_line(capsys)
    stamp = exp.crank.stamp.copy()
    stamp[[100, 101]] = stamp[[101, 100]]
    writer.write_experiment(tmp_path / 'unsorted', dataclasses.replace(
        exp, crank=dataclasses.replace(exp.crank, stamp=stamp)), 'mcap')
    assert main([str(tmp_path / 'unsorted'), '--total-mass', '0.17']) == 1
    assert 'non_monotonic' in _error_line(capsys)
    # a truncated file
    src = next((root / 'exp').glob('*.mcap'))
    (tmp_path / 'trunc').mkdir()
    data = src.read_bytes()
    (tmp_path / 'trunc' / src.name).write_bytes(data[:len(data) // 2])
    assert main([str(tmp_path / 'trunc' / src.name), '--total-mass', '0.17']) == 1
    _error_line(capsys)


def test_bad_arguments(bags, tmp_path, capsys):
    root, _ = bags
    exp = str(root / 'exp')
    for argv in ([exp, '--calibration', 'nomass'], [exp, '--calibration', 'take:-1'],
                 [exp, '--total-mass', '-0.1'], [exp, '--total-mass', 'abc']):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
    capsys.readouterr()
    assert main([exp, '--calibration', f'{root / "pull30"}:0.03']) == 1
    assert 'at least two' in _error_line(capsys)
    (tmp_path / 'empty_take').mkdir()
    assert main([exp, '--calibration', f'{root / "pull30"}:0.03', '--calibration',
                 f'{tmp_path / "empty_take"}:0.06']) == 1
    assert 'empty_take' in _error_line(capsys)
    assert main([exp, '--params', str(tmp_path / 'missing.yaml')]) == 1
    assert 'missing.yaml' in _error_line(capsys)
    assert main([exp, '--total-mass', '0.17', '--free', 'bogus']) == 1
    assert 'bogus' in _error_line(capsys)
    assert main([exp, '--total-mass', '0.17', '--train-fraction', '2']) == 1
    assert 'train_fraction' in _error_line(capsys)
    bad_out = tmp_path / 'file'
    bad_out.write_text('x')
    assert main([exp, '--calibration', f'{root / "pull30"}:0.03', '--calibration',
                 f'{root / "pull30"}:0.03', '--out', str(bad_out)]) == 1
    assert 'must differ' in _error_line(capsys)


def test_module_runs_as_a_program(tmp_path):
    proc = subprocess.run([sys.executable, '-m', 'kf_board_ros.ident.cli', str(tmp_path / 'x')],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    assert proc.stderr.startswith('identify: error:')
