"""natnet_emulator: command answers, realistic ticks, injected faults, pose sources, CLI."""
import struct
import time

import pytest

from kf_board_ros.mocap import natnet
from kf_board_ros.mocap.client import NatNetSession
from kf_board_ros.mocap.emulator import (CORRUPTION_MODES, BodyPose, EmulatorConfig,
                                         NatNetEmulator, SamplePoseSource, TwinPoseSource)
from kf_board_ros.mocap.emulator_cli import main as emulator_main


def source(t):
    return {'board': BodyPose((t, 0.0, 0.0)), 'slider': BodyPose((0.1, 0.0, 0.05))}


@pytest.fixture
def emulator():
    emu = NatNetEmulator(source, ['board', 'slider'],
                         EmulatorConfig(command_port=0, seed=1, multicast=False))
    yield emu
    emu.close()


def test_commands(emulator):
    client = ('127.0.0.1', 5000)
    reply = emulator.handle_command(natnet.pack_connect(), client)
    info = natnet.unpack_server_info(natnet.unpack_packet(reply)[1])
    assert info.natnet_version == (4, 1, 0, 0) and info.clock_frequency == 10_000_000
    assert emulator.clients == [client]
    reply = emulator.handle_command(natnet.pack_request_modeldef(), client)
    bodies = natnet.unpack_modeldef(natnet.unpack_packet(reply)[1], info.natnet_version)
    assert [(b.name, b.id) for b in bodies] == [('board', 1), ('slider', 2)]
    reply = emulator.handle_command(natnet.pack_request('FrameRate'), client)
    assert natnet.unpack_packet(reply) == (natnet.MessageId.NAT_RESPONSE, struct.pack('<f', 120))
    assert natnet.unpack_packet(emulator.handle_command(natnet.pack_request('Nope'), client))[0] \
        == natnet.MessageId.NAT_UNRECOGNIZED_REQUEST
    assert emulator.handle_command(natnet.pack_keepalive(), client) is None
    assert emulator.stats.keepalives == 1
    assert emulator.handle_command(b'\x00', client) is None and emulator.stats.bad_requests == 1
    emulator.handle_command(natnet.pack_packet(natnet.MessageId.NAT_DISCONNECT), client)
    assert emulator.clients == []


def session_for(emulator):
    session = NatNetSession()
    session.outgoing(0.0)  # server info and model definitions only as answers to requests
    session.handle(natnet.pack_server_info(emulator.server_info), 0.0)
    session.outgoing(0.0)
    session.handle(emulator.modeldef_packet(), 0.0)
    assert session.ready
    return session


@pytest.mark.parametrize('version', [(3, 1, 0, 0), (4, 0, 0, 0), (4, 1, 0, 0)])
def test_built_frames_have_realistic_ticks(version):
    emu = NatNetEmulator(source, ['board', 'slider'],
                         EmulatorConfig(version=version, seed=2, multicast=False))
    try:
        now = time.time()
        packet, _ = emu.build_frame(now - 0.004, now)
        frame = natnet.unpack_frame(natnet.unpack_packet(packet)[1], version)
        assert frame.mid_exposure_ticks < frame.data_received_ticks < frame.transmit_ticks
        system_latency = (frame.transmit_ticks - frame.mid_exposure_ticks) / 1e7
        assert system_latency == pytest.approx(0.004, abs=2e-7)
        assert frame.transmit_ticks > 2**32   # host epoch far back: exercises the u64 path
        assert [rb.id for rb in frame.rigid_bodies] == [1, 2]
        # Y-up on the wire: slider height 0.05 is Motive y
        assert frame.rigid_bodies[1].position == pytest.approx((0.1, 0.05, 0.0))
    finally:
        emu.close()


@pytest.mark.parametrize('mode', CORRUPTION_MODES)
@pytest.mark.parametrize('version', [(3, 1, 0, 0), (4, 1, 0, 0)])
def test_every_corruption_is_detected(mode, version):
    emu = NatNetEmulator(source, ['board', 'slider'],
                         EmulatorConfig(version=version, seed=5, corruption_modes=(mode,),
                                        multicast=False))
    try:
        session = session_for(emu)
        now = time.time()
        for k in range(100):
            emu.frame_number += 1
            packet, _ = emu.build_frame(now + k / 120, now + 0.004 + k / 120)
            assert session.handle(emu.corrupt(packet), 200.0 + k / 120) == []
        assert session.stats.malformed == 100
        assert session.stats.frames == 0
    finally:
        emu.close()


def test_loss_is_counted_as_frame_gaps():
    emu = NatNetEmulator(source, ['board', 'slider'],
                         EmulatorConfig(seed=9, loss=0.3, multicast=False))
    try:
        session = session_for(emu)
        sent = []
        now = time.time()
        for k in range(300):
            emu.frame_number += 1
            packet, _ = emu.build_frame(now + k / 120, now + 0.004 + k / 120)
            if emu._rng.random() >= 0.3:
                sent.append(emu.frame_number)
                session.handle(packet, 200.0 + k / 120)
        assert session.stats.lost == (sent[-1] - sent[0] + 1) - len(sent)
    finally:
        emu.close()


def test_config_validation():
    for bad in [dict(rate=0.0), dict(latency=-1.0), dict(loss=1.5), dict(up_axis='x'),
                dict(version=(2, 0, 0, 0)), dict(corruption_modes=('flip',)),
                dict(multicast=True, data_port=0), dict(unicast_target='both')]:
        with pytest.raises(ValueError):
            EmulatorConfig(**bad).validate()
    with pytest.raises(ValueError):
        NatNetEmulator(source, ['a', 'a'], EmulatorConfig(multicast=False))


def test_sample_source_holds_loops_and_occludes():
    times = [0.0, 0.1, 0.2]
    poses = [BodyPose((0.0, 0, 0)), None, BodyPose((2.0, 0, 0))]
    src = SamplePoseSource({'board': (times, poses)}, loop=True)
    assert src(0.05)['board'].position[0] == 0.0
    assert not src(0.15)['board'].valid
    assert src(0.2 + 0.05)['board'].position[0] == 0.0      # looped over the 0.2 s take
    assert SamplePoseSource({'board': (times, poses)}, loop=False)(5.0)['board'].position[0] == 2.0
    with pytest.raises(ValueError):
        SamplePoseSource({'board': ([], [])})


def test_twin_source():
    simulator = pytest.importorskip('kf_board_ros.model.simulator')
    params = pytest.importorskip('kf_board_ros.model.params')
    p = params.BoardParams.paper_simulation()
    twin = TwinPoseSource(simulator.BoardStepper(p), 0.3)
    reference = simulator.BoardStepper(p)
    poses = twin(0.5)
    while reference.t < 0.5 - 1e-12:
        reference.advance(min(1e-3, 0.5 - reference.t), 0.3)
    assert poses['board'].position == pytest.approx((reference.x1, 0.0, 0.0))
    x2, z2 = reference.slider_position()
    assert poses['slider'].position == pytest.approx((x2, 0.0, z2))


def test_cli_rejects_bad_options(capsys):
    assert emulator_main(['--source', 'csv']) == 2
    assert emulator_main(['--source', 'csv', '--csv', '/nonexistent.csv']) == 2
    assert emulator_main(['--rate', '-5', '--source', 'csv', '--csv', '/nonexistent.csv']) == 2
    assert 'natnet_emulator:' in capsys.readouterr().err


def test_cli_twin_streams_to_a_client(spawn):
    """natnet_emulator with the real board twin, as a separate process, read by the client."""
    pytest.importorskip('kf_board_ros.model.simulator')
    from test_mocap_client import free_udp_port, run_client

    class Remote:
        command_port = free_udp_port()

    proc = spawn('kf_board_ros.mocap.emulator_cli', '--unicast', '--command-port',
                 Remote.command_port, '--params', 'config/paper_simulation.yaml', '--rate', '120')
    assert 'command port' in proc.stdout.readline().decode()
    client, samples = run_client(Remote, False, 0, 1.5, first_timeout=90.0)  # numba JIT
    board = [s for s in samples if s.name == 'board']
    slider = [s for s in samples if s.name == 'slider']
    assert len(board) > 30 and len(slider) > 30
    # REP-103 on the client side: the board stays on the floor (y = z = 0), the slider moves in
    # the x-z plane above it, within the crank reach r + l of the board reference point
    assert all(abs(s.position[1]) < 1e-6 and abs(s.position[2]) < 1e-6 for s in board)
    heights = [s.position[2] for s in slider]
    assert max(heights) - min(heights) > 1e-3
    last_board = {s.frame: s.position[0] for s in board}
    for s in slider:
        if s.frame in last_board:
            assert abs(s.position[0] - last_board[s.frame]) < 0.025 + 0.085 + 1e-6
