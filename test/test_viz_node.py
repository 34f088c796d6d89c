"""board_viz_node over loopback ROS: poses in, MarkerArray out; garbage never crashes it."""
import math
import time

import pytest

pytest.importorskip('visualization_msgs')
pytestmark = pytest.mark.ros

from kf_board_ros.model.kinematics import slider_position  # noqa: E402
from kf_board_ros.model.params import BoardParams  # noqa: E402

PAPER = BoardParams.paper_experiment()


def _pose(x, y=0.0, z=0.0, q=(0.0, 0.0, 0.0, 1.0)):
    from geometry_msgs.msg import PoseStamped
    msg = PoseStamped()
    msg.header.frame_id = 'world'
    msg.header.stamp.sec = 5
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = x, y, z
    o = msg.pose.orientation
    o.x, o.y, o.z, o.w = q
    return msg


def _joints(names, positions):
    from sensor_msgs.msg import JointState
    return JointState(name=names, position=positions)


class _Rig:
    """The node under test, a peer publishing the plant topics of two sources, a marker
    subscriber; one executor."""

    def __init__(self, context, overrides):
        from geometry_msgs.msg import PoseStamped
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rclpy.parameter import Parameter
        from sensor_msgs.msg import JointState
        from visualization_msgs.msg import MarkerArray

        from kf_board_ros.ros.board_viz_node import BoardVizNode
        self.node = BoardVizNode(context=context, parameter_overrides=[
            Parameter(k, value=v) for k, v in overrides.items()])
        self.peer = Node('viz_test_peer', context=context)
        self.pubs = {}
        for ns in ('/kf_board', '/twin/identified'):
            self.pubs[ns] = {
                'board': self.peer.create_publisher(PoseStamped, f'{ns}/board/pose', 10),
                'slider': self.peer.create_publisher(PoseStamped, f'{ns}/slider/pose', 10),
                'joints': self.peer.create_publisher(JointState, f'{ns}/joint_states', 10)}
        self.arrays = []
        self.peer.create_subscription(MarkerArray, '/markers', self.arrays.append, 10)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.executor.add_node(self.peer)

    def spin(self, seconds, until=None):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.02)
            if until is not None and until():
                return True
        return False

    def publish(self, ns, kind, msg):
        self.pubs[ns][kind].publish(msg)

    def wait_matched(self):
        ok = self.spin(10.0, lambda: all(
            p.get_subscription_count() > 0 for d in self.pubs.values() for p in d.values()))
        assert ok, 'the viz node did not subscribe the plant topics'

    def latest(self):
        if not self.arrays:
            return {}
        return {(m.ns, m.id): m for m in self.arrays[-1].markers}

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        self.peer.destroy_node()


@pytest.fixture
def rig(ros_context):
    made = []

    def make(**overrides):
        base = {'sources': ['/kf_board', '/twin/identified'], 'rate': 50,   # an int: accepted
                'r': PAPER.r, 'l': PAPER.l, 'slider_angle': PAPER.slider_angle}
        base.update(overrides)
        made.append(_Rig(ros_context, base))
        return made[-1]
    yield make
    for r in made:
        r.close()


def _geometry_ok(markers, ns, x, theta):
    from kf_board_ros.viz.scene import SHAPE_NAMES
    rod = markers[(ns, SHAPE_NAMES.index('rod'))]
    p = slider_position(theta, PAPER.r, PAPER.l)
    phi = PAPER.slider_angle
    end = rod.points[1]
    return (abs(end.x - (x + p * math.cos(phi))) < 1e-9 and abs(end.z - p * math.sin(phi)) < 1e-9)


def test_poses_in_marker_array_out_for_two_sources(rig):
    from visualization_msgs.msg import Marker

    from kf_board_ros.viz.scene import SHAPE_NAMES
    r = rig(colors=['#1f77b4', '#d62728'])
    r.wait_matched()
    ids = {n: SHAPE_NAMES.index(n) for n in SHAPE_NAMES}

    def complete():
        m = r.latest()
        return all((ns, ids[n]) in m for ns in ('kf_board', 'twin/identified')
                   for n in ('board', 'slider', 'crank', 'rod', 'path'))
    for i in range(40):
        for ns, x0, theta in (('/kf_board', 0.0, 0.7), ('/twin/identified', 1.0, 2.0)):
            r.publish(ns, 'board', _pose(x0 + 0.002 * i))
            r.publish(ns, 'joints', _joints(['crank'], [theta]))
        r.spin(0.02)
        if complete():
            break
    assert r.spin(10.0, complete), f'markers seen: {sorted(r.latest())}'
    m = r.latest()
    board = m[('kf_board', ids['board'])]
    assert board.type == Marker.CUBE and board.header.frame_id == 'world'
    assert m[('kf_board', ids['path'])].type == Marker.LINE_STRIP
    assert len(m[('kf_board', ids['path'])].points) >= 2
    assert m[('twin/identified', ids['rod'])].color.r == pytest.approx(0xd6 / 255)
    assert _geometry_ok(m, 'kf_board', board.pose.position.x, 0.7)
    twin_board = m[('twin/identified', ids['board'])]
    assert _geometry_ok(m, 'twin/identified', twin_board.pose.position.x, 2.0)
    assert r.node.dropped() == dict.fromkeys(r.node.dropped(), 0)


def test_garbage_never_crashes_and_is_counted(rig):
    from kf_board_ros.viz.scene import SHAPE_NAMES
    r = rig()
    r.wait_matched()
    garbage = [('board', _pose(math.nan)), ('board', _pose(0.0, q=(0.0, 0.0, 0.0, 0.0))),
               ('slider', _pose(math.inf)), ('joints', _joints([], [])),
               ('joints', _joints(['crank'], [math.nan])), ('joints', _joints(['crank'], []))]
    for kind, msg in garbage:
        r.publish('/kf_board', kind, msg)
    key = 'kf_board/'
    expect = {f'{key}board/pose': 2, f'{key}slider/pose': 1, f'{key}joint_states': 3}

    def counted():
        d = r.node.dropped()
        return all(d[k] == v for k, v in expect.items())
    assert r.spin(10.0, counted), r.node.dropped()
    # still alive and drawing good input after the garbage
    r.arrays.clear()
    board_id = SHAPE_NAMES.index('board')

    def drawn():
        m = r.latest()
        return ('kf_board', board_id) in m and \
            abs(m[('kf_board', board_id)].pose.position.x - 0.25) < 1e-12
    for _ in range(20):
        r.publish('/kf_board', 'board', _pose(0.25))
        if r.spin(0.3, drawn):
            break
    assert drawn()
    assert all(math.isfinite(p.x) for mk in r.arrays[-1].markers for p in mk.points)


def test_unknown_and_bad_parameters_are_refused(ros_context):
    from rclpy.parameter import Parameter

    from kf_board_ros.ros.board_viz_node import BoardVizNode
    from kf_board_ros.viz.errors import VizError
    from kf_board_ros.ros._shell import UnknownParameterError
    with pytest.raises(UnknownParameterError, match="unknown parameter 'colour'"):
        BoardVizNode(context=ros_context, parameter_overrides=[Parameter('colour', value='red')])
    for overrides, match in (
                             ({'rate': 0.0}, 'rate'), ({'r': 0.1, 'l': 0.05}, 'r < l'),
                             ({'sources': ['/a', '/a']}, 'twice'),
                             ({'path_length': 1}, 'path_length'),
                             ({'path_length': 2.5}, 'path_length'),
                             ({'sources': 5}, 'sources'), ({'publish_tf': 'yes'}, 'publish_tf'),
                             ({'colors': ['#zz0000']}, 'colour')):
        with pytest.raises(VizError, match=match):
            BoardVizNode(context=ros_context, parameter_overrides=[
                Parameter(k, value=v) for k, v in overrides.items()])
    # a params file shared with the model and other nodes (/**) is accepted: the rest is ignored
    node = BoardVizNode(context=ros_context, cli_args=[
        '--ros-args', '--params-file', 'config/paper_experiment.yaml', '-p', 'slider_angle:=0'])
    assert node.scenes[0].geometry.slider_angle == 0.0
    node.destroy_node()


def test_node_runs_as_a_module_with_a_params_file_and_stops_on_sigint(spawn, tmp_path):
    import os
    import signal
    proc = spawn('kf_board_ros.ros.board_viz_node', '--ros-args', '--params-file',
                 'config/paper_experiment.yaml', '-p', 'rate:=5')
    lines = []
    end = time.monotonic() + 60
    while time.monotonic() < end:
        line = proc.stdout.readline().decode()
        lines.append(line)
        if 'drawing kf_board' in line or not line:
            break
    assert any('drawing kf_board' in s for s in lines), ''.join(lines)
    time.sleep(0.5)
    os.killpg(proc.pid, signal.SIGINT)
    out = proc.communicate(timeout=20)[0].decode()
    assert proc.returncode == 0 and 'Traceback' not in out, out
    bad = spawn('kf_board_ros.ros.board_viz_node', '--ros-args', '-p', 'sorces:=[/x]')
    out = bad.communicate(timeout=60)[0].decode()
    assert bad.returncode == 1 and 'sorces' in out and 'Traceback' not in out, out


def test_rviz_config_shows_the_node_markers_and_tf_in_its_frame():
    """rviz/kf_board.rviz: fixed frame = the node's frame_id default, a MarkerArray display of
    the node's topic, a TF display; installed by setup.py."""
    from pathlib import Path

    import yaml

    from kf_board_ros.ros.board_viz_node import PARAMETERS
    root = Path(__file__).resolve().parents[1]
    config = yaml.safe_load((root / 'rviz' / 'kf_board.rviz').read_text())
    manager = config['Visualization Manager']
    assert manager['Global Options']['Fixed Frame'] == PARAMETERS['frame_id'][0]
    displays = {d['Class']: d for d in manager['Displays']}
    assert displays['rviz_default_plugins/MarkerArray']['Topic']['Value'] == '/markers'
    assert displays['rviz_default_plugins/MarkerArray']['Topic']['Reliability Policy'] \
        == 'Reliable'
    assert 'rviz_default_plugins/TF' in displays
    setup = (root / 'setup.py').read_text()
    assert "glob('rviz/*.rviz')" in setup
    assert "'board_viz_node = kf_board_ros.ros.board_viz_node:main'" in setup


class _Broadcaster:
    """Stands in for tf2_ros.TransformBroadcaster (no tf2 wheels on PyPI): records sends."""

    def __init__(self, node):
        self.sent = []

    def sendTransform(self, transforms):  # noqa: N802 (tf2_ros' name)
        self.sent.append(list(transforms))


def test_transforms_go_to_the_broadcaster_where_tf2_exists(rig, monkeypatch):
    import kf_board_ros.ros.board_viz_node as viz
    monkeypatch.setattr(viz, '_tf_broadcaster', _Broadcaster)
    r = rig()
    r.wait_matched()

    def sent():
        return r.node._tf.sent and len(r.node._tf.sent[-1]) == 3
    for _ in range(20):
        r.publish('/kf_board', 'board', _pose(0.4))
        r.publish('/kf_board', 'joints', _joints(['crank'], [0.0]))
        if r.spin(0.3, sent):
            break
    assert sent(), r.node._tf.sent[-1:]
    tfs = {t.child_frame_id: t for t in r.node._tf.sent[-1]}
    assert set(tfs) == {'kf_board/board', 'kf_board/crank', 'kf_board/slider'}
    board = tfs['kf_board/board']
    assert board.header.frame_id == 'world' and board.header.stamp.sec == 5
    assert board.transform.translation.x == pytest.approx(0.4)
    slider = tfs['kf_board/slider']
    assert slider.header.frame_id == 'kf_board/board'
    p = slider_position(0.0, PAPER.r, PAPER.l)
    assert slider.transform.translation.x == pytest.approx(p * math.cos(PAPER.slider_angle))
    assert slider.transform.translation.z == pytest.approx(p * math.sin(PAPER.slider_angle))


def test_the_twin_slider_sits_at_the_end_of_the_drawn_rod(rig, spawn):
    """sim_node (a separate process) publishes its slider from its own dynamics; the viz node
    draws the rod from the crank angle alone: both meet (the kinematics agree)."""
    from kf_board_ros.viz.scene import SHAPE_NAMES
    proc = spawn('kf_board_ros.ros.sim_node', '--ros-args', '--params-file',
                 'config/paper_experiment.yaml', '-r', '__ns:=/kf_board', '-p', 'rate:=50')
    r = rig(sources=['/kf_board'])
    slider_id, rod_id = SHAPE_NAMES.index('slider'), SHAPE_NAMES.index('rod')
    gaps = []

    def enough():
        m = r.latest()
        if ('kf_board', rod_id) in m and r.node.scenes[0].slider_position is not None:
            end = m[('kf_board', rod_id)].points[1]
            s = m[('kf_board', slider_id)].pose.position
            gap = math.dist((end.x, end.y, end.z), (s.x, s.y, s.z))
            if not gaps or gaps[-1] != gap:
                gaps.append(gap)
        return len(gaps) >= 20 and sum(g < 1e-6 for g in gaps) >= 10
    # the slider pose and the crank angle of one twin step coincide (a later crank angle
    # before its slider pose arrives moves the rod's end by r dtheta). The median gap < 1e-6
    # failed at load 13-20: the two topics then arrive interleaved less often in step, which
    # measures the scheduler; a kinematics mismatch never gives a gap < 1e-6, so count the
    # exact meetings (10, within a generous deadline) instead of asking for a majority.
    assert r.spin(120.0, enough), f'{len(gaps)} arrays with a rod, ' \
        f'{sum(g < 1e-6 for g in gaps)} meetings; sim_node alive: {proc.poll() is None}'
    median = sorted(gaps)[len(gaps) // 2]
    print(f'rod-slider gaps [m]: median {median:.2e}, max {max(gaps):.2e}')
    # between meetings the two messages come from different twin steps (a skew of k steps moves
    # the rod's end by about k r omega dt, 15 mm per step at 50 Hz: 27 mm seen at load 10); both
    # points stay on the slider's stroke (2 r along the guide) plus the board's travel over the
    # skew. A gap beyond that is a frame or axis error, not the scheduler.
    assert max(gaps) < 2 * PAPER.r + 0.02
    theta = r.node.scenes[0].theta
    assert theta is not None and abs(theta) > 0.5       # the crank did turn


def test_one_params_file_serves_the_viz_node_and_the_others():
    """Every board_viz_node parameter is a known node parameter of the package, so sim_node
    and the tools ignore it in a shared params file instead of refusing it."""
    from kf_board_ros.model.params import field_names
    from kf_board_ros.ros.board_viz_node import BoardVizNode, PARAMETERS
    from kf_board_ros.ros.parameter_names import NODES, node_parameter_names
    assert set(PARAMETERS) - set(field_names()) <= node_parameter_names()
    assert NODES['board_viz_node'] is BoardVizNode.parameter_names
