"""Replay: the pure scheduler, restamping, and record -> replay -> record on loopback."""
import os
import re
import signal
import time

import numpy as np
import pytest

from kf_board_ros.bag.experiment import Experiment, JointSeries, PoseSeries, ScalarSeries
from kf_board_ros.bag.reader import RawMessage, decode, read_experiment, read_raw
from kf_board_ros.bag.replay import Player, ReplayPlan, restamp
from kf_board_ros.bag.writer import jazzy_typestore, write_experiment

REC = 'kf_board_ros.ros.recorder_node'
REP = 'kf_board_ros.ros.replayer_node'
T0 = 1_765_000_000.0


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def now(self):
        return self.t

    def wait(self, dt):
        assert dt > 0
        self.t += dt
        return False


def msgs(times_s, topic='/a'):
    return [RawMessage(topic, 'std_msgs/msg/Float64', int(round(t * 1e9)), b'') for t in times_s]


def test_player_timing_rate_offset_loop_and_clock():
    times = [10.0, 10.1, 10.25, 10.5, 11.0]
    plan = ReplayPlan.build(msgs(times), start_offset=0.2)
    assert [m.timestamp for m in plan.messages] == [int(t * 1e9) for t in times[2:]]
    clock = FakeClock()
    seen, ticks = [], []
    player = Player(plan, rate=2.0, loop=False, clock_hz=10.0, now=clock.now, wait=clock.wait)
    stopped = player.run(lambda m, p: seen.append((clock.t - 100.0, m.timestamp, p)),
                         lambda ns: ticks.append(ns))
    assert not stopped
    np.testing.assert_allclose([s[0] for s in seen], [0.025, 0.15, 0.4], atol=1e-9)
    assert ticks[0] == int(10.2e9) and all(np.diff(ticks) > 0)
    np.testing.assert_allclose(np.diff(ticks), 0.1 * 2.0 * 1e9, rtol=1e-6)   # 10 Hz wall, 2x bag
    # loop: passes back to back, one median interval apart
    clock = FakeClock()
    out = []

    def publish(m, p):
        out.append((clock.t - 100.0, p))
    calls = {'n': 0}

    def wait(dt):
        calls['n'] += 1
        clock.t += dt
        return len(out) >= 7
    Player(plan, rate=1.0, loop=True, now=clock.now, wait=wait).run(publish)
    assert [p for _, p in out] == [0, 0, 0, 1, 1, 1, 2]
    span = plan.span_ns * 1e-9
    np.testing.assert_allclose(out[3][0] - out[0][0], span, atol=1e-9)
    assert span == pytest.approx(0.8 + 0.375, abs=1e-9)   # 10.2 .. 11.0 + median step (0.25, 0.5)
    with pytest.raises(ValueError, match='past the end'):
        ReplayPlan.build(msgs(times), start_offset=5.0)
    with pytest.raises(ValueError, match='rate'):
        Player(plan, rate=0.0, now=clock.now, wait=clock.wait)
    with pytest.raises(ValueError, match='nothing to replay'):
        ReplayPlan.build(msgs(times), topics=['/b'])


def test_restamp_shifts_headers_only():
    ts = jazzy_typestore()
    types = ts.types
    pose = types['geometry_msgs/msg/PoseStamped'](
        header=types['std_msgs/msg/Header'](
            stamp=types['builtin_interfaces/msg/Time'](sec=5, nanosec=900_000_000),
            frame_id='world'),
        pose=types['geometry_msgs/msg/Pose'](
            position=types['geometry_msgs/msg/Point'](x=1.0, y=2.0, z=3.0),
            orientation=types['geometry_msgs/msg/Quaternion'](x=0.0, y=0.0, z=0.0, w=1.0)))
    raw = bytes(ts.serialize_cdr(pose, 'geometry_msgs/msg/PoseStamped'))
    pose = 'geometry_msgs/msg/PoseStamped'
    out = decode(ts, restamp(ts, raw, pose, 200_000_000), pose)
    assert (out.header.stamp.sec, out.header.stamp.nanosec) == (6, 100_000_000)
    assert out.pose.position.z == 3.0 and out.header.frame_id == 'world'
    f = bytes(ts.serialize_cdr(types['std_msgs/msg/Float64'](data=2.0), 'std_msgs/msg/Float64'))
    assert restamp(ts, f, 'std_msgs/msg/Float64', 10**9) == f
    with pytest.raises(ValueError):
        restamp(ts, b'\x00\x01\x00\x00\x01', 'geometry_msgs/msg/PoseStamped', 1)


def source_experiment(duration=1.5):
    rng = np.random.default_rng(3)
    tp = T0 + np.arange(0, duration, 1 / 120)
    tj = T0 + np.arange(0, duration, 1 / 100)
    board = PoseSeries.from_arrays(tp, np.c_[0.01 * (tp - T0), rng.normal(0, 1e-4, tp.size),
                                             0 * tp],
                                   recv=tp + 0.004)
    crank = JointSeries.from_arrays(tj, 10 * (tj - T0), np.full(tj.size, 10.0), recv=tj + 0.001)
    torque = ScalarSeries.from_arrays(tj + 0.002, 0.1 + 0.01 * np.arange(tj.size))
    return Experiment(board=board, crank=crank, torque_command=torque)


def replay_lateness(text):
    """The replayer's own measure of how late it published at worst [s] (its last line)."""
    found = re.search(r'max lateness ([0-9.]+) ms', text)
    assert found, f'the replayer did not report its lateness:\n{text}'
    return float(found.group(1)) * 1e-3


def _spin_until(executor, proc, timeout):
    end = time.monotonic() + timeout
    while proc.poll() is None and time.monotonic() < end:
        executor.spin_once(timeout_sec=0.02)
    assert proc.poll() is not None, 'child did not finish in time'


@pytest.mark.ros
@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_record_replay_record_reproduces_messages_and_timing(ros_context, spawn, tmp_path,
                                                             storage):
    import rclpy
    src = source_experiment()
    write_experiment(tmp_path / 'src', src, storage)
    watcher = rclpy.create_node('watcher', context=ros_context)
    rec = spawn(REC, '--ros-args', '-p', f'output:={tmp_path / "again"}',
                '-p', f'storage:={storage}')
    end = time.monotonic() + 20
    while watcher.count_subscribers('/kf_board/joint_states') == 0 and time.monotonic() < end:
        time.sleep(0.05)
    rep = spawn(REP, '--ros-args', '-p', f'bag:={tmp_path / "src"}', '-p', 'delay:=20.0',
                '-p', 'wait_for_subscribers:=1')
    out, _ = rep.communicate(timeout=30)
    assert rep.returncode == 0, out.decode()
    time.sleep(0.5)
    os.killpg(rec.pid, signal.SIGINT)
    rec_out, _ = rec.communicate(timeout=15)
    assert rec.returncode == 0, rec_out.decode()
    again = read_experiment(tmp_path / 'again')
    # the same messages: reliable topics exactly, best effort (almost) all; stamps kept
    np.testing.assert_array_equal(again.torque_command.value, src.torque_command.value)
    np.testing.assert_allclose(again.crank.stamp, src.crank.stamp, atol=5e-7)
    np.testing.assert_allclose(again.crank.position, src.crank.position)
    assert len(again.board) >= 0.97 * len(src.board)
    idx = np.searchsorted(src.board.stamp, again.board.stamp - 1e-6)
    np.testing.assert_allclose(again.board.position, src.board.position[idx])
    # timing: the receive times reproduce the recorded ones up to a constant offset, within
    # what the machine allowed: the replayer reports how late it published at worst (a busy
    # machine delays it by tens or hundreds of ms); delivery adds a few ms. The offset is the
    # median one, not the first message's: the replayer starts once its writers have matched
    # the recorder's readers, and a reader that has not yet matched the writer back gets the
    # first reliable samples only by repair, all at once tens of ms later (seen in CI: the
    # first three crank messages 28, 18, 8 ms late, the rest on time). A replay that ignored
    # the timing or the rate would be off by up to the bag's length (1.5 s).
    late = replay_lateness(out.decode())
    for a, b in [(again.crank.recv, src.crank.recv),
                 (again.torque_command.recv, src.torque_command.recv)]:
        err = (a - b) - np.median(a - b)
        assert np.median(np.abs(err)) < 0.010 + late, (np.median(np.abs(err)), late)
        assert np.percentile(np.abs(err), 95) < 0.050 + late, (
            np.flatnonzero(np.abs(err) > 0.05 + late), late, out.decode())
        # the rate: the offset at the end is the offset at the start (a replay at another
        # rate drifts by (rate - 1) x the bag's length between the first and last quarter)
        quarter = len(err) // 4
        drift = np.median(err[-quarter:]) - np.median(err[:quarter])
        assert abs(drift) < 0.02 + 2 * late, (drift, late)
    raw = read_raw(tmp_path / 'again')
    assert raw.qos['/kf_board/board/pose'][0].reliability.name == 'BEST_EFFORT'


@pytest.mark.ros
def test_replayer_rate_offset_clock_restamp_loop(ros_context, spawn, tmp_path):
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from rclpy.qos import qos_profile_sensor_data
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import Float64
    src = source_experiment(1.0)
    write_experiment(tmp_path / 'src', src)
    node = rclpy.create_node('listener', context=ros_context)
    got = {'torque': [], 'clock': [], 'pose': []}
    node.create_subscription(Float64, '/kf_board/motor/torque_command',
                             lambda m: got['torque'].append((time.monotonic(), m.data)), 100)
    from sensor_msgs.msg import JointState
    node.create_subscription(JointState, '/kf_board/joint_states', lambda m: None, 100)
    node.create_subscription(Clock, '/clock', lambda m: got['clock'].append(
        m.clock.sec + m.clock.nanosec * 1e-9), 100)
    node.create_subscription(PoseStamped, '/kf_board/board/pose', lambda m: got['pose'].append(
        m.header.stamp.sec + m.header.stamp.nanosec * 1e-9), qos_profile_sensor_data)
    executor = rclpy.executors.SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    rep = spawn(REP, '--ros-args', '-p', f'bag:={tmp_path / "src"}', '-p', 'rate:=2.0',
                '-p', 'start_offset:=0.5', '-p', 'clock:=50.0', '-p', 'restamp:=true',
                '-p', 'delay:=20.0',
                '-p', 'wait_for_subscribers:=1')
    _spin_until(executor, rep, 30)
    for _ in range(20):
        executor.spin_once(timeout_sec=0.02)
    rep_text = rep.stdout.read().decode()
    assert rep.returncode == 0, rep_text
    late = replay_lateness(rep_text)
    expected = src.torque_command.value[src.torque_command.recv >= src.board.recv[0] + 0.5 - 1e-9]
    # torque messages are the part after the offset (the offset counts from the first message)
    first_bag = min(src.board.recv[0], src.crank.recv[0], src.torque_command.recv[0])
    expected = src.torque_command.value[src.torque_command.recv >= first_bag + 0.5 - 1e-9]
    np.testing.assert_array_equal([v for _, v in got['torque']], expected)
    wall = got['torque'][-1][0] - got['torque'][0][0]
    after = src.torque_command.recv[src.torque_command.recv >= first_bag + 0.5 - 1e-9]
    bag_span = src.torque_command.recv[-1] - after[0]
    # at rate 2 the half-second bag takes half as long, within the replayer's own measured
    # lateness (a busy machine) and this listener's delay (same order)
    assert wall == pytest.approx(bag_span / 2.0, abs=0.1 + 2 * late), late
    assert len(got['clock']) >= 5
    assert all(first_bag + 0.49 <= c <= first_bag + 1.05 for c in got['clock']), \
        np.array(got['clock']) - first_bag
    assert got['pose'] and abs(got['pose'][0] - time.time()) < 30   # restamped to now, not 2025
    # loop: a short bag played repeatedly until SIGINT
    got['torque'].clear()
    rep = spawn(REP, '--ros-args', '-p', f'bag:={tmp_path / "src"}', '-p', 'loop:=true',
                '-p', 'rate:=4.0', '-p', 'delay:=20.0', '-p', 'wait_for_subscribers:=1')
    end = time.monotonic() + 30.0
    while time.monotonic() < end and len(got['torque']) <= 2 * len(src.torque_command):
        executor.spin_once(timeout_sec=0.02)
    os.killpg(rep.pid, signal.SIGINT)
    rep.communicate(timeout=15)
    assert len(got['torque']) > 2 * len(src.torque_command)
    node.destroy_node()


def test_replayer_bad_bag_is_a_clear_error(spawn, tmp_path):
    (tmp_path / 'junk.mcap').write_bytes(b'not an mcap at all' * 10)
    for args in (['-p', f'bag:={tmp_path / "junk.mcap"}'], ['-p', f'bag:={tmp_path / "none"}'],
                 []):
        proc = spawn(REP, '--ros-args', *args)
        out, _ = proc.communicate(timeout=20)
        text = out.decode(errors='replace')
        assert proc.returncode == 1, text
        assert '[replayer]: refusing to start' in text and 'Traceback' not in text, text
