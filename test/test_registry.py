"""The parameter and effect registry: every entry reaches each place that uses it, and the
places agree (BoardParams validation, sim_node's descriptors, the fit's bounds and scales, the
doctor's effects, the lab's truth draws, the report's columns)."""
import dataclasses
import math

import numpy as np
import pytest

from kf_board_ros.doctor.effects import EFFECTS
from kf_board_ros.ident import fit
from kf_board_ros.lab import report, truth
from kf_board_ros.model import registry
from kf_board_ros.model.errors import ParameterError
from kf_board_ros.model.params import BoardParams, field_names
from kf_board_ros.model.simulator import simulate

FLOATS = [p for p in registry.PARAMETERS if p.kind in (registry.FLOAT, registry.OPTIONAL_FLOAT)]
RANGED = [p for p in FLOATS if p.valid is not None]
FITTED = [p for p in registry.PARAMETER.values() if p.fit_bounds is not None]


def _outside(p):
    """Two values just outside the valid range of ``p`` (below and above)."""
    low, high = p.valid
    step = 1e-6 * max(1.0, high - low)
    return [low - step if not p.low_open else low, high + step]


def test_boardparams_fields_are_the_registry_entries():
    assert field_names() == registry.model_parameter_names()
    defaults = BoardParams()
    for p in registry.PARAMETERS:
        assert getattr(defaults, p.name) == p.default, p.name
        assert p.label and p.description.startswith(p.label)
        if p.kind in (registry.FLOAT, registry.OPTIONAL_FLOAT):
            assert p.unit, f'{p.name}: a number needs a unit'
    assert len(set(registry.PARAMETER)) == len(registry.PARAMETERS) + len(
        registry.MEASUREMENT_PARAMETERS)


@pytest.mark.parametrize('p', RANGED, ids=lambda p: p.name)
def test_boardparams_refuses_every_value_outside_the_registry_range(p):
    for value in _outside(p):
        with pytest.raises(ParameterError, match=rf'^{p.name}\b'):
            BoardParams(**{p.name: value})
    for value in (math.nan, math.inf, 'x', True):
        with pytest.raises(ParameterError, match=rf'^{p.name}\b'):
            BoardParams(**{p.name: value})


@pytest.mark.parametrize('p', [p for p in registry.PARAMETERS if p.choices],
                         ids=lambda p: p.name)
def test_boardparams_takes_exactly_the_registry_choices(p):
    for choice in p.choices:
        kw = {p.name: choice}
        if p.name == 'mechanism' and choice == 'ellipse':
            kw['crank_drive'] = 'speed'
        assert getattr(BoardParams(**kw), p.name) == choice
    with pytest.raises(ParameterError, match=rf'^{p.name}\b'):
        BoardParams(**{p.name: 'gremlins'})


@pytest.mark.parametrize('p', FITTED, ids=lambda p: p.name)
def test_fit_bounds_lie_inside_the_valid_range_and_the_fit_uses_the_declared_scale(p):
    lo, hi = p.fit_bounds
    assert lo < hi
    assert fit.DEFAULT_BOUNDS[p.name] == p.fit_bounds
    if p.excess_over is not None:        # bounds of the excess over another parameter
        base = registry.PARAMETER[p.excess_over]
        assert lo >= 0 and base.fit_bounds[1] + hi <= p.valid[1]
    elif p.valid is not None:
        assert p.valid[0] <= lo and hi <= p.valid[1]
        if p.low_open:
            assert lo > p.valid[0]
    if p.name in field_names():
        # the fit accepts the default bounds as they are, and scales as the registry says
        params0 = BoardParams.paper_experiment()
        space = fit._space({p.name: None}, params0, {})
        assert bool(space.log[0]) == (p.fit_scale == registry.LOG), p.name
        if p.fit_scale == registry.LINEAR:
            assert space.scale[0] == p.linear_scale
    assert (p.name in fit.SCALE_GROUP) == p.scale_group


def test_scale_group_is_a_symmetry_of_the_equations():
    """Scaling every scale-group parameter (masses, torque, inertia, dampings) by the same
    factor leaves the motion unchanged: the registry's group is what the equations say."""
    p = BoardParams.paper_experiment().replace(viscous_friction=0.3, wheel_inertia=0.02,
                                               motor_torque_speed=0.002)
    scaled = p.replace(**{q.name: 1.7 * getattr(p, q.name) for q in registry.PARAMETERS
                          if q.scale_group and q.name != 'torque_gain'})
    a = simulate(p, 1.0, rtol=1e-10)
    b = simulate(scaled, 1.0, rtol=1e-10)
    np.testing.assert_allclose(b.x1, a.x1, atol=1e-8)
    np.testing.assert_allclose(b.theta, a.theta, atol=1e-7)


CATALOGUED = [registry.EFFECT[i] for i in registry.EFFECT_IDS]


@pytest.mark.parametrize('spec', CATALOGUED, ids=lambda e: e.id)
def test_effect_null_value_is_the_base_model(spec):
    base = BoardParams.paper_experiment()
    e = EFFECTS[spec.id]
    assert e.param == spec.param and e.plausible == spec.plausible
    # the parameter's default is the null value, and the null value has magnitude 0
    assert registry.resolved(base, spec.param) == pytest.approx(e.null_value(base))
    assert e.magnitude(base) == 0.0
    assert truth.active_effects(base) == []
    same = simulate(e.apply(base, 0.0), 1.0, rtol=1e-9)
    ref = simulate(base, 1.0, rtol=1e-9)
    np.testing.assert_array_equal(same.x1, ref.x1)
    # a plausible instance is an active effect of exactly this id
    q = e.apply(base, spec.plausible[1])
    assert truth.active_effects(q) == [spec.id]
    assert e.magnitude(q) == pytest.approx(spec.plausible[1])


def test_static_friction_is_a_relative_excess_everywhere():
    base = BoardParams.paper_experiment()              # mu = 0.08
    e = EFFECTS['static_friction']
    q = e.apply(base, 0.5)
    assert q.mu_s == pytest.approx(0.12)
    assert e.fit_bounds(base) == (0.0, 0.3)            # the excess mu_s - mu, absolute
    drawn = truth.draw_truth('static_friction', 3, base)
    rel = (drawn.params.mu_s - drawn.params.mu) / drawn.params.mu
    lo, hi = registry.EFFECT['static_friction'].lab_draw
    assert lo <= rel <= hi
    assert e.magnitude(drawn.params) == pytest.approx(rel)


@pytest.mark.parametrize('spec', CATALOGUED, ids=lambda e: e.id)
def test_the_lab_hides_effects_the_fit_and_the_doctor_can_reach(spec):
    """The magnitudes the lab draws lie inside the fit's and the doctor's bounds (the lab used
    to draw sensor_latency at 20-50 ms while both bounded it at +-30 ms)."""
    e = EFFECTS[spec.id]
    lo_d, hi_d = spec.lab_draw
    assert 0 < lo_d < hi_d
    board = BoardParams.paper_experiment()
    for seed in range(20):
        t = truth.draw_truth(spec.id, seed, board)
        p = t.params
        assert t.effects == [spec.id]
        value = registry.resolved(p, spec.param)
        lo, hi = e.fit_bounds(p)
        if e.relative:
            value -= getattr(p, e.transform.base)
        assert lo <= value <= hi, (spec.id, value, (lo, hi))
        assert lo_d <= abs(e.magnitude(p)) <= hi_d + 1e-12


def test_the_report_shows_every_effect_parameter_with_its_unit():
    for spec in registry.EFFECT_SPECS:
        assert spec.param in report.TABLE_KEYS
        assert report.unit_of(spec.param) == spec.parameter.unit
    assert report.unit_of('sensor_latency') == 's' and report.unit_of('u') == 'N m'
    assert report.unit_of('encoder_offset') == 'rad' and report.unit_of('warp') == '?'


def test_the_lab_and_the_doctor_share_the_effect_ids():
    assert truth.EFFECT_IDS == tuple(EFFECTS) == registry.EFFECT_IDS
    assert truth.EFFECT_FIELDS == {e.id: e.param for e in CATALOGUED}
    for spec in registry.EFFECT_SPECS:
        assert spec.param in field_names()
        assert dataclasses.is_dataclass(spec.transform)


# --------------------------------------------------------------------------- ROS
@pytest.fixture
def sim_node():
    rclpy = pytest.importorskip('rclpy')
    from kf_board_ros.ros.sim_node import SimNode
    context = rclpy.context.Context()
    rclpy.init(context=context)
    node = SimNode(context=context, namespace='/kf_registry')
    try:
        yield node
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)


@pytest.mark.ros
def test_sim_node_descriptors_carry_the_registry_and_refuse_values_outside(sim_node):
    from rclpy.parameter import Parameter
    from kf_board_ros.ros.sim_node import DESCRIPTIONS
    for p in registry.PARAMETERS:
        desc = sim_node.describe_parameter(p.name)
        assert desc.description == p.description == DESCRIPTIONS[p.name]
        if p.valid is not None:
            rng = desc.floating_point_range[0]
            assert (rng.from_value, rng.to_value) == pytest.approx(p.valid)
            for value in _outside(p):
                result = sim_node.set_parameters([Parameter(p.name, value=value)])[0]
                assert not result.successful, (p.name, value)
        if p.choices:
            assert all(c in desc.additional_constraints for c in p.choices)
            result = sim_node.set_parameters([Parameter(p.name, value='gremlins')])[0]
            assert not result.successful
    assert sim_node.get_parameter('M').value == BoardParams().M     # nothing was taken


@pytest.mark.ros
@pytest.mark.parametrize('name, value', [('M', -0.1), ('sensor_latency', 2.0),
                                         ('rod_mass_k', 1.5)])
def test_sim_node_refuses_to_start_with_a_value_outside_the_range(name, value):
    rclpy = pytest.importorskip('rclpy')
    from rclpy.parameter import Parameter
    from kf_board_ros.ros.sim_node import SimNode
    context = rclpy.context.Context()
    rclpy.init(context=context)
    try:
        with pytest.raises(ParameterError, match=name):
            SimNode(context=context, parameter_overrides=[Parameter(name, value=value)])
    finally:
        rclpy.try_shutdown(context=context)
