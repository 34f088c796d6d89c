"""board_viz_node: the plant topics of one or more sources as RViz markers (and /tf).

For each namespace in ``sources`` (default ``['/kf_board']``) it subscribes ``board/pose``,
``slider/pose`` and ``joint_states`` (sensor-data QoS: reliable and best-effort publishers
both match) and publishes, at ``rate`` Hz, one ``visualization_msgs/MarkerArray`` on
``markers``: per source (marker namespace = the source's label) the board, the slider, the
crank and the rod (from the crank angle and r, l, slider_angle), the slider guide, the board's
path and a label. Where ``tf2_ros`` is importable (a ROS install; the PyPI wheels have none)
and ``publish_tf`` is true it also broadcasts ``frame_id -> LABEL/board``,
``LABEL/board -> LABEL/crank`` and ``LABEL/board -> LABEL/slider`` on /tf. docs/viz.md.

    python -m kf_board_ros.ros.board_viz_node --ros-args \
        --params-file config/paper_experiment.yaml \
        -p "sources:=[/kf_board, /twin/identified]" -p "colors:=['#1f77b4', '#d62728']"

The geometry is pure (``kf_board_ros.viz.scene``); this shell declares the parameters,
converts messages and publishes.
"""
from __future__ import annotations

import sys
from typing import Any

from geometry_msgs.msg import Point, PoseStamped, TransformStamped
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import JointState
from visualization_msgs.msg import Marker, MarkerArray

from kf_board_ros.model.params import BoardParams
from kf_board_ros.ros._shell import run, ShellNode
from kf_board_ros.ros.parameter_names import BOARD_VIZ_NODE
from kf_board_ros.viz.errors import VizError
from kf_board_ros.viz.scene import build_sources, Geometry, SHAPE_NAMES, SourceScene, TOPICS

NODE_NAME = 'board_viz_node'
_KINDS = {'cube': Marker.CUBE, 'sphere': Marker.SPHERE, 'line_strip': Marker.LINE_STRIP,
          'text': Marker.TEXT_VIEW_FACING}
_WARN_PERIOD = 5.0     # [s] at most one warning about refused messages this often
_DEFAULTS = BoardParams()
# name -> (default, description); all read at start-up (read-only)
PARAMETERS: dict[str, tuple[Any, str]] = {
    'sources': (['/kf_board'], 'namespaces offering the plant topics, one source each'),
    'colors': ([''], "one colour per source ('#rrggbb[aa]' or 'r,g,b[,a]'; empty: default)"),
    'frame_id': ('world', 'fixed frame of the markers and the parent of the /tf frames'),
    'rate': (20.0, 'marker (and tf) publish rate [Hz], (0, 200]'),
    'path_length': (2000, 'most points kept of each board path'),
    'path_min_step': (0.001, 'a new path point needs this distance from the last [m]'),
    'spacing': (0.0, 'source i is drawn i * spacing along world y [m] (0: overlaid)'),
    'publish_tf': (True, 'broadcast the frames on /tf where tf2_ros is importable'),
    'crank_offset': ([0.0, 0.0, 0.0], 'crank axis in the board frame from the board pose [m]'),
    'board_size': ([0.20, 0.12, 0.04], 'board box x, y, z [m]'),
    'slider_size': (0.03, 'slider cube edge [m]'),
    'r': (_DEFAULTS.r, 'crank length [m] (the model parameter; < l)'),
    'l': (_DEFAULTS.l, 'connecting rod length [m] (the model parameter)'),
    'slider_angle': (_DEFAULTS.slider_angle, 'slider guide inclination [rad] (the model)'),
}
_FLOATS = ('rate', 'path_min_step', 'spacing', 'slider_size', 'r', 'l', 'slider_angle')


def _seconds(msg: Any) -> float:
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec


def _number(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise VizError(f'{name}: {value!r} is not a number')
    return float(value)


def _numbers(name: str, value: Any, n: int) -> tuple[float, ...]:
    values = list(value) if isinstance(value, (list, tuple)) else None
    if values is None or len(values) != n:
        raise VizError(f'{name}: need {n} numbers, got {value!r}')
    return tuple(_number(name, v) for v in values)


def _tf_broadcaster(node: Node) -> Any | None:
    """A tf2_ros TransformBroadcaster, or None where tf2_ros is not importable."""
    try:
        from tf2_ros import TransformBroadcaster
    except ImportError:
        return None
    return TransformBroadcaster(node)


class BoardVizNode(ShellNode, Node):
    """Subscribes each source's plant topics; publishes MarkerArray (and /tf) at ``rate``."""

    parameter_names = BOARD_VIZ_NODE

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        for name, (default, text) in PARAMETERS.items():
            try:
                self.declare_parameter(name, default, ParameterDescriptor(
                    description=text, read_only=True, dynamic_typing=name in _FLOATS))
            except (InvalidParameterTypeException, InvalidParameterValueException) as err:
                raise VizError(f'{name}: {err}') from err
        self.refuse_unknown_parameters()
        value = {name: self.get_parameter(name).value for name in PARAMETERS}
        rate = _number('rate', value['rate'])
        if not 0.0 < rate <= 200.0:
            raise VizError(f'rate {rate} Hz: need (0, 200]')
        path_length = value['path_length']
        if isinstance(path_length, bool) or not isinstance(path_length, int) \
                or not 2 <= path_length <= 100_000:
            raise VizError(f'path_length {path_length!r}: need an integer in [2, 100000]')
        self.frame_id = str(value['frame_id'])
        if not self.frame_id:
            raise VizError('frame_id: empty')
        geometry = Geometry(_number('r', value['r']), _number('l', value['l']),
                            _number('slider_angle', value['slider_angle']),
                            _numbers('board_size', value['board_size'], 3),
                            _number('slider_size', value['slider_size']),
                            _numbers('crank_offset', value['crank_offset'], 3))
        colors = [] if list(value['colors']) == [''] else list(value['colors'])
        self.scenes = build_sources(list(value['sources']), colors, geometry,
                                    _number('spacing', value['spacing']), path_length,
                                    _number('path_min_step', value['path_min_step']))
        self._subs = []
        for ns, scene in zip(value['sources'], self.scenes):
            base = ns.rstrip('/')
            self._subs += [
                self.create_subscription(PoseStamped, f'{base}/board/pose',
                                         self._board_callback(scene), qos_profile_sensor_data),
                self.create_subscription(PoseStamped, f'{base}/slider/pose',
                                         self._slider_callback(scene), qos_profile_sensor_data),
                self.create_subscription(JointState, f'{base}/joint_states',
                                         self._joint_callback(scene), qos_profile_sensor_data)]
        self._pub = self.create_publisher(MarkerArray, 'markers', 10)
        self._tf = _tf_broadcaster(self) if value['publish_tf'] else None
        if value['publish_tf'] and self._tf is None:
            self.get_logger().info(
                'tf2_ros is not importable here (no tf2 wheels on PyPI): no /tf, the markers '
                'carry the geometry (on a ROS install: ros-jazzy-tf2-ros)')
        # each source's path as Point messages, extended as it grows (converting the whole
        # path every tick cost ~20 ms of CPU at 2 x 2000 points): [points, path_total seen]
        self._paths: list[list[Any]] = [[[], 0] for _ in self.scenes]
        self._warned = 0
        self._last_warn: Any = None
        self._timer = self.create_timer(1.0 / rate, self.timer_callback)
        self.get_logger().info(
            f'drawing {", ".join(s.label for s in self.scenes)} in {self.frame_id} at '
            f'{rate:g} Hz on {self._pub.topic_name} (r={geometry.r}, l={geometry.l}, '
            f'slider_angle={geometry.slider_angle:.4f})')

    # -- callbacks (each converts the message and hands it to the scene) -----------------------
    @staticmethod
    def _board_callback(scene: SourceScene):
        def board_callback(msg: PoseStamped) -> None:
            p, q = msg.pose.position, msg.pose.orientation
            scene.board(_seconds(msg), (p.x, p.y, p.z), (q.x, q.y, q.z, q.w))
        return board_callback

    @staticmethod
    def _slider_callback(scene: SourceScene):
        def slider_callback(msg: PoseStamped) -> None:
            p, q = msg.pose.position, msg.pose.orientation
            scene.slider((p.x, p.y, p.z), (q.x, q.y, q.z, q.w))
        return slider_callback

    @staticmethod
    def _joint_callback(scene: SourceScene):
        def joint_callback(msg: JointState) -> None:
            scene.joints(list(msg.name), list(msg.position))
        return joint_callback

    def timer_callback(self) -> None:
        """Publish the markers (and transforms) of every source; warn about refused input."""
        self._pub.publish(self.marker_array())
        if self._tf is not None:
            transforms = [self._transform_msg(t) for s in self.scenes
                          for t in s.transforms(self.frame_id)]
            if transforms:
                self._tf.sendTransform(transforms)
        dropped = self.dropped()
        total = sum(dropped.values())
        now = self.get_clock().now()
        if total > self._warned and (self._last_warn is None or (
                now - self._last_warn).nanoseconds > _WARN_PERIOD * 1e9):
            self._warned = total
            self._last_warn = now
            self.get_logger().warn('refused malformed messages (not drawn): ' + ', '.join(
                f'{k} {v}' for k, v in dropped.items() if v))

    def dropped(self) -> dict[str, int]:
        """Refused messages per source topic ('twin/identified/board/pose' -> count)."""
        return {f'{s.label}/{t}': s.dropped[t] for s in self.scenes for t in TOPICS}

    def marker_array(self) -> MarkerArray:
        """The current MarkerArray (marker ns = source label, id = index in SHAPE_NAMES)."""
        out = MarkerArray()
        for scene, cache in zip(self.scenes, self._paths):
            for shape in scene.shapes(path=False):
                m = Marker()
                m.header.frame_id = self.frame_id       # stamp 0: the latest transform
                m.ns = scene.label
                m.id = SHAPE_NAMES.index(shape.name)
                m.type = _KINDS[shape.kind]
                m.action = Marker.ADD
                m.pose.position.x, m.pose.position.y, m.pose.position.z = shape.position
                o = m.pose.orientation
                o.x, o.y, o.z, o.w = shape.orientation
                m.scale.x, m.scale.y, m.scale.z = shape.scale
                m.color.r, m.color.g, m.color.b, m.color.a = shape.color
                m.text = shape.text
                if shape.name == 'path':
                    m.points = self._path_points(scene, cache)
                else:
                    m.points = [Point(x=x, y=y, z=z) for x, y, z in shape.points]
                out.markers.append(m)
        return out

    @staticmethod
    def _path_points(scene: SourceScene, cache: list[Any]) -> list[Point]:
        points, seen = cache
        points.extend(Point(x=x, y=y, z=z) for x, y, z in scene.path_since(seen))
        cache[1] = scene.path_total
        excess = len(points) - len(scene.path)
        if excess > 0:
            del points[:excess]
        return points

    def _transform_msg(self, t: Any) -> TransformStamped:
        msg = TransformStamped()
        msg.header.frame_id = t.parent
        ns = int(round(t.stamp * 1e9))
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 1_000_000_000)
        msg.child_frame_id = t.child
        tr = msg.transform.translation
        tr.x, tr.y, tr.z = t.translation
        r = msg.transform.rotation
        r.x, r.y, r.z, r.w = t.rotation
        return msg


def main(args: list[str] | None = None) -> int:
    """Draw until Ctrl-C; exit status 1 when the arguments or parameters are invalid."""
    return run(BoardVizNode, args, name=NODE_NAME, errors=(VizError,))


if __name__ == '__main__':
    sys.exit(main())
