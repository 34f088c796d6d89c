"""gait_sweep CLI, batch runs and torque inputs."""
import csv

import numpy as np
import pytest

from kf_board_ros.model.params import BoardParams
from kf_board_ros.model.simulator import simulate
from kf_board_ros.model.sweep import run_batch
from kf_board_ros.model.sweep_cli import main


def test_figure_and_sweep_write_csv_and_png(tmp_path):
    assert main(['--figure', 'fig20', '--points', '5', '--t-end', '4', '--out', str(tmp_path),
                 '--sweep', 'torque', '--values', '0.2:0.3:3']) == 0
    png = tmp_path / 'fig20.png'
    assert png.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    rows = list(csv.DictReader((tmp_path / 'sweep_torque.csv').open()))
    assert [float(r['torque']) for r in rows] == [0.2, 0.25, 0.3]
    freq = [float(r['gait_frequency']) for r in rows]
    assert freq == sorted(freq)


def test_bad_arguments_are_clear_errors(tmp_path, capsys):
    bad = tmp_path / 'bad.yaml'
    bad.write_text('/**:\n  ros__parameters:\n    M: -1.0\n')
    assert main(['--params', str(bad), '--figure', 'fig7', '--out', str(tmp_path)]) == 2
    assert 'M:' in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(['--sweep', 'warp_factor', '--values', '1,2'])
    with pytest.raises(SystemExit):
        main(['--sweep', 'torque', '--values', 'a:b:c'])


def test_batch_reports_failures_instead_of_raising():
    res = run_batch([BoardParams(torque=0.3), BoardParams(torque=0.4, contact_loss='stop')],
                    t_end=3.0)
    assert res[0].metrics is not None and res[0].error is None
    assert res[1].metrics is None and 'contact lost' in res[1].error


def test_callable_and_table_inputs_agree():
    def u(t):
        return 0.25 + 0.05 * np.sin(2 * np.pi * t)
    a = simulate(BoardParams(), 2.0, torque=u)
    tt = np.linspace(0, 2.0, 2001)
    b = simulate(BoardParams(), 2.0, torque=(tt, u(tt)), interp='linear')
    np.testing.assert_allclose(a.x1, b.x1, atol=1e-9)
    c = simulate(BoardParams(), 2.0, torque=0.25)
    assert abs(c.x1[-1] - a.x1[-1]) > 1e-4          # the input matters
    with pytest.raises(Exception, match='increase'):
        simulate(BoardParams(), 1.0, torque=(np.array([0.0, 0.0]), np.array([1.0, 2.0])))
