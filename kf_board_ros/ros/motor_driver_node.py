"""motor_driver_node: ``motor/torque_command`` -> the crank motor (sim actuator or a real EV3).

A managed (lifecycle) node. configure builds the back end (ev3: opens the link), activate starts
driving, deactivate / cleanup / shutdown stop the motor. ``autostart`` runs configure + activate
at start-up.

* ``backend: sim`` -- publishes ``motor/applied_torque`` (std_msgs/Float64, N m): the command
  clamped to ``max_torque``, optionally cut to the DC motor's torque-speed band at the crank speed
  read from ``joint_states``, zero when the command is older than ``command_timeout``.
* ``backend: ev3`` -- a control thread at ``rate`` Hz sends ONE direct command per tick (power +
  start + tacho count + battery) and publishes ``joint_states`` (joint ``crank``: unwrapped angle
  [rad], filtered speed [rad/s], effort = modelled applied torque [N m]) stamped with the sample
  time. Stale command, link drop, exception or shutdown -> motor stop.

Link health goes to ``/diagnostics`` once per ``diagnostics_period``.
"""
from __future__ import annotations

import math
import sys
import threading
import time
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import (
    FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult)
from rclpy.duration import Duration
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

from kf_board_ros.ev3.driver import CommandWatchdog, Ev3Driver, SimActuator
from kf_board_ros.ev3.errors import Ev3Error, LinkError
from kf_board_ros.ev3.link import Backoff, Ev3Link
from kf_board_ros.ev3.motor import DcMotorModel
from kf_board_ros.ev3.transport import hid_available, make_transport
from kf_board_ros.ros._shell import run, ShellNode
from kf_board_ros.ros.parameter_names import MOTOR_DRIVER_NODE

#: How long stopping waits for subscribers to acknowledge the sim back end's zero torque [s].
_ZERO_ACK_TIMEOUT = 0.5
#: Cleanup/shutdown wait for the ev3 control thread a tick (at most reply_timeout) plus this
#: [s]; a connect in progress is not waited for, the thread finishes it alone.
_JOIN_SLACK = 0.2

_STRING_CHOICES = {
    'backend': ('sim', 'ev3'),
    'transport': ('tcp', 'serial', 'usb'),
    'motor_port': ('A', 'B', 'C', 'D'),
}

# name: (default, description, (low, high) or None)
PARAMETERS: dict[str, tuple[Any, str, tuple[float, float] | None]] = {
    'backend': ('sim', "'sim' (actuator model -> motor/applied_torque) or 'ev3' (drive a "
                "brick)", None),
    'transport': ('tcp', "EV3 link: 'tcp' (WiFi / emulator), 'serial' (Bluetooth RFCOMM, pty), "
                  "'usb' (HID)", None),
    'host': ('127.0.0.1', 'EV3 address for transport tcp', None),
    'port': (5555, 'EV3 TCP port for transport tcp', (1, 65535)),
    'serial_device': ('/dev/rfcomm0', 'serial device for transport serial', None),
    'serial_number': ('', 'EV3 serial number (12 hex digits) for the WiFi unlock / beacon '
                      'filter', None),
    'wifi_discovery': (False, 'tcp: wait for the UDP beacon instead of connecting to host:port',
                       None),
    'beacon_bind': ('', 'address the beacon listener binds ("" = all interfaces)', None),
    'beacon_port': (3015, 'UDP port of the EV3 beacon', (1, 65535)),
    'motor_port': ('A', 'EV3 output port of the crank motor, A..D', None),
    'gear_ratio': (1.0, 'crank turns per motor turn (negative reverses)', (-100.0, 100.0)),
    'stall_torque': (0.4, 'motor stall torque at 100 % power [N m]', (0.01, 10.0)),
    'no_load_speed': (170.0 * 2.0 * math.pi / 60.0,
                      'motor no-load speed at 100 % power [rad/s] (EV3 large: 170 rpm)',
                      (0.1, 200.0)),
    'command_timeout': (0.5, 'a torque command older than this stops the motor [s]', (0.01, 10.0)),
    'max_torque': (0.4, 'commands are clamped to +-max_torque [N m]', (0.0, 10.0)),
    'rate': (100.0, 'control loop / publish rate [Hz]', (1.0, 1000.0)),
    'reply_timeout': (0.1, 'ev3: wait at most this long for each reply [s]', (0.002, 2.0)),
    'connect_timeout': (2.0, 'ev3: connect / unlock timeout [s]', (0.05, 30.0)),
    'reconnect_max_delay': (2.0, 'ev3: longest reconnect backoff [s]', (0.05, 60.0)),
    'compensate_back_emf': (True, 'ev3: add the back-EMF term to the power so torque ~ command',
                            None),
    'power_dither': (True, 'ev3: carry the whole-percent rounding error of the power to the next '
                     'tick so the mean torque equals the command', None),
    'torque_speed_curve': (False, 'sim: limit the applied torque to the DC motor torque-speed '
                           'band', None),
    'velocity_filter': (0.02, 'ev3: low-pass time constant of the published crank speed [s] (the '
                        'back-EMF term uses the raw tick speed)', (0.0, 1.0)),
    'diagnostics_period': (1.0, 'period of /diagnostics messages [s]', (0.05, 60.0)),
    'autostart': (True, 'configure and activate at start-up', None),
}


class MotorDriverNode(ShellNode, LifecycleNode):
    """Lifecycle shell around :class:`SimActuator` / :class:`Ev3Driver`."""

    parameter_names = MOTOR_DRIVER_NODE

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('motor_driver_node', **kwargs)
        for name, (default, description, bounds) in PARAMETERS.items():
            descriptor = ParameterDescriptor(description=description)
            if bounds is not None and isinstance(default, float):
                descriptor.floating_point_range = [FloatingPointRange(
                    from_value=float(bounds[0]), to_value=float(bounds[1]), step=0.0)]
            elif bounds is not None:
                descriptor.integer_range = [IntegerRange(
                    from_value=int(bounds[0]), to_value=int(bounds[1]), step=1)]
            self.declare_parameter(name, default, descriptor)
        self.refuse_unknown_parameters()
        self.add_on_set_parameters_callback(self.parameters_callback)
        self._active = False
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop_thread = threading.Event()
        self._reset_handles()
        if self.get_parameter('autostart').value:
            if self.trigger_configure() == TransitionCallbackReturn.SUCCESS:
                self.trigger_activate()

    def _reset_handles(self) -> None:
        self._backend = ''
        self._watchdog: CommandWatchdog | None = None
        self._sim: SimActuator | None = None
        self._driver: Ev3Driver | None = None
        self._crank_speed = 0.0
        self._commands_received = 0
        self._ticks = 0
        self._exceptions = 0
        self._last_diag = (time.monotonic(), 0, 0)
        self._last_power: int | None = None
        self._connecting = False
        self._connects_logged = 0
        self._subs: list[Any] = []
        self._pubs: dict[str, Any] = {}
        self._timers: list[Any] = []

    # parameters ---------------------------------------------------------------------------------
    def parameters_callback(self, params: list[rclpy.parameter.Parameter]) -> SetParametersResult:
        """Reject unknown choices, out-of-range numbers and a zero gear ratio."""
        for param in params:
            name, value = param.name, param.value
            if name not in PARAMETERS:
                continue
            default, _, bounds = PARAMETERS[name]
            if type(value) is not type(default):
                return SetParametersResult(successful=False,
                                           reason=f'{name} must be {type(default).__name__}')
            if name in _STRING_CHOICES and value not in _STRING_CHOICES[name]:
                return SetParametersResult(
                    successful=False,
                    reason=f'{name} must be one of {_STRING_CHOICES[name]}, got {value!r}')
            if bounds is not None and not (
                    math.isfinite(value) and bounds[0] <= value <= bounds[1]):
                return SetParametersResult(
                    successful=False,
                    reason=f'{name} must be in [{bounds[0]}, {bounds[1]}], got {value}')
            if name == 'gear_ratio' and abs(value) < 1e-3:
                return SetParametersResult(successful=False, reason='gear_ratio must not be 0')
        return SetParametersResult(successful=True)

    def _param(self, name: str) -> Any:
        return self.get_parameter(name).value

    # lifecycle ----------------------------------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        # start-up overrides bypass the set-parameters callback: check them all here
        check = self.parameters_callback([self.get_parameter(name) for name in PARAMETERS])
        if not check.successful:
            self.get_logger().error(f'bad parameter: {check.reason}')
            return TransitionCallbackReturn.FAILURE
        try:
            motor = DcMotorModel(self._param('stall_torque'), self._param('no_load_speed'),
                                 self._param('gear_ratio'))
        except ValueError as err:
            self.get_logger().error(f'bad motor parameters: {err}')
            return TransitionCallbackReturn.FAILURE
        self._backend = self._param('backend')
        self._watchdog = CommandWatchdog(self._param('command_timeout'))
        self._subs.append(self.create_subscription(
            Float64, 'motor/torque_command', self.torque_command_callback, 10))
        self._pubs['diagnostics'] = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._timers.append(self.create_timer(self._param('diagnostics_period'),
                                              self.diagnostics_timer_callback))
        period = 1.0 / self._param('rate')
        if self._backend == 'sim':
            self._sim = SimActuator(motor, self._param('max_torque'), self._watchdog,
                                    self._param('torque_speed_curve'))
            self._pubs['applied'] = self.create_publisher(Float64, 'motor/applied_torque', 10)
            self._subs.append(self.create_subscription(
                JointState, 'joint_states', self.joint_states_callback, 10))
            self._timers.append(self.create_timer(period, self.sim_timer_callback))
        else:
            if self._param('transport') == 'usb' and not hid_available():
                self.get_logger().error(
                    'transport usb needs the hidapi module (pip install hidapi)')
                self._teardown()
                return TransitionCallbackReturn.FAILURE
            transport = make_transport(
                self._param('transport'), host=self._param('host'), port=self._param('port'),
                serial_device=self._param('serial_device'),
                serial_number=self._param('serial_number'),
                connect_timeout=self._param('connect_timeout'),
                discover=self._param('wifi_discovery'),
                beacon_bind=self._param('beacon_bind'), beacon_port=self._param('beacon_port'))
            link = Ev3Link(transport, self._param('motor_port'), time.monotonic,
                           self._param('reply_timeout'),
                           Backoff(maximum=self._param('reconnect_max_delay')))
            self._driver = Ev3Driver(link, motor, self._param('max_torque'), self._watchdog,
                                     self._param('velocity_filter'),
                                     self._param('compensate_back_emf'),
                                     self._param('power_dither'))
            self._pubs['joints'] = self.create_publisher(JointState, 'joint_states', 10)
            # the control thread opens the link: a connect + unlock can take connect_timeout,
            # and the executor (callbacks, lifecycle services) must not wait for it
            self.get_logger().info(f'connecting to {transport.describe()} (control thread)')
            self._stop_thread = threading.Event()     # this thread's own: see _teardown
            self._thread = threading.Thread(target=self._control_loop,
                                            args=(period, self._driver, self._stop_thread),
                                            name='motor_driver_control', daemon=True)
            self._thread.start()
        self.get_logger().info(f'configured: backend {self._backend}')
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._active = True
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._stop_motor()
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._teardown()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._teardown()
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._teardown()
        return TransitionCallbackReturn.SUCCESS

    def _stop_motor(self) -> None:
        """Stop driving now: forget the command, tell the motor to stop."""
        self._active = False
        if self._watchdog is not None:
            self._watchdog.clear()
        if self._sim is not None and 'applied' in self._pubs:
            if self.context.ok():
                publisher = self._pubs['applied']
                publisher.publish(Float64(data=0.0))
                # the node may be destroyed right after (shutdown): let the zero reach sim_node
                if not publisher.wait_for_all_acked(Duration(seconds=_ZERO_ACK_TIMEOUT)):
                    self.get_logger().warning(
                        f'the zero torque was not acknowledged within {_ZERO_ACK_TIMEOUT} s; '
                        "sim_node's applied_torque_timeout stops the twin if it was lost")
            else:       # the context went first (a main() without rclpy's signal handling off)
                self.get_logger().warning(
                    'ROS context already shut down: could not publish the zero torque; '
                    "sim_node's applied_torque_timeout stops the twin")
        if self._driver is not None:
            # the control thread is not holding the lock while it connects: the stop goes out
            # at once, or (link being opened) its first command on the new link is a stop
            with self._lock:
                if not self._connecting:
                    self._driver.stop()

    def _teardown(self) -> None:
        self._stop_motor()
        self._stop_thread.set()
        if self._thread is not None:
            # the thread owns the link and closes it (STOP first) when it ends; a connect +
            # unlock in progress ends within connect_timeout, which the executor does not wait
            self._thread.join(timeout=self._param('reply_timeout') + _JOIN_SLACK)
            if self._thread.is_alive():
                self.get_logger().info(
                    'control thread still busy (opening the link or waiting for a reply); it '
                    'stops the motor and closes the link when that ends')
            self._thread = None
        for timer in self._timers:
            self.destroy_timer(timer)
        for sub in self._subs:
            self.destroy_subscription(sub)
        for pub in self._pubs.values():
            self.destroy_publisher(pub)
        self._reset_handles()

    def destroy_node(self) -> None:
        """Stop the motor and the control thread before the node goes."""
        self._teardown()
        super().destroy_node()

    # callbacks ----------------------------------------------------------------------------------
    def torque_command_callback(self, msg: Float64) -> None:
        """Store the requested crank torque [N m] with its arrival time."""
        if self._watchdog is not None and self._active:
            if self._watchdog.update(msg.data, time.monotonic()):
                self._commands_received += 1

    def joint_states_callback(self, msg: JointState) -> None:
        """sim: remember the crank speed for the torque-speed curve."""
        if 'crank' in msg.name:
            i = msg.name.index('crank')
            if i < len(msg.velocity) and math.isfinite(msg.velocity[i]):
                self._crank_speed = msg.velocity[i]

    def sim_timer_callback(self) -> None:
        """sim: publish the torque the actuator applies now."""
        if self._sim is None or not self._active:
            return
        torque = self._sim.applied_torque(time.monotonic(), self._crank_speed)
        self._ticks += 1
        self._pubs['applied'].publish(Float64(data=torque))

    def _control_loop(self, period: float, driver: Ev3Driver, stop: threading.Event) -> None:
        """ev3: fixed-rate tick; the outermost safety boundary of the motor. Runs until
        ``stop``, then stops the motor and closes the link (STOP first)."""
        try:
            self._control_ticks(period, driver, stop)
        finally:
            with self._lock:
                driver.link.close()

    def _control_ticks(self, period: float, driver: Ev3Driver, stop: threading.Event) -> None:
        next_tick = time.monotonic()
        warned = 0.0
        while not stop.is_set():
            if not driver.link.connected:
                self._connect(driver)
                if stop.is_set():
                    return
            now = time.monotonic()
            try:
                with self._lock:
                    if not driver.link.connected:     # never connect under the lock
                        raise LinkError(f'{driver.link.transport.describe()} disconnected '
                                        f'({driver.link.stats.last_error})')
                    sample = driver.tick(now, self._active)
                self._ticks += 1
                self._last_power = sample.power
                if self._active:
                    self._publish_joint(sample.time, sample.angle, sample.velocity, sample.effort)
            except Ev3Error as err:
                self._last_power = None
                if now - warned > 1.0:
                    self.get_logger().warning(f'ev3 link: {err}')
                    warned = now
            except Exception as err:  # noqa: BLE001 -- safety boundary: log, stop motor, go on
                self._exceptions += 1
                self._last_power = None
                self.get_logger().error(f'control loop exception, motor stopped: {err!r}')
                with self._lock:
                    driver.stop()
            next_tick += period
            delay = next_tick - time.monotonic()
            if delay < -period:
                next_tick = time.monotonic()         # fell behind (slow link): do not burst
            elif delay > 0:
                stop.wait(delay)

    def _connect(self, driver: Ev3Driver) -> None:
        """Open the link (backoff permitting) without holding the lock: the executor thread
        (stop, diagnostics) never waits for a connect + unlock."""
        with self._lock:
            self._connecting = True
        try:
            connected = driver.link.connect()
        finally:
            with self._lock:
                self._connecting = False
        stats = driver.link.stats
        if connected and stats.connects != self._connects_logged:
            self._connects_logged = stats.connects
            self.get_logger().info(f'connected to {driver.link.transport.describe()}')
        elif not connected and stats.connect_failures == 1:
            self.get_logger().warning(
                f'{driver.link.transport.describe()} not reachable ({stats.last_error}); '
                'retrying with backoff')

    def _publish_joint(self, sample_time: float, angle: float, velocity: float,
                       effort: float) -> None:
        msg = JointState()
        age = max(0.0, time.monotonic() - sample_time)
        msg.header.stamp = (self.get_clock().now() - Duration(seconds=age)).to_msg()
        msg.name = ['crank']
        msg.position = [angle]
        msg.velocity = [velocity]
        msg.effort = [effort]
        self._pubs['joints'].publish(msg)

    def diagnostics_timer_callback(self) -> None:
        """Publish link / actuator health."""
        now = time.monotonic()
        t0, commands0, ticks0 = self._last_diag
        dt = max(now - t0, 1e-9)
        self._last_diag = (now, self._commands_received, self._ticks)
        status = DiagnosticStatus(name='motor_driver_node: ' + self._backend,
                                  hardware_id=self._backend)
        values = {
            'active': str(self._active),
            'command_rate_hz': f'{(self._commands_received - commands0) / dt:.1f}',
            'loop_rate_hz': f'{(self._ticks - ticks0) / dt:.1f}',
            'command_age_s': f'{self._watchdog.age(now):.3f}' if self._watchdog else 'inf',
            'exceptions': str(self._exceptions),
        }
        status.level = DiagnosticStatus.OK
        status.message = 'ok'
        if self._driver is not None:
            with self._lock:
                stats = self._driver.link.stats
                p50, p99 = stats.rtt_percentile(0.5), stats.rtt_percentile(0.99)
                state = self._driver.link.state
                status.hardware_id = self._driver.link.transport.describe()
                values.update({
                    'link_state': state,
                    'rtt_p50_ms': f'{p50 * 1e3:.3f}',
                    'rtt_p99_ms': f'{p99 * 1e3:.3f}',
                    'commands_sent': str(stats.commands),
                    'replies': str(stats.replies),
                    'drops': str(stats.drops),
                    'stale_replies': str(stats.stale_replies),
                    'reconnects': str(stats.reconnects),
                    'connect_failures': str(stats.connect_failures),
                    'battery_voltage': f'{stats.battery_voltage:.3f}',
                    'power_percent': ('stopped' if self._last_power is None
                                      else str(self._last_power)),
                    'last_error': stats.last_error,
                })
            if state != 'connected':
                status.level, status.message = DiagnosticStatus.ERROR, 'link down'
            elif stats.drops and values['loop_rate_hz'] == '0.0':
                status.level, status.message = DiagnosticStatus.WARN, 'no good exchange'
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._pubs['diagnostics'].publish(array)


def main(args: list[str] | None = None) -> int:
    """Run the node until Ctrl-C (the motor is stopped on the way out); 1 if it cannot start."""
    return run(MotorDriverNode, args, name='motor_driver_node')


if __name__ == '__main__':
    sys.exit(main())
