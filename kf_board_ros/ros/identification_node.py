"""identification_node: the offline ``identify`` fit, live on the plant topics.

Subscribes to ``board/pose``, ``slider/pose`` (sensor-data QoS), ``joint_states`` (joint
``crank``) and ``motor/torque_command``; keeps the last ``window`` seconds; fits on the
std_srvs/Trigger service ``~/identify`` or every ``fit_period`` seconds (0: only on request);
publishes the result as JSON (std_msgs/String, the ``report.json`` content) on
``identification/result`` and, when ``params_out`` is set, writes the identified parameters
as a ROS 2 parameters YAML there (the simulator loads it as is). ``params_out`` is read-only
after start: no node on the graph can redirect the write to another file.

The scale (masses and torque together) needs ``total_mass`` (weighed M + m) or
``calibration_mass`` (pulley M_c with ``calibration_mass_se``); without either the result
says that the scale is not determined. The model parameters (M, m, r, l, I, d_c, g, mu,
slider_angle, torque, torque_gain) are the known constants and starting values, so the same
``--params-file`` as the simulator's serves. ``command_at_effort`` (true for
motor_driver_node's ev3 back end) times each command step by the effort that shows it applied:
the command's own stamp is its receive time here.
"""
from __future__ import annotations

import json
import math
import sys
import threading
from pathlib import Path
from typing import Any

from geometry_msgs.msg import PoseStamped
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor, SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, qos_profile_sensor_data
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, String
from std_srvs.srv import Trigger

from kf_board_ros.ident.errors import IdentError
from kf_board_ros.ident.live import calibration_prior, identify_buffer, LiveBuffer
from kf_board_ros.model.errors import ModelError
from kf_board_ros.model.params import BoardParams, to_ros_yaml
from kf_board_ros.ros._shell import run, ShellNode
from kf_board_ros.ros.parameter_names import IDENTIFICATION_NODE

MODEL_PARAMETERS = ('M', 'm', 'r', 'l', 'I', 'd_c', 'g', 'mu', 'slider_angle', 'torque',
                    'torque_gain')
OUTPUT_PARAMETERS = ('params_out',)    # paths the node writes: fixed at start
#: subscription queue depth of every input topic: what may wait for the executor (a busy host,
#: a fit holding the GIL) without a loss, about 16 s of 120 Hz poses. The command topic had
#: 100: a CI run at a 2x replay held 99 commands queued when the test counted them.
QUEUE_DEPTH = 2000
_RANGES = {'window': (1.0, 600.0), 'fit_period': (0.0, 3600.0), 'total_mass': (0.0, 100.0),
           'calibration_mass': (0.0, 100.0), 'calibration_mass_se': (0.0, 10.0)}


def _stamp(msg: Any) -> float:
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec


def summary_line(report: dict) -> str:
    """One line: the identified M, m, u, mu (and the scale warning)."""
    p = report['params']
    text = (f"M = {p['M']:.5g} kg, m = {p['m']:.5g} kg, u = {p['u']:.5g} N m, "
            f"mu = {p['mu']:.5g}")
    if report['scale'].get('identifiable') is False:
        text += '; scale NOT determined (set total_mass or calibration_mass)'
    return text


class IdentificationNode(ShellNode, Node):
    """Live identification (see module doc)."""

    parameter_names = IDENTIFICATION_NODE

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('identification_node', **kwargs)
        defaults = BoardParams.paper_experiment()
        for name in MODEL_PARAMETERS:
            self.declare_parameter(name, float(getattr(defaults, name)), ParameterDescriptor(
                description=f'model parameter {name} (SI): known constant / starting value'))
        self._declare_float('window', 20.0, 'length of the identification window [s]')
        self._declare_float('fit_period', 0.0, 'fit every this many seconds (0: on request)')
        self._declare_float('total_mass', 0.0, 'weighed M + m [kg] (0: unknown)')
        self._declare_float('calibration_mass', 0.0,
                            'pulley inertial mass M_c = M + m (+ wheels) [kg] (0: none)')
        self._declare_float('calibration_mass_se', 0.001,
                            'standard error of calibration_mass [kg]')
        self.declare_parameter('command_at_effort', False, ParameterDescriptor(
            description='time each command step by the first joint_states effort that shows '
                        'it applied (motor_driver_node ev3 back end; see identify '
                        '--command-at-effort)'))
        # read-only: set at start (command line, params file) only, so another node on the
        # graph cannot point it at a file of its choice and have ~/identify overwrite it
        self.declare_parameter('params_out', '', ParameterDescriptor(
            description='write the identified parameters YAML here after each fit (empty: no); '
                        'read-only after start', read_only=True))
        self.refuse_unknown_parameters()
        self.add_on_set_parameters_callback(self.parameters_callback)
        # start-up overrides do not pass through the set callback: validate them here
        self.params0()
        for name in _RANGES:
            value = float(self.get_parameter(name).value)
            lo, hi = _RANGES[name]
            if not (lo <= value <= hi):
                raise IdentError(f'{name}: {value} is outside [{lo}, {hi}]')

        self._buffer = LiveBuffer(float(self.get_parameter('window').value))
        self._fit_lock = threading.Lock()
        self._last_report: dict | None = None
        self.fits = 0
        self.failures = 0
        sensor_qos = QoSProfile(depth=QUEUE_DEPTH,
                                reliability=qos_profile_sensor_data.reliability,
                                history=qos_profile_sensor_data.history,
                                durability=qos_profile_sensor_data.durability)
        self.create_subscription(PoseStamped, 'board/pose', self.board_callback, sensor_qos)
        self.create_subscription(PoseStamped, 'slider/pose', self.slider_callback, sensor_qos)
        self.create_subscription(JointState, 'joint_states', self.joint_callback, QUEUE_DEPTH)
        self.create_subscription(Float64, 'motor/torque_command', self.command_callback,
                                 QUEUE_DEPTH)
        self._result_pub = self.create_publisher(String, 'identification/result', 10)
        fit_group = MutuallyExclusiveCallbackGroup()
        self.create_service(Trigger, '~/identify', self.identify_callback,
                            callback_group=fit_group)
        period = float(self.get_parameter('fit_period').value)
        self._timer = (self.create_timer(period, self.timer_callback, callback_group=fit_group)
                       if period > 0 else None)

    def _declare_float(self, name: str, value: float, description: str) -> None:
        lo, hi = _RANGES[name]
        self.declare_parameter(name, value, ParameterDescriptor(
            description=description,
            floating_point_range=[FloatingPointRange(from_value=lo, to_value=hi, step=0.0)]))

    # -- parameters ---------------------------------------------------------------------------
    def parameters_callback(self, params: list[Any]) -> SetParametersResult:
        """Reject output paths, non-finite numbers and model values the model refuses."""
        changes = {}
        for p in params:
            if p.name in OUTPUT_PARAMETERS:   # also refused if a descriptor loses read_only
                return SetParametersResult(successful=False, reason=f'{p.name}: an output '
                                           'path is read-only after start')
            if p.name in MODEL_PARAMETERS or p.name in _RANGES:
                if not isinstance(p.value, (int, float)) or not math.isfinite(p.value):
                    return SetParametersResult(successful=False,
                                               reason=f'{p.name}: must be a finite number')
            if p.name in MODEL_PARAMETERS:
                changes[p.name] = float(p.value)
        if changes:
            try:
                self.params0().replace(**changes)
            except ModelError as err:
                return SetParametersResult(successful=False, reason=str(err))
        return SetParametersResult(successful=True)

    def params0(self) -> BoardParams:
        """The model's known constants / starting values from the node parameters."""
        values = {n: float(self.get_parameter(n).value) for n in MODEL_PARAMETERS}
        return BoardParams.paper_experiment().replace(**values)

    # -- subscriptions ------------------------------------------------------------------------
    def board_callback(self, msg: PoseStamped) -> None:
        p = msg.pose.position
        self._buffer.add_board(_stamp(msg), p.x, p.y, p.z)

    def slider_callback(self, msg: PoseStamped) -> None:
        p = msg.pose.position
        self._buffer.add_slider(_stamp(msg), p.x, p.y, p.z)

    def joint_callback(self, msg: JointState) -> None:
        if 'crank' not in msg.name:
            self._buffer.rejected['joint_states'] += 1
            return
        i = list(msg.name).index('crank')
        if i >= len(msg.position):
            self._buffer.rejected['joint_states'] += 1
            return
        effort = float(msg.effort[i]) if i < len(msg.effort) else math.nan
        self._buffer.add_joint(_stamp(msg), float(msg.position[i]), effort)

    def command_callback(self, msg: Float64) -> None:
        self._buffer.add_command(self.get_clock().now().nanoseconds * 1e-9, float(msg.data))

    # -- fitting ------------------------------------------------------------------------------
    def run_identification(self) -> tuple[bool, str]:
        """Fit on the current window; publish and write the result. Returns (ok, message)."""
        from kf_board_ros.ident.report import report_dict  # noqa: PLC0415
        if not self._fit_lock.acquire(blocking=False):
            return False, 'a fit is already running'
        try:
            total = float(self.get_parameter('total_mass').value) or None
            mc = float(self.get_parameter('calibration_mass').value)
            calibration = (calibration_prior(mc, float(
                self.get_parameter('calibration_mass_se').value)) if mc > 0 else None)
            ident = identify_buffer(
                self._buffer, self.params0(), total_mass=total, calibration=calibration,
                align_commands=bool(self.get_parameter('command_at_effort').value))
            report = report_dict(ident)
            out = str(self.get_parameter('params_out').value)
            if out:
                Path(out).write_text(to_ros_yaml(ident.fit.params,
                                                 header='identified live by identification_node'))
        except (ValueError, ArithmeticError, OSError) as err:
            # IdentError, ModelError, BagError are ValueErrors; numpy's LinAlgError as well:
            # a failed fit is counted and reported, the node keeps running
            self.failures += 1
            self.get_logger().warning(f'identification failed: {err}')
            return False, f'identification failed: {err}'
        finally:
            self._fit_lock.release()
        self.fits += 1
        self._last_report = report
        self._result_pub.publish(String(data=json.dumps(report, allow_nan=False)))
        line = summary_line(report)
        self.get_logger().info(f'identified: {line}')
        return True, line

    def identify_callback(self, request: Trigger.Request, response: Trigger.Response
                          ) -> Trigger.Response:
        response.success, response.message = self.run_identification()
        return response

    def timer_callback(self) -> None:
        self.run_identification()


def main(args: list[str] | None = None) -> int:
    """Spin the node until Ctrl-C; exit status 1 when its parameters are invalid."""
    return run(IdentificationNode, args, name='identification_node',
               errors=(IdentError, ModelError),
               executor=lambda: MultiThreadedExecutor(num_threads=2))


if __name__ == '__main__':
    sys.exit(main())
