"""sim_node: the KF board's digital twin as a ROS 2 node (paper Sec. 2 model, hybrid stick-slip).

Publishes the plant topics of interfaces.md (relative names; run it in namespace /kf_board):
``board/pose``, ``slider/pose`` (PoseStamped), ``joint_states`` (JointState, joint ``crank``),
``board/odom`` (Odometry), ``sim/contact`` (WrenchStamped), ``/diagnostics`` (1 Hz), and in
simulated-time mode ``/clock``. Input: ``motor/applied_torque`` (Float64) once received, else the
``torque`` parameter. Service ``~/reset`` (Trigger). Every BoardParams field is a parameter of
the same name; see docs/sim_node.md.

    python -m kf_board_ros.ros.sim_node --ros-args --params-file config/paper_experiment.yaml \
        -r __ns:=/kf_board
"""
from __future__ import annotations

import sys
from typing import Any

from builtin_interfaces.msg import Time as TimeMsg
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, WrenchStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor, SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from std_srvs.srv import Trigger

from kf_board_ros.model import registry
from kf_board_ros.model.errors import ParameterError
from kf_board_ros.model.params import BoardParams, field_names
from kf_board_ros.ros._shell import run, ShellNode
from kf_board_ros.ros.parameter_names import SIM_NODE
from kf_board_ros.ros._twin import (
    ContactLoss, MODEL_CHOICES, MODEL_RANGES, model_field_kinds,
    model_params_from_values, NODE_PARAMETERS, node_parameter_error, NS_PER_S, SimTimePacer,
    Twin, TwinSample, WallClockSync)

NODE_NAME = 'sim_node'
JOINT_NAME = 'crank'
BOARD_CHILD_FRAME = 'board'
# Simulated-time mode: wall time one timer callback may spend stepping before it yields to
# the executor (inputs, services, parameters) [s], and the timer's shortest period [s].
_SIM_BUDGET = 0.02
_SIM_MIN_PERIOD = 0.001
_DIAG_PERIOD = 1.0

# One line per BoardParams field (label [unit] note), from the registry.
DESCRIPTIONS: dict[str, str] = {p.name: p.description for p in registry.PARAMETERS}


class _Messages:
    """The outgoing messages, allocated once."""

    def __init__(self) -> None:
        self.board = PoseStamped()
        self.slider = PoseStamped()
        self.joint = JointState(name=[JOINT_NAME], position=[0.0], velocity=[0.0], effort=[0.0])
        self.odom = Odometry(child_frame_id=BOARD_CHILD_FRAME)
        self.contact = WrenchStamped()
        self.clock = ClockMsg()


def _set_header(header: Any, ns: int, frame_id: str) -> None:
    ns = max(0, int(ns))
    header.stamp.sec, header.stamp.nanosec = ns // NS_PER_S, ns % NS_PER_S
    header.frame_id = frame_id


def _stamp(ns: int) -> TimeMsg:
    """builtin_interfaces/Time of a time in nanoseconds (clamped at 0: Time is unsigned)."""
    ns = max(0, int(ns))
    return TimeMsg(sec=ns // NS_PER_S, nanosec=ns % NS_PER_S)


class SimNode(ShellNode, Node):
    """The twin node. Raises ParameterError (naming the key) when its parameters are invalid.

    Keyword arguments go to rclpy Node (context, namespace, parameter_overrides, cli_args).
    """

    parameter_names = SIM_NODE

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        self._kinds = model_field_kinds()
        try:
            params = self._configure_parameters()
        except ParameterError:
            self.destroy_node()
            raise
        self._twin = Twin(params,
                          input_timeout=float(self.get_parameter('applied_torque_timeout').value),
                          max_input=float(self.get_parameter('max_applied_torque').value))
        self._frame_id: str = self.get_parameter('frame_id').value
        self._sim_time: bool = self.get_parameter('sim_time').value
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._sync = WallClockSync()
        self._pacer: SimTimePacer | None = None
        self._sim_base = 0.0
        self._sim_steps = 0
        self._diag_seen = (0, 0)
        self._msgs = _Messages()

        self._board_pub = self.create_publisher(PoseStamped, 'board/pose', 10)
        self._slider_pub = self.create_publisher(PoseStamped, 'slider/pose', 10)
        self._joint_pub = self.create_publisher(JointState, 'joint_states', 10)
        self._odom_pub = self.create_publisher(Odometry, 'board/odom', 10)
        self._contact_pub = self.create_publisher(WrenchStamped, 'sim/contact', 10)
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._clock_pub = self.create_publisher(ClockMsg, '/clock', 10) if self._sim_time \
            else None
        self._torque_sub = self.create_subscription(
            Float64, 'motor/applied_torque', self.applied_torque_callback, 10)
        self._reset_srv = self.create_service(Trigger, '~/reset', self.reset_callback)
        self._tick_timer = None
        self._start_ticking(self.get_parameter('rate').value,
                            self.get_parameter('rate_factor').value)
        self._diag_timer = self.create_timer(
            _DIAG_PERIOD, self.diagnostics_callback,
            clock=self._steady if self._sim_time else None)
        self.add_on_set_parameters_callback(self.validate_parameters_callback)
        self.add_post_set_parameters_callback(self.apply_parameters_callback)
        mode = (f'simulated time x{self.get_parameter("rate_factor").value:g} (0 = max speed)'
                if self._sim_time else 'real time')
        self.get_logger().info(
            f'twin running in {mode} at {self.get_parameter("rate").value:g} Hz: M={params.M} '
            f'm={params.m} mu={params.mu} slider_angle={params.slider_angle:.4f} '
            f'torque={params.torque} (until motor/applied_torque arrives)')

    # ----------------------------------------------------------------- parameters
    def _declare_parameters(self) -> None:
        for name in (*field_names(), *NODE_PARAMETERS):
            try:
                self._declare_one(name)
            except (InvalidParameterValueException, InvalidParameterTypeException) as err:
                raise ParameterError(f'invalid parameter {name}: {err}') from err

    def _declare_one(self, name: str) -> None:
        defaults = BoardParams()
        if name in self._kinds:
            kind = self._kinds[name]
            text = DESCRIPTIONS.get(name, name)
            if kind in ('float', 'optional_float'):
                desc = ParameterDescriptor(description=text, dynamic_typing=True)
                if name in MODEL_RANGES:
                    low, high = MODEL_RANGES[name]
                    desc.floating_point_range = [FloatingPointRange(
                        from_value=float(low), to_value=float(high), step=0.0)]
                default = getattr(defaults, name)
                self.declare_parameter(name, None if default is None else float(default), desc)
            elif kind == 'str':
                choices = MODEL_CHOICES.get(name, ())
                desc = ParameterDescriptor(
                    description=text, additional_constraints=f'one of {", ".join(choices)}')
                self.declare_parameter(name, getattr(defaults, name), desc)
            else:
                self.declare_parameter(name, getattr(defaults, name),
                                       ParameterDescriptor(description=text))
        else:
            default, text = NODE_PARAMETERS[name]
            desc = ParameterDescriptor(description=text)
            if name == 'rate':
                desc.floating_point_range = [FloatingPointRange(
                    from_value=0.0, to_value=10_000.0, step=0.0)]
                desc.dynamic_typing = True
            elif name == 'rate_factor':
                desc.floating_point_range = [FloatingPointRange(
                    from_value=0.0, to_value=1_000.0, step=0.0)]
                desc.dynamic_typing = True
            elif name == 'sim_time':
                desc.read_only = True
            elif name in ('applied_torque_timeout', 'max_applied_torque'):
                desc.dynamic_typing = True      # node_parameter_error checks type and range
            self.declare_parameter(name, default, desc)

    def _configure_parameters(self) -> BoardParams:
        """Check the given values, declare every parameter, return the model parameters."""
        self._check_overrides()
        self._declare_parameters()
        for name in NODE_PARAMETERS:
            problem = node_parameter_error(name, self.get_parameter(name).value)
            if problem is not None:
                raise ParameterError(f'invalid parameter {problem}')
        try:
            return model_params_from_values(self._model_values())
        except ParameterError as err:
            raise ParameterError(f'invalid parameter {err}') from err

    def _check_overrides(self) -> None:
        # rclpy keeps the command-line/params-file overrides here (name -> Parameter). Checked
        # before declaring, so that a bad value gets BoardParams' message (rclpy's range check
        # would otherwise answer first) and a key no parameter takes (a typo that would be
        # ignored silently) is refused, as the model loader refuses it.
        overrides = {name: getattr(p, 'value', p) for name, p in
                     getattr(self, '_parameter_overrides', {}).items()}
        self.check_parameter_table(declared=(*field_names(), *NODE_PARAMETERS))
        unknown = self.unknown_parameter(declared=(*field_names(), *NODE_PARAMETERS))
        if unknown is not None:
            raise ParameterError(unknown)
        for name in NODE_PARAMETERS:
            if name in overrides:
                problem = node_parameter_error(name, overrides[name])
                if problem is not None:
                    raise ParameterError(f'invalid parameter {problem}')
        try:
            model_params_from_values({k: v for k, v in overrides.items() if k in self._kinds})
        except ParameterError as err:
            raise ParameterError(f'invalid parameter {err}') from err

    def _model_values(self, changes: dict[str, Any] | None = None) -> dict[str, Any]:
        values = {name: self.get_parameter(name).value for name in field_names()}
        values.update(changes or {})
        return values

    def validate_parameters_callback(self, parameters: list[Parameter]) -> SetParametersResult:
        """Accept a change only if the whole new parameter set is valid."""
        model_changes = {}
        for param in parameters:
            if param.name in self._kinds:
                model_changes[param.name] = param.value
            elif param.name in NODE_PARAMETERS:
                problem = node_parameter_error(param.name, param.value)
                if problem is not None:
                    return SetParametersResult(successful=False, reason=problem)
        if model_changes:
            try:
                model_params_from_values(self._model_values(model_changes))
            except ParameterError as err:
                return SetParametersResult(successful=False, reason=str(err))
        return SetParametersResult(successful=True)

    def apply_parameters_callback(self, parameters: list[Parameter]) -> None:
        """Apply accepted changes: rebuild the twin (state kept), re-time the ticks."""
        names = {p.name for p in parameters}
        if names & set(self._kinds):
            self._twin.set_params(model_params_from_values(self._model_values()))
            self.get_logger().info(
                f'model parameters changed ({", ".join(sorted(names & set(self._kinds)))}): '
                f'twin rebuilt at t = {self._twin.t:.3f} s keeping its state')
        if 'frame_id' in names:
            self._frame_id = self.get_parameter('frame_id').value
        if 'applied_torque_timeout' in names:
            self._twin.input_timeout = float(self.get_parameter('applied_torque_timeout').value)
        if 'max_applied_torque' in names:
            self._twin.max_input = float(self.get_parameter('max_applied_torque').value)
        if names & {'rate', 'rate_factor'}:
            self._start_ticking(self.get_parameter('rate').value,
                                self.get_parameter('rate_factor').value)

    def _start_ticking(self, rate: float, rate_factor: float) -> None:
        if self._tick_timer is not None:
            self.destroy_timer(self._tick_timer)
        step = 1.0 / float(rate)
        if self._sim_time:
            self._sim_base, self._sim_steps = self._twin.t, 0
            self._pacer = SimTimePacer(float(rate_factor), step, self._wall())
            period = _SIM_MIN_PERIOD if rate_factor == 0 else max(_SIM_MIN_PERIOD,
                                                                  step / rate_factor)
            self._tick_timer = self.create_timer(period, self.sim_tick_callback,
                                                 clock=self._steady)
        else:
            self._tick_timer = self.create_timer(step, self.realtime_tick_callback)

    def _wall(self) -> float:
        return self._steady.now().nanoseconds / NS_PER_S

    # ----------------------------------------------------------------- ticking
    def realtime_tick_callback(self) -> None:
        """Advance the twin to the node clock's now and publish."""
        self._expire_input()
        t_target = self._sync.target(self.get_clock().now().nanoseconds, self._twin.t)
        if t_target <= self._twin.t:
            return
        self._report_loss(self._twin.advance_to(t_target))
        self._publish(self._twin.sample(), self._sync.stamp_ns)

    def sim_tick_callback(self) -> None:
        """Do the sim-time steps that are due (1/rate each), publishing /clock and the state."""
        self._expire_input()
        wall0 = self._wall()
        step = 1.0 / float(self.get_parameter('rate').value)
        steps = self._pacer.due(wall0, limit=100_000)
        for done in range(steps):
            self._sim_steps += 1
            self._report_loss(self._twin.advance_to(self._sim_base + self._sim_steps * step))
            sample = self._twin.sample()
            self._msgs.clock.clock = _stamp(round(sample.t * NS_PER_S))
            self._clock_pub.publish(self._msgs.clock)
            self._publish(sample, lambda t: round(t * NS_PER_S))
            if self._wall() - wall0 > _SIM_BUDGET:
                steps = done + 1
                break
        self._pacer.done(steps)

    def _report_loss(self, loss: ContactLoss | None) -> None:
        if self._twin.halted and loss is not None:
            self.get_logger().error(f'twin halted: {self._twin.fault}; call ~/reset or change '
                                    'a model parameter to go on')
        elif loss is not None:
            self.get_logger().warning(
                f'contact lost (N <= 0) {loss.count} time(s) between t = {loss.t_from:.4f} s and '
                f'{loss.t_to:.4f} s (twin time); {loss.total} loss(es) so far; contact_loss = '
                f"'{self._twin.params.contact_loss}'", throttle_duration_sec=1.0)

    def _publish(self, s: TwinSample, stamp_ns: Any) -> None:
        # the messages are allocated once and refilled (publish serializes them at once)
        m = self._msgs
        ns, pose_ns = stamp_ns(s.t), stamp_ns(s.pose_t)
        for msg in (m.board, m.slider):
            _set_header(msg.header, pose_ns, self._frame_id)
        for msg in (m.joint, m.odom, m.contact):
            _set_header(msg.header, ns, self._frame_id)
        m.board.pose.position.x = s.x1
        m.slider.pose.position.x, m.slider.pose.position.z = s.x2, s.z2
        m.joint.position[0], m.joint.velocity[0], m.joint.effort[0] = \
            s.theta, s.omega, s.applied_torque
        m.odom.pose.pose.position.x, m.odom.twist.twist.linear.x = s.x1, s.v
        m.contact.wrench.force.x, m.contact.wrench.force.z = s.friction, s.normal
        self._board_pub.publish(m.board)
        self._slider_pub.publish(m.slider)
        self._joint_pub.publish(m.joint)
        self._odom_pub.publish(m.odom)
        self._contact_pub.publish(m.contact)

    # ----------------------------------------------------------------- inputs, services
    def applied_torque_callback(self, msg: Float64) -> None:
        """Take the applied crank torque [N m]; non-finite or out-of-range values
        (|torque| > max_applied_torque) are refused, counted and logged."""
        if not self._twin.set_torque_input(msg.data, self._wall()):
            self.get_logger().warning(
                f'refused motor/applied_torque: {self._twin.last_refusal} '
                f'({self._twin.dropped_inputs} refused so far)', throttle_duration_sec=1.0)

    def _expire_input(self) -> None:
        """The torque drops to zero when motor/applied_torque is older than its timeout."""
        if self._twin.expire_input(self._wall()):
            self.get_logger().warning(
                f'motor/applied_torque stale (none for {self._twin.input_timeout:g} s): '
                'torque set to zero until the next one')

    def reset_callback(self, request: Trigger.Request,
                       response: Trigger.Response) -> Trigger.Response:
        """Put the twin back to its initial state (time goes on)."""
        self._twin.reset()
        response.success = True
        response.message = (f'twin reset to the initial state at t = {self._twin.t:.3f} s '
                            f'(torque from {self._twin.torque_source})')
        self.get_logger().info(response.message)
        return response

    def diagnostics_callback(self) -> None:
        """Publish the twin's health on /diagnostics."""
        twin = self._twin
        status = DiagnosticStatus(name=f'{self.get_fully_qualified_name()}: twin',
                                  hardware_id='kf_board_twin')
        new_losses = twin.contact_losses - self._diag_seen[0]
        new_drops = twin.dropped_inputs - self._diag_seen[1]
        self._diag_seen = (twin.contact_losses, twin.dropped_inputs)
        if twin.halted:
            status.level, status.message = DiagnosticStatus.ERROR, f'halted: {twin.fault}'
        elif twin.stale:
            status.level = DiagnosticStatus.WARN
            status.message = 'motor/applied_torque stale: torque zero'
        elif new_losses or new_drops:
            status.level = DiagnosticStatus.WARN
            status.message = (f'{new_losses} contact loss(es), {new_drops} dropped torque '
                              f'input(s) in the last {_DIAG_PERIOD:g} s')
        else:
            status.level, status.message = DiagnosticStatus.OK, 'running'
        sample = twin.sample()
        values = {
            'time': f'{sample.t:.6f}', 'mode': sample.mode,
            'normal_force': f'{sample.normal:.6g}', 'torque_source': twin.torque_source,
            'torque_command': f'{twin.torque_command:.6g}',
            'contact_losses': str(twin.contact_losses),
            'dropped_inputs': str(twin.dropped_inputs), 'resets': str(twin.resets),
            'out_of_range_inputs': str(twin.out_of_range_inputs),
            'stale_inputs': str(twin.stale_inputs),
            'clock_jumps': str(self._sync.jumps),
            'pacing_overruns': str(self._pacer.overruns if self._pacer else 0),
        }
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = (_stamp(round(sample.t * NS_PER_S)) if self._sim_time
                            else self.get_clock().now().to_msg())
        self._diag_pub.publish(msg)


def main(args: list[str] | None = None) -> int:
    """Run the twin until Ctrl-C; exit status 1 when the arguments or parameters are invalid."""
    return run(SimNode, args, name=NODE_NAME, errors=(ParameterError,))


if __name__ == '__main__':
    sys.exit(main())
