"""torque_profile_node: publish an experiment's torque staircase on ``motor/torque_command``.

Parameters: ``torque_profile_times`` [s] (double[], ascending from 0), ``torque_profile_values``
[N m] (double[]), ``duration`` [s] (0: last step + mean step), ``rate`` [Hz] (publish rate,
default 100), ``wait_for_subscribers`` (int: start once this many subscribers of
motor/torque_command are matched, default 1), ``start_delay`` [s] (0 is commanded meanwhile, so a
recording shows the motor off before the profile). After ``duration`` it
publishes 0 a few times and exits (status 0), printing ``profile done``.

    python -m kf_board_ros.ros.torque_profile_node --ros-args \
        --params-file config/lab_experiment.yaml -r __ns:=/kf_board
"""
from __future__ import annotations

import sys
from typing import Any

import rclpy
from rcl_interfaces.msg import (
    FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult)
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from std_msgs.msg import Float64

from kf_board_ros.model.profile import ProfileError, TorqueProfile
from kf_board_ros.ros._shell import run, ShellNode
from kf_board_ros.ros.parameter_names import TORQUE_PROFILE_NODE


class TorqueProfileNode(ShellNode, Node):
    """Publishes the profile's command at ``rate``; raises ProfileError on a bad profile."""

    parameter_names = TORQUE_PROFILE_NODE

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('torque_profile_node', **kwargs)
        self.declare_parameter('torque_profile_times', [0.0], ParameterDescriptor(
            description='start times of the torque steps [s], ascending from 0'))
        self.declare_parameter('torque_profile_values', [0.0], ParameterDescriptor(
            description='commanded crank torque of each step [N m]'))
        self.declare_parameter('duration', 0.0, ParameterDescriptor(
            description='end of the experiment [s] (0: last step + mean step)',
            floating_point_range=[FloatingPointRange(from_value=0.0, to_value=3600.0)]))
        self.declare_parameter('rate', 100.0, ParameterDescriptor(
            description='publish rate [Hz]',
            floating_point_range=[FloatingPointRange(from_value=1.0, to_value=1000.0)]))
        self.declare_parameter('wait_for_subscribers', 1, ParameterDescriptor(
            description='start when this many subscribers are matched',
            integer_range=[IntegerRange(from_value=0, to_value=100, step=1)]))
        self.declare_parameter('start_delay', 0.0, ParameterDescriptor(
            description='wait this long after the subscribers matched [s]',
            floating_point_range=[FloatingPointRange(from_value=0.0, to_value=60.0)]))
        self.refuse_unknown_parameters()
        self.add_on_set_parameters_callback(self.parameters_callback)
        self.profile = TorqueProfile.from_values({
            'torque_profile_times': list(self.get_parameter('torque_profile_times').value),
            'torque_profile_values': list(self.get_parameter('torque_profile_values').value),
            'duration': self.get_parameter('duration').value})
        self.done = False
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._start_ns: int | None = None
        self._matched_ns: int | None = None
        self._tail = 0
        self._wait = int(self.get_parameter('wait_for_subscribers').value)
        self._delay = float(self.get_parameter('start_delay').value)
        self._pub = self.create_publisher(Float64, 'motor/torque_command', 10)
        self._timer = self.create_timer(1.0 / self.get_parameter('rate').value,
                                        self.timer_callback, clock=self._steady)
        self.get_logger().info(
            f'profile {list(self.profile.times)} s -> {list(self.profile.values)} N m, '
            f'{self.profile.duration:g} s; waiting for {self._wait} subscriber(s)')

    def parameters_callback(self, params: list[rclpy.parameter.Parameter]) -> SetParametersResult:
        """The profile is read once: changing it later is refused."""
        for param in params:
            if param.name in ('torque_profile_times', 'torque_profile_values', 'duration'):
                return SetParametersResult(successful=False,
                                           reason=f'{param.name} is read once at start-up')
        return SetParametersResult(successful=True)

    def timer_callback(self) -> None:
        """Publish the command of now; start after the subscribers matched; stop at the end."""
        now = self._steady.now().nanoseconds
        if self._start_ns is None:
            if self._pub.get_subscription_count() < self._wait:
                return
            if self._matched_ns is None:
                self._matched_ns = now
            if now - self._matched_ns < self._delay * 1e9:
                self._pub.publish(Float64(data=0.0))    # the log shows the motor off until then
                return
            self._start_ns = now
            print('profile started', flush=True)
        t = (now - self._start_ns) * 1e-9
        self._pub.publish(Float64(data=self.profile.value_at(t)))
        if t >= self.profile.duration:
            self._tail += 1
            if self._tail >= 5 and not self.done:
                self.done = True
                print(f'profile done after {t:.2f} s', flush=True)


def main(args: list[str] | None = None) -> int:
    """Run the profile once, then exit (status 2 on a bad profile)."""
    return run(TorqueProfileNode, args, name='torque_profile_node', errors=(ProfileError,),
               error_status=2, until=lambda node: node.done)


if __name__ == '__main__':
    sys.exit(main())
