"""Motor safety end to end (issue 12.4 / 12.7): the twin never keeps a torque nobody applies.

* sim_node refuses out-of-range / non-finite motor/applied_torque (counted, logged), and drops
  its torque to zero when that input goes stale (applied_torque_timeout);
* stopping (SIGINT) or killing (SIGKILL) the sim motor driver brings the twin's torque to zero;
* the EV3 link sends STOP before it closes, also after protocol errors;
* the EV3 link is opened off the executor thread (callbacks do not wait for an unlock).

Timing: bounds are the configured timeout plus generous slack for a busy 2-core machine, and
each test first shows the torque *held* over a comparable time, so a bound can only pass when
the safety mechanism acted.
"""
import importlib.util
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest

from kf_board_ros.ev3.emulator import Faults, TcpEndpoint, VirtualBrick, bench_plant
from kf_board_ros.ev3.errors import Ev3Error
from kf_board_ros.ev3.link import Backoff, Ev3Link
from kf_board_ros.ev3.motor import DcMotorModel
from kf_board_ros.ev3.transport import TcpTransport
from kf_board_ros.model.params import BoardParams
from kf_board_ros.ros._twin import node_parameter_error, Twin


def wait_for(predicate, timeout, step=0.01):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(step)
    return predicate()


# --- the twin's torque input (pure) --------------------------------------------------------
def test_twin_refuses_out_of_range_torque_and_does_not_integrate_it():
    twin = Twin(BoardParams())
    assert twin.set_torque_input(0.1, now=0.0)
    for bad in (1e9, -1e9, 1e300, 10.5):
        assert not twin.set_torque_input(bad, now=0.0)
    assert twin.out_of_range_inputs == 4 and twin.dropped_inputs == 4
    assert 'max_applied_torque' in twin.last_refusal
    assert twin.torque_command == 0.1
    twin.advance_to(1.0)
    sample = twin.sample()
    assert abs(sample.x1) < 0.5 and abs(sample.omega) < 50.0     # not thrown 207 m


def test_twin_torque_goes_to_zero_when_the_input_is_stale_and_comes_back():
    twin = Twin(BoardParams(torque=0.3), input_timeout=0.5)
    assert twin.torque_command == 0.3 and not twin.expire_input(100.0)  # parameter: never stale
    twin.set_torque_input(0.2, now=10.0)
    assert not twin.expire_input(10.5) and twin.torque_command == 0.2
    assert twin.expire_input(10.51) and twin.torque_command == 0.0      # zero, not the parameter
    assert twin.torque_source == 'topic (stale)' and not twin.expire_input(11.0)
    assert twin.stale_inputs == 1
    assert not twin.set_torque_input(1e9, now=11.0) and twin.stale      # a refused one: still
    twin.set_torque_input(0.15, now=12.0)
    assert twin.torque_command == 0.15 and twin.torque_source == 'topic'
    never = Twin(BoardParams(), input_timeout=0.0)
    never.set_torque_input(0.2, now=0.0)
    assert not never.expire_input(1e6) and never.torque_command == 0.2


@pytest.mark.parametrize('name, value, ok', [
    ('applied_torque_timeout', 0.5, True), ('applied_torque_timeout', 0, True),
    ('applied_torque_timeout', -1.0, False), ('applied_torque_timeout', math.inf, False),
    ('max_applied_torque', 2, True), ('max_applied_torque', 0.0, False),
    ('max_applied_torque', 1e9, False), ('max_applied_torque', 'x', False)])
def test_torque_input_parameters_are_checked(name, value, ok):
    assert (node_parameter_error(name, value) is None) == ok


# --- the EV3 link ---------------------------------------------------------------------------
def _link_to(brick, faults=None):
    endpoint = TcpEndpoint(brick, faults=faults).start()
    transport = TcpTransport('127.0.0.1', endpoint.port, connect_timeout=2.0)
    return endpoint, Ev3Link(transport, 'A', time.monotonic, 0.05,
                             Backoff(initial=0.05, maximum=0.05))


def test_link_sends_stop_before_it_closes_after_protocol_errors():
    motor = DcMotorModel()
    brick = VirtualBrick(bench_plant(motor), motor, time.monotonic)
    faults = Faults()
    endpoint, link = _link_to(brick, faults)
    try:
        assert link.connect()
        link.exchange(40)
        assert brick.outputs[0].running
        faults.error_status = 1.0            # the brick runs each command, its replies are bad
        for _ in range(link.max_consecutive_errors):
            with pytest.raises(Ev3Error):
                link.exchange(40)             # each one switches the motor on again
        assert not link.connected             # third error in a row: the link re-opens ...
        assert wait_for(lambda: not brick.outputs[0].running, 2.0)   # ... after a STOP
        assert link.stats.stops >= 3
    finally:
        link.close()
        endpoint.stop()


def test_link_close_stops_the_motor():
    motor = DcMotorModel()
    brick = VirtualBrick(bench_plant(motor), motor, time.monotonic)
    endpoint, link = _link_to(brick)
    try:
        assert link.connect()
        link.exchange(30)
        assert brick.outputs[0].running
        link.close()
        assert wait_for(lambda: not brick.outputs[0].running, 2.0)
    finally:
        endpoint.stop()


# --- ROS: sim_node input, the sim driver's shutdown paths, link set-up off the executor
rclpy = pytest.importorskip('rclpy')
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402

from kf_board_ros.ros.sim_node import SimNode  # noqa: E402

#: a namespace of this session only (another session may share the ROS domain)
NS = f'/ev3_safety_{os.getpid()}'
#: the shared node shell (ros/_shell.py) runs destroy_node before the context shuts down
HAVE_SHELL = importlib.util.find_spec('kf_board_ros.ros._shell') is not None


class TwinRig:
    """sim_node in this process (its twin inspectable) + a publisher, spun in a thread."""

    def __init__(self, ros_context, *overrides):
        self.executor = SingleThreadedExecutor(context=ros_context)
        self.sim = SimNode(context=ros_context, namespace=NS, parameter_overrides=[
            Parameter(k, value=v) for k, v in overrides])
        self.node = rclpy.create_node('probe', context=ros_context, namespace=NS)
        self.applied = self.node.create_publisher(Float64, 'motor/applied_torque', 10)
        self.command = self.node.create_publisher(Float64, 'motor/torque_command', 10)
        self.zeros = []        # arrival times of zero motor/applied_torque messages
        self.node.create_subscription(
            Float64, 'motor/applied_torque',
            lambda m: self.zeros.append(time.monotonic()) if m.data == 0.0 else None, 50)
        self.executor.add_node(self.sim)
        self.executor.add_node(self.node)
        self._spin = threading.Thread(target=self.executor.spin, daemon=True)
        self._spin.start()
        self._stop = threading.Event()
        self._pub_thread = None

    @property
    def torque(self):
        return self.sim._twin.torque_command

    def publish_commands(self, value, rate=50.0):
        def loop():
            while not self._stop.wait(1.0 / rate):
                self.command.publish(Float64(data=value))
        self._pub_thread = threading.Thread(target=loop, daemon=True)
        self._pub_thread.start()

    def close(self):
        self._stop.set()
        if self._pub_thread is not None:
            self._pub_thread.join(2.0)
        self.executor.shutdown(timeout_sec=2.0)
        self.sim.destroy_node()
        self.node.destroy_node()


@pytest.fixture
def twin_rig(ros_context):
    rigs = []

    def make(*overrides):
        rigs.append(TwinRig(ros_context, *overrides))
        return rigs[-1]
    yield make
    for rig in rigs:
        rig.close()


@pytest.mark.ros
def test_sim_node_refuses_1e9_and_drops_a_stale_torque(twin_rig):
    rig = twin_rig(('torque', 0.0), ('applied_torque_timeout', 0.5))
    assert wait_for(lambda: rig.applied.get_subscription_count() > 0, 10.0)
    rig.applied.publish(Float64(data=0.1))
    assert wait_for(lambda: rig.torque == 0.1, 10.0)
    rig.applied.publish(Float64(data=1e9))
    assert wait_for(lambda: rig.sim._twin.out_of_range_inputs == 1, 10.0)
    assert rig.torque in (0.1, 0.0)          # refused: never 1e9 (0 once 0.1 is stale)
    assert abs(rig.sim._twin.sample().x1) < 1.0
    # held while fed (20 Hz for 1 s, twice the timeout) ...
    for _ in range(20):
        rig.applied.publish(Float64(data=0.1))
        last = time.monotonic()
        time.sleep(0.05)
    assert rig.torque == 0.1 and rig.sim._twin.stale_inputs == 0
    # ... zero once nothing comes for the timeout, counted from the last input: the twin
    # receives it after it was sent, so the zero comes >= 0.5 s after `last` (50 ms slack for
    # the clocks). Counted from after the sleep, as before, a busy machine's overrunning sleep
    # ate the slack: CI saw the zero 0.425 s after it
    assert wait_for(lambda: rig.torque == 0.0, 0.5 + 5.0)
    assert time.monotonic() - last >= 0.45
    assert rig.sim._twin.torque_source == 'topic (stale)'


def _start_driver(env_extra=()):
    env = dict(os.environ)
    env.update(env_extra)
    return subprocess.Popen(
        [sys.executable, '-u', '-m', 'kf_board_ros.ros.motor_driver_node', '--ros-args',
         '-r', f'__ns:={NS}', '-p', 'backend:=sim', '-p', 'command_timeout:=0.5'],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)


def _kill(proc):
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
    out = proc.communicate(timeout=10)[0]
    return out.decode(errors='replace')


@pytest.mark.ros
@pytest.mark.timeout(120)
@pytest.mark.parametrize('how', [signal.SIGINT, signal.SIGTERM, signal.SIGKILL])
def test_stopping_or_killing_the_sim_driver_brings_the_twin_torque_to_zero(twin_rig, how):
    rig = twin_rig(('torque', 0.0), ('applied_torque_timeout', 0.5))
    driver = _start_driver()
    try:
        rig.publish_commands(0.1)            # the commands keep coming: only the driver dies
        assert wait_for(lambda: rig.torque == pytest.approx(0.1), 60.0), _kill(driver)
        held = time.monotonic()
        time.sleep(1.5)                      # three timeouts: the driver keeps it alive
        # a busy 2-core machine can stall a process past the 0.5 s timeout (CI saw it once per
        # run): the twin then rightly zeroes the torque until the driver's next message, so the
        # claim is that the live driver brings it back at once and such stalls stay rare; a
        # dead or silent driver leaves it at zero
        assert wait_for(lambda: rig.torque == pytest.approx(0.1), 5.0)
        assert rig.sim._twin.stale_inputs <= 2, rig.sim._twin.stale_inputs
        os.killpg(driver.pid, how)
        signalled = time.monotonic()
        assert signalled - held >= 1.5
        assert wait_for(lambda: rig.torque == 0.0, 0.5 + 5.0)
        if how != signal.SIGKILL and HAVE_SHELL:
            # with the node shell's signal handling the driver publishes its own zero
            assert wait_for(lambda: any(t > signalled for t in rig.zeros), 5.0)
        if how != signal.SIGKILL:
            driver.wait(timeout=30)
            out = _kill(driver)
            assert 'Traceback' not in out, out
    finally:
        _kill(driver)


@pytest.mark.ros
@pytest.mark.timeout(60)
def test_ev3_link_setup_does_not_block_the_executor(ros_context):
    # a brick that accepts TCP but never answers the unlock: connect_timeout 5 s per attempt
    from kf_board_ros.ros.motor_driver_node import MotorDriverNode
    server = socket.socket()
    server.bind(('127.0.0.1', 0))
    server.listen(4)
    port = server.getsockname()[1]
    executor = SingleThreadedExecutor(context=ros_context)
    ticks = []
    probe = rclpy.create_node('tick_probe', context=ros_context)
    probe.create_timer(0.02, lambda: ticks.append(time.monotonic()))
    executor.add_node(probe)
    spin = threading.Thread(target=executor.spin, daemon=True)
    spin.start()
    start = time.monotonic()
    node = MotorDriverNode(context=ros_context, parameter_overrides=[
        Parameter('backend', value='ev3'), Parameter('port', value=port),
        Parameter('connect_timeout', value=5.0)])
    configured = time.monotonic() - start
    executor.add_node(node)
    try:
        time.sleep(1.0)                       # the first unlock attempt is waiting
        ok = time.monotonic()
        node.trigger_deactivate()             # lifecycle calls while the link is being set up
        deactivate = time.monotonic() - ok
        link = node._driver.link
        ok = time.monotonic()
        node.trigger_cleanup()
        cleanup = time.monotonic() - ok
        window = [t for t in ticks if t > start + configured]
        gaps = [b - a for a, b in zip(window, window[1:])]
        # configure (in the constructor: autostart), deactivate and cleanup return well before
        # one connect_timeout (5 s); the executor kept ticking (gaps far below an unlock)
        assert configured < 2.5 and deactivate < 2.5 and cleanup < 2.5, (
            configured, deactivate, cleanup)
        assert len(window) > 10 and max(gaps) < 2.5, max(gaps)
        # the control thread ends its attempt by itself and leaves the link closed
        assert wait_for(lambda: link.stats.connect_failures >= 1, 10.0)
        assert not link.connected
    finally:
        executor.shutdown(timeout_sec=2.0)
        node.destroy_node()
        probe.destroy_node()
        server.close()
