"""interfaces.md: u = torque gain x the take's command level while the board walks (a rest at
zero command does not dilute it); a staircase also reports u_levels (one per level)."""
import json

import numpy as np
import pytest

from kf_board_ros.ident.data import prepare
from kf_board_ros.ident.pipeline import identify
from kf_board_ros.ident.report import report_dict, write
from kf_board_ros.ident.synthetic import staircase, synthesize
from kf_board_ros.model.params import BoardParams

START = BoardParams.paper_experiment()


def test_command_levels_ignore_a_rest_at_zero():
    run = synthesize(START, 3.0, np.random.default_rng(1),
                     torque=(np.array([0.0, 0.5, 2.5]), np.array([0.0, 0.16, 0.0])))
    data = prepare(run.experiment, lead_in=None)
    levels = data.command_levels()
    assert [c for c, _ in levels] == [0.16]
    assert levels[0][1] == pytest.approx(2.0, abs=0.02)
    assert data.walking_command() == pytest.approx(0.16)
    assert data.mean_command() < 0.12          # what the old report called u


def test_u_of_a_take_with_a_leading_rest_is_the_applied_torque():
    """20 s take, 0.5 s of rest at zero command first: u within 0.5 % of gain x level and its
    interval covers it (the time mean of the command came out 3.4 % low)."""
    truth = START.replace(M=0.104, m=0.063, mu=0.075, torque_gain=0.93)
    run = synthesize(truth, 20.0, np.random.default_rng(12),
                     torque=(np.array([0.0, 0.5]), np.array([0.0, 0.17])))
    ident = identify(run.experiment, START, total_mass=truth.M + truth.m)
    report = report_dict(ident)
    applied = truth.torque_gain * 0.17
    u = report['params']['u']
    assert abs(u / applied - 1) < 0.005, (u, applied)
    lo, hi = report['intervals']['u']
    assert lo <= applied <= hi, (lo, hi, applied)
    assert report['u_levels'] == [pytest.approx(u)]
    assert report['command_levels'][0]['command'] == 0.17
    json.dumps(report, allow_nan=False)


def test_staircase_reports_one_applied_torque_per_level(tmp_path):
    truth = START.replace(M=0.102, m=0.066, mu=0.07, torque_gain=0.9)
    tu, uu = staircase([0.17, 0.21, 0.19], 2.0)
    tu = np.concatenate([[0.0], tu + 0.5])
    uu = np.concatenate([[0.0], uu])
    run = synthesize(truth, 6.5, np.random.default_rng(4), torque=(tu, uu))
    ident = identify(run.experiment, START, total_mass=truth.M + truth.m)
    report = write(ident, tmp_path / 'out', plots=False)
    levels = report['u_levels']
    assert len(levels) == 3
    for value, cmd, (lo, hi) in zip(levels, (0.17, 0.21, 0.19), report['intervals']['u_levels']):
        assert value == pytest.approx(0.9 * cmd, rel=0.02)
        assert lo <= 0.9 * cmd <= hi
    # u: the time-weighted mean of the levels over the whole take (2 s each), rest excluded
    assert report['params']['u'] == pytest.approx(report['params']['torque_gain'] * 0.19,
                                                  rel=1e-9)
    on_disk = json.loads((tmp_path / 'out' / 'report.json').read_text())
    assert on_disk['u_levels'] == pytest.approx(levels)
    assert 'u_levels' in (tmp_path / 'out' / 'report.md').read_text()
