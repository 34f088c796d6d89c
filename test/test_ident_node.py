"""identification_node: live plant topics in, identified parameters out (loopback ROS)."""
import json
import time

import numpy as np
import pytest

from kf_board_ros.ident.errors import DataError, IdentError
from kf_board_ros.ident.live import LiveBuffer
from kf_board_ros.ident.synthetic import synthesize
from kf_board_ros.model.params import BoardParams, load_params

START = BoardParams.paper_experiment()
TRUTH = START.replace(M=0.1, m=0.066, torque=0.2, mu=0.07)


def test_live_buffer_is_bounded_and_refuses_bad_samples():
    buf = LiveBuffer(window=1.0, max_samples=50)
    for i in range(200):
        buf.add_board(10.0 + i * 0.01, 0.0, 0.0, 0.0)
    assert buf.counts()['board/pose'] == 50
    buf2 = LiveBuffer(window=0.5)
    for i in range(100):
        buf2.add_board(10.0 + i * 0.01, 0.0, 0.0, 0.0)
    assert buf2.counts()['board/pose'] == 51          # 0.5 s at 100 Hz, both ends
    assert not buf2.add_board(float('nan'), 0, 0, 0)
    assert not buf2.add_board(5.0, 0, 0, 0)             # back in time
    assert not buf2.add_joint(20.0, float('inf'))
    assert not buf2.add_command(0.0, 0.1)               # unset stamp
    assert buf2.rejected == {'board/pose': 2, 'slider/pose': 0, 'joint_states': 1,
                             'motor/torque_command': 1}
    with pytest.raises(DataError, match='slider/pose'):
        buf2.experiment()
    with pytest.raises(IdentError, match='window'):
        LiveBuffer(window=0.0)


def test_live_buffer_keeps_the_effort_that_times_command_steps():
    """Live commands are stamped when received (here 15 ms late); the joint effort shows when
    each step was applied, and prepare(align_commands=True) moves the steps there."""
    from kf_board_ros.ident.data import prepare
    from kf_board_ros.ident.synthetic import staircase
    tu, uu = staircase([0.16, 0.2, 0.13], 2.0)
    run = synthesize(TRUTH, 6.0, np.random.default_rng(5), torque=(tu, uu))
    exp = run.experiment
    buf = LiveBuffer(window=30.0)
    for t, p in zip(exp.board.stamp, exp.board.position):
        buf.add_board(t, *p)
    for t, p in zip(exp.slider.stamp, exp.slider.position):
        buf.add_slider(t, *p)
    for t, th, e in zip(exp.crank.stamp, exp.crank.position, exp.crank.effort):
        assert buf.add_joint(t, th, e)
    for t, u in zip(exp.torque_command.stamp, exp.torque_command.value):
        buf.add_command(t + 0.015, u)
    assert buf.add_joint(exp.crank.stamp[-1] + 0.01, 0.0)          # effort not reported
    assert not buf.add_joint(exp.crank.stamp[-1] + 0.02, 0.0, float('inf'))
    live = buf.experiment()
    assert np.isnan(live.crank.effort[-1])
    late = prepare(live)
    aligned = prepare(live, align_commands=True)
    steps = run.t0 + tu[1:] - late.t_ref
    assert np.all(np.abs(late.tu[1:] - steps - 0.015) < 1e-6)
    lag = aligned.tu[1:] - steps     # the first encoder sample (100 Hz) at or after the step
    assert np.all((lag >= 0) & (lag < 0.0101))


def test_live_identification_with_a_calibration_mass_gives_json():
    from kf_board_ros.ident.live import calibration_prior, identify_buffer
    from kf_board_ros.ident.report import report_dict
    run = synthesize(TRUTH, 4.0, np.random.default_rng(2))
    buf = LiveBuffer(window=30.0)
    exp = run.experiment
    for t, p in zip(exp.board.stamp, exp.board.position):
        buf.add_board(t, *p)
    for t, p in zip(exp.slider.stamp, exp.slider.position):
        buf.add_slider(t, *p)
    for t, th in zip(exp.crank.stamp, exp.crank.position):
        buf.add_joint(t, th)
    buf.add_command(exp.torque_command.stamp[0], exp.torque_command.value[0])
    ident = identify_buffer(buf, START, calibration=calibration_prior(TRUTH.M + TRUTH.m, 2e-4))
    report = report_dict(ident)
    text = json.dumps(report, allow_nan=False)
    assert report['params']['M'] == pytest.approx(TRUTH.M, rel=0.02)
    assert 'calibration inertial mass' in text and report['scale']['identifiable']
    with pytest.raises(IdentError, match='calibration mass'):
        calibration_prior(-1.0, 1e-3)


def _publish_experiment(node, exp, executor, deadline):
    from geometry_msgs.msg import PoseStamped
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64
    best_effort = qos_profile_sensor_data
    pubs = {'board': node.create_publisher(PoseStamped, 'board/pose', best_effort),
            'slider': node.create_publisher(PoseStamped, 'slider/pose', best_effort),
            'joint': node.create_publisher(JointState, 'joint_states', 100),
            'cmd': node.create_publisher(Float64, 'motor/torque_command', 10)}
    # a best-effort sample sent before its subscription matched is gone: at load 13-21 the
    # identification node got 295 of 478 board poses when publishing began after a fixed 0.5 s
    # slept before these publishers even existed. Start once every topic has matched.
    while any(pub.get_subscription_count() < 1 for pub in pubs.values()):
        executor.spin_once(timeout_sec=0.05)
        assert time.monotonic() < deadline, 'the identification node never subscribed'

    def pose(t, p):
        msg = PoseStamped()
        sec = int(t)
        msg.header.stamp.sec, msg.header.stamp.nanosec = sec, int(round((t - sec) * 1e9))
        msg.header.frame_id = 'world'
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in p)
        msg.pose.orientation.w = 1.0
        return msg
    events = []
    for t, p in zip(exp.board.stamp, exp.board.position):
        events.append((t, 'board', pose(t, p)))
    for t, p in zip(exp.slider.stamp, exp.slider.position):
        events.append((t, 'slider', pose(t, p)))
    for t, th in zip(exp.crank.stamp, exp.crank.position):
        msg = JointState()
        sec = int(t)
        msg.header.stamp.sec, msg.header.stamp.nanosec = sec, int(round((t - sec) * 1e9))
        msg.name = ['crank']
        msg.position = [float(th)]
        events.append((t, 'joint', msg))
    events.sort(key=lambda e: e[0])
    pubs['cmd'].publish(Float64(data=float(exp.torque_command.value[0])))
    for i, (_, kind, msg) in enumerate(events):
        pubs[kind].publish(msg)
        if i % 20 == 0:
            executor.spin_once(timeout_sec=0.002)
        assert time.monotonic() < deadline, 'publishing took too long'


@pytest.mark.ros
def test_node_identifies_on_trigger_and_writes_params(ros_context, tmp_path):
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from std_msgs.msg import String
    from std_srvs.srv import Trigger

    from kf_board_ros.ros.identification_node import IdentificationNode

    out = tmp_path / 'live.yaml'
    node = IdentificationNode(context=ros_context, namespace='/kf_board', parameter_overrides=[
        Parameter('total_mass', value=TRUTH.M + TRUTH.m), Parameter('window', value=30.0),
        Parameter('params_out', value=str(out))])
    peer = Node('ident_test_peer', context=ros_context, namespace='/kf_board')
    executor = MultiThreadedExecutor(num_threads=3, context=ros_context)
    executor.add_node(node)
    executor.add_node(peer)
    results = []
    peer.create_subscription(String, 'identification/result',
                             lambda m: results.append(json.loads(m.data)), 10)
    client = peer.create_client(Trigger, 'identification_node/identify')
    try:
        assert client.wait_for_service(timeout_sec=10.0)
        # before any data: a clear failure, not a crash
        fut = client.call_async(Trigger.Request())
        executor.spin_until_future_complete(fut, timeout_sec=30.0)
        assert fut.result() is not None and fut.result().success is False
        assert 'no board/pose' in fut.result().message
        # rejected parameter values
        bad = node.set_parameters([Parameter('M', value=-1.0)])
        assert not bad[0].successful
        run = synthesize(TRUTH, 4.0, np.random.default_rng(12), t0=1000.0)
        deadline = time.monotonic() + 60.0
        _publish_experiment(peer, run.experiment, executor, deadline)
        # drain until every board pose is in or the count has stood still for 5 s (a fixed
        # 2 s counted samples still queued on a loaded host)
        counts, still = node._buffer.counts(), time.monotonic()
        while (counts['board/pose'] < len(run.experiment.board)
               and time.monotonic() < still + 5.0):
            executor.spin_once(timeout_sec=0.05)
            if node._buffer.counts() != counts:
                counts, still = node._buffer.counts(), time.monotonic()
        assert counts['board/pose'] > 0.9 * len(run.experiment.board)
        fut = client.call_async(Trigger.Request())
        executor.spin_until_future_complete(fut, timeout_sec=120.0)
        res = fut.result()
        assert res is not None and res.success, res and res.message
        end = time.monotonic() + 5.0
        while not results and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        assert results, 'no result published'
        params = results[-1]['params']
        for name, true in (('M', TRUTH.M), ('m', TRUTH.m), ('u', TRUTH.torque),
                           ('mu', TRUTH.mu)):
            assert params[name] == pytest.approx(true, rel=0.02), name
        written = load_params(out)
        assert written.M == pytest.approx(params['M'])
    finally:
        executor.shutdown()
        peer.destroy_node()
        node.destroy_node()


@pytest.mark.ros
def test_node_runs_as_a_module_and_stops_on_sigint(spawn):
    import signal
    proc = spawn('kf_board_ros.ros.identification_node', '--ros-args', '-p', 'fit_period:=0.0',
                 '-p', 'window:=10.0')
    time.sleep(4.0)
    assert proc.poll() is None, proc.stdout.read().decode()
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=15) in (0, -signal.SIGINT)


@pytest.mark.ros
def test_node_refuses_bad_start_up_parameters(spawn):
    proc = spawn('kf_board_ros.ros.identification_node', '--ros-args', '-p', 'M:=-1.0')
    assert proc.wait(timeout=60) == 1
    out = proc.stdout.read().decode()
    assert 'refusing to start' in out and 'M' in out


@pytest.mark.ros
def test_a_foreign_node_cannot_redirect_params_out(ros_context, tmp_path):
    """params_out is read-only at run time: set_parameters over the graph (and locally) is
    refused, the value stays, and ~/identify never touches the other file."""
    from rcl_interfaces.msg import Parameter as ParameterMsg, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters, SetParametersAtomically
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from std_srvs.srv import Trigger

    from kf_board_ros.ros.identification_node import IdentificationNode

    out = tmp_path / 'live.yaml'
    victim = tmp_path / 'victim.txt'
    victim.write_text('precious\n')
    node = IdentificationNode(context=ros_context, namespace='/kf_board', parameter_overrides=[
        Parameter('params_out', value=str(out))])
    peer = Node('intruder', context=ros_context, namespace='/elsewhere')
    executor = MultiThreadedExecutor(num_threads=2, context=ros_context)
    executor.add_node(node)
    executor.add_node(peer)
    msg = ParameterMsg(name='params_out', value=ParameterValue(
        type=ParameterType.PARAMETER_STRING, string_value=str(victim)))
    try:
        for srv_type, name, request in (
                (SetParameters, 'set_parameters', SetParameters.Request(parameters=[msg])),
                (SetParametersAtomically, 'set_parameters_atomically',
                 SetParametersAtomically.Request(parameters=[msg]))):
            client = peer.create_client(srv_type, f'/kf_board/identification_node/{name}')
            assert client.wait_for_service(timeout_sec=10.0)
            fut = client.call_async(request)
            executor.spin_until_future_complete(fut, timeout_sec=30.0)
            results = fut.result().results if name == 'set_parameters' else [
                fut.result().result]
            assert not results[0].successful, name
        local = node.set_parameters([Parameter('params_out', value=str(victim))])
        assert not local[0].successful
        assert node.get_parameter('params_out').value == str(out)
        trigger = peer.create_client(Trigger, '/kf_board/identification_node/identify')
        assert trigger.wait_for_service(timeout_sec=10.0)
        fut = trigger.call_async(Trigger.Request())
        executor.spin_until_future_complete(fut, timeout_sec=30.0)
        assert fut.result() is not None and not fut.result().success   # no data yet
        assert victim.read_text() == 'precious\n'
        # the other parameters stay settable (read-only is only for the output path)
        assert node.set_parameters([Parameter('fit_period', value=0.0)])[0].successful
    finally:
        executor.shutdown()
        peer.destroy_node()
        node.destroy_node()
