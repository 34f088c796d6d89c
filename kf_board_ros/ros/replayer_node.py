"""replayer: publish a recorded bag with its original timing, so live tools see it as live.

Parameters:
  bag (string)          bag directory or .mcap/.db3 file (required).
  rate (double)         speed factor, 0.01..100 (default 1.0).
  start_offset (double) [s] skip this much of the bag's beginning (default 0).
  loop (bool)           repeat forever (default false; else the node exits at the end).
  clock (double)        [Hz] publish /clock (rosgraph_msgs/Clock) with the bag time at this rate;
                        0 = off (default). Tools run with use_sim_time:=true then live in bag time.
  restamp (bool)        shift header stamps to now (default false, see below).
  topics (string[])     only these topics (default: all).
  delay (double)        [s] wait before the first message, so subscribers are discovered
                        (default 0.5).
  wait_for_subscribers (int)  start as soon as every topic has this many subscribers (at most
                        ``delay`` s); 0 (default) = wait ``delay``.
  recover (bool)        replay an unfinished bag (recorder killed) as far as it was flushed.

Each topic is published with the first QoS profile the bag recorded for it (the pose topics:
sensor-data, best effort), messages as the recorded serialized bytes. At the end of the bag the
node waits (at most ``ACK_TIMEOUT`` s) until its reliable subscribers have acknowledged every
message before it says "replay finished" and exits (as ``ros2 bag play --wait-for-all-acked``):
the DDS layer sends in the background, and a process that exits at once can take the last
messages of a loaded host with it.

Header stamps: kept as recorded by default. ``header.stamp`` is the measurement time (contract,
interfaces.md) and the identification aligns streams on it, so a replay must not alter it; with
``clock`` > 0 and use_sim_time the stamps and the clock agree, as with ``ros2 bag play --clock``.
``restamp:=true`` maps bag time to the replay's ROS time (stamp' = start + (stamp - first) /
rate, plus the pass length on each loop), for tools that compare stamps with their wall clock
(TF buffers, message_filters, "stale data" checks) without sim time.
"""
from __future__ import annotations

import sys
import threading
import time

from rcl_interfaces.msg import (
    FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult)
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock

from kf_board_ros.bag.errors import BagReadError
from kf_board_ros.bag.reader import read_raw
from kf_board_ros.bag.replay import Player, ReplayPlan, restamp
from kf_board_ros.bag.writer import jazzy_typestore
from kf_board_ros.ros._shell import run, ShellNode
from kf_board_ros.ros.parameter_names import REPLAYER_NODE
from kf_board_ros.ros.recorder_node import message_class


#: [s] longest wait at the end of a replay for the reliable subscribers' acknowledgements
ACK_TIMEOUT = 5.0


def _rclpy_qos(bag_qos: list) -> QoSProfile:
    """The first recorded offered profile as rclpy QoS (reliable, depth 10 if none)."""
    if not bag_qos:
        return QoSProfile(depth=10)
    q = bag_qos[0]
    best_effort = q.reliability.name == 'BEST_EFFORT'
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=max(10, int(q.depth)),
        reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE,
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if q.durability.name == 'TRANSIENT_LOCAL'
                    else DurabilityPolicy.VOLATILE))


class ReplayerNode(ShellNode, Node):
    """Publishes a bag; see the module docstring."""

    parameter_names = REPLAYER_NODE

    def __init__(self, **kwargs) -> None:
        super().__init__('replayer', **kwargs)
        ro = dict(read_only=True)
        self.declare_parameter('bag', '', ParameterDescriptor(description='bag to replay', **ro))
        self.declare_parameter('rate', 1.0, ParameterDescriptor(
            description='speed factor', floating_point_range=[
                FloatingPointRange(from_value=0.01, to_value=100.0)], **ro))
        self.declare_parameter('start_offset', 0.0, ParameterDescriptor(
            description='[s] skip the beginning of the bag', floating_point_range=[
                FloatingPointRange(from_value=0.0, to_value=1e9)], **ro))
        self.declare_parameter('loop', False, ParameterDescriptor(description='repeat', **ro))
        self.declare_parameter('clock', 0.0, ParameterDescriptor(
            description='[Hz] /clock rate with the bag time, 0 = off', floating_point_range=[
                FloatingPointRange(from_value=0.0, to_value=1000.0)], **ro))
        self.declare_parameter('restamp', False, ParameterDescriptor(
            description='shift header stamps to the replay time (default: keep recorded)', **ro))
        self.declare_parameter('topics', [''], ParameterDescriptor(
            description='only these topics (default all)', **ro))
        self.declare_parameter('delay', 0.5, ParameterDescriptor(
            description='[s] wait before publishing (discovery); with wait_for_subscribers: '
                        'the longest wait', floating_point_range=[
                FloatingPointRange(from_value=0.0, to_value=600.0)], **ro))
        self.declare_parameter('wait_for_subscribers', 0, ParameterDescriptor(
            description='start once every topic has this many subscribers (0: just wait delay)',
            integer_range=[IntegerRange(from_value=0, to_value=1000, step=1)], **ro))
        self.declare_parameter('recover', False, ParameterDescriptor(
            description='replay an unfinished bag as far as it was flushed', **ro))
        self.refuse_unknown_parameters()
        self.add_on_set_parameters_callback(
            lambda params: SetParametersResult(successful=False,
                                               reason='parameters are read-only'))

        gp = self.get_parameter
        path = gp('bag').value
        if not path:
            raise BagReadError('parameter bag is empty: give the bag to replay (-p bag:=PATH)')
        bag = read_raw(path, recover=bool(gp('recover').value))
        topics = [t for t in gp('topics').value if t]
        self.plan = ReplayPlan.build(bag.messages, float(gp('start_offset').value), topics)
        self._restamp = bool(gp('restamp').value)
        self._rate = float(gp('rate').value)
        self._typestore = jazzy_typestore()
        self._topic_pubs = {}
        for topic in sorted({m.topic for m in self.plan.messages}):
            msgtype = bag.topics[topic]
            self._topic_pubs[topic] = self.create_publisher(
                message_class(msgtype), topic, _rclpy_qos(bag.qos.get(topic, [])))
        clock_hz = float(gp('clock').value)
        self._clock_pub = self.create_publisher(Clock, '/clock', 10) if clock_hz > 0 else None
        self.done = threading.Event()
        self._stop = threading.Event()
        self._ros_start_ns = 0
        self.player = Player(self.plan, self._rate, bool(gp('loop').value), clock_hz,
                             now=time.monotonic, wait=self._stop.wait)
        self.get_logger().info(
            f'replaying {len(self.plan.messages)} messages on {len(self._topic_pubs)} topics of '
            f'{path} at rate {self._rate}')
        self._delay = float(gp('delay').value)
        self._wait_subs = int(gp('wait_for_subscribers').value)
        self._thread = threading.Thread(target=self._run, name='replay', daemon=True)
        self._thread.start()

    def _wait_for_start(self) -> bool:
        """Wait ``delay``, or until every topic has ``wait_for_subscribers``; True if stopped."""
        if not self._wait_subs:
            return self._stop.wait(self._delay)
        end = time.monotonic() + self._delay
        while time.monotonic() < end:
            if all(p.get_subscription_count() >= self._wait_subs
                   for p in self._topic_pubs.values()):
                return self._stop.wait(0.3)   # let the subscribers' side match too
            if self._stop.wait(0.05):
                return True
        self.get_logger().warning(f'not every topic has {self._wait_subs} subscriber(s) after '
                                  f'{self._delay} s: starting anyway')
        return False

    def _run(self) -> None:
        if self._wait_for_start():
            self.done.set()
            return
        self._ros_start_ns = self.get_clock().now().nanoseconds
        try:
            if not self.player.run(self._publish, self._tick if self._clock_pub else None):
                self._wait_for_acks()
        finally:
            self.get_logger().info(
                f'replay finished: {self.player.published} messages, {self.player.passes} '
                f'pass(es), max lateness {self.player.max_lateness * 1e3:.1f} ms')
            self.done.set()

    def _wait_for_acks(self) -> None:
        """Wait until the reliable subscribers acknowledged everything (ACK_TIMEOUT at most)."""
        end = time.monotonic() + ACK_TIMEOUT
        for topic, pub in self._topic_pubs.items():
            left = max(0.0, end - time.monotonic())
            if not pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9))):
                self.get_logger().warning(f'{topic}: not every message was acknowledged by '
                                          f'its reliable subscribers within {ACK_TIMEOUT} s')

    def _publish(self, message, pass_index: int) -> None:
        data = message.data
        if self._restamp:
            plan = self.plan
            shift = (self._ros_start_ns + int((pass_index * plan.span_ns) / self._rate)
                     - plan.start_ns)
            rel = message.timestamp - plan.start_ns
            shift += int(rel / self._rate) - rel   # rate-scaled offset of this message
            try:
                data = restamp(self._typestore, data, message.msgtype, shift)
            except ValueError as err:
                self.get_logger().warning(f'{message.topic}: not restamped: {err}',
                                          throttle_duration_sec=5.0)
        self._topic_pubs[message.topic].publish(data)

    def _tick(self, bag_ns: int) -> None:
        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = divmod(int(bag_ns), 10**9)
        self._clock_pub.publish(msg)

    def destroy_node(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """Replay the bag once (or until Ctrl-C with loop); exit status 1 on a bad bag."""
    return run(ReplayerNode, args, name='replayer', errors=(BagReadError, ValueError),
               until=lambda node: node.done.is_set())


if __name__ == '__main__':
    sys.exit(main())
