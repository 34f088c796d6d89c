"""The doctor's pieces: effect catalogue, residual statistics, command-line errors."""
from __future__ import annotations

import math
import types

import numpy as np
import pytest

from kf_board_ros.doctor import diagnostics as D
from kf_board_ros.doctor.cli import main
from kf_board_ros.doctor.doctor import DoctorConfig, hopeless_gate
from kf_board_ros.doctor.effects import CANDIDATES, EFFECT_IDS, EFFECTS, get_effect
from kf_board_ros.doctor.errors import EffectError
from kf_board_ros.model.params import BoardParams
from kf_board_ros.model.simulator import simulate

INTERFACE_IDS = ('static_friction', 'viscous_friction', 'direction_dependent_friction',
                 'floor_slope', 'sensor_latency', 'wheel_inertia', 'rod_mass',
                 'slider_guide_friction', 'motor_torque_speed')


def test_catalogue_covers_the_interface_ids():
    assert set(EFFECT_IDS) == set(INTERFACE_IDS)
    for e in EFFECTS.values():
        assert e.meaning and e.absorbed_by and e.experiment
        lo, hi = e.plausible
        assert 0 < lo < hi
        assert e.param in BoardParams.__dataclass_fields__


@pytest.mark.parametrize('effect_id', EFFECT_IDS)
def test_null_value_is_the_base_model_and_an_instance_changes_it(effect_id):
    e = EFFECTS[effect_id]
    p = BoardParams.paper_experiment().replace(mu=0.25, torque=0.25)
    assert e.magnitude(p) == pytest.approx(0.0)
    base = simulate(p, 1.0, rtol=1e-9)
    same = simulate(e.apply(p, 0.0), 1.0, rtol=1e-9)
    np.testing.assert_allclose(same.x1, base.x1, atol=1e-12)
    mag = e.plausible[1]
    q = e.apply(p, mag)
    assert e.magnitude(q) == pytest.approx(mag)
    if effect_id != 'sensor_latency':  # a measurement effect: the dynamics are unchanged
        changed = simulate(q, 1.0, rtol=1e-9)
        assert np.max(np.abs(changed.x1 - base.x1)) > 1e-5 or np.max(
            np.abs(changed.theta - base.theta)) > 1e-3


def test_every_candidate_is_reported_under_an_interface_id():
    """The doctor tries both motor laws and names either motor_torque_speed, with its form;
    both static friction laws likewise (static_friction), both drag laws (viscous_friction);
    every other candidate is its own interface id."""
    assert {e.reported_id for e in CANDIDATES.values()} == set(INTERFACE_IDS)
    motor = {e.form: i for i, e in CANDIDATES.items() if e.reported_id == 'motor_torque_speed'}
    assert motor == {'command_independent': 'motor_torque_speed',
                     'command_proportional': 'motor_torque_speed_proportional'}
    assert CANDIDATES['motor_torque_speed_proportional'].param == 'motor_speed_drop'
    friction = {e.form: i for i, e in CANDIDATES.items() if e.reported_id == 'static_friction'}
    assert friction == {'step': 'static_friction', 'stribeck': 'stribeck_friction'}
    drag = {e.form: i for i, e in CANDIDATES.items() if e.reported_id == 'viscous_friction'}
    assert drag == {'linear': 'viscous_friction', 'quadratic': 'quadratic_drag'}
    assert CANDIDATES['quadratic_drag'].refines == 'viscous_friction'


def test_hopeless_gate_names_only_an_extension_that_explains_everything():
    """A base fit with RSS/n above hopeless_ratio: a cause that passed the held-out rule is
    kept only when its extension leaves no misfit beyond noise; below the ratio the gate
    changes nothing."""
    cfg = DoctorConfig()
    best = types.SimpleNamespace(effect='viscous_friction')   # a Refit that passed
    n = 1000
    hopeless = 2.0 * cfg.hopeless_ratio * n
    assert hopeless_gate(best, False, hopeless, n, cfg) == (best, None)
    kept, why = hopeless_gate(best, True, hopeless, n, cfg)
    assert kept is None and 'cannot follow' in why and 'viscous_friction' in why
    kept, why = hopeless_gate(None, True, hopeless, n, cfg)
    assert kept is None and 'no extension' in why
    ordinary = 0.5 * cfg.hopeless_ratio * n
    assert hopeless_gate(best, True, ordinary, n, cfg) == (best, None)
    assert hopeless_gate(None, True, ordinary, n, cfg) == (None, None)


def test_bad_effects_are_refused():
    with pytest.raises(EffectError, match='unknown effect'):
        get_effect('gremlins')
    with pytest.raises(EffectError):
        EFFECTS['viscous_friction'].apply(BoardParams(), -1.0)
    with pytest.raises(EffectError):
        EFFECTS['static_friction'].apply(BoardParams(), -0.1)
    with pytest.raises(EffectError):
        EFFECTS['floor_slope'].apply(BoardParams(), 0.9)


def test_ljung_box_tells_white_from_correlated():
    rng = np.random.default_rng(0)
    white = rng.standard_normal(2000)
    q, p = D.ljung_box(white, 20)
    assert p > 1e-3
    ar = np.zeros(2000)
    for i in range(1, 2000):
        ar[i] = 0.5 * ar[i - 1] + white[i]
    q2, p2 = D.ljung_box(ar, 20)
    assert p2 < 1e-10 and q2 > q
    # segments: correlation only across borders does not count
    seg = np.repeat(np.arange(200), 10)
    blocks = np.repeat(rng.standard_normal(200), 10)
    assert D.ljung_box(blocks, 5)[1] < 1e-10
    assert D.ljung_box(blocks + 1e-9 * white, 5, seg)[0] > 0  # defined, finite
    assert math.isnan(D.ljung_box(white[:10], 20)[0])


def test_chi2_excess_spectrum_and_cross_correlation():
    rng = np.random.default_rng(1)
    r = rng.standard_normal(5000)
    assert abs(D.chi2_excess(r, 5000)) < 4
    assert D.chi2_excess(1.2 * r, 5000) > 10
    t = np.arange(0, 10, 1 / 120)
    f, share = D.spectrum_peak(t, np.sin(2 * np.pi * 3.3 * t) + 0.1 * rng.standard_normal(t.size))
    assert f == pytest.approx(3.3, abs=0.15) and share > 0.3
    x = rng.standard_normal(1000)
    c, lag = D.cross_correlation(np.roll(x, 3), x)
    assert lag == 3 and c > 0.9


def test_cli_refuses_missing_bag(tmp_path, capsys):
    assert main([str(tmp_path / 'nope'), '--out', str(tmp_path / 'o'), '--quiet']) == 2
    assert 'nope' in capsys.readouterr().err


@pytest.mark.parametrize('arg', ['take', 'take:', 'take:abc', 'take:-1', 'take:nan'])
def test_cli_refuses_bad_calibration_argument(tmp_path, arg):
    with pytest.raises(SystemExit) as exc:
        main([str(tmp_path), '--calibration', arg])
    assert exc.value.code == 2


def test_cli_refuses_garbage_bag_and_missing_topics(tmp_path, capsys):
    from kf_board_ros.bag.experiment import Experiment, PoseSeries
    from kf_board_ros.bag.writer import write_experiment
    junk = tmp_path / 'junk'
    junk.mkdir()
    (junk / 'metadata.yaml').write_text('::: not yaml [')
    assert main([str(junk), '--quiet', '--out', str(tmp_path / 'o1')]) == 2
    assert 'junk' in capsys.readouterr().err
    t = 100 + np.arange(200) / 120
    board = PoseSeries.from_arrays(t, np.zeros((200, 3)))
    bag = write_experiment(tmp_path / 'board_only', Experiment(board=board))
    assert main([str(bag), '--quiet', '--out', str(tmp_path / 'o2')]) == 2
    err = capsys.readouterr().err
    assert 'joint_states' in err and 'slider/pose' in err


def test_cli_refuses_too_short_recording(tmp_path, capsys):
    from kf_board_ros.bag.writer import write_experiment
    from kf_board_ros.doctor.trials import make_trial
    trial = make_trial(np.random.default_rng(3), [], duration=2.0)
    bag = write_experiment(tmp_path / 'short', trial.experiment)
    assert main([str(bag), '--quiet', '--out', str(tmp_path / 'o')]) == 2
    assert 'too short' in capsys.readouterr().err


def test_misfit_verdict_and_unexplained_description():
    lb_white = {'Q': 20.0, 'p': 0.4, 'n': 800}
    base = dict(rss=3000.0, n=3200, dof=3100, chi2_excess=-1.3,
                ljung_box={'x1': lb_white, 'slider_x': lb_white, 'slider_z': lb_white,
                           'theta': {'Q': 900.0, 'p': 0.0, 'n': 700}},
                channel_rms={}, prior_residuals=[0.5],
                cross_correlation={'sgn_v': {'lag0': 0.1, 'max': 0.6, 'lag': 2},
                                   'omega': {'lag0': 0.0, 'max': -0.2, 'lag': 0},
                                   'cos_theta': {'lag0': 0.0, 'max': 0.05, 'lag': 0}},
                spectrum={'dominant_hz': 6.2, 'power_share': 0.4, 'crank_hz': 3.1,
                          'ratio_to_crank': 2.0},
                by_phase={}, by_motion={}, stick={}, gait={})
    # the encoder's quantisation residual is not white, yet it is no misfit
    assert D.Diagnostics(**base).detected() == (False, [])
    bad = dict(base, chi2_excess=12.0)
    ok, reasons = D.Diagnostics(**bad).detected()
    assert ok and 'noise level' in reasons[0]
    prior = dict(base, prior_residuals=[0.1, -7.5])
    assert D.Diagnostics(**prior).detected()[0]
    text = D.describe_unexplained(D.Diagnostics(**bad))
    assert text.index('sgn_v') < text.index('omega')
    assert '6.20 Hz' in text and '2.00 x the crank' in text


def test_an_effect_probe_the_simulator_cannot_integrate_does_not_stop_the_diagnosis(monkeypatch):
    """A probe that fails (e.g. a step size underflow) costs that effect its column only."""
    import numpy as np
    from kf_board_ros.doctor import shooting
    from kf_board_ros.doctor.doctor import diagnose
    from kf_board_ros.doctor.errors import DiagnosisError
    from kf_board_ros.doctor.trials import START, make_trial
    real = shooting.predict_windows

    def fragile(data, params, *args, **kwargs):
        if params.rod_mass_fraction != 0.0:
            raise DiagnosisError('window 0: simulation failed: step size underflow')
        return real(data, params, *args, **kwargs)
    monkeypatch.setattr(shooting, 'predict_windows', fragile)
    trial = make_trial(np.random.default_rng(7), {'viscous_friction': 0.4}, duration=6.0)
    diag = diagnose(trial.experiment, START, effects=['viscous_friction', 'rod_mass'])
    rod = next(s for s in diag.screens if s.effect == 'rod_mass')
    assert rod.lm == 0.0 and not rod.eligible
    assert diag.discrepancy_detected and diag.cause == 'viscous_friction'


def test_refit_starts_add_mid_plausible_on_the_line_search_side():
    from kf_board_ros.doctor.doctor import _starts
    p = BoardParams.paper_experiment()
    sf = EFFECTS['static_friction']           # relative excess 0.35-0.7: mid 0.525
    starts = _starts(sf, p, p.mu * 1.175, p.mu * 0.9)
    assert starts[0] == (p.mu * 1.175, p.mu * 0.9)
    assert starts[1] == pytest.approx((p.mu * 1.525, p.mu))
    assert len(_starts(sf, p, p.mu * 1.5, p.mu)) == 1      # already near the middle
    fs = EFFECTS['floor_slope']               # two-sided: the middle on the side found
    assert _starts(fs, p, -0.004, p.mu)[1] == pytest.approx((-0.02, p.mu))
    assert _starts(fs, p, 0.004, p.mu)[1] == pytest.approx((0.02, p.mu))
    for e in EFFECTS.values():                # every start is inside the refit's bounds
        for v, _mu in _starts(e, p, e.null_value(p), p.mu):
            lo, hi = e.fit_bounds(p)
            assert (lo <= v - p.mu <= hi) if e.param == 'mu_s' else (lo <= v <= hi)


def test_lab_adopts_only_an_extension_that_passed_the_heldout_rule():
    """The virtual lab's extended twin takes the doctor's extension only when the report shows
    it passed the held-out rule (a cause, its ranking entry credible, a BIC gain)."""
    from kf_board_ros.lab.pipeline import extension_rejected  # noqa: PLC0415
    ok = {'discrepancy_detected': True, 'cause': 'static_friction',
          'extended': {'effect': 'static_friction', 'params': {'mu_s': 0.15}},
          'ranking': [{'effect': 'floor_slope', 'delta_bic': -900.0, 'heldout_credible': False},
                      {'effect': 'static_friction', 'delta_bic': -400.0,
                       'heldout_credible': True}]}
    assert extension_rejected(ok) is None
    assert 'no effect named' in extension_rejected(dict(ok, extended=None))
    assert 'names no cause' in extension_rejected(dict(ok, cause='unexplained'))
    assert 'names no cause' in extension_rejected(dict(ok, discrepancy_detected=False))
    failed = dict(ok, ranking=[dict(ok['ranking'][1], heldout_credible=False)])
    assert 'did not pass the held-out rule' in extension_rejected(failed)
    assert 'did not pass the held-out rule' in extension_rejected(dict(ok, ranking=[]))
    weak = dict(ok, ranking=[dict(ok['ranking'][1], delta_bic=-3.0)])
    assert 'no significant BIC gain' in extension_rejected(weak)



def test_advice_never_asks_for_what_the_take_already_has():
    """The separating experiment given what the recording has: a staircase take is not told to
    record a staircase, the floor_slope / direction_dependent_friction tie gets the
    heading-reversed take, a missing part (pulley takes, weighing) is named alone."""
    from kf_board_ros.doctor.doctor import separating_experiment  # noqa: PLC0415
    constant = {'staircase': False, 'calibration': False, 'total_mass': False}
    stair = dict(constant, staircase=True)
    full = {'staircase': True, 'calibration': True, 'total_mass': True}
    assert 'torque staircase' in separating_experiment(['slider_guide_friction'], constant)
    for effect in ('sensor_latency', 'slider_guide_friction'):
        text = separating_experiment([effect], stair)
        assert 'other operating points than this staircase' in text
    motor = separating_experiment(['motor_torque_speed'], stair)
    assert 'pulley' in motor and 'weighed' in motor and 'torque staircase' not in motor
    assert 'torque staircase' not in separating_experiment(['wheel_inertia'], full)
    for have in (constant, stair):
        tie = separating_experiment(['floor_slope', 'direction_dependent_friction'], have)
        assert 'turned around' in tie
    assert 'torque staircase' in separating_experiment(['rod_mass', 'wheel_inertia'], constant)
    assert 'than this staircase' in separating_experiment(['rod_mass', 'wheel_inertia'], stair)
