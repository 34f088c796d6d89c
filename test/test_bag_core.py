"""Bag core: round trips, rclpy-serialized bags, bad bags, checker, bounded loss of BagSink."""
import errno
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from kf_board_ros.bag.check import check_bag, check_experiment, read_checked
from kf_board_ros.bag.errors import BagCheckError, BagReadError, BagWriteError
from kf_board_ros.bag.experiment import (
    CALIBRATION_TOPICS, Experiment, JointSeries, PoseSeries, ScalarSeries)
from kf_board_ros.bag.reader import decode, read_experiment, read_raw
from kf_board_ros.bag.writer import (
    BagSink, jazzy_typestore, make_qos, sensor_data_qos, write_calibration_take, write_experiment)

T0 = 1_765_000_000.0
STORAGES = ['mcap', 'sqlite3']


def synthetic(duration=2.0, seed=0, with_applied=False):
    """A plausible experiment: mocap 120 Hz with 0.2 mm noise, encoder/command 100 Hz."""
    rng = np.random.default_rng(seed)
    tp = T0 + np.arange(0.0, duration, 1 / 120) + rng.normal(0, 1e-4, int(np.ceil(duration * 120)))
    tp.sort()
    x1 = 0.01 * (tp - T0) + 0.002 * np.sin(2 * np.pi * 3 * (tp - T0))
    board = PoseSeries.from_arrays(
        tp, np.c_[x1, np.zeros_like(x1), np.zeros_like(x1)] + rng.normal(0, 2e-4, (tp.size, 3)),
        recv=tp + 0.003)
    slider = PoseSeries.from_arrays(
        tp, np.c_[x1 + 0.03 * np.cos(tp), np.zeros_like(x1), 0.02 * np.sin(tp)],
        orientation=np.tile([0.0, 0.0, np.sin(0.2), np.cos(0.2)], (tp.size, 1)), recv=tp + 0.003)
    tj = T0 + np.arange(0.0, duration, 0.01)
    theta = np.round((12.0 * (tj - T0)) / np.deg2rad(1)) * np.deg2rad(1)
    crank = JointSeries.from_arrays(tj, theta, np.full_like(tj, 12.0), np.full_like(tj, 0.18),
                                    recv=tj + 0.001)
    torque = ScalarSeries.from_arrays(tj + 0.0005, np.full_like(tj, 0.18))
    applied = ScalarSeries.from_arrays(tj + 0.0007, np.full_like(tj, 0.17)) if with_applied \
        else ScalarSeries.empty()
    return Experiment(board=board, slider=slider, crank=crank, torque_command=torque,
                      applied_torque=applied)


def assert_same(a: Experiment, b: Experiment, tol=5e-7):
    for name in ('board', 'slider', 'crank', 'torque_command', 'applied_torque'):
        sa, sb = getattr(a, name), getattr(b, name)
        assert len(sa) == len(sb), name
        for field in sa.__dataclass_fields__:
            va, vb = getattr(sa, field), getattr(sb, field)
            if isinstance(va, np.ndarray):
                np.testing.assert_allclose(va, vb, rtol=0, atol=tol, equal_nan=True,
                                           err_msg=f'{name}.{field}')


@pytest.mark.parametrize('storage', STORAGES)
def test_round_trip(tmp_path, storage):
    exp = synthetic(with_applied=True)
    write_experiment(tmp_path / 'bag', exp, storage)
    back = read_experiment(tmp_path / 'bag')
    assert_same(exp, back)
    assert back.board.frame_id == 'world'
    assert not back.recovered and not back.dropped
    assert check_experiment(back).ok
    meta = (tmp_path / 'bag' / 'metadata.yaml').read_text()
    assert 'version: 9' in meta and f'storage_identifier: {storage}' in meta
    raw = read_raw(tmp_path / 'bag')
    assert raw.qos['/kf_board/board/pose'][0] == sensor_data_qos()
    assert raw.qos['/kf_board/joint_states'][0].reliability.name == 'RELIABLE'


@pytest.mark.parametrize('storage', STORAGES)
def test_absent_fields_and_namespace(tmp_path, storage):
    t = T0 + np.arange(50) * 0.01
    exp = Experiment(crank=JointSeries.from_arrays(t, np.arange(50.0)), namespace='/other')
    write_experiment(tmp_path / 'b', exp, storage)
    back = read_experiment(tmp_path / 'b', namespace='/other')
    assert np.isnan(back.crank.velocity).all() and np.isnan(back.crank.effort).all()
    np.testing.assert_array_equal(back.crank.position, np.arange(50.0))
    assert len(read_experiment(tmp_path / 'b').crank) == 0  # default namespace: nothing there
    report = check_experiment(back, required=('joint_states',))
    assert report.ok, report.summary()  # all-NaN fields are absent fields, not NaN values


def test_calibration_take(tmp_path):
    board = synthetic().board
    write_calibration_take(tmp_path / 'cal', board)
    back = read_experiment(tmp_path / 'cal')
    assert set(back.topic_counts) == {'/kf_board/board/pose'}
    assert check_experiment(back, CALIBRATION_TOPICS).ok
    report = check_experiment(back)
    assert {(i.topic, i.kind) for i in report.errors} == {
        ('/kf_board/slider/pose', 'missing'), ('/kf_board/joint_states', 'missing'),
        ('/kf_board/motor/torque_command', 'missing')}
    with pytest.raises(ValueError, match='empty'):
        write_calibration_take(tmp_path / 'cal2', PoseSeries.empty())


@pytest.mark.parametrize('storage', STORAGES)
def test_extra_topics_are_tolerated_and_counted(tmp_path, storage):
    ts = jazzy_typestore()
    exp = synthetic(0.5)
    path = tmp_path / 'b'
    from kf_board_ros.bag.writer import experiment_messages
    with BagSink(path, storage, min_free_bytes=0) as sink:
        sink.add_topic('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray', [make_qos()])
        sink.add_topic('/kf_board/sim/contact', 'geometry_msgs/msg/WrenchStamped', [make_qos()])
        diag = ts.types['diagnostic_msgs/msg/DiagnosticArray'](
            header=ts.types['std_msgs/msg/Header'](
                stamp=ts.types['builtin_interfaces/msg/Time'](sec=1, nanosec=0), frame_id=''),
            status=[])
        for i in range(7):
            sink.write('/diagnostics', int(T0 * 1e9) + i,
                       bytes(ts.serialize_cdr(diag, 'diagnostic_msgs/msg/DiagnosticArray')))
        for t_ns, topic, msgtype, raw in experiment_messages(exp, ts):
            sink.add_topic(topic, msgtype, [make_qos()])
            sink.write(topic, t_ns, raw)
    back = read_experiment(path)
    assert back.topic_counts['/diagnostics'] == 7
    assert back.topic_counts['/kf_board/sim/contact'] == 0
    assert_same(exp, back)


def test_rclpy_serialized_bag_reads_the_same(tmp_path):
    """Bytes as rclpy makes them (what `ros2 bag record` stores) decode like rosbags' own."""
    serialization = pytest.importorskip('rclpy.serialization')
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64
    exp = synthetic(0.5)
    path = tmp_path / 'rclpy_bag'
    lens = set()
    with BagSink(path, 'mcap', min_free_bytes=0) as sink:
        for rel, topic, msgtype in [
                ('board', '/kf_board/board/pose', 'geometry_msgs/msg/PoseStamped'),
                ('crank', '/kf_board/joint_states', 'sensor_msgs/msg/JointState'),
                ('torque_command', '/kf_board/motor/torque_command', 'std_msgs/msg/Float64')]:
            sink.add_topic(topic, msgtype, [make_qos()])
            s = getattr(exp, rel)
            for i in range(len(s)):
                stamp = divmod(int(round(s.stamp[i] * 1e9)), 10**9)
                if rel == 'board':
                    m = PoseStamped()
                    m.header.stamp.sec, m.header.stamp.nanosec = stamp
                    m.header.frame_id = 'world'
                    pos = m.pose.position
                    pos.x, pos.y, pos.z = map(float, s.position[i])
                elif rel == 'crank':
                    m = JointState()
                    m.header.stamp.sec, m.header.stamp.nanosec = stamp
                    m.name = ['crank']
                    m.position, m.velocity = [float(s.position[i])], [float(s.velocity[i])]
                    m.effort = []  # empty last array: rclpy adds 4 bytes rosbags rejects
                else:
                    m = Float64(data=float(s.value[i]))
                raw = serialization.serialize_message(m)
                lens.add((rel, len(raw)))
                sink.write(topic, int(round(s.recv[i] * 1e9)), raw)
    ts = jazzy_typestore()
    crank_raw = serialization.serialize_message(
        JointState(name=['crank'], position=[1.0], velocity=[2.0]))
    with pytest.raises(Exception, match='size mismatch'):   # the gotcha this reader handles
        ts.deserialize_cdr(crank_raw, 'sensor_msgs/msg/JointState')
    back = read_experiment(path)
    assert not back.dropped, back.notes
    np.testing.assert_allclose(back.board.position, exp.board.position, atol=1e-15)
    np.testing.assert_allclose(back.board.stamp, exp.board.stamp, atol=5e-7)
    np.testing.assert_allclose(back.crank.position, exp.crank.position, atol=1e-15)
    assert np.isnan(back.crank.effort).all()
    np.testing.assert_allclose(back.torque_command.value, exp.torque_command.value)


def test_decode_tolerates_rclpy_padding_but_rejects_garbage():
    serialization = pytest.importorskip('rclpy.serialization')
    from sensor_msgs.msg import JointState
    ts = jazzy_typestore()
    m = JointState(name=['a', 'b', 'crank'], position=[1.0, 2.0, 3.0], velocity=[4.0, 5.0, 6.0])
    raw = serialization.serialize_message(m)
    back = decode(ts, raw, 'sensor_msgs/msg/JointState')
    assert list(back.position) == [1.0, 2.0, 3.0] and len(back.effort) == 0
    with pytest.raises(ValueError):
        decode(ts, b'\x00\x01\x00\x00' + b'\xff' * 40, 'sensor_msgs/msg/JointState')
    with pytest.raises(ValueError):
        decode(ts, raw + b'\x00' * 16, 'sensor_msgs/msg/JointState')


# ------------------------------------------------------------------------------------ bad bags

def test_missing_and_empty_topics_are_named(tmp_path):
    exp = synthetic(0.5)
    exp = Experiment(board=exp.board, crank=exp.crank)
    path = tmp_path / 'b'
    with BagSink(path, 'mcap', min_free_bytes=0) as sink:
        sink.add_topic('/kf_board/slider/pose', 'geometry_msgs/msg/PoseStamped',
                       [sensor_data_qos()])
        from kf_board_ros.bag.writer import experiment_messages
        for t_ns, topic, msgtype, raw in experiment_messages(exp):
            sink.add_topic(topic, msgtype)
            sink.write(topic, t_ns, raw)
    _, report = check_bag(path)
    kinds = {(i.topic, i.kind) for i in report.errors}
    assert kinds == {('/kf_board/slider/pose', 'empty'),
                     ('/kf_board/motor/torque_command', 'missing')}
    with pytest.raises(BagCheckError, match='torque_command missing') as info:
        read_checked(path)
    assert info.value.report is not None


@pytest.mark.parametrize('storage', STORAGES)
def test_nan_unsorted_duplicates_gaps_outliers(tmp_path, storage):
    exp = synthetic(2.0)
    b = exp.board
    stamp, pos = b.stamp.copy(), b.position.copy()
    stamp[10] = 0.0                                # unset header stamp
    stamp[[40, 41]] = stamp[[41, 40]]              # unsorted pair
    stamp[60] = stamp[59]                          # duplicate
    keep = np.ones(stamp.size, bool)
    keep[100:110] = False                          # a gap of 11 frames
    pos[150, 0] += 0.05                            # a 5 cm mocap glitch
    pos[170, 2] = np.inf
    board = PoseSeries.from_arrays(stamp[keep], pos[keep], recv=b.recv[keep])
    bad = Experiment(board=board, slider=exp.slider, crank=exp.crank,
                     torque_command=exp.torque_command)
    write_experiment(tmp_path / 'b', bad, storage)
    _, report = check_bag(tmp_path / 'b')
    t = '/kf_board/board/pose'
    assert report.count(t, 'nan_stamp') == 1
    assert report.count(t, 'non_monotonic') == 1
    assert report.count(t, 'duplicate') == 1
    assert report.count(t, 'gap') == 1
    assert report.count(t, 'outlier') >= 1
    assert report.count(t, 'nan_value') == 1
    assert not report.ok
    others = [i for i in report.issues if i.topic != t]
    assert others == [], report.summary()   # clean topics stay clean (no false alarms)
    with pytest.raises(BagCheckError, match='non_monotonic'):
        report.raise_for_errors()


def test_checker_has_no_false_alarms_on_noise_free_stick_slip():
    t = T0 + np.arange(0, 3, 1 / 120)
    phase = (t - T0) % 0.5                     # stick 0.3 s, slip: +-3 m/s^2 for 0.1 s each
    v = np.where(phase < 0.3, 0.0, np.where(phase < 0.4, 3.0 * (phase - 0.3), 3.0 * (0.5 - phase)))
    x = np.cumsum(v) / 120
    board = PoseSeries.from_arrays(t, np.c_[x, 0 * x, 0 * x])
    report = check_experiment(Experiment(board=board), required=CALIBRATION_TOPICS)
    assert report.ok and not report.issues, report.summary()
    with pytest.raises(ValueError, match='finite'):
        write_experiment('/nonexistent/never', Experiment(board=PoseSeries.from_arrays(
            [np.nan], [[0.0, 0.0, 0.0]], recv=[1.0])))


def test_undecodable_messages_are_counted(tmp_path):
    path = tmp_path / 'b'
    ts = jazzy_typestore()
    good = ts.types['std_msgs/msg/Float64'](data=0.5)
    with BagSink(path, 'mcap', min_free_bytes=0) as sink:
        sink.add_topic('/kf_board/motor/torque_command', 'std_msgs/msg/Float64')
        sink.add_topic('/kf_board/board/pose', 'std_msgs/msg/Float64')   # wrong type
        for i in range(5):
            sink.write('/kf_board/motor/torque_command', i,
                       bytes(ts.serialize_cdr(good, 'std_msgs/msg/Float64')))
        sink.write('/kf_board/motor/torque_command', 9, b'\x00\x01\x00\x00\x01')
        sink.write('/kf_board/board/pose', 10,
                   bytes(ts.serialize_cdr(good, 'std_msgs/msg/Float64')))
    exp, report = check_bag(path)
    assert len(exp.torque_command) == 5
    assert report.count('motor/torque_command', 'undecodable') == 1
    assert report.count('board/pose', 'undecodable') == 1
    assert 'expected geometry_msgs/msg/PoseStamped' in report.summary()


@pytest.mark.parametrize('storage', STORAGES)
def test_truncated_file_is_a_clear_error_and_recoverable(tmp_path, storage):
    exp = synthetic(3.0)
    write_experiment(tmp_path / 'b', exp, storage)
    (f,) = [p for p in (tmp_path / 'b').iterdir() if p.suffix in ('.mcap', '.db3')]
    data = f.read_bytes()
    f.write_bytes(data[:len(data) * 2 // 3])
    with pytest.raises(BagReadError, match=str(f.name)):
        read_experiment(tmp_path / 'b')
    if storage == 'mcap':
        # rosbags writes one >1 MiB chunk at most: a 3 s bag is one chunk, cut -> nothing usable
        back = read_experiment(tmp_path / 'b', recover=True)
        assert back.recovered and 'no MCAP footer' in ' '.join(back.notes)
        _, report = check_bag(tmp_path / 'b', recover=True)
        assert report.count('', 'truncated') == 1


def test_not_a_bag_garbage_empty_missing(tmp_path):
    with pytest.raises(BagReadError, match='does not exist'):
        read_experiment(tmp_path / 'nope')
    (tmp_path / 'notabag').mkdir()
    (tmp_path / 'notabag' / 'readme.txt').write_text('hello')
    with pytest.raises(BagReadError, match='not a rosbag2 bag'):
        read_experiment(tmp_path / 'notabag')
    g = tmp_path / 'garbage.mcap'
    g.write_bytes(np.random.default_rng(1).bytes(5000))
    with pytest.raises(BagReadError, match='garbage.mcap'):
        read_experiment(g)
    e = tmp_path / 'empty.db3'
    e.write_bytes(b'')
    with pytest.raises(BagReadError, match='empty'):
        read_experiment(e)
    d = tmp_path / 'badmeta'
    d.mkdir()
    (d / 'metadata.yaml').write_text(': : [ not yaml')
    with pytest.raises(BagReadError, match='metadata'):
        read_experiment(d)
    write_experiment(tmp_path / 'ok', synthetic(0.3))
    (tmp_path / 'ok' / 'ok.mcap').unlink()
    with pytest.raises(BagReadError, match='missing'):
        read_experiment(tmp_path / 'ok')


def test_sqlite_garbage_inside(tmp_path):
    write_experiment(tmp_path / 'b', synthetic(1.0), 'sqlite3')
    f = tmp_path / 'b' / 'b.db3'
    data = bytearray(f.read_bytes())
    data[100:4096] = b'\xab' * (4096 - 100)   # trash the schema page
    f.write_bytes(bytes(data))
    with pytest.raises(BagReadError, match='b.db3'):
        read_experiment(tmp_path / 'b')


@pytest.fixture(scope='module')
def small_mcap(tmp_path_factory):
    path = tmp_path_factory.mktemp('m') / 'b'
    exp = synthetic(0.4)
    with BagSink(path, 'mcap', min_free_bytes=0) as sink:
        from kf_board_ros.bag.writer import experiment_messages
        for n, (t_ns, topic, msgtype, raw) in enumerate(experiment_messages(exp)):
            sink.add_topic(topic, msgtype)
            sink.write(topic, t_ns, raw)
            if n % 20 == 19:
                sink.flush()   # many small chunks
    return path, (path / 'b.mcap').read_bytes()


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cut=st.floats(0.0, 1.0),
       flips=st.lists(st.tuples(st.floats(0, 1), st.integers(0, 255)), max_size=4))
def test_fuzzed_mcap_never_crashes(tmp_path, small_mcap, cut, flips):
    src, data = small_mcap
    data = bytearray(data[:int(len(data) * cut)])
    for where, value in flips:
        if data:
            data[int(where * (len(data) - 1))] = value
    target = tmp_path / f'f{abs(hash((cut, tuple(flips))))}'
    shutil.copytree(src, target)
    (target / 'b.mcap').write_bytes(bytes(data))
    for recover in (False, True):
        try:
            exp = read_experiment(target, recover=recover)
        except BagReadError as err:
            assert 'b.mcap' in str(err) or str(target) in str(err)
            continue
        check_experiment(exp)     # whatever came out can be checked without crashing
        assert len(exp.board) <= 49


# ----------------------------------------------------------------------- BagSink: target, flush

def test_sink_refuses_bad_targets(tmp_path):
    write_experiment(tmp_path / 'exists', synthetic(0.1))
    with pytest.raises(BagWriteError, match='exists') as info:
        BagSink(tmp_path / 'exists')
    assert info.value.errno == errno.EEXIST
    (tmp_path / 'file').write_text('x')
    with pytest.raises(BagWriteError, match='not a directory'):
        BagSink(tmp_path / 'file' / 'bag')
    with pytest.raises(BagWriteError, match='does not exist'):
        BagSink(tmp_path / 'no' / 'such' / 'bag')
    with pytest.raises(BagWriteError, match='bytes free') as info:
        BagSink(tmp_path / 'big', min_free_bytes=10**18)
    assert info.value.errno == errno.ENOSPC and not (tmp_path / 'big').exists()
    with pytest.raises(BagWriteError, match='storage'):
        BagSink(tmp_path / 'x', storage='rosbag1')
    with pytest.raises(BagWriteError,
                       match='not writable|Read-only|Permission|not a directory|bag'):
        BagSink(Path('/proc/kf_board_bag_test'))


@pytest.mark.parametrize('storage', STORAGES)
def test_flush_bounds_the_loss_of_a_hard_kill(tmp_path, storage):
    """Copy the bag while the sink is still open (what a SIGKILL leaves): all flushed messages
    are readable with recover=True, and nothing written after the last flush for MCAP."""
    ts = jazzy_typestore()
    path = tmp_path / 'live'
    sink = BagSink(path, storage, min_free_bytes=0)
    sink.add_topic('/kf_board/motor/torque_command', 'std_msgs/msg/Float64')
    float64 = ts.types['std_msgs/msg/Float64']
    raw = [bytes(ts.serialize_cdr(float64(data=float(i)), 'std_msgs/msg/Float64'))
           for i in range(300)]
    for i in range(200):
        sink.write('/kf_board/motor/torque_command', 10**9 + i * 10**7, raw[i])
    sink.flush()
    for i in range(200, 300):
        sink.write('/kf_board/motor/torque_command', 10**9 + i * 10**7, raw[i])
    shutil.copytree(path, tmp_path / 'killed')
    sink.close()
    before = sorted(p.name for p in (tmp_path / 'killed').iterdir())
    with pytest.raises(BagReadError, match='recover=True'):
        read_experiment(tmp_path / 'killed')
    back = read_experiment(tmp_path / 'killed', recover=True)
    assert back.recovered
    n = len(back.torque_command)
    assert n == 200       # exactly what was flushed (sqlite3: the journal is rolled back)
    np.testing.assert_array_equal(back.torque_command.value, np.arange(n, dtype=float))
    assert not list((tmp_path / 'killed').glob('*.tmp')), 'recovery must not write into the bag'
    assert sorted(p.name for p in (tmp_path / 'killed').iterdir()) == before
    assert len(read_experiment(path).torque_command) == 300


@pytest.mark.parametrize('storage', STORAGES)
def test_killed_between_flushes_is_still_recovered(tmp_path, storage):
    """A kill right after a flush leaves intact storage files (sqlite3: committed, no hot
    journal; MCAP: here closed with its footer) but no metadata.yaml: the bag is unfinished all
    the same, so recover=True marks it recovered, with the reason in the notes (the CI once
    read such a sqlite3 bag as recovered=False, depending on the instant of the kill)."""
    ts = jazzy_typestore()
    path = tmp_path / 'live'
    sink = BagSink(path, storage, min_free_bytes=0)
    sink.add_topic('/kf_board/motor/torque_command', 'std_msgs/msg/Float64')
    float64 = ts.types['std_msgs/msg/Float64']
    for i in range(50):
        sink.write('/kf_board/motor/torque_command', 10**9 + i * 10**7,
                   bytes(ts.serialize_cdr(float64(data=float(i)), 'std_msgs/msg/Float64')))
    sink.flush()
    shutil.copytree(path, tmp_path / 'killed')        # sqlite3: committed, nothing open
    sink.close()
    closed = tmp_path / 'closed'                      # MCAP: complete file, footer and all
    shutil.copytree(path, closed)
    (closed / 'metadata.yaml').unlink()
    for bag in ([tmp_path / 'killed'] if storage == 'sqlite3' else []) + [closed]:
        assert not (bag / 'metadata.yaml').exists()
        if storage == 'sqlite3':
            assert not list(bag.glob('*-journal')) and not list(bag.glob('*-wal'))
        with pytest.raises(BagReadError, match='recover=True'):
            read_experiment(bag)
        back = read_experiment(bag, recover=True)
        assert back.recovered and 'no metadata.yaml' in ' '.join(back.notes), back.notes
        np.testing.assert_array_equal(back.torque_command.value, np.arange(50.0))
        _, report = check_bag(bag, recover=True)
        assert report.count('', 'truncated') == 1
    # a storage file given by its own path is not a bag directory: read as it is, not recovered
    (single,) = [p for p in closed.iterdir() if p.suffix in ('.mcap', '.db3')]
    back = read_experiment(single)
    assert not back.recovered and len(back.torque_command) == 50
    assert not read_experiment(path, recover=True).recovered   # closed with metadata: intact


def _digest(folder):
    import hashlib
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


@pytest.mark.parametrize('storage', STORAGES)
def test_reading_never_modifies_the_bag(tmp_path, storage):
    write_experiment(tmp_path / 'b', synthetic(0.5), storage)
    before = _digest(tmp_path / 'b')
    read_experiment(tmp_path / 'b')
    check_bag(tmp_path / 'b')
    read_experiment(tmp_path / 'b', recover=True)
    assert _digest(tmp_path / 'b') == before


def test_scanner_agrees_with_rosbags_on_a_closed_file(small_mcap):
    from kf_board_ros.bag.mcap_scan import scan_mcap
    path, _ = small_mcap
    scan = scan_mcap(path / 'b.mcap')
    assert scan.complete and not scan.problem
    raw = read_raw(path)
    assert len(scan.messages) == len(raw.messages)
    assert sorted((t, d) for t, _, d in scan.messages) == \
        sorted((m.timestamp, m.data) for m in raw.messages)
    assert {c[0] for c in scan.channels.values()} == set(raw.topics)


@pytest.mark.parametrize('fraction', [0.0, 0.1, 0.3, 0.5, 0.77, 0.95, 0.999])
def test_truncated_sqlite_never_crashes(tmp_path, fraction):
    write_experiment(tmp_path / 'b', synthetic(1.0), 'sqlite3')
    f = tmp_path / 'b' / 'b.db3'
    data = f.read_bytes()
    f.write_bytes(data[:int(len(data) * fraction)])
    for recover in (False, True):
        try:
            exp = read_experiment(tmp_path / 'b', recover=recover)
        except BagReadError as err:
            assert 'b.db3' in str(err) or 'truncated' in str(err)
            continue
        assert recover, 'a truncated sqlite bag was read as complete'
        check_experiment(exp)
