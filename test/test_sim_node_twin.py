"""The rclpy-free logic behind sim_node: twin time base, inputs, faults, clock sync, pacing."""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from kf_board_ros.model.errors import ParameterError
from kf_board_ros.model.params import BoardParams, field_names
from kf_board_ros.model.simulator import BoardStepper
from kf_board_ros.ros._twin import (
    MODEL_CHOICES, MODEL_RANGES, model_field_kinds,
    model_params_from_values, NODE_PARAMETERS, node_parameter_error, NS_PER_S, SimTimePacer,
    Twin, WallClockSync)


def crank_speed(twin, t0, t1):
    """Mean crank speed [rad/s] of the twin between t0 and t1 (advancing it)."""
    twin.advance_to(t0)
    a = twin.sample()
    twin.advance_to(t1)
    b = twin.sample()
    return (b.theta - a.theta) / (b.t - a.t)


def test_ticks_reproduce_one_long_run():
    twin = Twin(BoardParams())
    for k in range(1, 401):
        assert twin.advance_to(k / 200) is None
    ref = BoardStepper(BoardParams())
    ref.advance(2.0)
    s = twin.sample()
    assert s.t == pytest.approx(2.0, abs=1e-12)
    assert s.x1 == pytest.approx(ref.x1, abs=1e-6)
    assert s.theta == pytest.approx(ref.theta, abs=1e-5)
    assert s.x1 > 0.01  # it walked forward
    x2, z2 = ref.slider_position()
    assert (s.x2, s.z2) == pytest.approx((x2, z2), abs=1e-5)
    assert s.normal > 0 and s.applied_torque == pytest.approx(0.3)


def test_advance_backward_or_nan_is_a_no_op():
    twin = Twin(BoardParams())
    twin.advance_to(0.1)
    before = twin.sample()
    for target in (0.05, 0.1, math.nan, -math.inf):
        twin.advance_to(target)
    assert twin.sample() == before


def test_torque_input_replaces_parameter_and_drops_non_finite():
    twin = Twin(BoardParams())
    assert twin.torque_source == 'parameter' and twin.torque_command == 0.3
    assert twin.set_torque_input(0.15)
    for bad in (math.nan, math.inf, -math.inf, 'x', None, True):
        assert not twin.set_torque_input(bad)
    assert twin.dropped_inputs == 6
    assert twin.torque_source == 'topic' and twin.torque_command == 0.15
    assert crank_speed(twin, 2.0, 3.0) == pytest.approx(14.95, rel=0.03)


def test_set_params_keeps_state_and_time():
    twin = Twin(BoardParams())
    twin.advance_to(1.0)
    before = twin.sample()
    twin.set_params(BoardParams.paper_experiment())
    after = twin.sample()
    assert (after.t, after.x1, after.theta, after.omega, after.v) == \
        (before.t, before.x1, before.theta, before.omega, before.v)
    assert twin.params.M == 0.111 and twin.rebuilds == 1
    assert crank_speed(twin, 3.0, 4.0) == pytest.approx(18.14, rel=0.02)


def test_reset_returns_to_initial_state_and_time_goes_on():
    params = BoardParams(x1_0=0.5, theta_0=1.0)
    twin = Twin(params)
    twin.set_torque_input(0.2)
    twin.advance_to(1.0)
    twin.reset()
    s = twin.sample()
    assert s.t == pytest.approx(1.0) and s.x1 == 0.5 and s.theta == 1.0 and s.v == 0.0
    assert twin.torque_source == 'topic' and twin.resets == 1
    twin.advance_to(1.5)
    assert twin.sample().t == pytest.approx(1.5)


def test_contact_loss_is_counted_with_its_interval():
    twin = Twin(BoardParams(torque=0.6))
    losses = [loss for k in range(1, 601) if (loss := twin.advance_to(k / 200)) is not None]
    assert losses, 'u = 0.6 N m makes the board hop (N <= 0) in this model'
    assert sum(loss.count for loss in losses) == twin.contact_losses == losses[-1].total
    assert all(loss.t_to - loss.t_from == pytest.approx(1 / 200) for loss in losses)
    assert not twin.halted


def test_contact_loss_stop_policy_halts_without_crashing():
    twin = Twin(BoardParams(torque=0.6, contact_loss='stop'))
    loss = None
    for k in range(1, 401):
        loss = loss or twin.advance_to(k / 200)
    assert twin.halted and 'contact lost' in twin.fault and loss.count == 1
    frozen = twin.sample()
    twin.advance_to(3.0)
    assert twin.sample().t == pytest.approx(3.0) and twin.sample().x1 == frozen.x1
    twin.reset()
    assert not twin.halted
    twin.advance_to(3.1)
    assert twin.sample().theta > 0


def test_sensor_latency_shifts_pose_time_only():
    twin = Twin(BoardParams(sensor_latency=0.03))
    twin.advance_to(0.5)
    s = twin.sample()
    assert s.pose_t == pytest.approx(s.t + 0.03)


# --------------------------------------------------------------------------- parameters
def test_every_field_has_a_kind_and_choices_match_board_params():
    kinds = model_field_kinds()
    assert set(kinds) == set(field_names())
    assert kinds['mu_s'] == 'optional_float' and kinds['gravity_sign_erratum'] == 'bool'
    for name, choices in MODEL_CHOICES.items():
        assert kinds[name] == 'str'
        for choice in choices:
            BoardParams(**{name: choice})
        with pytest.raises(ParameterError, match=name):
            BoardParams(**{name: 'bogus'})


@pytest.mark.parametrize('name', sorted(MODEL_RANGES))
def test_declared_ranges_match_board_params(name):
    """Just outside each descriptor range BoardParams refuses; on the closed bounds (or just
    inside an open one) it accepts, so the ROS ranges and the model's validation agree."""
    low, high = MODEL_RANGES[name]
    base = {'mu_s': None}
    eps = 1e-9 * max(1.0, abs(low), abs(high))
    for outside in (low - eps, high + eps):
        with pytest.raises(ParameterError, match=name):
            BoardParams(**{**base, name: outside})
    for inside in (low + eps, high - eps):
        kwargs = {**base, name: inside}
        if name == 'r':
            kwargs['l'] = 100.0
        if name in ('l',) and inside <= 0.025:
            kwargs['r'] = inside / 2
        if name == 'mu_s':
            kwargs['mu'] = 0.0
        if name == 'mu_backward_delta' and inside < 0:
            kwargs['mu'] = 10.0
        if name == 'rod_mass_fraction' and inside > 0.5:
            kwargs['rod_mass_fraction'] = 1 - 1e-6
        BoardParams(**kwargs)


def test_model_values_accept_ints_and_name_the_key():
    p = model_params_from_values({'M': 1, 'torque': 0, 'mu_s': None})
    assert p.M == 1.0 and isinstance(p.M, float) and p.mu_s is None
    for values, key in (({'M': -1.0}, 'M'), ({'M': 'heavy'}, 'M'), ({'mu': True}, 'mu'),
                        ({'kinematics': 3}, 'kinematics'), ({'mechanism': 'gear'}, 'mechanism'),
                        ({'gravity_sign_erratum': 1}, 'gravity_sign_erratum'),
                        ({'r': 0.1}, 'r'), ({'mu_s': 0.1}, 'mu_s'), ({'g': math.nan}, 'g'),
                        ({'typo': 1.0}, 'typo')):
        with pytest.raises(ParameterError, match=key):
            model_params_from_values(values)


_values = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6),
                    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8),
                    st.sampled_from(['exact', 'ellipse', 'speed', 'stop']))


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.sampled_from(field_names()), _values, max_size=4))
def test_garbage_model_values_are_refused_by_name_or_valid(values):
    try:
        p = model_params_from_values(values)
    except ParameterError as err:
        assert any(str(err).startswith(f'{name}:') for name in [*field_names(), 'r'])
    else:
        assert isinstance(p, BoardParams)


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(sorted(NODE_PARAMETERS)), _values)
def test_garbage_node_values_are_refused_by_name_or_valid(name, value):
    problem = node_parameter_error(name, value)
    if problem is not None:
        assert problem.startswith(f'{name}:')
    elif name == 'rate':
        assert 0 < value <= 10_000
    elif name == 'rate_factor':
        assert 0 <= value <= 1_000
    elif name == 'sim_time':
        assert isinstance(value, bool)
    elif name == 'applied_torque_timeout':
        assert 0 <= value <= 60
    elif name == 'max_applied_torque':
        assert 0 < value <= 100
    else:
        assert isinstance(value, str) and value.strip()


# --------------------------------------------------------------------------- time
def test_wall_clock_sync_follows_the_clock_and_rebases_on_jumps():
    sync = WallClockSync(max_jump=1.0)
    t0_ns = 1_700_000_000 * NS_PER_S
    assert sync.target(t0_ns, 0.0) == 0.0
    assert sync.target(t0_ns + 5_000_000, 0.0) == pytest.approx(0.005)
    assert sync.stamp_ns(0.005) == t0_ns + 5_000_000
    assert sync.target(t0_ns + 4_000_000, 0.005) == 0.005   # small step back: wait
    assert sync.target(t0_ns + 10 * NS_PER_S, 0.005) == 0.005  # suspend: re-base
    assert sync.jumps == 1
    assert sync.stamp_ns(0.005) == t0_ns + 10 * NS_PER_S
    assert sync.target(t0_ns + 10 * NS_PER_S + 2_000_000, 0.005) == pytest.approx(0.007)
    assert sync.target(t0_ns, 0.007) == 0.007 and sync.jumps == 2  # clock went back (bag loop)
    assert sync.stamp_ns(0.007) == t0_ns
    with pytest.raises(ValueError):
        WallClockSync(max_jump=0.0)


def test_pacer_real_time_factor_and_as_fast_as_possible():
    pacer = SimTimePacer(rate_factor=2.0, step=0.005, wall_now=100.0)
    assert pacer.due(100.0, limit=1000) == 0
    n = pacer.due(100.1, limit=1000)
    assert n == 40            # 0.1 s wall x 2 = 0.2 s sim = 40 steps of 5 ms
    pacer.done(n)
    assert pacer.due(100.1, limit=1000) == 0
    assert pacer.due(100.2, limit=10) == 10
    assert SimTimePacer(0.0, 0.005, 0.0).due(0.0, limit=77) == 77
    with pytest.raises(ValueError):
        SimTimePacer(-1.0, 0.005, 0.0)
    with pytest.raises(ValueError):
        SimTimePacer(1.0, 0.0, 0.0)


def test_pacer_gives_up_a_backlog_instead_of_bursting():
    pacer = SimTimePacer(rate_factor=1.0, step=0.01, wall_now=0.0, max_behind=50)
    assert pacer.due(10.0, limit=10_000) == 1   # stalled 10 s: 1000 steps owed, not burst
    pacer.done(1)
    assert pacer.overruns == 1
    assert pacer.due(10.0 + 0.05, limit=10_000) == 5
    assert np.isfinite(pacer.due(1e9, limit=10))


def test_twin_module_is_free_of_rclpy():
    import ast
    from pathlib import Path
    import kf_board_ros.ros._twin as twin_module
    tree = ast.parse(Path(twin_module.__file__).read_text())
    names = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    names |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert not {m for m in names if m.split('.')[0] in ('rclpy', 'rosgraph_msgs', 'std_msgs')}
