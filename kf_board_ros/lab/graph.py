"""Readiness of the lab's processes from the ROS graph (and a TCP port for plain servers).

:class:`GraphProbe` is one ROS node of the lab itself (its own Context, on the lab's domain)
that answers the conditions of :class:`~kf_board_ros.lab.processes.Ready`: a lifecycle state
(``<node>/get_state``), a topic's first message, a service's availability, a node's
subscriptions in the graph. Nothing reads another process's log text: a changed log line
cannot break the lab.

The probe is polled from the supervisor's wait loop (``poll()`` spins the probe's executor for
a moment), so no thread touches rclpy besides the caller's.
"""
from __future__ import annotations

import importlib
import os
import socket
from collections.abc import Callable
from typing import Any

from kf_board_ros.lab.errors import LabError
from kf_board_ros.lab.processes import Ready


def _ros_type(name: str, kind: str) -> Any:
    """The Python class of ``pkg/msg/Type`` or ``pkg/srv/Type`` (LabError if unknown)."""
    try:
        package, sub, type_name = name.split('/')
        if sub != kind:
            raise ValueError(name)
        return getattr(importlib.import_module(f'{package}.{sub}'), type_name)
    except (ValueError, ImportError, AttributeError) as err:
        raise LabError(f'unknown ROS {kind} type {name!r}') from err


def tcp_accepts(host: str, port: int, timeout: float = 0.2) -> bool:
    """Whether ``host``:``port`` accepts a TCP connection now."""
    try:
        with socket.create_connection((host, int(port)), timeout=timeout):
            return True
    except OSError:
        return False


class GraphProbe:
    """The lab's own ROS node for readiness checks.

    Args:
        domain_id: ROS_DOMAIN_ID of the lab's children.
        discovery_range: ROS_AUTOMATIC_DISCOVERY_RANGE of the children (the probe must use the
            same; rmw reads it from the environment at init, so it is set in this process).
    Close with :meth:`close` (the supervisor does).
    """

    def __init__(self, domain_id: int, discovery_range: str = 'LOCALHOST') -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = discovery_range
        os.environ.pop('ROS_LOCALHOST_ONLY', None)
        self._rclpy = rclpy
        self.context = Context()
        # no rclpy signal handlers: SIGINT/SIGTERM stay the lab's (Supervisor.signals)
        rclpy.init(context=self.context, domain_id=domain_id,
                   signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
        try:
            self.node = rclpy.create_node('lab_supervisor', context=self.context,
                                          start_parameter_services=False)
        except BaseException:
            self.context.try_shutdown()
            raise
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._first: dict[str, bool] = {}
        self._subs: dict[str, Any] = {}
        self._clients: dict[str, Any] = {}
        self._states: dict[str, str] = {}
        self._pending: dict[str, Any] = {}

    def poll(self, timeout: float = 0.05) -> None:
        """Process what arrived (callbacks, service answers) for up to ``timeout`` [s]."""
        self.executor.spin_once(timeout_sec=timeout)

    # -- conditions -----------------------------------------------------------------------------
    def check(self, ready: Ready) -> bool:
        """Whether ``ready`` holds now (starts the subscription / request on first use)."""
        if ready.kind == 'tcp':
            return tcp_accepts(ready.host, int(ready.port))
        if ready.kind == 'topic':
            return self._first_message(ready.target, ready.msg_type)
        if ready.kind == 'lifecycle':
            return self.lifecycle_state(ready.target) == ready.state
        if ready.kind == 'service':
            return self._client(ready.target, ready.msg_type).service_is_ready()
        if ready.kind == 'subscribed':
            return all(self.subscribes(ready.target, topic) for topic in ready.topics)
        raise LabError(f'unknown readiness kind {ready.kind!r}')

    def _first_message(self, topic: str, msg_type: str) -> bool:
        if self._subs.get(topic, False) is None:
            return True                      # seen before (the subscription is gone)
        if topic not in self._subs:
            from rclpy.qos import qos_profile_sensor_data
            self._first[topic] = False

            def callback(msg: Any, topic: str = topic) -> None:
                self._first[topic] = True
            # best effort matches reliable and best-effort publishers alike
            self._subs[topic] = self.node.create_subscription(
                _ros_type(msg_type, 'msg'), topic, callback, qos_profile_sensor_data)
        if self._first[topic]:
            self.node.destroy_subscription(self._subs[topic])
            self._subs[topic] = None
            return True
        return False

    def forget(self, topic: str) -> None:
        """Forget a topic's first message (a later wait needs a new one)."""
        sub = self._subs.pop(topic, None)
        if sub is not None:
            self.node.destroy_subscription(sub)
        self._first.pop(topic, None)

    def stamp_ages(self, topic: str, msg_type: str, seconds: float) -> list[float]:
        """(receive time - header stamp) [s] of the messages of ``topic`` over ``seconds``,
        on this process's ROS clock (the clocks check: a node on a machine whose clock is off
        stamps its poses off by as much)."""
        from rclpy.qos import qos_profile_sensor_data
        ages: list[float] = []
        clock = self.node.get_clock()

        def callback(msg: Any) -> None:
            stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
            ages.append(clock.now().nanoseconds * 1e-9 - stamp)
        sub = self.node.create_subscription(_ros_type(msg_type, 'msg'), topic, callback,
                                            qos_profile_sensor_data)
        try:
            end = clock.now().nanoseconds * 1e-9 + seconds
            while clock.now().nanoseconds * 1e-9 < end:
                self.poll(0.05)
        finally:
            self.node.destroy_subscription(sub)
        return ages

    def watch_motion(self, topic: str) -> MotionWatch:
        """Start watching the x position of a PoseStamped topic (see :class:`MotionWatch`)."""
        return MotionWatch(self, topic)

    def _client(self, service: str, srv_type: str) -> Any:
        if service not in self._clients:
            self._clients[service] = self.node.create_client(_ros_type(srv_type, 'srv'),
                                                             service)
        return self._clients[service]

    def lifecycle_state(self, node: str) -> str:
        """The last lifecycle state label of ``node`` ('' until it answered); asks again
        whenever the previous answer arrived."""
        from lifecycle_msgs.srv import GetState
        client = self._client(f'{node}/get_state', 'lifecycle_msgs/srv/GetState')
        future = self._pending.get(node)
        if future is not None and future.done():
            self._pending.pop(node)
            result = future.result()
            if result is not None:
                self._states[node] = result.current_state.label
            future = None
        if future is None and client.service_is_ready():
            self._pending[node] = client.call_async(GetState.Request())
        return self._states.get(node, '')

    def subscribes(self, node: str, topic: str) -> bool:
        """Whether the graph shows node ``node`` (fully qualified) subscribing ``topic``."""
        for info in self.node.get_subscriptions_info_by_topic(topic):
            ns = info.node_namespace.rstrip('/')
            if f'{ns}/{info.node_name}' == node:
                return True
        return False

    def close(self) -> None:
        """Destroy the probe's node and shut its context down."""
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        self.context.try_shutdown()


class MotionWatch:
    """The x positions [m] of a PoseStamped topic with their stamps [s], as they arrive.

    ``settled()``: the board moved at least ``moved`` [m] from its first pose and its speed,
    the slope of a line through the last ``hold`` seconds, is below ``speed`` [m/s], i.e. a
    motion (a pulley take) is over, as an experimenter watching the poses would judge it.
    Close with :meth:`close`.
    """

    def __init__(self, probe: GraphProbe, topic: str) -> None:
        from rclpy.qos import qos_profile_sensor_data
        self.probe = probe
        self.t: list[float] = []
        self.x: list[float] = []
        self._sub = probe.node.create_subscription(
            _ros_type('geometry_msgs/msg/PoseStamped', 'msg'), topic, self.pose_callback,
            qos_profile_sensor_data)

    def pose_callback(self, msg: Any) -> None:
        """Keep the stamp and x."""
        self.t.append(msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9)
        self.x.append(msg.pose.position.x)

    def settled(self, moved: float = 5e-3, speed: float = 5e-3, hold: float = 0.3) -> bool:
        """Whether the motion is over (:func:`kf_board_ros.lab.checks.motion_settled`)."""
        from kf_board_ros.lab.checks import motion_settled
        return motion_settled(self.t, self.x, moved=moved, speed=speed, hold=hold)

    def close(self) -> None:
        """Stop watching."""
        self.probe.node.destroy_subscription(self._sub)


ProbeFactory = Callable[[int], GraphProbe]
