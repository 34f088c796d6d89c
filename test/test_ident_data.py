"""Command steps moved to when the applied torque (joint effort) shows them (ident.data)."""
import numpy as np
import pytest

from kf_board_ros.ident.data import applied_times


def _ticks(tu, uu, lag, rng, noise=1.5e-3, period=0.01, t_end=4.0, phase=0.0043):
    """Joint stamps at a driver's ticks and the effort: each command applied at the first tick
    at least ``lag`` after its stamp, plus whole-percent-like noise."""
    te = phase + period * np.arange(int(t_end / period))
    applied = np.zeros_like(te)
    true_times = []
    for t_c, u in zip(tu, uu):
        k = int(np.searchsorted(te, t_c + lag))
        applied[k:] = u
        true_times.append(te[k])
    return te, applied + rng.uniform(-noise, noise, te.size), np.array(true_times)


def test_clear_steps_move_to_the_tick_that_applied_them():
    rng = np.random.default_rng(1)
    tu = np.array([0.0, 1.003, 2.0071, 3.0])
    uu = np.array([0.0, 0.16, 0.20, 0.13])
    te, effort, truth = _ticks(tu, uu, 0.0065, rng)
    moved = applied_times(tu, uu, te, effort)
    assert moved[0] == tu[0]
    np.testing.assert_allclose(moved[1:], truth[1:], atol=1e-9)
    assert np.all(moved[1:] - tu[1:] > 0.0065)         # later than the stamps, by the lag


def test_small_absent_or_contradicting_efforts_keep_the_command_stamps():
    rng = np.random.default_rng(2)
    tu = np.array([0.0, 1.0, 2.0])
    uu = np.array([0.1, 0.102, 0.2])                    # first step within the effort noise
    te, effort, truth = _ticks(tu, uu, 0.008, rng, noise=3e-3)
    moved = applied_times(tu, uu, te, effort)
    assert moved[1] == tu[1] and moved[2] == pytest.approx(truth[2])
    assert np.array_equal(applied_times(tu, uu, te, np.full(te.size, np.nan)), tu)
    flipped = applied_times(tu, uu, te, -effort)        # effort moving against the command
    assert np.array_equal(flipped, tu)
    assert np.array_equal(applied_times(tu[:1], uu[:1], te, effort), tu[:1])


def test_steps_faster_than_the_lag_stay_ordered():
    rng = np.random.default_rng(3)
    tu = np.array([0.0, 1.0, 1.004, 2.0])               # two commands within one tick
    uu = np.array([0.0, 0.1, 0.2, 0.0])
    te, effort, _ = _ticks(tu, uu, 0.02, rng)
    moved = applied_times(tu, uu, te, effort)
    assert np.all(np.diff(moved) > 0)


def test_a_long_rest_before_the_motor_starts_is_cut_to_the_lead_in():
    from kf_board_ros.ident.data import prepare
    from kf_board_ros.ident.synthetic import synthesize
    from kf_board_ros.model.params import load_params
    from pathlib import Path
    params = load_params(Path(__file__).resolve().parents[1] / 'config' / 'paper_experiment.yaml')
    run = synthesize(params, 5.0, np.random.default_rng(5), torque=([0.0, 3.0], [0.0, 0.18]))
    whole = prepare(run.experiment, lead_in=None)
    cut = prepare(run.experiment)
    t_move = whole.first_motion()
    assert 3.0 < t_move < 3.1                           # the crank leaves rest right after 3 s
    assert cut.t_start == pytest.approx(t_move - 0.5, abs=0.02) and whole.t_start < 0.02
    assert cut.t_end == whole.t_end and cut.te.size < whole.te.size
    assert np.array_equal(cut.tu, whole.tu)             # the command table stays whole
    resting = synthesize(params, 2.0, np.random.default_rng(6), torque=0.0)
    assert prepare(resting.experiment).t_start == prepare(resting.experiment, lead_in=None).t_start
