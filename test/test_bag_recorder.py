"""recorder in a child process: clean stop, hard kill, refusals, disk full, offered QoS."""
import os
import resource
import signal
import time

import numpy as np
import pytest

from kf_board_ros.bag.errors import BagReadError
from kf_board_ros.bag.reader import read_experiment, read_raw

pytestmark = pytest.mark.ros
REC = 'kf_board_ros.ros.recorder_node'


class Plant:
    """Publishes plant topics (and /extra) from the test process, numbered 0, 1, 2, ..."""

    def __init__(self, ros_context):
        import rclpy
        from geometry_msgs.msg import PoseStamped
        from rclpy.qos import qos_profile_sensor_data
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64, String
        self.rclpy = rclpy
        self.node = rclpy.create_node('test_plant', context=ros_context)
        self.types = PoseStamped, JointState, Float64, String
        self.pose = self.node.create_publisher(PoseStamped, '/kf_board/board/pose',
                                               qos_profile_sensor_data)
        # reliable KEEP_LAST 10 lets the writer overwrite what a starved recorder has not yet
        # acknowledged: at load 15-20 a recording missed 6 commands in the middle (71 after
        # 64); the tests count every message, so the plant keeps a second of them
        self.joint = self.node.create_publisher(JointState, '/kf_board/joint_states', 1000)
        self.torque = self.node.create_publisher(Float64, '/kf_board/motor/torque_command',
                                                 1000)
        self.extra = self.node.create_publisher(String, '/extra', 1000)
        self.n = 0

    def wait_for(self, proc, pubs=None, timeout=20.0):
        pubs = pubs or [self.pose, self.joint, self.torque]
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if all(p.get_subscription_count() > 0 for p in pubs):
                time.sleep(0.3)   # let the matching settle on both sides
                return
            if proc.poll() is not None:
                pytest.fail(f'recorder exited early: {proc.stdout.read().decode()}')
            time.sleep(0.05)
        pytest.fail('recorder did not subscribe in time')

    def publish(self, count, period=0.005, extra=False):
        PoseStamped, JointState, Float64, String = self.types
        for _ in range(count):
            i = self.n
            stamp = self.node.get_clock().now().to_msg()
            m = PoseStamped()
            m.header.stamp, m.header.frame_id = stamp, 'world'
            m.pose.position.x = i * 1e-3
            self.pose.publish(m)
            j = JointState()
            j.header.stamp, j.name, j.position, j.velocity = stamp, ['crank'], [i * 0.01], [1.0]
            self.joint.publish(j)
            self.torque.publish(Float64(data=float(i)))
            if extra:
                self.extra.publish(String(data=str(i)))
            self.n += 1
            time.sleep(period)


def stop(proc, sig=signal.SIGINT, timeout=15):
    os.killpg(proc.pid, sig)
    out, _ = proc.communicate(timeout=timeout)
    return proc.returncode, out.decode(errors='replace')


@pytest.mark.parametrize('storage,sig', [('mcap', signal.SIGINT), ('sqlite3', signal.SIGINT),
                                         ('mcap', signal.SIGTERM)])
def test_clean_stop_keeps_every_message(ros_context, spawn, tmp_path, storage, sig):
    plant = Plant(ros_context)
    bag = tmp_path / 'bag'
    proc = spawn(REC, '--ros-args', '-p', f'output:={bag}', '-p', f'storage:={storage}',
                 '-p', "topics:=['/extra']")
    plant.wait_for(proc, [plant.pose, plant.joint, plant.torque])
    deadline = time.monotonic() + 10     # the extra topic is subscribed once discovered
    while plant.extra.get_subscription_count() == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.3)
    plant.publish(150, extra=True)
    time.sleep(0.5)
    code, out = stop(proc, sig)
    assert code == 0, out
    assert 'closed bag' in out
    assert (bag / 'metadata.yaml').exists()
    exp = read_experiment(bag)          # strict: the bag was closed properly
    assert len(exp.crank) == 150 and len(exp.torque_command) == 150
    assert len(exp.board) >= 145        # best effort on loopback: (almost) all
    np.testing.assert_array_equal(exp.torque_command.value, np.arange(150.0))
    np.testing.assert_allclose(exp.crank.position, np.arange(150) * 0.01)
    assert exp.topic_counts['/extra'] == 150
    raw = read_raw(bag)
    assert raw.qos['/kf_board/board/pose'][0].reliability.name == 'BEST_EFFORT'
    assert np.all(np.diff(exp.torque_command.recv) >= 0)


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_sigkill_loses_at_most_one_flush_period(ros_context, spawn, tmp_path, storage):
    plant = Plant(ros_context)
    bag = tmp_path / 'bag'
    flush = 0.2
    proc = spawn(REC, '--ros-args', '-p', f'output:={bag}', '-p', f'storage:={storage}',
                 '-p', f'flush_period:={flush}')
    plant.wait_for(proc)
    plant.publish(100, period=0.01)          # 1 s at 100 Hz
    time.sleep(flush + 0.5)                  # one flush has certainly happened since
    plant.publish(100, period=0.01)          # 1 s more, then kill at once
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=5)
    assert not (bag / 'metadata.yaml').exists()
    with pytest.raises(BagReadError, match='recover=True'):
        read_experiment(bag)
    exp = read_experiment(bag, recover=True)
    assert exp.recovered
    n = len(exp.torque_command)
    # everything up to one flush period (+ scheduling slack) before the kill is there
    assert n >= 200 - (flush + 0.3) * 100, n
    np.testing.assert_array_equal(exp.torque_command.value, np.arange(n, dtype=float))  # a prefix
    assert len(exp.crank) >= 200 - (flush + 0.3) * 100


def test_refusals_are_immediate_and_clear(spawn, tmp_path):
    (tmp_path / 'exists').mkdir()
    (tmp_path / 'afile').write_text('x')
    cases = [
        (tmp_path / 'exists', [], 'exists already'),
        (tmp_path / 'afile' / 'bag', [], 'not a directory'),
        (tmp_path / 'missing' / 'bag', [], 'does not exist'),
        (tmp_path / 'full', ['-p', 'min_free_bytes:=4000000000000000000'], 'bytes free'),
        (tmp_path / 'bad', ['-p', 'storage:=rosbag1'], 'storage'),
    ]
    procs = [(spawn(REC, '--ros-args', '-p', f'output:={path}', *extra), msg)
             for path, extra, msg in cases]
    for proc, msg in procs:
        out, _ = proc.communicate(timeout=20)
        text = out.decode(errors='replace')
        assert proc.returncode == 1, text
        assert msg in text, text
        assert 'Traceback' not in text, text
    assert not (tmp_path / 'full').exists()


def _limit_file_size(limit):
    def pre():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return pre


def test_disk_full_at_start_is_a_clear_error(spawn, tmp_path):
    """RLIMIT_FSIZE = 0: the very first write (MCAP magic) fails with EFBIG."""
    proc = spawn(REC, '--ros-args', '-p', f'output:={tmp_path / "bag"}',
                 preexec_fn=_limit_file_size(0))
    out, _ = proc.communicate(timeout=20)
    text = out.decode(errors='replace')
    assert proc.returncode == 1, text
    assert 'disk full or file size limit' in text and 'Traceback' not in text, text


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_disk_full_while_recording_stops_cleanly(ros_context, spawn, tmp_path, storage):
    """The file size limit is hit mid-recording: error and exit 1, the flushed part is readable."""
    plant = Plant(ros_context)
    bag = tmp_path / 'bag'
    proc = spawn(REC, '--ros-args', '-p', f'output:={bag}', '-p', f'storage:={storage}',
                 '-p', 'flush_period:=0.1', preexec_fn=_limit_file_size(48 * 1024))
    plant.wait_for(proc)
    for _ in range(60):
        if proc.poll() is not None:
            break
        plant.publish(20, period=0.002)
    out, _ = proc.communicate(timeout=20)
    text = out.decode(errors='replace')
    assert proc.returncode == 1, text
    assert 'disk full or file size limit' in text and 'Traceback' not in text, text
    exp = read_experiment(bag, recover=True)
    n = len(exp.torque_command)
    assert n > 0
    np.testing.assert_array_equal(exp.torque_command.value, np.arange(n, dtype=float))
    # 12.7: a metadata.yaml left behind never claims more messages than the storage holds
    meta_file = bag / 'metadata.yaml'
    if meta_file.exists():
        import yaml
        info = yaml.safe_load(meta_file.read_text())['rosbag2_bagfile_information']
        held = {}
        for message in read_raw(bag, recover=True).messages:
            held[message.topic] = held.get(message.topic, 0) + 1
        claimed = {t['topic_metadata']['name']: t['message_count']
                   for t in info['topics_with_message_count']}
        assert claimed == {t: held.get(t, 0) for t in claimed}, (claimed, held)
        assert info['message_count'] == sum(held.values())


def test_recorded_qos_is_what_the_publishers_offer(ros_context, spawn, tmp_path):
    """rosbag2 keeps each publisher's offered QoS: a reliable pose publisher (sim_node) is
    recorded reliable, a best-effort one (mocap_node) best effort, and a replay of the reliable
    one reaches a reliable subscriber (a best-effort replay would give it nothing)."""
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
    node = rclpy.create_node('qos_plant', context=ros_context)
    board = node.create_publisher(PoseStamped, '/kf_board/board/pose', 10)     # as sim_node
    slider = node.create_publisher(PoseStamped, '/kf_board/slider/pose', qos_profile_sensor_data)
    bag = tmp_path / 'bag'
    proc = spawn(REC, '--ros-args', '-p', f'output:={bag}')
    end = time.monotonic() + 30
    while min(board.get_subscription_count(), slider.get_subscription_count()) == 0:
        assert time.monotonic() < end and proc.poll() is None, 'recorder did not subscribe'
        time.sleep(0.05)
    time.sleep(0.3)
    for i in range(50):
        msg = PoseStamped()
        msg.header.stamp = node.get_clock().now().to_msg()
        msg.pose.position.x = float(i)
        board.publish(msg)
        slider.publish(msg)
        time.sleep(0.005)
    time.sleep(0.5)
    code, out = stop(proc)
    assert code == 0, out
    qos = read_raw(bag).qos
    assert [q.reliability.name for q in qos['/kf_board/board/pose']] == ['RELIABLE']
    assert [q.reliability.name for q in qos['/kf_board/slider/pose']] == ['BEST_EFFORT']
    node.destroy_node()

    listener = rclpy.create_node('reliable_listener', context=ros_context)
    got = []
    listener.create_subscription(
        PoseStamped, '/kf_board/board/pose', lambda m: got.append(m.pose.position.x),
        QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    executor = rclpy.executors.SingleThreadedExecutor(context=ros_context)
    executor.add_node(listener)
    rep = spawn('kf_board_ros.ros.replayer_node', '--ros-args', '-p', f'bag:={bag}',
                '-p', "topics:=['/kf_board/board/pose']", '-p', 'delay:=20.0',
                '-p', 'wait_for_subscribers:=1')
    end = time.monotonic() + 40
    while rep.poll() is None and time.monotonic() < end:
        executor.spin_once(timeout_sec=0.05)
    for _ in range(20):
        executor.spin_once(timeout_sec=0.02)
    text = rep.stdout.read().decode()
    assert rep.returncode == 0, text
    executor.remove_node(listener)
    listener.destroy_node()
    executor.shutdown()
    assert got == [float(i) for i in range(len(got))] and len(got) >= 45, (len(got), text)
