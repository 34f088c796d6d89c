"""Hidden effects: the doctor, run blind on a bag, must name what was hidden in it.

Each test draws a truth away from the fit's start (M, m, torque, mu off by 4-10 %), hides an
effect at a seeded random plausible magnitude, samples it with the realistic sensor model of
kf_board_ros.ident.synthetic (truth at rtol 1e-11, the fits run at 1e-7; 0.2 mm mocap noise at
120 Hz, 1-degree encoder at 100 Hz, stamp jitter, dropped frames, marker offsets), writes it as
an MCAP bag (and pulley takes as bags where the protocol needs them), and runs the ``doctor``
command line on the files only.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from kf_board_ros.bag.writer import write_calibration_take, write_experiment
from kf_board_ros.doctor.cli import main
from kf_board_ros.doctor.effects import EFFECT_IDS, EFFECTS
from kf_board_ros.doctor.trials import START, make_trial
from kf_board_ros.model.params import to_ros_yaml

pytestmark = pytest.mark.slow

DURATION = 10.0
#: effects whose separating protocol includes pulley takes and the weighed mass
NEEDS_PULLEY = ('wheel_inertia', 'motor_torque_speed')
#: effects one constant-torque take cannot reveal (absorbed by a base-parameter change)
CONSTANT_CONFOUNDED = ('wheel_inertia', 'slider_guide_friction', 'motor_torque_speed')


def run_doctor(tmp_path, trial, name: str = 'run', plots: bool = False) -> dict:
    """Write the trial as bags, run the CLI blind, return report.json."""
    bag = tmp_path / f'{name}_bag'
    write_experiment(bag, trial.experiment)
    params = tmp_path / 'start.yaml'
    params.write_text(to_ros_yaml(START))
    argv = [str(bag), '--params', str(params), '--out', str(tmp_path / f'{name}_out'),
            '--quiet'] + ([] if plots else ['--no-plots'])
    for i, (take, mass) in enumerate(trial.takes):
        path = write_calibration_take(tmp_path / f'{name}_take{i}', take.board)
        argv += ['--calibration', f'{path}:{mass}']
    if trial.total_mass is not None:
        argv += ['--total-mass', str(trial.total_mass)]
    assert main(argv) == 0
    rep = json.loads((tmp_path / f'{name}_out' / 'report.json').read_text())
    assert (tmp_path / f'{name}_out' / 'extended.yaml').is_file()
    return rep


def _summary(rep: dict, trial) -> str:
    return (f"hidden {trial.effects}; cause {rep['cause']}; ranking "
            f"{[(r['effect'], round(r['delta_bic'])) for r in rep['ranking']]}; confounded "
            f"{[c['effect'] for c in rep['confounded']]}; reasons {rep['reasons']}")


@pytest.mark.parametrize('effect_id', EFFECT_IDS)
def test_hidden_effect_is_named(tmp_path, effect_id):
    seed = 1000 + EFFECT_IDS.index(effect_id)
    trial = make_trial(np.random.default_rng(seed), [effect_id], duration=DURATION,
                       staircase_take=True, pulley=effect_id in NEEDS_PULLEY)
    rep = run_doctor(tmp_path, trial)
    info = _summary(rep, trial)
    assert rep['discrepancy_detected'], info
    assert rep['cause'] == effect_id, info
    assert rep['gain'] is not None and rep['gain'] > 0, info
    assert rep['extended']['effect'] == effect_id
    assert rep['extended']['heldout_rmse_m'] < rep['baseline']['heldout_rmse_m']
    # the extension carries the effect's parameter near the truth's sign and size
    e = EFFECTS[effect_id]
    fitted = rep['extended']['params'][e.param]
    true = e.value(trial.truth)
    null = e.null_value(trial.truth)
    assert np.sign(fitted - null) == np.sign(true - null), info
    assert rep['ranking'][0]['effect'] == effect_id


@pytest.mark.parametrize('staircase', [False, True], ids=['constant', 'staircase'])
def test_no_effect_no_discrepancy(tmp_path, staircase):
    trial = make_trial(np.random.default_rng(77 + staircase), [], duration=DURATION,
                       staircase_take=staircase)
    rep = run_doctor(tmp_path, trial)
    assert rep['discrepancy_detected'] is False, _summary(rep, trial)
    assert rep['cause'] is None
    assert rep['baseline']['heldout_rmse_m'] < 1e-3


def test_two_effects_stronger_named_first(tmp_path):
    rng = np.random.default_rng(4242)
    trial = make_trial(rng, {'rod_mass': 0.45, 'viscous_friction': 0.3}, duration=DURATION,
                       staircase_take=True)
    rep = run_doctor(tmp_path, trial, plots=True)
    info = _summary(rep, trial)
    assert rep['cause'] == 'rod_mass', info
    assert rep['ranking'][0]['effect'] == 'rod_mass'
    assert rep['gain'] > 0
    # the human report and its plots
    out = tmp_path / 'run_out'
    md = (out / 'report.md').read_text()
    assert 'rod_mass' in md and 'residuals.png' in md
    for png in ('residuals.png', 'heldout.png'):
        assert (out / png).stat().st_size > 10_000
    # the extended parameters file runs in the simulator and carries the effect
    from kf_board_ros.model.params import load_params
    from kf_board_ros.model.simulator import simulate
    ext = load_params(out / 'extended.yaml')
    assert ext.rod_mass_fraction == pytest.approx(rep['extended']['params']['rod_mass_fraction'])
    assert simulate(ext, 0.5).x1.size > 0


@pytest.mark.parametrize('effect_id', CONSTANT_CONFOUNDED)
def test_constant_take_reports_confounded_not_a_false_cause(tmp_path, effect_id):
    # the lower half of the plausible range: at its top, guide friction shows on a constant
    # take through the crank-angle shape of its torque loss (and is then named, rightly)
    rng = np.random.default_rng(2000 + EFFECT_IDS.index(effect_id))
    lo, hi = EFFECTS[effect_id].plausible
    trial = make_trial(rng, {effect_id: rng.uniform(lo, 0.5 * (lo + hi))}, duration=DURATION)
    rep = run_doctor(tmp_path, trial)
    info = _summary(rep, trial)
    assert rep['cause'] in (None, 'unexplained'), info
    confounded = {c['effect']: c for c in rep['confounded']}
    assert effect_id in confounded, info
    assert confounded[effect_id]['experiment']
    assert any(r['effect'] == effect_id for r in rep['recommendations'])
