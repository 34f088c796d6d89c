"""Record -> replay -> identify on loopback reproduces the offline identification."""
import json
import time

import numpy as np
import pytest

from kf_board_ros.bag import reader, writer
from kf_board_ros.ident.pipeline import identify
from kf_board_ros.ident.report import report_dict
from kf_board_ros.ident.synthetic import synthesize
from kf_board_ros.model.params import BoardParams


START = BoardParams.paper_experiment()
TRUTH = START.replace(M=0.118, m=0.052, torque=0.195, mu=0.088)


@pytest.mark.ros
def test_replayed_bag_identified_live_matches_offline(ros_context, spawn, tmp_path):
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from std_msgs.msg import String
    from std_srvs.srv import Trigger

    from kf_board_ros.ros.identification_node import IdentificationNode

    total = TRUTH.M + TRUTH.m
    run = synthesize(TRUTH, 5.0, np.random.default_rng(44), t0=1_765_000_000.0)
    bag = writer.write_experiment(tmp_path / 'exp', run.experiment, 'mcap')
    offline = report_dict(identify(reader.read_experiment(bag), START, total_mass=total))

    node = IdentificationNode(context=ros_context, namespace='/kf_board', parameter_overrides=[
        Parameter('total_mass', value=total), Parameter('window', value=60.0)])
    peer = Node('ident_replay_peer', context=ros_context, namespace='/kf_board')
    executor = MultiThreadedExecutor(num_threads=3, context=ros_context)
    executor.add_node(node)
    executor.add_node(peer)
    results = []
    peer.create_subscription(String, 'identification/result',
                             lambda m: results.append(json.loads(m.data)), 10)
    client = peer.create_client(Trigger, 'identification_node/identify')
    try:
        # the replay starts once each of its topics has matched our subscription (at most
        # 30 s: discovery on a loaded host takes longer than a fixed delay of 2 s)
        proc = spawn('kf_board_ros.ros.replayer_node', '--ros-args', '-p', f'bag:={bag}',
                     '-p', 'rate:=2.0', '-p', 'delay:=30.0', '-p', 'wait_for_subscribers:=1')
        deadline = time.monotonic() + 90.0
        while proc.poll() is None:
            executor.spin_once(timeout_sec=0.05)
            assert time.monotonic() < deadline, 'replay did not finish'
        assert proc.returncode == 0, proc.stdout.read().decode(errors='replace')
        # the messages wait in the subscriptions' queues until the executor takes them (one
        # callback per spin_once): drain until every count is complete or stops growing. The
        # CI counted after a fixed 1 s and found 60 % of every topic (the rest still queued)
        sent = {'board/pose': len(run.experiment.board), 'slider/pose': len(run.experiment.slider),
                'joint_states': len(run.experiment.crank),
                'motor/torque_command': len(run.experiment.torque_command)}
        counts, still = node._buffer.counts(), time.monotonic()
        while any(counts[t] < n for t, n in sent.items()) and time.monotonic() < still + 5.0:
            executor.spin_once(timeout_sec=0.05)
            if node._buffer.counts() != counts:
                counts, still = node._buffer.counts(), time.monotonic()
        board = node._buffer._data['board/pose']
        # which end is missing (a late match cuts the start, an early exit the end)
        t_bag = run.experiment.board.stamp
        where = (f'{counts}; board stamps received {board[0][0] - t_bag[0]:.3f}..'
                 f'{board[-1][0] - t_bag[0]:.3f} s of 0..{t_bag[-1] - t_bag[0]:.3f} s'
                 if board else counts)
        assert counts['board/pose'] >= 0.98 * sent['board/pose'], where
        assert counts['slider/pose'] >= 0.98 * sent['slider/pose'], where
        # reliable topics: all of them (nothing may be lost from a queue that overflows)
        assert counts['joint_states'] == sent['joint_states'], where
        assert counts['motor/torque_command'] == sent['motor/torque_command'], where
        assert client.wait_for_service(timeout_sec=10.0)
        fut = client.call_async(Trigger.Request())
        executor.spin_until_future_complete(fut, timeout_sec=120.0)
        assert fut.result() is not None and fut.result().success, fut.result()
        end = time.monotonic() + 5.0
        while not results and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        live = results[-1]
        for name in ('M', 'm', 'u', 'mu'):
            assert live['params'][name] == pytest.approx(offline['params'][name], rel=5e-3), name
            sd = offline['std'][name]
            assert abs(live['params'][name] - offline['params'][name]) < 0.5 * sd + 1e-12, name
    finally:
        executor.shutdown()
        peer.destroy_node()
        node.destroy_node()
