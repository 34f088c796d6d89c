"""The visible board's pure core (kf_board_ros.viz.scene) against the model's kinematics and
against geometry worked out by hand; garbage input refused and counted."""
import math

import numpy as np
import pytest

from kf_board_ros.model.kinematics import slider_position
from kf_board_ros.model.params import BoardParams
from kf_board_ros.viz.errors import VizError
from kf_board_ros.viz.scene import (about_y, build_sources, Geometry, parse_color, quat_rotate,
                                    SHAPE_NAMES, SourceScene, TOPICS)

PAPER = BoardParams.paper_experiment()           # r 0.025, l 0.085, slider angle pi/9
GEOM = Geometry.from_params(PAPER)
BLUE = (0.0, 0.0, 1.0, 1.0)


def _scene(**kw):
    return SourceScene('kf_board', kw.pop('geometry', GEOM), BLUE, **kw)


def _shape(scene, name):
    return {s.name: s for s in scene.shapes()}[name]


@pytest.mark.parametrize('theta', np.linspace(-7.0, 7.0, 29))
def test_slider_from_the_markers_is_p_theta_along_the_guide(theta):
    """The rod's end (the model's slider) is p(theta) (paper Eq. 2) from the crank axis along
    the guide inclined by the slider angle; the crank has length r, the rod length l."""
    scene = _scene()
    assert scene.board(1.0, (0.3, 0.0, 0.0), (0, 0, 0, 1))
    assert scene.joints(['crank'], [theta])
    crank = _shape(scene, 'crank').points
    rod = _shape(scene, 'rod').points
    p = slider_position(theta, PAPER.r, PAPER.l)
    phi = PAPER.slider_angle
    expected = (0.3 + p * math.cos(phi), 0.0, p * math.sin(phi))
    assert rod[1] == pytest.approx(expected, abs=1e-12)
    assert _shape(scene, 'slider').position == pytest.approx(expected, abs=1e-12)
    assert crank[0] == pytest.approx((0.3, 0.0, 0.0))
    assert math.dist(*crank) == pytest.approx(PAPER.r, rel=1e-12)
    assert math.dist(*rod) == pytest.approx(PAPER.l, rel=1e-12)
    # the crank pin turns with theta from the guide direction (theta = 0: on the guide)
    pin = np.subtract(crank[1], crank[0])
    assert math.atan2(pin[2], pin[0]) == pytest.approx(
        math.atan2(math.sin(theta + phi), math.cos(theta + phi)), abs=1e-12)


def test_a_board_turned_around_carries_its_mechanism():
    """A board yawed by 180 deg (driving along -x) has its slider at -x of the crank axis."""
    scene = _scene()
    yaw = (0.0, 0.0, 1.0, 0.0)
    scene.board(0.0, (1.0, 2.0, 0.0), yaw)
    scene.joints(['other', 'crank'], [9.0, 0.0])
    p = slider_position(0.0, PAPER.r, PAPER.l)
    phi = PAPER.slider_angle
    assert _shape(scene, 'rod').points[1] == pytest.approx(
        (1.0 - p * math.cos(phi), 2.0, p * math.sin(phi)), abs=1e-12)


def test_measured_slider_and_crank_offset_are_used():
    scene = _scene(geometry=Geometry(PAPER.r, PAPER.l, PAPER.slider_angle,
                                     crank_offset=(0.05, 0.0, 0.02)))
    scene.board(0.0, (0.0, 0.0, 0.0), (0, 0, 0, 1))
    assert 'crank' not in {s.name for s in scene.shapes()}    # no crank angle yet
    assert scene.slider((0.2, 0.01, 0.03))
    scene.joints(['crank'], [0.0])
    assert _shape(scene, 'slider').position == (0.2, 0.01, 0.03)     # what was measured
    assert _shape(scene, 'crank').points[0] == pytest.approx((0.05, 0.0, 0.02))
    assert _shape(scene, 'rod').points[1][0] == pytest.approx(
        0.05 + (PAPER.r + PAPER.l) * math.cos(PAPER.slider_angle))


def test_transforms_compose_to_the_drawn_points():
    scene = _scene()
    scene.board(12.5, (0.1, 0.2, 0.0), (0.0, 0.0, math.sin(0.3), math.cos(0.3)))
    theta = 1.1
    scene.joints(['crank'], [theta])
    tfs = {t.child: t for t in scene.transforms('world')}
    assert set(tfs) == {'kf_board/board', 'kf_board/crank', 'kf_board/slider'}
    board = tfs['kf_board/board']
    assert board.parent == 'world' and board.stamp == 12.5
    # crank frame x axis, in world, points at the crank pin, r away
    crank = tfs['kf_board/crank']
    x_in_board = quat_rotate(crank.rotation, (PAPER.r, 0.0, 0.0))
    pin_world = np.add(board.translation, quat_rotate(board.rotation, x_in_board))
    assert pin_world == pytest.approx(_shape(scene, 'crank').points[1], abs=1e-12)
    slider = tfs['kf_board/slider']
    s_world = np.add(board.translation, quat_rotate(board.rotation, slider.translation))
    assert s_world == pytest.approx(_shape(scene, 'slider').position, abs=1e-12)
    # the slider frame's x is the guide direction
    assert quat_rotate(slider.rotation, (1, 0, 0)) == pytest.approx(
        (math.cos(PAPER.slider_angle), 0.0, math.sin(PAPER.slider_angle)), abs=1e-12)
    assert quat_rotate(about_y(math.pi / 2), (1, 0, 0)) == pytest.approx((0, 0, -1), abs=1e-12)


def test_path_is_bounded_and_thinned():
    scene = _scene(path_length=50, path_min_step=0.001)
    for i in range(1000):
        scene.board(i * 0.01, (i * 0.0005, 0.0, 0.0), (0, 0, 0, 1))
    path = _shape(scene, 'path').points
    assert len(path) == 50
    steps = np.linalg.norm(np.diff(np.array(path), axis=0), axis=1)
    assert np.all(steps >= 0.001 - 1e-12)
    assert path[-1][0] == pytest.approx(0.4995 - 0.0005, abs=0.0006)


@pytest.mark.parametrize('position, orientation', [
    ((math.nan, 0.0, 0.0), (0, 0, 0, 1)), ((0.0, math.inf, 0.0), (0, 0, 0, 1)),
    ((0.0, 0.0, 0.0), (0, 0, 0, 0)), ((0.0, 0.0, 0.0), (math.nan, 0, 0, 1)),
    ((1e300, 0.0, 0.0), (0, 0, 0, 1)), ((0.0, 0.0), (0, 0, 0, 1))])
def test_garbage_poses_are_refused_and_counted(position, orientation):
    scene = _scene()
    assert scene.board(0.0, (0.1, 0.0, 0.0), (0, 0, 0, 1))
    before = scene.shapes()
    assert not scene.board(1.0, position, orientation)
    assert not scene.slider(position, orientation)
    assert scene.dropped == {'board/pose': 1, 'slider/pose': 1, 'joint_states': 0}
    assert scene.received['board/pose'] == 2
    assert scene.shapes() == before                 # nothing of it drawn


@pytest.mark.parametrize('names, positions', [
    ([], []), (['crank'], []), (['wheel'], [1.0]), (['crank'], [math.nan]),
    (['crank'], [math.inf]), (['a', 'crank'], [0.1])])
def test_garbage_joint_states_are_refused_and_counted(names, positions):
    scene = _scene()
    scene.board(0.0, (0.0, 0.0, 0.0), (0, 0, 0, 1))
    assert not scene.joints(names, positions)
    assert scene.dropped['joint_states'] == 1 and scene.theta is None
    assert 'rod' not in {s.name for s in scene.shapes()}


def test_nothing_is_drawn_before_a_board_pose():
    scene = _scene()
    scene.joints(['crank'], [0.5])
    scene.slider((0.1, 0.0, 0.0))
    assert scene.shapes() == [] and scene.transforms('world') == []


def test_sources_side_by_side_with_colours_and_lanes():
    sources = build_sources(['/kf_board', '/twin/identified'], ['#ff0000', '0,1,0,0.5'], GEOM,
                            spacing=0.3)
    assert [s.label for s in sources] == ['kf_board', 'twin/identified']
    assert sources[0].color == (1.0, 0.0, 0.0, 1.0) and sources[1].color == (0, 1, 0, 0.5)
    for s in sources:
        s.board(0.0, (0.5, 0.0, 0.0), (0, 0, 0, 1))
    assert _shape(sources[1], 'board').position == (0.5, 0.3, 0.0)
    assert sources[1].transforms('world')[0].translation == (0.5, 0.3, 0.0)
    assert len(build_sources(['a', 'b', 'c'], [], GEOM)) == 3        # default colours
    assert {s.name for s in sources[0].shapes()} <= set(SHAPE_NAMES)
    assert set(sources[0].dropped) == set(TOPICS)


@pytest.mark.parametrize('kwargs, match', [
    (dict(namespaces=[]), 'at least one'), (dict(namespaces=['/a', 'a']), 'twice'),
    (dict(namespaces=['/']), 'empty'), (dict(namespaces=['/a b']), 'not a ROS namespace'),
    (dict(colors=['#12345', '']), 'colour'), (dict(colors=['1,2,3']), 'colour'),
    (dict(colors=['a', 'b', 'c']), 'colours for'), (dict(spacing=math.nan), 'spacing'),
    (dict(path_length=1), 'path_length'), (dict(path_min_step=-1.0), 'path_min_step')])
def test_bad_settings_are_clear_errors(kwargs, match):
    args = dict(namespaces=['/kf_board', '/twin'], colors=[], geometry=GEOM)
    args.update(kwargs)
    with pytest.raises(VizError, match=match):
        build_sources(args.pop('namespaces'), args.pop('colors'), args.pop('geometry'), **args)


@pytest.mark.parametrize('kwargs, match', [
    (dict(r=0.1, l=0.05), 'r < l'), (dict(r=math.nan), 'r'), (dict(slider_angle=2.0), 'pi/2'),
    (dict(board_size=(0.1, 0.1)), 'board_size'), (dict(slider_size=0.0), '> 0')])
def test_bad_geometry_is_refused(kwargs, match):
    args = dict(r=0.025, l=0.085, slider_angle=0.3)
    args.update(kwargs)
    with pytest.raises(VizError, match=match):
        Geometry(**args)


def test_colour_parsing():
    assert parse_color('#ff000080') == pytest.approx((1.0, 0.0, 0.0, 128 / 255))
    assert parse_color(' 0.1, 0.2, 0.3 ') == (0.1, 0.2, 0.3, 1.0)
    for bad in ('red', '#gg0000', '1.5,0,0', 'nan,0,0'):
        with pytest.raises(VizError):
            parse_color(bad)


def test_a_copy_extended_with_path_since_stays_the_path():
    """The node keeps its own copy of each path (path_since): after any number of appends,
    also past the bound, the copy is the drawn path."""
    scene = SourceScene('kf_board', GEOM, BLUE, offset=(0.0, 0.5, 0.0), path_length=30)
    copy, seen = [], 0
    rng = np.random.default_rng(3)
    x = 0.0
    for burst in rng.integers(0, 45, 40):
        for _ in range(burst):
            x += float(rng.uniform(0.0, 0.003))
            scene.board(0.0, (x, 0.0, 0.0), (0, 0, 0, 1))
        copy.extend(scene.path_since(seen))
        seen = scene.path_total
        del copy[:max(0, len(copy) - len(scene.path))]
        drawn = {s.name: s for s in scene.shapes()}.get('path')
        if drawn is not None:
            assert tuple(copy) == drawn.points
            assert {s.name: s for s in scene.shapes(path=False)}['path'].points == ()
    assert seen > 30


def test_measured_slider_keeps_a_constant_offset_from_the_drawn_rod_end():
    """On a synthetic take (a finer truth simulation seen through markers offset from the
    model points, mocap noise, drops, jitter, a quantised encoder), the rod drawn from the
    encoder angle ends at the measured slider minus its marker offset: the gap is that
    offset, constant over the cycle to the sensor noise (a wrong crank sign or slider angle
    would swing it by ~r)."""
    from kf_board_ros.ident.synthetic import SensorModel, synthesize
    sensors = SensorModel()
    truth = PAPER.replace(M=0.1, m=0.066, torque=0.2, mu=0.07)
    exp = synthesize(truth, 2.0, np.random.default_rng(11), sensors=sensors).experiment
    scene = SourceScene('kf_board', Geometry(truth.r, truth.l, truth.slider_angle,
                                             crank_offset=tuple(-np.asarray(
                                                 sensors.board_marker_offset))), BLUE)
    bt, bp = np.asarray(exp.board.stamp), np.asarray(exp.board.position)
    ct, th = np.asarray(exp.crank.stamp), np.asarray(exp.crank.position)
    gaps = []
    for t, p in zip(np.asarray(exp.slider.stamp), np.asarray(exp.slider.position)):
        i = int(np.argmin(np.abs(bt - t)))
        if abs(bt[i] - t) > 1e-3 or not ct[0] <= t <= ct[-1]:
            continue
        scene.board(t, bp[i], (0, 0, 0, 1))
        scene.joints(['crank'], [float(np.interp(t, ct, th))])
        scene.slider(p)
        gaps.append(np.subtract(p, scene.model_points()[1]))
    gaps = np.array(gaps)
    assert len(gaps) > 200 and np.ptp(th) > 4 * math.pi        # the crank turned
    assert gaps.mean(axis=0) == pytest.approx(sensors.slider_marker_offset, abs=5e-4)
    print(f'gap mean {gaps.mean(axis=0)} m, std {gaps.std(axis=0)} m over {len(gaps)} frames')
    assert np.all(gaps.std(axis=0) < 1e-3), gaps.std(axis=0)
