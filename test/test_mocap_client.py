"""Axis conversion, capture-time mapping and the client session (no sockets), and loopback I/O."""
import math
import socket
import time

import numpy as np
import pytest

from kf_board_ros.mocap import natnet
from kf_board_ros.mocap.client import (CaptureClock, NatNetClient, NatNetSession, UdpTransport)
from kf_board_ros.mocap.emulator import BodyPose, EmulatorConfig, NatNetEmulator
from kf_board_ros.mocap.frames import motive_to_rep103, rep103_to_motive

V41 = (4, 1, 0, 0)


def quat_matrix(q):
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


RX90 = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # +90 deg about x


@pytest.mark.parametrize('seed', range(5))
def test_y_up_conversion_is_the_rotation_rx90(seed):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    p = rng.normal(size=3)
    p2, q2 = motive_to_rep103(tuple(p), tuple(q), 'y')
    assert np.allclose(p2, RX90 @ p)
    # world and body axes both re-expressed (a body level in Motive is level in ROS):
    # R_ros = Rx90 R_motive Rx90^T, and a vector rotated in Motive maps to the rotated vector
    assert np.allclose(quat_matrix(q2), RX90 @ quat_matrix(q) @ RX90.T)
    v = rng.normal(size=3)
    assert np.allclose(quat_matrix(q2) @ (RX90 @ v), RX90 @ (quat_matrix(q) @ v))
    assert np.linalg.det(quat_matrix(q2)) == pytest.approx(1.0)
    back = rep103_to_motive(p2, q2, 'y')
    assert np.allclose(back[0], p) and np.allclose(back[1], q)
    assert motive_to_rep103(tuple(p), tuple(q), 'z') == (tuple(p), tuple(q))


def test_known_motive_rotation():
    """Motive up is +y: a yaw of 30 deg about Motive y is a yaw about ROS z; height y -> z."""
    s, c = math.sin(math.radians(15)), math.cos(math.radians(15))
    p, q = motive_to_rep103((0.1, 0.05, -0.02), (0.0, s, 0.0, c), 'y')
    assert p == pytest.approx((0.1, 0.02, 0.05))
    assert q == pytest.approx((0.0, 0.0, s, c))


def test_capture_clock_min_delay():
    clock = CaptureClock(drift_allowance=0.0)
    offset = 1234.5
    delays = [0.004, 0.0003, 0.002, 0.0001, 0.01]
    for k, d in enumerate(delays):
        host_tx = 10.0 + k * 0.01
        clock.observe(host_tx, host_tx + offset + d)
    assert clock.offset == pytest.approx(offset + 0.0001)
    assert clock.to_local(10.0) == pytest.approx(10.0 + offset + 0.0001)
    with pytest.raises(ValueError):
        CaptureClock(drift_allowance=-1.0)


def test_capture_clock_follows_drift():
    clock = CaptureClock(drift_allowance=1e-4)
    for k in range(2000):  # local clock 50 ppm fast
        host = k * 0.01
        clock.observe(host, 100.0 + host * (1 + 50e-6) + 0.0002)
    assert clock.offset == pytest.approx(100.0 + 19.99 * 50e-6 + 0.0002, abs=1e-4)


def make_session_packets(version=V41, multicast=True):
    info = natnet.ServerInfo('Motive', (3, 1, 0, 0), version, 1_000_000, 1511, multicast,
                             '239.255.42.99')
    modeldef = natnet.pack_modeldef([natnet.RigidBodyDescription('board', 3),
                                     natnet.RigidBodyDescription('slider', 9)], version)
    return natnet.pack_server_info(info), modeldef


def frame_packet(number, mid, tx, bodies, version=V41, params=0):
    frame = natnet.FrameOfData(number, tuple(bodies), 0, 0, mid / 1e6, mid, (mid + tx) // 2, tx,
                               0, 0, params)
    return natnet.pack_frame(frame, version)


def body(rb_id, pos=(0.1, 0.2, 0.3), valid=True):
    return natnet.RigidBodyData(rb_id, pos, (0.0, 0.0, 0.0, 1.0), 0.0001, valid)


def test_session_handshake_and_stamps():
    session = NatNetSession(multicast=False, retry_interval=0.5, keepalive_interval=1.0)
    out = session.outgoing(0.0)
    assert [natnet.unpack_packet(p)[0] for p in out] == [natnet.MessageId.NAT_CONNECT]
    assert session.outgoing(0.1) == []                        # retry not due yet
    info, modeldef = make_session_packets()
    frame = frame_packet(10, 4_990_000, 4_994_000, [body(3)])  # arrives 0.5 ms after transmit
    assert session.handle(frame, 99.9945) == []               # before server info: waits
    assert session.stats.waiting_for_server_info == 1
    session.handle(info, 1.0)
    ids = [natnet.unpack_packet(p)[0] for p in session.outgoing(1.0)]
    assert ids == [natnet.MessageId.NAT_REQUEST_MODELDEF, natnet.MessageId.NAT_KEEPALIVE]
    assert session.handle(frame, 99.9945) == []               # names unknown: not published
    assert session.stats.unnamed_bodies == 1
    session.handle(modeldef, 1.0)
    assert session.ready
    # host time 5.000 s captured, 5.004 s transmitted; arrives at local 100.0043 (0.3 ms transit)
    packet = frame_packet(11, 5_000_000, 5_004_000, [body(3), body(9, valid=False)])
    samples = session.handle(packet, 100.0043)
    assert [s.name for s in samples] == ['board']
    assert samples[0].stamp == pytest.approx(100.0003, abs=1e-9)
    assert samples[0].position == pytest.approx((0.1, -0.3, 0.2))  # Y-up -> Z-up
    assert session.stats.invalid_bodies == 1
    # later frame with less transit: the offset tightens; stamps never use arrival
    samples = session.handle(frame_packet(14, 5_030_000, 5_034_000, [body(3)]), 100.0341)
    assert samples[0].stamp == pytest.approx(100.0301, abs=1e-9)
    assert session.stats.lost == 2
    assert session.stats.last_latency == pytest.approx(0.004)
    # duplicates and stale frames are dropped
    assert session.handle(frame_packet(14, 5_030_000, 5_034_000, [body(3)]), 100.04) == []
    assert session.stats.duplicates == 1
    # models changed flag -> modeldef re-requested
    session.handle(frame_packet(15, 5_040_000, 5_044_000, [body(3)], params=0x02), 100.0443)
    assert natnet.MessageId.NAT_REQUEST_MODELDEF in [natnet.unpack_packet(p)[0]
                                                     for p in session.outgoing(100.03)]


@pytest.mark.parametrize('bad', [
    b'', b'\x07', b'\x07\x00\x05\x00abc', b'\x63\x00\x00\x00',       # truncated, wrong size, id 99
    natnet.pack_packet(natnet.MessageId.NAT_CONNECT, b'Ping\0'),   # a client message
    natnet.pack_packet(natnet.MessageId.NAT_FRAMEOFDATA, b'\xff' * 40),
])
def test_session_counts_malformed(bad):
    session = NatNetSession()
    info, modeldef = make_session_packets()
    session.outgoing(0.0)
    session.handle(info, 0.0)
    session.outgoing(0.0)
    session.handle(modeldef, 0.0)
    assert session.handle(bad, 1.0) == []
    assert session.stats.malformed == 1 and session.stats.last_error


def test_session_rejects_impossible_ticks():
    session = NatNetSession()
    info, modeldef = make_session_packets()
    session.outgoing(0.0)
    session.handle(info, 0.0)
    session.outgoing(0.0)
    session.handle(modeldef, 0.0)
    assert session.handle(frame_packet(1, 5_004_000, 5_000_000, [body(3)]), 1.0) == []
    assert session.handle(frame_packet(2, 1_000_000, 5_000_000, [body(3)]), 1.0) == []  # 4 s
    assert session.stats.malformed == 2


def free_udp_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def run_client(emu, multicast, data_port, duration, first_timeout=10.0):
    """Run a client against emu for duration [s] after its first pose (waits first_timeout)."""
    transport = UdpTransport(server_address='127.0.0.1', local_address='127.0.0.1',
                             multicast=multicast, command_port=emu.command_port,
                             data_port=data_port, clock=time.time)
    client = NatNetClient(NatNetSession(multicast=multicast), transport, time.time)
    samples = []
    try:
        end = time.time() + first_timeout
        while time.time() < end and not samples:
            samples += client.poll(0.02)
        end = time.time() + duration
        while time.time() < end:
            samples += client.poll(0.02)
    finally:
        client.close()
    return client, samples


@pytest.mark.parametrize('multicast, target', [(True, 'command'), (False, 'command'),
                                               (False, 'data')])
@pytest.mark.parametrize('version', [(3, 1, 0, 0), (4, 0, 0, 0), V41])
def test_loopback_emulator_to_client(multicast, target, version):
    port = free_udp_port()
    cfg = EmulatorConfig(version=version, multicast=multicast, data_port=port, rate=240.0,
                         unicast_target=target, client_data_port=port, loss=0.05,
                         corruption=0.05, seed=3)

    def source(t):
        return {'board': BodyPose((t, 0.0, 0.0)), 'slider': BodyPose((0.2, 0.0, 0.05))}

    with NatNetEmulator(source, ['board', 'slider'], cfg) as emu:
        client, samples = run_client(emu, multicast, port, 0.6)
    st = client.stats
    assert st.frames > 50
    assert {s.name for s in samples} == {'board', 'slider'}
    errors = []
    first = samples[0].frame
    for s in samples:
        capture, poses = emu.captures[s.frame]
        assert s.position == pytest.approx(poses[s.name].position, abs=1e-6)
        if s.frame > first + 20:  # after the clock offset filter has seen a few frames
            errors.append(abs(s.stamp - capture))
    assert errors and max(errors) < 1e-3
    assert st.malformed >= 1 and st.lost >= st.malformed
    assert st.malformed <= emu.stats.corrupted
    assert st.lost <= emu.stats.lost + emu.stats.corrupted
    if not multicast:
        assert emu.stats.keepalives >= 1
