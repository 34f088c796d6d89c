"""recorder: write the plant topics (and others asked for) to a rosbag2 bag with rosbags.

Parameters (all read once at start):
  output (string)        bag directory to create; '' = ./kf_board_<UTC date_time>. Must not exist.
  storage (string)       'mcap' (default, as Jazzy) or 'sqlite3'.
  plant_namespace (str)  namespace of the plant topics, default '/kf_board'.
  topics (string[])      extra absolute topics; their type is discovered from the graph.
  flush_period (double)  [s] how often the bag is made durable (0.05..60, default 0.5).
  min_free_bytes (int)   refuse to start with less free disk space (default 16 MiB).
  fsync (bool)           also fsync on every flush (survives power loss; default false).
  depth (int)            subscription queue depth (default 1000).
  ready_topics (string[]) absolute topics: once each has a recorded message, the recorder
                         publishes std_msgs/Empty on ``~/ready`` (and again every flush
                         period), so a supervisor knows from the graph that the recording runs.

Bag timestamps are the middleware's receive times (``received_timestamp`` of the message info,
system time), or the ROS clock under ``use_sim_time``.

Durability: messages are written as they arrive; every ``flush_period`` the pending MCAP chunk
is closed and flushed to the OS (sqlite3: the transaction is committed). SIGINT/SIGTERM close
the bag (index, footer, metadata.yaml). After SIGKILL (or a crash) at most the messages of the
last ``flush_period`` are lost; the bag has no metadata.yaml/footer and is read with
``read_experiment(path, recover=True)``. Write errors (disk full, EFBIG) stop the recorder with
a clear error and exit code 1.
"""
from __future__ import annotations

import datetime
import importlib
import signal
import sys

from rcl_interfaces.msg import (
    FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult)
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import (
    DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy)
from std_msgs.msg import Empty

from kf_board_ros.bag.errors import BagWriteError
from kf_board_ros.bag.experiment import SENSOR_DATA_TOPICS, TOPIC_TYPES, full_topic
from kf_board_ros.bag.writer import STORAGES, BagSink, make_qos, sensor_data_qos
from kf_board_ros.ros._shell import run, ShellNode
from kf_board_ros.ros.parameter_names import RECORDER_NODE

READ_ONLY = ('output', 'storage', 'plant_namespace', 'topics', 'min_free_bytes', 'fsync', 'depth',
             'ready_topics')


def message_class(msgtype: str):
    """'pkg/msg/Type' -> the rclpy message class (ImportError/AttributeError/ValueError)."""
    parts = msgtype.split('/')
    if len(parts) != 3:
        raise ValueError(f'message type {msgtype!r} is not of the form pkg/msg/Type')
    return getattr(importlib.import_module(f'{parts[0]}.{parts[1]}'), parts[2])


def _bag_time(duration) -> object:
    from rosbags.interfaces import QosTime  # noqa: PLC0415 -- rosbags is imported lazily
    return QosTime(*divmod(int(duration.nanoseconds), 1_000_000_000))


def bag_qos_of(profile) -> object:
    """A publisher's rclpy QoS profile, every policy, as the rosbags Qos of bag metadata.

    rosbag2 writes the publishers' offered profiles (``offered_qos_profiles``); a replay uses
    them, so a reliable publisher is replayed reliable (a reliable subscriber gets nothing from
    a best-effort replay).
    """
    from rosbags import interfaces as bag  # noqa: PLC0415

    def policy(enum, value):
        return getattr(enum, value.name, enum.UNKNOWN)
    return bag.Qos(
        history=policy(bag.QosHistory, profile.history), depth=int(profile.depth),
        reliability=policy(bag.QosReliability, profile.reliability),
        durability=policy(bag.QosDurability, profile.durability),
        deadline=_bag_time(profile.deadline), lifespan=_bag_time(profile.lifespan),
        liveliness=policy(bag.QosLiveliness, profile.liveliness),
        liveliness_lease_duration=_bag_time(profile.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions))


class RecorderNode(ShellNode, Node):
    """Records topics to a bag; see the module docstring for parameters and durability."""

    parameter_names = RECORDER_NODE

    def __init__(self, **kwargs) -> None:
        super().__init__('recorder', **kwargs)
        self.declare_parameter('output', '', ParameterDescriptor(
            description='bag directory to create (must not exist); empty: ./kf_board_<UTC time>',
            read_only=True))
        self.declare_parameter('storage', 'mcap', ParameterDescriptor(
            description="storage plugin: 'mcap' (default) or 'sqlite3'", read_only=True))
        self.declare_parameter('plant_namespace', '/kf_board', ParameterDescriptor(
            description='namespace of the plant topics', read_only=True))
        self.declare_parameter('topics', [''], ParameterDescriptor(
            description='extra absolute topics to record (type discovered from the graph)',
            read_only=True))
        self.declare_parameter('flush_period', 0.5, ParameterDescriptor(
            description='[s] period of making the bag durable; a hard kill loses at most this '
                        'much',
            floating_point_range=[FloatingPointRange(from_value=0.05, to_value=60.0)]))
        self.declare_parameter('min_free_bytes', 16 * 1024 * 1024, ParameterDescriptor(
            description='[bytes] refuse to start with less free disk space', read_only=True,
            integer_range=[IntegerRange(from_value=0, to_value=2**62, step=1)]))
        self.declare_parameter('fsync', False, ParameterDescriptor(
            description='fsync on every flush (survives power loss)', read_only=True))
        self.declare_parameter('depth', 1000, ParameterDescriptor(
            description='subscription queue depth', read_only=True,
            integer_range=[IntegerRange(from_value=1, to_value=100000, step=1)]))
        self.declare_parameter('ready_topics', [''], ParameterDescriptor(
            description='absolute topics whose first recorded message makes ~/ready publish',
            read_only=True))
        self.refuse_unknown_parameters()
        self.add_on_set_parameters_callback(self._on_set_parameters)

        gp = self.get_parameter
        storage = gp('storage').value
        if storage not in STORAGES:
            raise BagWriteError(22, f'parameter storage={storage!r}: expected one of {STORAGES}')
        output = gp('output').value or datetime.datetime.now(datetime.timezone.utc).strftime(
            'kf_board_%Y%m%d_%H%M%S')
        self._depth = int(gp('depth').value)
        self.sink = BagSink(output, storage, min_free_bytes=int(gp('min_free_bytes').value),
                            fsync=bool(gp('fsync').value))
        self.get_logger().info(f'recording to {self.sink.path} ({storage})')
        self._topic_subs = []
        # topic -> (type, profile for the metadata if no publisher shows its own): a topic goes
        # into the bag with its publishers' offered QoS when its first message arrives
        self._subscribed: dict[str, tuple[str, object]] = {}
        namespace = gp('plant_namespace').value
        for rel, msgtype in TOPIC_TYPES.items():
            sensor = rel in SENSOR_DATA_TOPICS
            self._subscribe(full_topic(namespace, rel), msgtype, best_effort=sensor,
                            fallback=sensor_data_qos() if sensor else make_qos(True, 10))
        self._pending = [t for t in gp('topics').value if t and t not in self._subscribed]
        self._discovery_timer = self.create_timer(0.25, self.discovery_callback)
        self._ready_topics = [t for t in gp('ready_topics').value if t]
        self._ready_pub = self.create_publisher(Empty, '~/ready', 10) if self._ready_topics \
            else None
        self._flush_timer = self.create_timer(gp('flush_period').value, self.flush_callback)

    def _on_set_parameters(self, params) -> SetParametersResult:
        for p in params:
            if p.name in READ_ONLY:
                return SetParametersResult(successful=False, reason=f'{p.name} is read-only')
            if p.name == 'flush_period':
                if not 0.05 <= float(p.value) <= 60.0:
                    return SetParametersResult(successful=False,
                                               reason='flush_period must be in [0.05, 60] s')
                self._flush_timer.timer_period_ns = int(float(p.value) * 1e9)
        return SetParametersResult(successful=True)

    def _subscribe(self, topic: str, msgtype: str, best_effort: bool, fallback) -> None:
        qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=self._depth,
            reliability=(ReliabilityPolicy.BEST_EFFORT if best_effort
                         else ReliabilityPolicy.RELIABLE),
            durability=DurabilityPolicy.VOLATILE)
        sub = self.create_subscription(message_class(msgtype), topic,
                                       self._make_callback(topic), qos, raw=True)
        self._subscribed[topic] = (msgtype, fallback)
        self._topic_subs.append(sub)

    def _add_to_bag(self, topic: str) -> None:
        """Register a topic in the bag with the QoS its publishers offer now."""
        msgtype, fallback = self._subscribed[topic]
        try:
            infos = self.get_publishers_info_by_topic(topic)
        except _rclpy.RCLError:      # the context is gone (shut down from outside)
            infos = []
        offered = [bag_qos_of(i.qos_profile) for i in infos]
        self.sink.add_topic(topic, msgtype, offered or [fallback])

    def _make_callback(self, topic: str):
        clock = self.get_clock()

        def message_callback(raw: bytes, info: dict) -> None:
            # the middleware's receive time, as rosbag2 records: a busy executor (a flush, a
            # slow disk) must not shift the bag timestamps. Under sim time: the ROS clock.
            stamp = info.get('received_timestamp') or 0
            if stamp <= 0 or clock.ros_time_is_active:
                stamp = clock.now().nanoseconds
            first = not self.sink.has_topic(topic)
            if first:
                self._add_to_bag(topic)
                self.get_logger().info(f'first message on {topic}')
            self.sink.write(topic, stamp, raw)
            if first:
                self.publish_ready()
        return message_callback

    def discovery_callback(self) -> None:
        """Subscribe to extra topics once a publisher has shown their type and QoS."""
        if not self._pending:
            self._discovery_timer.cancel()
            return
        types = dict(self.get_topic_names_and_types())
        for topic in list(self._pending):
            if topic not in types:
                continue
            msgtype = types[topic][0]
            infos = self.get_publishers_info_by_topic(topic)
            best_effort = any(i.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
                              for i in infos)
            try:
                self._subscribe(topic, msgtype, best_effort, make_qos())
            except (ImportError, AttributeError, ValueError) as err:
                self.get_logger().error(f'cannot record {topic} ({msgtype}): {err}')
            self._pending.remove(topic)
            self.get_logger().info(f'recording {topic} ({msgtype})')

    def flush_callback(self) -> None:
        self.sink.flush()
        self.publish_ready()

    def publish_ready(self) -> None:
        """``~/ready`` once every ready topic has a recorded message (repeated: a late
        subscriber sees it too)."""
        if self._ready_pub is not None and self.sink.is_open and all(
                self.sink.has_topic(t) for t in self._ready_topics):
            self._ready_pub.publish(Empty())

    def close(self) -> None:
        """Finish the bag (idempotent); log what was written."""
        if self.sink.is_open:
            # topics that got no message are in the bag too (with no messages), as before
            for topic in self._subscribed:
                if not self.sink.has_topic(topic):
                    self._add_to_bag(topic)
            self.sink.close()
            counts = ', '.join(f'{t}: {n}' for t, n in self.sink.counts.items())
            self.get_logger().info(f'closed bag {self.sink.path} ({counts})')

    def destroy_node(self) -> None:
        """Finish the bag; if that fails, keep what was flushed (exit status 1)."""
        try:
            self.close()
        except BagWriteError as err:
            self.get_logger().error(f'could not finish the bag: {err}; what was flushed before '
                                    'stays readable with recover=True')
            self.sink.abort()
            self.exit_code = 1
        finally:
            super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """Record until SIGINT/SIGTERM; exit status 1 when the bag cannot be written."""
    # a file size limit (RLIMIT_FSIZE) must give EFBIG errors, not kill the process
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    # the shell's SIGINT/SIGTERM only set a flag, checked between callbacks: rclpy's own
    # handlers raise KeyboardInterrupt wherever the main thread is, and one raised inside a
    # write left a half-written MCAP chunk that close() then sealed (a corrupt bag, seen once)
    return run(RecorderNode, args, name='recorder', errors=(BagWriteError,))


if __name__ == '__main__':
    sys.exit(main())
