"""Our MCAP bags read by the MCAP project's own Python reader (PyPI ``mcap``), not by rosbags.

rosbag2's MCAP storage plugin (what ``ros2 bag info/play`` use) expects: profile ``ros2``,
schemas of encoding ``ros2msg`` named ``pkg/msg/Type``, channels with message encoding ``cdr``
and the publishers' QoS in the channel metadata (``offered_qos_profiles``), a summary whose
statistics agree with the messages and with metadata.yaml, log times in nanoseconds. Each
message decodes with rclpy's own deserializer to what we wrote.
"""
import numpy as np
import pytest
import yaml

from kf_board_ros.bag.experiment import Experiment, JointSeries, PoseSeries, ScalarSeries
from kf_board_ros.bag.writer import write_experiment

mcap_reader = pytest.importorskip('mcap.reader', reason='the mcap package is not installed')

T0 = 1_700_000_000.0


def _experiment():
    tp = T0 + np.arange(0.0, 1.0, 1 / 120)
    x1 = 0.01 * (tp - T0)
    board = PoseSeries.from_arrays(tp, np.c_[x1, 0 * x1, 0 * x1], recv=tp + 0.002)
    slider = PoseSeries.from_arrays(tp, np.c_[x1 + 0.03, 0 * x1, 0.01 + 0 * x1],
                                    recv=tp + 0.002)
    tj = T0 + np.arange(0.0, 1.0, 0.01)
    crank = JointSeries.from_arrays(tj, 18.0 * (tj - T0), np.full(tj.size, 18.0),
                                    np.full(tj.size, 0.18), recv=tj + 0.001)
    torque = ScalarSeries.from_arrays(tj, np.full(tj.size, 0.182))
    return Experiment(board=board, slider=slider, crank=crank, torque_command=torque)


def test_our_mcap_bag_reads_with_the_mcap_reader_as_rosbag2_expects(tmp_path):
    exp = _experiment()
    bag = write_experiment(tmp_path / 'bag', exp, 'mcap')
    files = sorted(bag.glob('*.mcap'))
    assert len(files) == 1
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    with open(files[0], 'rb') as f:
        reader = mcap_reader.make_reader(f)
        header = reader.get_header()
        summary = reader.get_summary()
        assert header.profile == 'ros2'
        channels = summary.channels
        schemas = summary.schemas
        by_topic = {c.topic: c for c in channels.values()}
        expected = {'/kf_board/board/pose': 'geometry_msgs/msg/PoseStamped',
                    '/kf_board/slider/pose': 'geometry_msgs/msg/PoseStamped',
                    '/kf_board/joint_states': 'sensor_msgs/msg/JointState',
                    '/kf_board/motor/torque_command': 'std_msgs/msg/Float64'}
        for topic, msgtype in expected.items():
            channel = by_topic[topic]
            assert channel.message_encoding == 'cdr'
            schema = schemas[channel.schema_id]
            assert schema.name == msgtype and schema.encoding == 'ros2msg' and schema.data
            qos = yaml.safe_load(channel.metadata['offered_qos_profiles'])
            assert isinstance(qos, list) and qos and 'reliability' in qos[0]
        counts = {}
        decoded = {}
        last = -1
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            assert message.log_time >= last
            last = message.log_time
            decoded.setdefault(channel.topic, []).append((schema.name, message))
    stats = summary.statistics
    assert stats.message_count == sum(counts.values())
    assert {by_topic[t].id: n for t, n in counts.items()} == dict(stats.channel_message_counts)
    meta_counts = {t['topic_metadata']['name']: t['message_count']
                   for t in meta['topics_with_message_count']}
    assert {t: meta_counts[t] for t in counts} == counts
    assert meta['message_count'] == sum(counts.values())
    assert counts['/kf_board/board/pose'] == len(exp.board.stamp)
    assert counts['/kf_board/joint_states'] == len(exp.crank.stamp)
    # log time = receive time [ns]; the payload decodes with rclpy's deserializer
    from rclpy.serialization import deserialize_message
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import JointState
    name, first = decoded['/kf_board/board/pose'][0]
    pose = deserialize_message(first.data, PoseStamped)
    assert first.log_time == pytest.approx(exp.board.recv[0] * 1e9, abs=1e3)
    assert pose.header.stamp.sec + pose.header.stamp.nanosec * 1e-9 == pytest.approx(
        exp.board.stamp[0], abs=1e-6)
    assert pose.pose.position.x == pytest.approx(exp.board.position[0, 0])
    _, joint = decoded['/kf_board/joint_states'][10]
    js = deserialize_message(joint.data, JointState)
    assert list(js.name) == ['crank'] and js.position[0] == pytest.approx(exp.crank.position[10])
    assert js.velocity[0] == pytest.approx(18.0) and js.effort[0] == pytest.approx(0.18)
