"""sim_node as a ROS node: topics, params files, refusal, input, reset, sim time, SIGINT."""
import math
import os
import signal
import time
from pathlib import Path

import pytest

rclpy = pytest.importorskip('rclpy')
from geometry_msgs.msg import PoseStamped, WrenchStamped  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from kf_board_ros.model.errors import ParameterError  # noqa: E402
from kf_board_ros.model.params import field_names  # noqa: E402
from kf_board_ros.ros.sim_node import DESCRIPTIONS, SimNode  # noqa: E402

pytestmark = pytest.mark.ros
ROOT = Path(__file__).resolve().parents[1]
EXPERIMENT = ROOT / 'config' / 'paper_experiment.yaml'
NS = '/kf_board'
PLANT = {'board/pose': PoseStamped, 'slider/pose': PoseStamped, 'joint_states': JointState,
         'board/odom': Odometry, 'sim/contact': WrenchStamped}
# first start of a fresh checkout compiles the numba kernel (cached afterwards)
STARTUP_TIMEOUT = 60.0


def stamp_s(msg):
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


class Probe:
    """A subscriber node recording every message of the given topics."""

    def __init__(self, context, topics, ns=NS, name='probe'):
        self.node = rclpy.create_node(name, context=context)
        self.msgs = {name: [] for name in topics}
        for name, kind in topics.items():
            full = name if name.startswith('/') else f'{ns}/{name}'
            self.node.create_subscription(kind, full, self.msgs[name].append, 1000)

    def publisher(self, kind, name):
        return self.node.create_publisher(kind, f'{NS}/{name}', 10)


def spin_until(executor, predicate, timeout):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.02)
        if predicate():
            return True
    return False


@pytest.fixture
def executor(ros_context):
    ex = SingleThreadedExecutor(context=ros_context)
    yield ex
    for node in list(ex.get_nodes()):
        ex.remove_node(node)
        node.destroy_node()
    ex.shutdown()


def start(ros_context, executor, overrides=(), cli=()):
    node = SimNode(context=ros_context, namespace=NS,
                   parameter_overrides=[Parameter(k, value=v) for k, v in overrides],
                   cli_args=['--ros-args', *cli] if cli else None)
    executor.add_node(node)
    return node


def mean_speed(joint_msgs, t0, t1):
    """Crank speed [rad/s] from unwrapped theta between stamps t0 and t1 (robust to drops)."""
    window = [m for m in joint_msgs if t0 <= stamp_s(m) <= t1]
    assert len(window) >= 2, f'no joint_states between {t0} and {t1} s'
    a, b = window[0], window[-1]
    return (b.position[0] - a.position[0]) / (stamp_s(b) - stamp_s(a))


# --------------------------------------------------------------------------- topics
def test_publishes_every_plant_topic_with_consistent_content(ros_context, executor):
    start(ros_context, executor)
    probe = Probe(ros_context, {**PLANT, '/diagnostics': DiagnosticArray})
    executor.add_node(probe.node)
    assert spin_until(executor, lambda: all(len(v) >= 20 for k, v in probe.msgs.items()
                                            if k != '/diagnostics')
                      and probe.msgs['/diagnostics'], STARTUP_TIMEOUT), \
        {k: len(v) for k, v in probe.msgs.items()}
    board, slider = probe.msgs['board/pose'][-1], probe.msgs['slider/pose'][-1]
    joint, odom = probe.msgs['joint_states'][-1], probe.msgs['board/odom'][-1]
    contact = probe.msgs['sim/contact'][-1]
    for msg in (board, slider, joint, odom, contact):
        assert msg.header.frame_id == 'world'
    assert joint.name == ['crank'] and len(joint.position) == len(joint.effort) == 1
    assert joint.effort[0] == pytest.approx(0.3)            # the torque parameter
    # the slider sits on the guide at slider_angle pi/6, between l - r and l + r from the crank
    dx, dz = slider.pose.position.x - board.pose.position.x, slider.pose.position.z
    if stamp_s(slider) == stamp_s(board):
        assert math.atan2(dz, dx) == pytest.approx(math.pi / 6, abs=1e-9)
        assert 0.085 - 0.025 - 1e-9 <= math.hypot(dx, dz) <= 0.085 + 0.025 + 1e-9
    assert odom.pose.pose.position.x == pytest.approx(
        next(b for b in reversed(probe.msgs['board/pose'])
             if stamp_s(b) == stamp_s(odom)).pose.position.x)
    # the normal force swings over a crank cycle (0.36-6.2 N at u = 0.3: one sample may sit
    # anywhere in that band); in contact it stays positive, friction within mu N, and over
    # >= 1 s (about 4.6 cycles) its mean is the weight (M + m) g = 3.92 N (periodic vertical
    # momentum; the simulator's 1 s means stay within 4 %)
    assert spin_until(executor, lambda: stamp_s(probe.msgs['sim/contact'][-1])
                      - stamp_s(probe.msgs['sim/contact'][0]) >= 1.0, STARTUP_TIMEOUT)
    contacts = list(probe.msgs['sim/contact'])
    assert all(c.wrench.force.z > 0.0 for c in contacts)
    assert all(abs(c.wrench.force.x) <= 0.3 * c.wrench.force.z + 1e-9 for c in contacts)
    mean_fz = sum(c.wrench.force.z for c in contacts) / len(contacts)
    assert mean_fz == pytest.approx((0.2 + 0.2) * 9.81, rel=0.25)   # M + m
    stamps = [stamp_s(m) for m in probe.msgs['joint_states']]
    assert all(b > a for a, b in zip(stamps, stamps[1:])), 'stamps must increase'
    assert abs(stamps[-1] - time.time()) < 5.0, 'real-time mode stamps are node-clock time'
    thetas = [m.position[0] for m in probe.msgs['joint_states']]
    assert thetas[-1] > thetas[0] > -1e-9                   # the crank turns (unwrapped)
    diag = probe.msgs['/diagnostics'][-1].status[0]
    assert 'twin' in diag.name and {kv.key for kv in diag.values} >= {'contact_losses', 'mode'}


def test_every_model_parameter_is_declared_with_description(ros_context, executor):
    node = start(ros_context, executor)
    for name in field_names():
        desc = node.describe_parameter(name)
        assert desc.description and desc.description == DESCRIPTIONS[name]
    assert node.describe_parameter('M').floating_point_range[0].to_value == 1e3
    assert 'small_lambda' in node.describe_parameter('kinematics').additional_constraints
    assert node.get_parameter('rate').value == 200.0
    assert node.get_parameter('frame_id').value == 'world'


def test_subprocess_runs_with_no_arguments_and_stops_cleanly_on_sigint(ros_context, spawn):
    proc = spawn('kf_board_ros.ros.sim_node', '--ros-args', '-r', f'__ns:={NS}')
    executor = SingleThreadedExecutor(context=ros_context)
    probe = Probe(ros_context, PLANT)
    executor.add_node(probe.node)
    try:
        ok = spin_until(executor, lambda: all(len(v) >= 5 for v in probe.msgs.values()),
                        STARTUP_TIMEOUT)
    finally:
        executor.remove_node(probe.node)
        probe.node.destroy_node()
        executor.shutdown()
    assert ok, {k: len(v) for k, v in probe.msgs.items()}
    os.killpg(proc.pid, signal.SIGINT)
    out, _ = proc.communicate(timeout=15)
    text = out.decode(errors='replace')
    assert proc.returncode == 0, text
    assert 'Traceback' not in text, text
    assert 'twin running in real time' in text


# --------------------------------------------------------------------------- params files
def test_params_file_changes_the_crank_speed(ros_context, spawn):
    """paper_experiment.yaml (u = 0.182 N m, M = 0.111 kg): ~18.1 rad/s; default ~29 rad/s."""
    fast = ('-p', 'sim_time:=true', '-p', 'rate_factor:=0.0', '-p', 'rate:=100.0')
    spawn('kf_board_ros.ros.sim_node', '--ros-args', *fast, '-r', '__ns:=/kf_a')
    spawn('kf_board_ros.ros.sim_node', '--ros-args', '--params-file', EXPERIMENT, *fast,
          '-r', '__ns:=/kf_b')
    executor = SingleThreadedExecutor(context=ros_context)
    probe_a = Probe(ros_context, {'joint_states': JointState}, ns='/kf_a', name='probe_a')
    probe_b = Probe(ros_context, {'joint_states': JointState}, ns='/kf_b', name='probe_b')
    executor.add_node(probe_a.node)
    executor.add_node(probe_b.node)

    def settled(msgs):
        # the twin may run far ahead of discovery and the probe may drop messages: take the
        # messages after it settled (t >= 2 s) once they span at least 2 s of simulated time
        return [m for m in msgs if stamp_s(m) >= 2.0]

    def done():
        for p in (probe_a, probe_b):
            window = settled(p.msgs['joint_states'])
            if len(window) < 2 or stamp_s(window[-1]) - stamp_s(window[0]) < 2.0:
                return False
        return True
    try:
        ok = spin_until(executor, done, STARTUP_TIMEOUT)
    finally:
        for p in (probe_a, probe_b):
            executor.remove_node(p.node)
            p.node.destroy_node()
        executor.shutdown()
    assert ok
    speeds = []
    for p in (probe_a, probe_b):
        window = settled(p.msgs['joint_states'])
        speeds.append(mean_speed(window, stamp_s(window[0]), stamp_s(window[-1])))
    assert speeds[0] == pytest.approx(29.0, rel=0.03)
    assert speeds[1] == pytest.approx(18.1, rel=0.03)
    assert probe_b.msgs['joint_states'][-1].effort[0] == pytest.approx(0.182)


def test_params_file_in_process(ros_context, executor):
    node = start(ros_context, executor, cli=['--params-file', str(EXPERIMENT)])
    assert node.get_parameter('M').value == 0.111
    assert node.get_parameter('mu_s').value == 0.08
    assert node._twin.params.slider_angle == pytest.approx(math.pi / 9)


# --------------------------------------------------------------------------- bad parameters
@pytest.mark.parametrize('key, value', [('M', -0.2), ('m', 0.0), ('r', 0.1), ('mu', -0.1),
                                        ('mu_s', 0.05), ('kinematics', 'bogus'),
                                        ('g', math.nan), ('rate', 0.0), ('rate_factor', -1.0),
                                        ('frame_id', ''), ('mu_k', 0.3), ('M', 'heavy')])
def test_refuses_bad_parameters_at_start(ros_context, key, value):
    with pytest.raises(ParameterError,
                       match=rf"invalid parameter {key}\b|unknown parameter '{key}'"):
        SimNode(context=ros_context, namespace=NS,
                parameter_overrides=[Parameter(key, value=value)])


def test_subprocess_refuses_negative_mass_with_nonzero_exit(spawn):
    proc = spawn('kf_board_ros.ros.sim_node', '--ros-args', '-p', 'M:=-0.2')
    out, _ = proc.communicate(timeout=STARTUP_TIMEOUT)
    text = out.decode(errors='replace')
    assert proc.returncode == 1, text
    assert 'refusing to start: invalid parameter M: -0.2 is outside' in text, text
    assert 'Traceback' not in text


def test_subprocess_refuses_bad_params_files(spawn, tmp_path):
    files = {'neg.yaml': '/**:\n  ros__parameters:\n    M: -3.0\n',
             'typo.yaml': '/**:\n  ros__parameters:\n    mu_k: 0.3\n',
             'garbage.yaml': '/**:\n  ros__parameters:\n    M: [1, 2\n\x00',
             'missing.yaml': None}
    procs = {}
    for name, text in files.items():
        if text is not None:
            (tmp_path / name).write_text(text)
        procs[name] = spawn('kf_board_ros.ros.sim_node', '--ros-args', '--params-file',
                            tmp_path / name)
    expect = {'neg.yaml': 'invalid parameter M: -3.0 is outside', 'typo.yaml': 'mu_k',
              'garbage.yaml': 'garbage.yaml', 'missing.yaml': 'missing.yaml'}
    for name, proc in procs.items():
        out, _ = proc.communicate(timeout=STARTUP_TIMEOUT)
        text = out.decode(errors='replace')
        assert proc.returncode == 1, (name, text)
        assert 'refusing to start' in text and expect[name] in text, (name, text)
        assert 'Traceback' not in text, text


def test_refuses_bad_parameters_at_runtime(ros_context, executor):
    node = start(ros_context, executor)
    for key, value, why in [('M', -1.0, 'M'), ('r', 0.1, 'r: the crank length'),
                            ('mu_s', 0.1, 'mu_s: static'), ('kinematics', 'bogus', 'kinematics'),
                            ('M', 'heavy', 'M: expected a number'), ('rate', -5.0, 'rate'),
                            ('rate_factor', math.inf, 'rate_factor'),
                            ('frame_id', ' ', 'frame_id')]:
        before = node.get_parameter(key).value
        result = node.set_parameters([Parameter(key, value=value)])[0]
        assert not result.successful, (key, value)
        assert why in result.reason or key in result.reason, result.reason
        assert node.get_parameter(key).value == before
    assert not node.set_parameters([Parameter('sim_time', value=True)])[0].successful
    assert node._twin.params.M == 0.2 and node._twin.rebuilds == 0


def test_accepted_runtime_change_rebuilds_keeping_state(ros_context, executor):
    node = start(ros_context, executor)
    assert spin_until(executor, lambda: node._twin.t > 0.3, STARTUP_TIMEOUT)
    x1, t = node._twin.sample().x1, node._twin.t
    result = node.set_parameters_atomically([Parameter('mu', value=0.1),
                                             Parameter('torque', value=0)])
    assert result.successful
    twin = node._twin
    assert twin.params.mu == 0.1 and twin.params.torque == 0.0 and twin.rebuilds == 1
    assert twin.t >= t and twin.sample().x1 == pytest.approx(x1, abs=0.02)
    assert node.set_parameters([Parameter('frame_id', value='map')])[0].successful
    assert node.set_parameters([Parameter('rate', value=50)])[0].successful
    assert node._tick_timer.timer_period_ns == 20_000_000
    for garbage in ([1.0, 2.0], [b'x'], True, -7, 'heavy'):
        assert not node.set_parameters([Parameter('M', value=garbage)])[0].successful
    assert node.get_parameter('M').value == 0.2
    probe = Probe(ros_context, {'board/pose': PoseStamped})
    executor.add_node(probe.node)
    assert spin_until(executor, lambda: probe.msgs['board/pose'], 10.0)
    assert probe.msgs['board/pose'][-1].header.frame_id == 'map'


# --------------------------------------------------------------------------- input, reset
SIM_FAST = [('sim_time', True), ('rate_factor', 0.0), ('rate', 100.0)]
# in-process the probe shares the executor with the twin: 5 x real time keeps it up to date
SIM_5X = [('sim_time', True), ('rate_factor', 5.0), ('rate', 100.0)]


def test_applied_torque_input_changes_crank_speed(ros_context, executor):
    probe = Probe(ros_context, {'joint_states': JointState})
    executor.add_node(probe.node)
    pub = probe.publisher(Float64, 'motor/applied_torque')
    # one input, held for seconds: never stale (the staleness is test_ev3_safety's)
    node = start(ros_context, executor, [*SIM_5X, ('applied_torque_timeout', 0.0)])
    joint = probe.msgs['joint_states']

    def settled_second():  # 1 s of received data after the start transient (t > 1 s)
        return joint and stamp_s(joint[-1]) - max(stamp_s(joint[0]), 1.0) > 1.0
    assert spin_until(executor, lambda: pub.get_subscription_count() > 0 and settled_second(),
                      STARTUP_TIMEOUT)
    t_before = stamp_s(joint[-1])
    pub.publish(Float64(data=math.nan))
    assert spin_until(executor, lambda: node._twin.dropped_inputs == 1, 10.0)
    pub.publish(Float64(data=0.15))
    assert spin_until(executor, lambda: node._twin.torque_source == 'topic', 10.0)
    t_switch = node._twin.t
    assert spin_until(executor, lambda: stamp_s(joint[-1]) > t_switch + 5.0, STARTUP_TIMEOUT)
    before = mean_speed(joint, t_before - 1.0, t_before)
    after = mean_speed(joint, t_switch + 2.0, t_switch + 5.0)   # ~7 crank turns
    assert before == pytest.approx(29.0, rel=0.06)
    assert after == pytest.approx(14.8, rel=0.05)   # 14.7 (switched from 0.3), 14.95 (from rest)
    assert joint[-1].effort[0] == pytest.approx(0.15)
    assert node._twin.dropped_inputs == 1


def test_reset_service_puts_the_board_back(ros_context, executor):
    probe = Probe(ros_context, {'board/pose': PoseStamped})
    executor.add_node(probe.node)
    client = probe.node.create_client(Trigger, f'{NS}/sim_node/reset')
    node = start(ros_context, executor, [*SIM_5X, ('x1_0', 0.25)])
    # the received poses, not the twin's state, must have passed 0.26 (the pose in flight when
    # the twin passed it read 0.2588 at load 13)
    assert spin_until(executor, lambda: probe.msgs['board/pose']
                      and probe.msgs['board/pose'][-1].pose.position.x > 0.26, STARTUP_TIMEOUT)
    # a spinning wait: a blocking wait_for_service stalls the twin, whose catch-up burst
    # afterwards can outrun its publishers' queues of 10
    assert spin_until(executor, client.service_is_ready, STARTUP_TIMEOUT)
    poses = probe.msgs['board/pose']
    future = client.call_async(Trigger.Request())
    assert spin_until(executor, future.done, STARTUP_TIMEOUT)
    assert future.result().success and 'reset' in future.result().message
    t_reset = node._twin.t      # the twin may have stepped on after the reset: an upper bound
    assert spin_until(executor, lambda: stamp_s(poses[-1]) > t_reset + 0.05, STARTUP_TIMEOUT)
    xs = [m.pose.position.x for m in poses]
    jumps = [k for k in range(1, len(xs)) if xs[k] < xs[k - 1] - 0.005]
    assert len(jumps) == 1, 'the board jumps back exactly once'
    k = jumps[0]
    assert xs[k - 1] > 0.26 and xs[k] == pytest.approx(0.25, abs=0.003)
    assert stamp_s(poses[k]) <= t_reset + 0.01 + 1e-9   # first sample: one 1/rate step on
    stamps = [stamp_s(m) for m in poses]
    assert all(b > a for a, b in zip(stamps, stamps[1:])), 'time goes on through a reset'


# --------------------------------------------------------------------------- sim time
def test_sim_time_publishes_clock_and_stamps_follow_it(ros_context, executor):
    probe = Probe(ros_context, {'/clock': Clock, 'joint_states': JointState,
                                'board/pose': PoseStamped})
    executor.add_node(probe.node)
    node = start(ros_context, executor, SIM_5X)
    assert spin_until(executor, lambda: node._twin.t > 2.0 and probe.msgs['joint_states']
                      and stamp_s(probe.msgs['joint_states'][-1]) > 1.0, STARTUP_TIMEOUT)
    clocks = [c.clock.sec + c.clock.nanosec * 1e-9 for c in probe.msgs['/clock']]
    stamps = [stamp_s(m) for m in probe.msgs['joint_states']]
    assert clocks[0] < 1.0 and abs(clocks[-1] - time.time()) > 1e6, 'sim time starts at 0'
    assert all(abs(c * 100 - round(c * 100)) < 1e-6 for c in clocks), 'steps of 1/rate'
    assert all(b > a for a, b in zip(clocks, clocks[1:]))
    assert set(stamps) <= set(clocks), 'each state is stamped with the /clock time it refers to'
    assert {stamp_s(m) for m in probe.msgs['board/pose']} <= set(clocks)


# 20 Hz: a step (one integration over 50 ms, six messages) costs well under a millisecond of
# CPU, so real time is cheap to keep and "as fast as possible" is far faster than real time
# even at a tenth of a core. At the default 200 Hz with six publishes a step, max speed on a
# loaded 2-core machine (load 13-20) was below 1.5 x real time and 2 x could not be kept:
# the ratios measured the machine, not the pacing.
SIM_PACE_RATE = ('rate', 20.0)


def test_sim_time_rate_factor_zero_runs_faster_than_real_time(ros_context, executor):
    node = start(ros_context, executor, [('sim_time', True), ('rate_factor', 0.0),
                                         SIM_PACE_RATE])
    assert spin_until(executor, lambda: node._twin.t > 0.05, STARTUP_TIMEOUT)
    t0, wall0 = node._twin.t, time.monotonic()
    spin_until(executor, lambda: False, 1.0)
    ratio = (node._twin.t - t0) / (time.monotonic() - wall0)
    assert ratio > 1.5, ratio


def test_sim_time_rate_factor_paces_sim_time(ros_context, executor):
    node = start(ros_context, executor, [('sim_time', True), ('rate_factor', 2.0),
                                         SIM_PACE_RATE])
    assert spin_until(executor, lambda: node._twin.t > 0.05, STARTUP_TIMEOUT)
    t0, wall0 = node._twin.t, time.monotonic()
    spin_until(executor, lambda: False, 2.0)
    ratio = (node._twin.t - t0) / (time.monotonic() - wall0)
    assert 1.5 < ratio < 2.6, ratio  # 2 x real time, within a 50 ms step and a late tick


# --------------------------------------------------------------------------- contact loss
def test_contact_loss_is_reported_in_diagnostics(ros_context, executor):
    node = start(ros_context, executor, [*SIM_FAST, ('torque', 0.6)])
    probe = Probe(ros_context, {'/diagnostics': DiagnosticArray})
    executor.add_node(probe.node)
    assert spin_until(executor, lambda: any(
        s.level == s.WARN and 'contact loss' in s.message
        for d in probe.msgs['/diagnostics'] for s in d.status), STARTUP_TIMEOUT)
    assert node._twin.contact_losses > 0 and not node._twin.halted


def test_contact_loss_stop_policy_halts_and_reset_recovers(ros_context, executor):
    node = start(ros_context, executor, [*SIM_FAST, ('torque', 0.6), ('contact_loss', 'stop')])
    probe = Probe(ros_context, {'/diagnostics': DiagnosticArray})
    executor.add_node(probe.node)
    assert spin_until(executor, lambda: any(
        s.level == s.ERROR and 'contact lost' in s.message
        for d in probe.msgs['/diagnostics'] for s in d.status), STARTUP_TIMEOUT)
    assert node._twin.halted
    assert node.set_parameters([Parameter('contact_loss', value='free')])[0].successful
    assert not node._twin.halted
