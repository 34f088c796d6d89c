"""The doctor against truths it has never seen (kf_board_ros.doctor.alt_truth).

The second truth generator has its own Lagrangian, friction and motor laws, integrator and
sensor model. The generator is checked against physics and against the model core where the
laws coincide; the doctor is then run blind, as the ``doctor`` executable on bags, and must
follow the rule: the right cause, a reported tie including it, ``none``/``unexplained``, or a
cause with ``remaining_discrepancy`` -- never a wrong cause presented as the whole story.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from kf_board_ros.doctor.alt_truth import (ALT_TRUTHS, AltBoard, AltSensors, AltTruthError,
                                           make_alt_trial, sample, simulate_alt, verdict,
                                           write_trial)
from kf_board_ros.doctor.cli import main
from kf_board_ros.doctor.doctor import DoctorConfig, Heldout, compare_heldout
from kf_board_ros.doctor.trials import START
from kf_board_ros.model.params import BoardParams, to_ros_yaml
from kf_board_ros.model.simulator import simulate

CONST = (np.array([0.0]), np.array([0.18]))


def test_no_effect_agrees_with_the_model_core():
    """Where the laws coincide (Coulomb floor, no effect) two independent derivations and
    integrators give the same motion: a check of both."""
    t = np.linspace(0.0, 3.0, 1201)
    alt = simulate_alt(AltBoard(), 3.0, t, CONST)
    ref = simulate(BoardParams.paper_experiment().replace(mu=0.15, torque=0.18), 3.0,
                   t_out=t, rtol=1e-11)
    assert np.max(np.abs(alt['x1'] - ref.x1)) < 1e-6
    assert np.max(np.abs(alt['theta'] - ref.theta)) < 1e-5
    assert abs(alt['x1'][-1]) > 0.05     # it walks


def test_step_size_convergence():
    t = np.linspace(0.0, 2.0, 401)
    b = AltBoard(mu_s=0.3, friction_law='stribeck')
    fine = simulate_alt(b, 2.0, t, CONST, step=1e-5)
    coarse = simulate_alt(b, 2.0, t, CONST, step=4e-5)
    assert np.max(np.abs(fine['x1'] - coarse['x1'])) < 2e-5


def test_strong_static_friction_regime():
    """mu_s = 2.8 mu_k on the paper floor: stuck ~40 % of every cycle, never sliding back
    (the truth of issue 11.1)."""
    t = np.linspace(0.0, 5.0, 4001)
    tr = simulate_alt(AltBoard(mu_k=0.08, mu_s=0.224), 5.0, t, CONST)
    late = t > 1.0
    assert 0.3 < np.mean(tr['mode'][late] == 0) < 0.55
    assert not np.any(tr['mode'][late] == -1)
    assert np.all(np.diff(tr['x1']) > -1e-9)


def test_smooth_law_never_sticks_and_motor_laws_differ():
    t = np.linspace(0.0, 2.0, 801)
    smooth = simulate_alt(AltBoard(friction_law='smooth', eps=0.004), 2.0, t, CONST)
    assert not np.any(smooth['mode'] == 0)
    stair = (np.array([0.0, 1.0]), np.array([0.15, 0.23]))
    prop = simulate_alt(AltBoard(motor_law='proportional', omega0=47.0, gain=1.2), 2.0, t,
                        stair)
    w = prop['omega']
    # tau = k c (1 - w / omega0): the torque drop is the speed fraction, at every level
    drop = 1.0 - prop['tau_motor'] / (1.2 * np.where(t <= 1.0, 0.15, 0.23))
    away = (np.abs(t - 1.0) > 1e-3) & (t > 0)    # not at a step (a sample straddles it)
    assert np.allclose(drop[away], w[away] / 47.0, atol=1e-4)
    assert 0.2 < np.mean(drop[t > 1.5]) < 0.6


def test_energy_balance_without_friction_losses():
    """No floor friction work in stick: with the board held (huge mu_s), the motor work
    equals the crank's kinetic + potential energy plus the damping losses."""
    t = np.linspace(0.0, 0.5, 20001)
    b = AltBoard(mu_k=2.0, mu_s=2.0)
    tr = simulate_alt(b, 0.5, t, CONST)
    assert np.all(tr['mode'] == 0)
    th, w = tr['theta'], tr['omega']
    st = np.sin(th)
    p = b.r * np.cos(th) + np.sqrt(b.l ** 2 - b.r ** 2 * st ** 2)
    dp = -b.r * st - b.r ** 2 * st * np.cos(th) / np.sqrt(b.l ** 2 - b.r ** 2 * st ** 2)
    energy = 0.5 * (b.I + b.m * dp ** 2) * w ** 2 + b.m * b.g * p * math.sin(b.phi)
    loss = b.d_c * np.concatenate([[0.0], np.cumsum(0.5 * (w[1:] ** 2 + w[:-1] ** 2)
                                                    * np.diff(t))])
    work = 0.18 * (th - th[0])
    assert np.max(np.abs((energy - energy[0]) + loss - work)) < 1e-4 * work[-1]


def test_sensor_model():
    rng = np.random.default_rng(3)
    exp, _ = sample(AltBoard(), AltSensors(latency=0.008, latency_jitter=0.002), 4.0, CONST,
                    rng)
    dt = np.diff(exp.board.stamp)
    assert 100 < 1.0 / np.median(dt) < 140
    q = math.radians(1.0)
    assert np.allclose(exp.crank.position / q, np.round(exp.crank.position / q), atol=1e-6)
    assert len(exp.board) < 0.99 * 4.0 * 120    # dropped frames and a dropout burst


def test_bad_parameters_are_refused():
    with pytest.raises(AltTruthError):
        AltBoard(mu_k=0.2, mu_s=0.1)
    with pytest.raises(AltTruthError):
        AltBoard(friction_law='lugre')
    with pytest.raises(AltTruthError):
        simulate_alt(AltBoard(), 1.0, np.array([0.5, 0.1]), CONST)


def test_verdict_classifies_reports():
    spec = ALT_TRUTHS['stribeck']
    assert verdict(spec, {'discrepancy_detected': False}) == 'none'
    assert verdict(spec, {'discrepancy_detected': True, 'cause': 'unexplained'}) == \
        'unexplained'
    assert verdict(spec, {'discrepancy_detected': True, 'cause': 'static_friction'}) == 'right'
    assert verdict(spec, {'discrepancy_detected': True, 'cause': 'rod_mass',
                          'equally_explained_by': ['static_friction']}) == 'right'
    assert verdict(spec, {'discrepancy_detected': True, 'cause': 'rod_mass',
                          'remaining_discrepancy': True}) == 'partial'
    assert verdict(spec, {'discrepancy_detected': True, 'cause': 'rod_mass',
                          'remaining_discrepancy': False}) == 'false'
    assert verdict(spec, {'discrepancy_detected': True, 'cause': 'static_friction',
                          'second_cause': 'rod_mass', 'remaining_discrepancy': False}) == \
        'false'


def _ho(free, chi2, n=1000):
    return Heldout(dict(zip(('x1', 'slider_x', 'slider_z', 'theta'), free)),
                   dict(zip(('x1', 'slider_x', 'slider_z', 'theta'), chi2)),
                   dict.fromkeys(('x1', 'slider_x', 'slider_z', 'theta'), n), 0.0)


def test_compare_heldout_beyond_noise():
    cfg = DoctorConfig()
    sigma = {'x1': 2e-4, 'slider_x': 2e-4, 'slider_z': 2e-4, 'theta': 5e-3}
    base = _ho((7.5e-3, 7e-3, 1e-3, 0.2), (5000, 5000, 1100, 1000))
    # issue 11.2: the free run of the board 38 % worse -> worse beyond noise
    worse = compare_heldout(base, _ho((10.3e-3, 7e-3, 1e-3, 0.2), (5050, 5000, 1100, 1000)),
                            sigma, cfg)
    assert worse['x1']['worsened'] and not worse['x1']['improved']
    # ... unless the windowed test (windows' states refitted on the tail) finds it better:
    # a free run through stick-slip drifts with any small error of the stick timing
    drift = compare_heldout(base, _ho((10.3e-3, 7e-3, 1e-3, 0.2), (1200, 1300, 1100, 1000)),
                            sigma, cfg)
    assert drift['x1']['improved'] and not drift['x1']['worsened']
    assert drift['x1']['free_run']['worsened']
    # windowed worse beyond noise vetoes whatever the free run says
    veto = compare_heldout(base, _ho((2e-3, 7e-3, 1e-3, 0.2), (9000, 5000, 1100, 1000)),
                           sigma, cfg)
    assert veto['x1']['worsened'] and not veto['x1']['improved']
    # a change within the noise on every channel is neither
    same = compare_heldout(base, _ho((7.45e-3, 7e-3, 1e-3, 0.2), (4950, 5010, 1100, 990)),
                           sigma, cfg)
    assert not any(v['improved'] or v['worsened'] for v in same.values())
    better = compare_heldout(base, _ho((2e-3, 2e-3, 1e-3, 0.2), (1100, 1200, 1100, 1000)),
                             sigma, cfg)
    assert better['x1']['improved'] and not any(v['worsened'] for v in better.values())
    # a windowed test the extension could not run counts as worse
    broken = Heldout(base.free_rmse, {}, {}, math.inf)
    assert compare_heldout(base, broken, sigma, cfg)['x1']['worsened']


#: a Stribeck truth's draw (v_s 5.6 mm/s, mu_s 1.55 mu_k) whose step-law refit is not
#: credible on the held-out tail (the bench's seed 13)
STRIBECK_SEED = (13, 1, 0)


def run_blind(tmp_path, name: str, seed) -> tuple[dict, object]:
    trial = make_alt_trial(name, np.random.default_rng(seed))
    argv = write_trial(trial, tmp_path, name)
    params = tmp_path / 'start.yaml'
    params.write_text(to_ros_yaml(START))
    out = tmp_path / f'{name}_out'
    assert main(argv + ['--params', str(params), '--out', str(out), '--quiet',
                        '--no-plots']) == 0
    rep = json.loads((out / 'report.json').read_text())
    for key in ('channel_gains', 'remaining_discrepancy', 'gain', 'cause'):
        assert key in rep
    return rep, trial


def run_blind_named(tmp_path, name: str, seed, cause: str, form: str) -> tuple[dict, object]:
    """A blind run that must name ``cause`` with ``form``, the whole misfit explained and a
    held-out gain above 0.5; returns (the extended model's params, the trial)."""
    rep, trial = run_blind(tmp_path, name, seed)
    _check_rule(rep, trial)
    info = (trial.drawn, rep['reasons'])
    assert rep['cause'] == cause, info
    assert rep['extended']['form'] == form, info
    assert rep['remaining_discrepancy'] is False, info
    assert rep['gain'] > 0.5
    return rep['extended']['params'], trial


def _check_rule(rep: dict, trial) -> None:
    v = verdict(trial.spec, rep)
    assert v != 'false', (f'{trial.spec.name} ({trial.drawn}): named {rep["cause"]} with no '
                          f'remaining discrepancy; reasons {rep["reasons"]}')
    if rep['cause'] not in (None, 'unexplained') and rep['discrepancy_detected']:
        cg = rep['channel_gains']
        assert set(cg) == {'x1', 'slider_x', 'slider_z', 'theta'}


# one blind run in the default suite: the fast-decay motor of issue 11.2 (its base fit misfits
# at RSS/n ~1600, beyond the doctor's hopeless ratio); every truth under the slow marker
def test_blind_fast_decay_motor_is_named_with_its_form(tmp_path):
    """tau = k c (1 - omega / omega0): named motor_torque_speed, form command_proportional,
    the drop 1/omega0 recovered, the whole misfit explained."""
    params, trial = run_blind_named(tmp_path, 'motor_proportional', 22, 'motor_torque_speed',
                                    'command_proportional')
    assert params['motor_speed_drop'] == pytest.approx(1.0 / trial.board.omega0, rel=0.1)


def test_the_stribeck_law_refines_the_step_law():
    """Static friction's two laws: the Stribeck law is a candidate reported as
    static_friction, never screened on its own (no effect without mu_s > mu), refitted with
    mu_s free, from the step law's friction and the parameters file's masses."""
    from types import SimpleNamespace  # noqa: PLC0415

    from kf_board_ros.doctor.doctor import _effect_free, _refinement_starts  # noqa: PLC0415
    from kf_board_ros.doctor.effects import CANDIDATES, EFFECT_IDS  # noqa: PLC0415
    e = CANDIDATES['stribeck_friction']
    assert 'stribeck_friction' not in EFFECT_IDS
    assert (e.reported_id, e.form, e.refines) == ('static_friction', 'stribeck',
                                                  'static_friction')
    assert CANDIDATES['static_friction'].form == 'step'
    p = START.replace(mu=0.15)
    free = _effect_free(e, p)
    assert set(free) == {'mu_s', 'stribeck_velocity'}
    assert free['stribeck_velocity'][0] > 0.0      # fitted in log scale
    step = START.replace(M=0.13, m=0.07, mu=0.14, mu_s=0.22)
    parent = SimpleNamespace(params=step, result=SimpleNamespace(values={
        'M': 0.13, 'm': 0.07, 'torque_gain': 1.1, 'mu': 0.14, 'mu_s': 0.22,
        'slider_offset_x': 0.003}))
    starts = _refinement_starts(e, parent, START, {'M': None, 'm': None, 'torque_gain': None,
                                                  'mu': None})
    assert [s['stribeck_velocity'] for s in starts] == pytest.approx([0.003, 0.006])
    for s in starts:
        assert (s['M'], s['m'], s['torque_gain']) == (START.M, START.m, START.torque_gain)
        assert (s['mu'], s['mu_s']) == (0.14, 0.22)
        assert 'slider_offset_x' not in s


def test_the_quadratic_drag_refines_the_linear_one():
    """Floor drag's two laws: c v (viscous_friction, form linear) and c v + c2 v|v| (the
    candidate quadratic_drag, reported as viscous_friction, form quadratic), refitted with c
    free, after a significant linear refit that still misfits; no short-window pass (that is
    for the rugged laws of a threshold effect)."""
    from kf_board_ros.doctor.doctor import DoctorConfig, _effect_free  # noqa: PLC0415
    from kf_board_ros.doctor.effects import CANDIDATES, EFFECT_IDS  # noqa: PLC0415
    e = CANDIDATES['quadratic_drag']
    assert 'quadratic_drag' not in EFFECT_IDS
    assert (e.reported_id, e.form, e.refines) == ('viscous_friction', 'quadratic',
                                                  'viscous_friction')
    assert CANDIDATES['viscous_friction'].form == 'linear'
    assert set(_effect_free(e, START)) == {'viscous_friction', 'quadratic_drag'}
    assert e.refines not in DoctorConfig().always_refit


def test_stuck_starts_spread_around_the_files_mu_when_the_base_fit_dropped_the_friction():
    """A base fit can imitate long stick phases with the masses and window states and drop mu
    to its bound (strong static truth, seed (12, 2, 0): base mu 1e-4): the spread starts then
    lie around the parameters file's mu, else around the base fit's."""
    from types import SimpleNamespace  # noqa: PLC0415

    from kf_board_ros.doctor.doctor import STUCK_STARTS, _stuck_starts  # noqa: PLC0415
    base_free = {'M': None, 'm': None, 'torque_gain': None, 'mu': None}
    values = {'M': 0.137, 'm': 0.057, 'torque_gain': 1.2, 'slider_offset_x': 0.002}
    for base_mu, ref in ((1e-4, START.mu), (0.2, 0.2)):
        base = SimpleNamespace(params=START.replace(mu=base_mu), values=dict(values, mu=base_mu))
        starts = _stuck_starts(base, START, base_free)
        got = [v for s in starts for v in (s['mu'], s['mu_s'])]
        assert got == pytest.approx([v * ref for ab in STUCK_STARTS for v in ab])
        for s in starts:
            assert (s['M'], s['m'], s['torque_gain']) == (START.M, START.m, START.torque_gain)
            assert s['slider_offset_x'] == 0.002


QUADRATIC_SEED = (13, 4, 0)


@pytest.mark.slow
def test_blind_quadratic_drag_is_named_with_its_form(tmp_path):
    """F = -c2 v|v| on the floor: the linear drag's refit predicts slider_x on the held-out
    tail (the staircase's last, fastest level) worse; the quadratic law explains the misfit:
    viscous_friction, form quadratic, c2 recovered."""
    params, trial = run_blind_named(tmp_path, 'quadratic_drag', QUADRATIC_SEED,
                                    'viscous_friction', 'quadratic')
    assert params['quadratic_drag'] == pytest.approx(trial.board.c_quad, rel=0.2)


@pytest.mark.slow
def test_blind_stribeck_friction_is_named_with_its_form(tmp_path):
    """mu(v) = mu_k + (mu_s - mu_k) exp(-(v / v_s)^2): the step law's refit predicts the
    held-out tail worse on the board channels, the Stribeck law's explains the whole misfit:
    static_friction, form stribeck, v_s and mu_s recovered."""
    params, trial = run_blind_named(tmp_path, 'stribeck', STRIBECK_SEED, 'static_friction',
                                    'stribeck')
    assert params['stribeck_velocity'] == pytest.approx(trial.board.v_s, rel=0.25)
    assert params['mu_s'] == pytest.approx(trial.board.mu_s, rel=0.05)


@pytest.mark.slow
def test_blind_pair_whose_first_effect_alone_fits_the_training_span_worse(tmp_path):
    """Static friction (mu_s 1.65 mu_k) and a floor slope of 0.017 rad (the bench's seed 16):
    the static-friction refit alone fits the training span worse than the base model (delta
    BIC +32383: the slope's misfit bends it) while it predicts the held-out windows three times
    better; every effect that fits the span better predicts the tail worse. The pair from the
    static-friction refit is named (before: 'unexplained', the only pair tried being the
    confounded heading pair), with the whole misfit explained."""
    rep, trial = run_blind(tmp_path, 'static_and_slope', (16, 10, 0))
    _check_rule(rep, trial)
    info = (trial.drawn, rep['reasons'], rep['second_stage'])
    assert rep['cause'] == 'static_friction', info
    assert rep['second_cause'] in ('floor_slope', 'direction_dependent_friction'), info
    assert rep['remaining_discrepancy'] is False, info
    assert rep['channel_gains']['x1'] > 0.5, info
    assert rep['extended']['params']['mu_s'] == pytest.approx(trial.board.mu_s, rel=0.15)


@pytest.mark.slow
@pytest.mark.parametrize('name', list(ALT_TRUTHS))
def test_blind_every_alternative_truth(tmp_path, name):
    rep, trial = run_blind(tmp_path, name, 100 + list(ALT_TRUTHS).index(name))
    _check_rule(rep, trial)


@pytest.mark.slow
@pytest.mark.parametrize('seed', [7, (12, 2, 0)], ids=['seed7', 'base_mu_dropped'])
def test_strong_static_refit_reaches_the_truths_likelihood(seed):
    """Issue 11.1: with mu_s = 2.8 mu_k the board is stuck ~43 % of every cycle; the doctor's
    static-friction refit must end at least as low as a fit started at the truth's own
    parameters (its likelihood compared with the truth's), and be named. (Before the spread
    starts of doctor._stuck_starts the refit ended at cost 2.6e5, mu 0.143, mu_s 0.271; the
    truth gives 1.6e3.) The draw (12, 2, 0) makes the base fit drop mu to its bound; the
    refit from spread starts around it stayed at the base fit's cost (delta BIC +9)."""
    from kf_board_ros.doctor.doctor import diagnose  # noqa: PLC0415
    from kf_board_ros.ident.fit import default_free, fit  # noqa: PLC0415
    trial = make_alt_trial('strong_static', np.random.default_rng(seed))
    d = diagnose(trial.experiment, START)
    refit = {rf.effect: rf for rf in d.refits}['static_friction']
    b = trial.board
    truth = START.replace(M=b.M, m=b.m, mu=b.mu_k, torque_gain=b.gain)
    free = dict(default_free(d.train, START))
    free['mu_s'] = (0.0, max(2.0 * b.mu_k, 0.3))
    at_truth = fit(d.train, truth, free=free, start={'mu_s': b.mu_s, 'mu': b.mu_k,
                                                     'torque_gain': b.gain},
                   sigma=d.inputs['sigma'], rtol=1e-7, warmup_window=None, window=1.5,
                   max_nfev=40)
    assert refit.result.cost <= 1.02 * at_truth.cost + 25.0, (refit.result.cost, at_truth.cost)
    assert d.cause == 'static_friction'
    assert abs(refit.params.mu_static / refit.params.mu - 2.8) < 0.3
