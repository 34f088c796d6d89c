"""motor_driver_node: sim back end, and hardware-in-the-loop against ev3_emulator (TCP and pty)."""
import importlib.util
import math
import os
import select
import signal
import threading
import time

import pytest

from kf_board_ros.ev3.emulator import PtyEndpoint, TcpEndpoint, VirtualBrick, bench_plant
from kf_board_ros.ev3.motor import DcMotorModel

pytestmark = pytest.mark.ros
rclpy = pytest.importorskip('rclpy')
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402

from kf_board_ros.ros.motor_driver_node import MotorDriverNode  # noqa: E402

HAVE_MODEL = importlib.util.find_spec('kf_board_ros.model.simulator') is not None
MOTOR = DcMotorModel()


def wait_for(predicate, timeout, step=0.01):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(step)
    return predicate()


class Probe:
    """The test's side of the topics, spun with the driver in one executor thread."""

    def __init__(self, ros_context, **overrides):
        self.executor = SingleThreadedExecutor(context=ros_context)
        params = [Parameter(k, value=v) for k, v in overrides.items()]
        self.driver = MotorDriverNode(context=ros_context, namespace='kf_board',
                                      parameter_overrides=params)
        self.node = rclpy.create_node('probe', context=ros_context, namespace='kf_board')
        self.command = self.node.create_publisher(Float64, 'motor/torque_command', 10)
        self.joint_pub = self.node.create_publisher(JointState, 'joint_states', 10)
        self.applied, self.joints, self.diagnostics = [], [], []
        self.node.create_subscription(Float64, 'motor/applied_torque',
                                      lambda m: self.applied.append((time.monotonic(), m.data)),
                                      50)
        self.node.create_subscription(JointState, 'joint_states',
                                      lambda m: self.joints.append((time.monotonic(), m)), 200)
        self.node.create_subscription(DiagnosticArray, '/diagnostics',
                                      lambda m: self.diagnostics.append(m), 10)
        self.executor.add_node(self.driver)
        self.executor.add_node(self.node)
        self._spin = threading.Thread(target=self.executor.spin, daemon=True)
        self._spin.start()
        self._publishing = threading.Event()
        self._torque = 0.0
        self._pub_thread = threading.Thread(target=self._publish_loop, daemon=True)
        self._stop = threading.Event()
        self._pub_thread.start()
        self.last_command = -math.inf

    def _publish_loop(self):
        while not self._stop.wait(0.02):
            if self._publishing.is_set():
                self.command.publish(Float64(data=self._torque))
                self.last_command = time.monotonic()

    def drive(self, torque):
        self._torque = torque
        self._publishing.set()

    def silence(self):
        self._publishing.clear()
        time.sleep(0.03)            # a publish in flight
        return self.last_command

    def diag_values(self):
        if not self.diagnostics:
            return {}
        return {kv.key: kv.value for kv in self.diagnostics[-1].status[0].values}

    def close(self):
        self._stop.set()
        self._pub_thread.join(2)
        self.executor.shutdown(timeout_sec=2)
        self.driver.destroy_node()
        self.node.destroy_node()
        self._spin.join(2)


@pytest.fixture
def probe(ros_context):
    made = []

    def _make(**overrides):
        made.append(Probe(ros_context, **overrides))
        return made[-1]
    yield _make
    for p in made:
        p.close()


# --- sim back end --------------------------------------------------------------------------------
def test_sim_backend_clamps_and_watchdog_stops(probe):
    p = probe(backend='sim', max_torque=0.2, command_timeout=0.3, rate=50.0)
    p.drive(1.0)
    assert wait_for(lambda: p.applied and p.applied[-1][1] == pytest.approx(0.2), 5.0)
    p.drive(-0.15)
    assert wait_for(lambda: p.applied[-1][1] == pytest.approx(-0.15), 2.0)
    t_last = p.silence()
    assert wait_for(lambda: p.applied[-1][1] == 0.0, 2.0)
    first_zero = next(t for t, v in p.applied if t > t_last and v == 0.0)
    # timeout + a 20 ms period + what this machine's delivery hiccups were (relative bound)
    times = [t for t, _ in p.applied if t <= t_last]
    worst_gap = max(b - a for a, b in zip(times, times[1:]))
    assert 0.3 - 0.05 < first_zero - t_last < 0.3 + 0.02 + 3 * worst_gap + 0.2


def test_sim_backend_torque_speed_curve(probe):
    p = probe(backend='sim', max_torque=0.4, torque_speed_curve=True, rate=50.0)
    p.drive(0.4)
    assert wait_for(lambda: p.applied and p.applied[-1][1] == pytest.approx(0.4), 5.0)
    half = MOTOR.no_load_speed / 2
    for _ in range(20):
        p.joint_pub.publish(JointState(name=['crank'], position=[0.0], velocity=[half],
                                       effort=[0.0]))
        time.sleep(0.02)
    assert wait_for(lambda: p.applied[-1][1] == pytest.approx(0.2, abs=1e-6), 2.0)


def test_parameters_are_validated(probe):
    p = probe(backend='sim')
    driver = p.driver
    results = driver.set_parameters([Parameter('backend', value='warp')])
    assert not results[0].successful
    assert not driver.set_parameters([Parameter('gear_ratio', value=0.0)])[0].successful
    assert not driver.set_parameters([Parameter('rate', value=0.0)])[0].successful
    assert not driver.set_parameters([Parameter('motor_port', value='E')])[0].successful
    assert driver.set_parameters([Parameter('max_torque', value=0.3)])[0].successful
    descriptor = driver.describe_parameter('command_timeout')
    assert descriptor.description and descriptor.floating_point_range[0].to_value == 10.0


def test_bad_startup_parameter_fails_configure(probe):
    p = probe(backend='ev3', transport='carrier-pigeon')
    assert p.driver._state_machine.current_state[1] == 'unconfigured'
    assert p.driver._driver is None
    descriptor = p.driver.describe_parameter('command_timeout')
    assert descriptor.description and descriptor.floating_point_range[0].to_value == 10.0


# --- hardware in the loop ------------------------------------------------------------------------
def emulated_brick():
    """The emulator's brick with the twin (BoardStepper) when the model core exists, else a
    bench crank."""
    if HAVE_MODEL:
        from kf_board_ros.ev3.emulator import board_plant
        plant = board_plant(MOTOR)
    else:
        plant = bench_plant(MOTOR, damping=0.05)
    return VirtualBrick(plant, MOTOR, time.monotonic)


def check_follows(p, brick, seconds):
    """Published crank angle tracks the emulated one while the motor turns."""
    errors = []
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        time.sleep(0.1)
        if not p.joints:
            continue
        t_msg, msg = p.joints[-1]
        truth = brick.crank_angle()
        speed = abs(brick.plant.omega)
        errors.append(abs(msg.position[0] - truth) - speed * (time.monotonic() - t_msg + 0.05))
    assert len(errors) >= seconds * 5
    assert sorted(errors)[len(errors) // 2] < math.radians(1.5), errors   # median: 1 count + slack
    assert max(errors) < math.radians(10.0), errors          # a loaded CI box may stall
    assert abs(brick.crank_angle()) > 0.5                              # it did turn


def test_hil_tcp_follow_stale_and_diagnostics(probe):
    brick = emulated_brick()
    endpoint = TcpEndpoint(brick).start()
    try:
        p = probe(backend='ev3', transport='tcp', port=endpoint.port, command_timeout=0.3,
                  max_torque=0.3, rate=100.0, diagnostics_period=0.5)
        assert wait_for(lambda: p.driver._driver.link.connected, 3.0)
        p.drive(0.12)
        assert wait_for(lambda: brick.outputs[0].running, 3.0)
        check_follows(p, brick, 2.0)
        msg = p.joints[-1][1]
        efforts = sorted(m.effort[0] for _, m in p.joints[-50:])
        assert msg.name == ['crank'] and efforts[25] == pytest.approx(0.12, abs=0.03)
        stamps = [m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for _, m in p.joints[-50:]]
        assert all(b > a for a, b in zip(stamps, stamps[1:]))
        rate = (len(p.joints[-50:]) - 1) / (stamps[-1] - stamps[0])
        assert rate > 30                                                  # loose: 2 shared cores
        t_last = p.silence()
        assert wait_for(lambda: not brick.outputs[0].running, 2.0)
        assert time.monotonic() - t_last < 0.3 + 0.4                     # within timeout + slack
        assert wait_for(lambda: p.diag_values().get('power_percent') == 'stopped', 2.0)
        values = p.diag_values()
        assert values['link_state'] == 'connected'
        assert float(values['rtt_p50_ms']) > 0
        assert float(values['battery_voltage']) == pytest.approx(7.8)
        # loaded CI: a rare timeout
        assert int(values['drops']) <= 2 and float(values['loop_rate_hz']) > 30
        p.driver.trigger_deactivate()                             # lifecycle: stop on deactivate
        p.drive(0.2)
        time.sleep(0.3)
        assert not brick.outputs[0].running
    finally:
        endpoint.stop()


def test_hil_pty_follow(probe):
    brick = emulated_brick()
    endpoint = PtyEndpoint(brick).start()
    try:
        p = probe(backend='ev3', transport='serial', serial_device=endpoint.device, max_torque=0.3)
        p.drive(-0.1)
        assert wait_for(lambda: brick.outputs[0].running, 3.0)
        check_follows(p, brick, 1.5)
        assert p.joints[-1][1].position[0] < 0
    finally:
        endpoint.stop()


def _read_endpoint(proc, prefix, timeout=10.0):
    """The word after ``prefix`` on the emulator's stdout (raw fd reads: no hidden buffering)."""
    buffer = b''
    deadline = time.monotonic() + timeout
    fd = proc.stdout.fileno()
    while time.monotonic() < deadline:
        for line in buffer.decode(errors='replace').splitlines():
            if line.startswith(prefix):
                return (line.split() + [''])[1]
        ready, _, _ = select.select([fd], [], [], 0.1)
        if ready:
            chunk = os.read(fd, 4096)
            if not chunk:
                break
            buffer += chunk
    raise AssertionError(f'emulator did not print {prefix!r}: {buffer!r}')


def test_hil_emulator_killed_stops_output_and_reconnects(probe, spawn):
    plant = ['--plant', 'board' if HAVE_MODEL else 'bench']
    emulator = spawn('kf_board_ros.ev3.emulator_cli', '--port', 0, *plant)
    port = int(_read_endpoint(emulator, 'tcp', timeout=90.0).rsplit(':', 1)[1])   # cold numba
    p = probe(backend='ev3', transport='tcp', port=port, reconnect_max_delay=0.3,
              reply_timeout=0.05, diagnostics_period=0.2)
    p.drive(0.1)
    assert wait_for(lambda: len(p.joints) > 20, 5.0)
    os.killpg(emulator.pid, signal.SIGKILL)
    emulator.wait(5)
    assert wait_for(lambda: p.diag_values().get('link_state') == 'disconnected', 3.0)
    assert p.diag_values()['power_percent'] == 'stopped'
    n = len(p.joints)
    time.sleep(0.3)
    assert len(p.joints) <= n + 1                                        # no more samples
    emulator = spawn('kf_board_ros.ev3.emulator_cli', '--port', port, *plant)
    _read_endpoint(emulator, 'ready', timeout=60.0)
    assert wait_for(lambda: len(p.joints) > n + 20, 5.0)
    assert wait_for(lambda: p.diag_values().get('link_state') == 'connected'
                    and int(p.diag_values()['reconnects']) >= 1, 3.0)
