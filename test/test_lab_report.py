"""The lab report (kf_board_ros.lab.report) on report inputs built here, not from a lab run:
a parameter table with units, one gain with its definition, formatted intervals, failed refits
marked, advice consistent with the take, links to the stage reports, figures embedded."""
import json
from pathlib import Path
import re
from types import SimpleNamespace

import numpy as np
import pytest

from kf_board_ros.doctor.effects import EFFECTS
from kf_board_ros.lab.compare import Prediction, RunData
from kf_board_ros.lab.pipeline import LabResult
from kf_board_ros.lab.report import (advice, format_interval, parameter_table, ranking_table,
                                     outcome_of, refit_verdict, Take, take_of, unit_of,
                                     write_report)
from kf_board_ros.lab.truth import LabHardware, Truth
from kf_board_ros.model.params import BoardParams

STAIRCASE_TEXT = EFFECTS['motor_torque_speed'].experiment


def _doctor(constant_torque=False, calibration=True, total_mass=0.17, recommendations=None):
    return {
        'discrepancy_detected': True, 'cause': 'static_friction', 'gain': 0.62,
        'equally_explained_by': ['viscous_friction'],
        'ranking': [
            {'effect': 'static_friction', 'delta_bic': -812.0, 'heldout_rmse_m': 0.0009,
             'likelihood_ratio': 820.0},
            {'effect': 'viscous_friction', 'delta_bic': -800.0, 'heldout_rmse_m': 0.0011,
             'likelihood_ratio': 808.0},
            {'effect': 'floor_slope', 'delta_bic': -20.0, 'heldout_rmse_m': 0.004,
             'likelihood_ratio': 28.0},
            {'effect': 'rod_mass', 'delta_bic': 7.9, 'heldout_rmse_m': 0.005,
             'likelihood_ratio': 0.1},
            {'effect': 'sensor_latency', 'delta_bic': 31.0, 'heldout_rmse_m': 0.006,
             'likelihood_ratio': -23.0},
        ],
        'recommendations': recommendations if recommendations is not None else [
            {'effect': 'motor_torque_speed', 'experiment': STAIRCASE_TEXT,
             'why': 'motor_torque_speed is absorbed by torque in this recording'}],
        'inputs': {'constant_torque': constant_torque, 'calibration': calibration,
                   'total_mass': total_mass},
    }


def _ident():
    return {'params': {'M': 0.118, 'm': 0.0551, 'u': 0.1968, 'mu': 0.1374,
                       'torque_gain': 0.99996},
            'intervals': {'M': [0.11123456789, 0.12512345], 'm': [0.05, 0.06],
                          'mu': [0.13, None], 'torque_gain': [0.98, 1.02],
                          'u': [0.19, 0.2], 'd_c': [0.009, 0.011],
                          'slider_offset_x': [-0.0341, -0.0339],
                          'encoder_offset': [-0.009, -0.006],
                          'u_levels': [[0.159, 0.161], [0.199, 0.201]]},
            'u_levels': [0.16, 0.2],
            'command_levels': [{'command': 0.16, 'duration_s': 4.0, 'u': 0.16,
                                'interval': [0.159, 0.161]},
                               {'command': 0.2, 'duration_s': 4.0, 'u': 0.2,
                                'interval': [0.199, 0.201]}],
            'confidence': 0.95}


def _experiment_file(tmp_path, values=(0.16, 0.20, 0.13)):
    path = tmp_path / 'experiment.yaml'
    times = [4.0 * i for i in range(len(values))]
    path.write_text('/**:\n  ros__parameters:\n'
                    f'    torque_profile_times: {times}\n'
                    f'    torque_profile_values: {list(values)}\n'
                    f'    duration: {4.0 * len(values)}\n')
    return path


def _pipeline(truth_params):
    t = np.linspace(0.0, 5.0, 200)
    meas = 0.01 * t
    data = RunData(0.0, t, meas, np.array([0.0, 2.0]), np.array([0.18, 0.14]), t, 19.0 * t,
                   np.full_like(t, 19.0), 5.0)

    def pred(err):
        x = meas + err * np.sin(t)
        return Prediction(t, x, meas, np.full_like(t, 19.0),
                          float(np.sqrt(np.mean((x - meas) ** 2))), float(x[-1] - meas[-1]))
    identified = truth_params.replace(M=0.118, m=0.0551, mu=0.1374)
    return SimpleNamespace(
        twin_params=lambda: {'before': BoardParams.paper_experiment(),
                             'identified': identified,
                             'extended': identified.replace(mu_s=0.2)},
        predictions={'before': pred(0.01), 'identified': pred(0.004),
                     'extended': pred(0.001)},
        validation_data=data)


@pytest.fixture
def lab_run(tmp_path):
    run = tmp_path / 'run'
    for sub in ('identify', 'doctor'):
        (run / sub).mkdir(parents=True)
        (run / sub / 'report.md').write_text('# stage report\n')
        (run / sub / 'report.json').write_text('{}')
    (run / 'identify' / 'fit.png').write_bytes(b'\x89PNG fake')
    (run / 'doctor' / 'heldout.png').write_bytes(b'\x89PNG fake')
    truth = Truth(BoardParams.paper_experiment().replace(mu_s=0.2, M=0.12), LabHardware())
    result = LabResult(run, truth=truth, hidden_effects=truth.effects,
                       identify_report=_ident(), doctor_report=_doctor(),
                       scores={'before': 0.010, 'identified': 0.004, 'extended': 0.001},
                       cycle_scores={'before': 0.008, 'identified': 0.003, 'extended': 0.001},
                       takes=[(tmp_path / 'p1', 0.05), (tmp_path / 'p2', 0.08)])
    options = SimpleNamespace(experiment=_experiment_file(tmp_path))
    md = write_report(result, options, _pipeline(truth.params))
    return {'run': run, 'md': md.read_text(), 'json': json.loads((run / 'report.json')
                                                                  .read_text())}


def test_units_come_from_the_base_model_and_the_effect_catalogue():
    assert unit_of('M') == 'kg' and unit_of('u') == 'N m' and unit_of('mu') == '-'
    for effect in EFFECTS.values():
        assert unit_of(effect.param) == effect.unit
    assert unit_of('sensor_latency') == 's' and unit_of('motor_torque_speed') == 'N m s/rad'


def test_parameter_table_has_a_unit_for_every_row_and_formatted_intervals():
    truth = BoardParams.paper_experiment().replace(mu_s=0.2)
    lines = parameter_table(truth, {'before': BoardParams.paper_experiment()}, _ident())
    header = [c.strip() for c in lines[0].strip('|').split('|')]
    assert header[:3] == ['parameter', 'unit', 'meaning'] and '95 % interval' in header[-1]
    rows = {c[0]: c for c in ([x.strip() for x in line.strip('|').split('|')]
                              for line in lines[2:] if line.startswith('|'))}
    for name, cells in rows.items():
        assert cells[1] not in ('', '?'), f'{name} has no unit'
        assert len(cells) == len(header)
    assert rows['M'][1] == 'kg' and rows['floor_slope'][1] == 'rad'
    assert rows['M'][-1] == '[0.1112, 0.1251]'
    assert rows['mu'][-1] == 'not determined'          # an unbounded side (JSON null)
    assert rows['u'][5] == '0.1968' and rows['u'][-1] == '[0.19, 0.2]'
    assert rows['d_c'][1] == 'N m s' and rows['d_c'][-1] == '[0.009, 0.011]'   # extra row
    assert rows['mu_s'][3] == '0.2'                     # the truth's static coefficient
    assert rows['viscous_friction'][-1] == '-'          # not fitted: no interval
    assert rows['u at 0.16 N m'][1] == 'N m' and rows['u at 0.2 N m'][-1] == '[0.199, 0.201]'
    assert 'u_levels' not in rows and 'torque' not in rows     # u is the applied torque
    assert rows['slider_offset_x'][1] == 'm' and rows['encoder_offset'][1] == 'rad'
    assert 'marker' in rows['slider_offset_x'][2]
    text = '\n'.join(lines)
    assert 'malformed' not in text
    assert '{' not in text and '"' not in text          # no JSON left in the table


def test_format_interval_never_dumps_json():
    assert format_interval([0.123456789, 1.0]) == '[0.1235, 1]'
    assert format_interval([0.12041, 0.12043]) == '[0.12041, 0.12043]'     # ends told apart
    assert format_interval([0.5, 0.5]) == '[0.5, 0.5]'
    assert format_interval([None, 1.0]) == 'not determined'
    assert format_interval([float('inf'), 1.0]) == 'not determined'
    assert format_interval(None) == '-'
    assert format_interval('garbage').startswith('malformed')
    assert format_interval([True, 1.0]) == 'not determined'


def test_refits_with_positive_delta_bic_are_marked():
    doctor = _doctor()
    verdicts = {e['effect']: refit_verdict(e, doctor['cause'], doctor['equally_explained_by'])
                for e in doctor['ranking']}
    assert verdicts['static_friction'] == 'named cause'
    assert 'tie' in verdicts['viscous_friction']
    assert 'not chosen' in verdicts['floor_slope']
    assert verdicts['rod_mass'].startswith('**rejected**')
    assert verdicts['sensor_latency'].startswith('**refit failed**')   # worse than its start
    assert refit_verdict({'effect': 'x', 'delta_bic': None}, None, []).startswith('**refit')
    table = '\n'.join(ranking_table(doctor))
    assert '2 refit(s) with delta BIC > 0' in table


def test_advice_never_asks_for_a_staircase_when_the_take_is_one():
    staircase = Take((0.16, 0.2, 0.13), True, 2, 0.17)
    lines = advice(_doctor(), staircase)
    assert len(lines) == 1
    text = lines[0]
    assert 'already' in text and '0.13-0.2 N m' in text and 'wider command range' in text
    assert 'motor current' in text        # what the catalogue says the staircase cannot do
    assert not re.search(r'\badd\b', text, re.I)
    assert 'several command levels' not in text          # the catalogue's staircase request


def test_advice_asks_for_what_the_take_lacks():
    constant = Take((0.18,), False, 0, None)
    text = advice(_doctor(), constant)[0]
    for need in ('staircase', 'pulley calibration', 'weighed total mass'):
        assert need in text
    partly = Take((0.16, 0.2), True, 0, 0.17)
    text = advice(_doctor(), partly)[0]
    assert 'pulley calibration' in text and 'already has a torque staircase' in text
    assert 'several command levels' not in text
    assert advice(_doctor(recommendations=[]), partly)[0].startswith('- Nothing to add')
    wheels = [{'effect': 'wheel_inertia', 'experiment': EFFECTS['wheel_inertia'].experiment,
               'why': 'wheel_inertia is absorbed by M and m in this recording'}]
    text = advice(_doctor(recommendations=wheels), Take((0.18,), False, 2, 0.17))[0]
    assert 'already' in text and 'more and heavier hanging masses' in text
    assert 'staircase over' not in text


def test_take_follows_the_experiment_file_and_the_doctor(tmp_path):
    result = SimpleNamespace(takes=[('a', 0.05)])
    take = take_of(result, SimpleNamespace(experiment=_experiment_file(tmp_path)), _doctor())
    assert take.staircase and take.levels == (0.16, 0.2, 0.13) and take.calibration_takes == 1
    assert take.weighed_mass == 0.17
    one = take_of(SimpleNamespace(takes=[]),
                  SimpleNamespace(experiment=_experiment_file(tmp_path, (0.18,))),
                  _doctor(constant_torque=True, calibration=False, total_mass=None))
    assert not one.staircase and one.calibration_takes == 0 and one.weighed_mass is None
    assert 'constant torque' in one.describe()
    broken = take_of(result, SimpleNamespace(experiment=tmp_path / 'missing.yaml'), {})
    assert broken.levels == () and not broken.staircase


def test_report_defines_one_gain_and_names_the_others(lab_run):
    md = lab_run['md']
    gains = re.findall(r'\*\*Gain: ([-0-9.]+)\*\*', md)
    assert len(gains) == 1 and float(gains[0]) == pytest.approx(1 - 0.001 / 0.010, abs=1e-3)
    assert '1 - RMSE(after) / RMSE(before)' in md
    assert 'not the gain above' in md and "extension's share" in md and 'held-out score' in md
    assert md.lower().count('gain of') == 0 and md.count('own gain') == 0
    assert lab_run['json']['gain_definition'].startswith('1 - ')


def test_report_links_the_human_stage_reports_and_embeds_figures(lab_run):
    md, run = lab_run['md'], lab_run['run']
    assert '[identification report](identify/report.md)' in md
    assert '[model doctor report](doctor/report.md)' in md
    assert '](doctor/report.json)' not in md and '](identify/report.json)' not in md
    images = re.findall(r'!\[[^\]]*\]\(([^)]+)\)', md)
    assert 'report_validation.png' in images and 'identify/fit.png' in images
    assert 'doctor/heldout.png' in images and 'doctor/residuals.png' not in images
    for rel in images:
        assert (run / rel).exists()


def test_report_marks_failed_refits_and_gives_take_consistent_advice(lab_run):
    md = lab_run['md']
    assert '| rod_mass | 7.9 |' in md and '**rejected**' in md
    assert '| sensor_latency | 31 |' in md and '**refit failed**' in md
    advice_part = md.split('## What to measure next')[1].split('##')[0]
    assert 'already' in advice_part and 'several command levels' not in advice_part
    assert 'a torque staircase of 3 levels' in md
    assert "Hidden cause (the lab's truth): **static_friction**" in md
    assert 'Cause named by the doctor: **static_friction**' in md and '**MATCH' in md
    assert 'Identify intervals: `{' not in md


def test_report_without_pipeline_or_stage_reports(tmp_path):
    """A run stopped early: no twin columns, no figures, the missing reports said so."""
    result = LabResult(tmp_path / 'r', identify_report=_ident())
    (tmp_path / 'r').mkdir()
    md = Path(write_report(result, None)).read_text()
    assert 'identification report (`identify/report.md` not written)' in md
    assert '## Figures' not in md and '| M | kg |' in md


def test_report_of_a_real_rig_gives_no_verdict(tmp_path):
    """real_lab has no hidden truth: the doctor's cause is reported, never MATCH/MISMATCH."""
    run = tmp_path / 'r'
    run.mkdir()
    result = LabResult(run, identify_report=_ident(), doctor_report=_doctor())
    md = Path(write_report(result, None)).read_text()
    assert md.startswith('# Lab report')
    assert 'Cause named by the doctor: **static_friction**' in md
    assert 'Hidden cause' not in md and 'MATCH' not in md and 'hidden truth' not in md
    assert json.loads((run / 'report.json').read_text())['match'] is None


@pytest.mark.parametrize('cause, ties, verdict', [
    ('viscous_friction', [], 'MATCH'),
    ('floor_slope', ['viscous_friction'], 'MATCH (equally explained)'),
    ('unexplained', [], 'MISSED'),
    (None, [], 'MISSED'),
    ('floor_slope', [], 'MISMATCH'),
])
def test_verdict_tells_a_missed_effect_from_a_wrong_cause(cause, ties, verdict):
    """'MISSED' (no cause named) is not 'MISMATCH' (a cause the lab did not hide)."""
    result = SimpleNamespace(hidden_effects=['viscous_friction'], truth=object(), scores={})
    out = outcome_of(result, {'cause': cause, 'equally_explained_by': ties})
    assert out.verdict == verdict
    real = SimpleNamespace(hidden_effects=[], truth=None, scores={})
    assert outcome_of(real, {'cause': cause}).verdict is None
