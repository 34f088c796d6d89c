"""mocap_node end to end on loopback: emulator -> node -> topics; parameters and lifecycle."""
import math
import socket
import time

import pytest

from kf_board_ros.mocap.emulator import BodyPose, EmulatorConfig, NatNetEmulator

pytestmark = pytest.mark.ros

S15, C15 = math.sin(math.radians(15)), math.cos(math.radians(15))


def free_udp_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def motive_source(t):
    """Raw Motive (Y-up) poses: board moves along x with t; slider yawed 30 deg about Motive y."""
    return {'board': BodyPose((t, 0.0, 0.0)),
            'slider': BodyPose((0.1, 0.05, -0.02), (0.0, S15, 0.0, C15)),
            'ghost': BodyPose((1.0, 1.0, 1.0), valid=False)}


class Collector:
    """A subscriber node on the plant topics (sensor-data QoS) and /diagnostics."""

    def __init__(self, context, topics):
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseStamped
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import qos_profile_sensor_data
        self.node = rclpy.create_node('mocap_test_collector', context=context)
        self.messages = {t: [] for t in topics}
        self.diagnostics = []
        for topic in topics:
            self.node.create_subscription(
                PoseStamped, topic, lambda m, t=topic: self.messages[t].append(m),
                qos_profile_sensor_data)
        self.node.create_subscription(DiagnosticArray, '/diagnostics',
                                      self.diagnostics.append, 10)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)

    def spin_until(self, predicate, timeout):
        end = time.monotonic() + timeout
        while time.monotonic() < end and not predicate():
            self.executor.spin_once(timeout_sec=0.05)
        return predicate()

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()


def diag_values(collector):
    for array in reversed(collector.diagnostics):
        for status in array.status:
            if 'NatNet' in status.name:
                return {kv.key: kv.value for kv in status.values}
    return {}


def stamp_seconds(msg):
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


@pytest.mark.parametrize('multicast, version', [(True, '4.1'), (False, '3.1')])
def test_emulator_to_node_to_topics(ros_context, spawn, multicast, version):
    data_port = free_udp_port()
    cfg = EmulatorConfig(version=tuple(int(v) for v in version.split('.')) + (0, 0),
                         multicast=multicast, data_port=data_port, rate=120.0, up_axis='z',
                         loss=0.1, seed=7)
    topics = ['/kf_board/board/pose', '/kf_board/slider/pose', '/kf_board/ghost/pose']
    # Motive order differs from the map order: ids 1 = slider, 2 = ghost, 3 = board
    with NatNetEmulator(motive_source, ['slider', 'ghost', 'board'], cfg) as emu:
        spawn('kf_board_ros.ros.mocap_node', '--ros-args', '-r', '__ns:=/kf_board',
              '-p', f'command_port:={emu.command_port}',
              '-p', f'data_port:={data_port if multicast else 0}',
              '-p', f'multicast:={"true" if multicast else "false"}',
              '-p', 'rigid_bodies:=[board=board/pose, "slider:slider/pose", ghost=ghost/pose]')
        collector = Collector(ros_context, topics)
        try:
            assert collector.spin_until(
                lambda: len(collector.messages[topics[0]]) >= 150 and diag_values(collector)
                and int(diag_values(collector).get('frames', 0)) > 150, 30.0), \
                f'received {[len(v) for v in collector.messages.values()]}'
            captures = dict(emu.captures)
            emu_lost = emu.stats.lost
        finally:
            collector.close()
    board = collector.messages[topics[0]]
    slider = collector.messages[topics[1]]
    assert collector.messages[topics[2]] == []          # never tracked -> never published
    # stamps = capture time (matched by the board x, which encodes the capture time)
    by_x = {round(poses['board'].position[0], 4): c for c, poses in captures.values()}
    errors = []
    for msg in board[30:]:  # after the clock offset filter has seen a few frames
        capture = by_x.get(round(msg.pose.position.x, 4))
        if capture is not None:
            errors.append(abs(stamp_seconds(msg) - capture))
    assert len(errors) > 80
    assert max(errors) < 1e-3
    # axis conversion: Motive (0.1, 0.05, -0.02), yaw about +y -> ROS (0.1, 0.02, 0.05), yaw z
    m = slider[-1]
    assert m.header.frame_id == 'world'
    assert (m.pose.position.x, m.pose.position.y, m.pose.position.z) == \
        pytest.approx((0.1, 0.02, 0.05), abs=1e-6)
    assert (m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z,
            m.pose.orientation.w) == pytest.approx((0.0, 0.0, S15, C15), abs=1e-6)
    diag = diag_values(collector)
    assert int(diag['lost']) > 0 and int(diag['lost']) <= emu_lost
    assert diag['bodies_seen'] == 'board,slider'
    assert diag['natnet_version'].startswith(version)
    # emulator: captured 4 ms before the nominal send; a busy machine only sends later
    assert 3.9 < float(diag['latency_ms']) < 4.0 + 200.0
    assert int(diag['last_frame_number']) > 1000


def test_emulator_cli_csv_unicast_to_node(ros_context, spawn, tmp_path):
    from test_mocap_csv import motive_take

    from kf_board_ros.ros.mocap_node import MocapNode
    from rclpy.parameter import Parameter
    take = tmp_path / 'take.csv'
    take.write_text(motive_take())
    port = free_udp_port()
    proc = spawn('kf_board_ros.mocap.emulator_cli', '--source', 'csv', '--csv', take,
                 '--unicast', '--version', '4.0', '--command-port', port, '--rate', '200')
    line = proc.stdout.readline().decode()
    assert f'command port {port}' in line, line
    node = MocapNode(context=ros_context, namespace='kf_board', parameter_overrides=[
        Parameter('command_port', value=port), Parameter('multicast', value=False),
        Parameter('data_port', value=0)])
    collector = Collector(ros_context, ['/kf_board/slider/pose', '/kf_board/board/pose'])
    collector.executor.add_node(node)
    try:
        assert collector.spin_until(
            lambda: min(len(v) for v in collector.messages.values()) >= 20, 20.0)
    finally:
        collector.executor.remove_node(node)
        node.destroy_node()
        collector.close()
    xs = {round(m.pose.position.x, 6) for m in collector.messages['/kf_board/slider/pose']}
    assert xs <= {0.1, 0.11, 0.12} and len(xs) >= 2
    zs = {round(m.pose.position.z, 6) for m in collector.messages['/kf_board/slider/pose']}
    assert zs <= {0.05, 0.06, 0.07}                    # mm, Y-up take -> m, Z-up


def test_parameters_and_lifecycle(ros_context):
    from lifecycle_msgs.msg import State
    from rclpy.lifecycle import TransitionCallbackReturn
    from rclpy.parameter import Parameter

    from kf_board_ros.ros.mocap_node import MocapNode, parse_rigid_bodies
    node = MocapNode(context=ros_context, parameter_overrides=[
        Parameter('autostart', value=False), Parameter('data_port', value=0),
        Parameter('multicast', value=False)])
    try:
        assert node._state_machine.current_state[0] == State.PRIMARY_STATE_UNCONFIGURED
        for name, value in [('up_axis', 'x'), ('server_address', 'motive.local'),
                            ('multicast_group', '10.0.0.1'), ('rigid_bodies', ['board']),
                            ('rigid_bodies', ['a:x/pose', 'a:y/pose']),
                            ('rigid_bodies', ['a:bad topic']), ('frame_id', ' ')]:
            result = node.set_parameters([Parameter(name, value=value)])[0]
            assert not result.successful, (name, value)
        assert not node.set_parameters([Parameter('command_port', value=70000)])[0].successful
        assert node.set_parameters([Parameter('up_axis', value='z')])[0].successful
        assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
        assert node.trigger_activate() == TransitionCallbackReturn.SUCCESS
        assert node.trigger_deactivate() == TransitionCallbackReturn.SUCCESS
        assert node.trigger_cleanup() == TransitionCallbackReturn.SUCCESS
    finally:
        node.destroy_node()
    assert parse_rigid_bodies(['board:board/pose', ' slider : slider/pose ']) == \
        {'board': 'board/pose', 'slider': 'slider/pose'}


@pytest.mark.ros
def test_wrongly_typed_parameter_is_refused_clearly(spawn):
    # a bare y is YAML's bool true: the node says so and exits 1, no traceback
    proc = spawn('kf_board_ros.ros.mocap_node', '--ros-args', '-p', 'up_axis:=y',
                 '-p', 'autostart:=false')
    out, _ = proc.communicate(timeout=60)
    text = out.decode()
    assert proc.returncode == 1, text
    assert 'refusing to start' in text and 'up_axis' in text
    assert 'Traceback' not in text


class Forger:
    """Sends forged NatNet packets from a loopback address of its own (127.0.0.2) or from the
    server's address on another port (127.0.0.1), to the node's multicast data port and its
    command socket."""

    def __init__(self, address, group, data_port, command_address):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((address, 0))
        self.sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(address))
        self.sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
        self.sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        self.targets = [(group, data_port), command_address]

    def send(self, packet):
        for target in self.targets:
            self.sock.sendto(packet, target)

    def close(self):
        self.sock.close()


def forged_packets(emu, rng, foreign):
    """One round of the forgeries of issue 12, built from what the emulator streams now."""
    from kf_board_ros.mocap import natnet
    version = emu.version
    info = emu.server_info
    now = time.time()
    _, real = natnet.unpack_packet(emu.build_frame(now - 0.004, now)[0])
    frame = natnet.unpack_frame(real, version)
    freq = info.clock_frequency
    board = frame.rigid_bodies[0]
    out = [natnet.pack_server_info(info._replace(clock_frequency=2**62)),
           natnet.pack_server_info(info._replace(natnet_version=(3, 0, 0, 0))),
           natnet.pack_frame(frame._replace(frame_number=frame.frame_number + 900), version),
           natnet.pack_frame(frame._replace(
               frame_number=frame.frame_number + 1,
               mid_exposure_ticks=frame.mid_exposure_ticks + 1000 * freq,
               data_received_ticks=frame.data_received_ticks + 1000 * freq,
               transmit_ticks=frame.transmit_ticks + 1000 * freq), version),
           natnet.pack_frame(frame._replace(frame_number=frame.frame_number + 1, rigid_bodies=(
               board._replace(position=(board.position[0] + 5.0,) + board.position[1:]),)
               + frame.rigid_bodies[1:]), version)]
    # byte flips: of the frame being sent (foreign source), or of one already delivered
    # (replayed from the server's address: a flip that keeps it plausible could otherwise
    # stand in for a frame not yet received, see test_mocap_forged.py)
    old = frame if foreign else frame._replace(frame_number=frame.frame_number - 3)
    for _ in range(5):
        raw = bytearray(natnet.pack_frame(old, version))
        for _ in range(rng.randint(1, 3)):
            raw[rng.randrange(4, len(raw))] ^= 1 << rng.randrange(8)
        out.append(bytes(raw))
    return out


def test_forged_packets_change_nothing_published(ros_context, spawn):
    """Issue 12.1: forged packets (another source address, the server's address on another
    port; clock frequency 2^62, NatNet 3.0 announce, frame +900, host ticks +1000 s, board
    x + 5 m, byte flips) change nothing published; real frames keep flowing; WARN diagnostics
    count them."""
    import random
    data_port = free_udp_port()
    cfg = EmulatorConfig(multicast=True, data_port=data_port, rate=120.0, up_axis='z', seed=3)

    def source(t):
        return {'board': BodyPose((0.3 + 0.05 * t, 0.0, 0.0)),
                'slider': BodyPose((0.1, 0.05, -0.02))}

    topic = '/kf_board/board/pose'
    rng = random.Random(12)
    with NatNetEmulator(source, ['board', 'slider'], cfg) as emu:
        spawn('kf_board_ros.ros.mocap_node', '--ros-args', '-r', '__ns:=/kf_board',
              '-p', f'command_port:={emu.command_port}', '-p', f'data_port:={data_port}')
        collector = Collector(ros_context, [topic, '/kf_board/slider/pose'])
        forgers = []
        try:
            assert collector.spin_until(lambda: len(collector.messages[topic]) >= 30
                                        and emu.clients, 30.0)
            command_address = emu.clients[0]
            forgers = [Forger(a, cfg.multicast_group, data_port, command_address)
                       for a in ('127.0.0.2', '127.0.0.1')]
            attack_start = time.time()
            sent = 0
            while time.time() < attack_start + 3.0:
                for forger in forgers:
                    for packet in forged_packets(emu, rng, forger is forgers[0]):
                        forger.send(packet)
                        sent += 1
                collector.spin_until(lambda: False, 0.1)
            attack_end = time.time()
            assert collector.spin_until(
                lambda: int(diag_values(collector).get('rejected_total', 0)) >= sent, 10.0), \
                diag_values(collector)
            warned = [s for a in collector.diagnostics for s in a.status
                      if 'NatNet' in s.name and s.level == s.WARN
                      and any(kv.key == 'rejected_foreign_source' and kv.value != '0'
                              for kv in s.values)]
            collector.spin_until(lambda: len(collector.messages[topic]) > 0
                                 and stamp_seconds(collector.messages[topic][-1])
                                 > attack_end + 1.0, 10.0)
            captures = dict(emu.captures)
        finally:
            for forger in forgers:
                forger.close()
            collector.close()
    assert warned, 'no WARN diagnostics with rejection counters during the attack'
    diag = diag_values(collector)
    assert int(diag['rejected_foreign_source']) >= 1
    assert int(diag['stream_resets']) == 0
    assert diag['natnet_version'] == '4.1.0.0'
    import bisect
    streamed_x = sorted((p['board'].position[0], c) for c, p in captures.values())
    xs = [x for x, _ in streamed_x]
    board = collector.messages[topic]
    stamps = []
    for msg in board[10:]:
        x = msg.pose.position.x
        i = min(range(max(bisect.bisect(xs, x) - 1, 0), min(bisect.bisect(xs, x) + 1, len(xs))),
                key=lambda j: abs(xs[j] - x))
        assert abs(xs[i] - x) < 1e-6, f'published board x {x} never streamed'
        assert abs(stamp_seconds(msg) - streamed_x[i][1]) < 2e-3
        assert (msg.pose.position.y, msg.pose.position.z) == pytest.approx((0.0, 0.0))
        stamps.append(stamp_seconds(msg))
    during = [t for t in stamps if attack_start <= t <= attack_end]
    streamed = [c for c, _ in captures.values() if attack_start <= c <= attack_end]
    assert len(during) >= 0.5 * len(streamed), (len(during), len(streamed))
    # no black-out: between two published poses the node never lost more than 0.5 s of what
    # the emulator streamed (an emulator stalled by a busy machine leaves a gap of its own in
    # its captures: that gap is not the node's)
    captured = sorted(c for c, _ in captures.values())
    lost = []
    for a, b in zip(stamps, stamps[1:]):
        inside = [c for c in captured if a - 2e-3 <= c <= b + 2e-3]
        own = max((d - c for c, d in zip(inside, inside[1:])), default=b - a)
        lost.append((b - a) - own)
    assert max(lost) < 0.5, (max(lost), max(b - a for a, b in zip(stamps, stamps[1:])))
    assert stamps[-1] > attack_end + 1.0                           # and it goes on
