"""natnet_emulator driven by NatNet clients we did not write (PyPI ``natnetsdk``, ``natnet``).

``natnetsdk`` 4.1.1 is OptiTrack's own NatNet SDK Python sample (NatNetClient.py) repackaged:
it sends NAT_REQUEST_MODELDEF and NAT_KEEPALIVE with nDataBytes 0 plus one NUL byte, and a
keep-alive after every packet its command socket receives.  ``natnet`` 0.3.0
(TimSchneider42/python-natnet-client) declares the NUL (nDataBytes 1) and connects with
"Ping".  Both must get server info, model definitions and frames, and stay connected beyond
the emulator's keep-alive timeout.  Skipped with the reason when a package is not installed.
"""
import contextlib
import io
import socket
import struct
import time

import pytest

from kf_board_ros.mocap import natnet
from kf_board_ros.mocap.emulator import BodyPose, EmulatorConfig, NatNetEmulator
from kf_board_ros.mocap.errors import NatNetError

#: keep-alive timeout of the emulator in these tests [s]; the clients must outlive it
KEEPALIVE_TIMEOUT = 1.5
#: how long the clients stream [s] (several keep-alive timeouts)
RUN_TIME = 3.0 * KEEPALIVE_TIMEOUT

SLIDER_REP103 = (0.2, 0.05, -0.03)


def source(t):
    """REP-103 poses: the board moves along x, the slider stands still."""
    return {'board': BodyPose((0.1 * t, 0.0, 0.0)), 'slider': BodyPose(SLIDER_REP103)}


def free_udp_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


# -- the request bytes themselves ------------------------------------------------------------

SDK_MODELDEF = b'\x04\x00\x00\x00\x00'     # natnetsdk: id 4, nDataBytes 0, one NUL
SDK_KEEPALIVE = b'\x0a\x00\x00\x00\x00'    # natnetsdk: id 10, nDataBytes 0, one NUL
PYPI_NATNET_KEEPALIVE = b'\x0a\x00\x01\x00\x00'  # natnet 0.3.0: the NUL declared


def test_unpack_request_tolerates_trailing_nul_only():
    assert natnet.unpack_request(SDK_MODELDEF) == (natnet.MessageId.NAT_REQUEST_MODELDEF, b'')
    assert natnet.unpack_request(SDK_KEEPALIVE) == (natnet.MessageId.NAT_KEEPALIVE, b'')
    assert natnet.unpack_request(PYPI_NATNET_KEEPALIVE) == (natnet.MessageId.NAT_KEEPALIVE,
                                                            b'\0')
    assert natnet.unpack_request(b'\x02\x00\x0a\x00FrameRate\0\0') == (
        natnet.MessageId.NAT_REQUEST, b'FrameRate\0')
    for bad in (b'\x0a\x00', b'\x0a\x00\x00\x00x', b'\x02\x00\x0a\x00FrameRate',
                b'\x02\x00\x05\x00FrameRate\0'):
        with pytest.raises(NatNetError):
            natnet.unpack_request(bad)
    with pytest.raises(NatNetError):  # frames from a server stay exact
        natnet.unpack_packet(SDK_KEEPALIVE)


def test_emulator_answers_sdk_requests_as_motive():
    cfg = EmulatorConfig(multicast=False, keepalive_timeout=KEEPALIVE_TIMEOUT)
    emu = NatNetEmulator(source, ['board', 'slider'], cfg)
    try:
        client = ('127.0.0.1', 40000)
        assert emu.handle_command(natnet.pack_connect(), client)[:2] == b'\x01\x00'
        reply = emu.handle_command(SDK_MODELDEF, client)
        assert reply == emu.modeldef_packet()
        assert emu.handle_command(SDK_KEEPALIVE, client) is None  # Motive does not answer
        assert emu.handle_command(PYPI_NATNET_KEEPALIVE, client) is None
        rate = emu.handle_command(b'\x02\x00\x0a\x00FrameRate\0\0', client)
        assert struct.unpack('<f', rate[4:]) == (cfg.rate,)
        assert emu.stats.bad_requests == 0
        assert emu.stats.keepalives == 2 and emu.stats.modeldefs == 1
        assert emu.clients == [client]
    finally:
        emu.close()


# -- OptiTrack's NatNet SDK Python client ----------------------------------------------------


def _stop_sdk_client(client):
    """natnetsdk's shutdown() closes the sockets under its running threads (its command thread
    then sends a keep-alive on a closed socket) and joins a data thread blocked in recvfrom
    without a timeout: stop the threads, wake the data socket with one datagram, let both
    threads end, then shut down."""
    client.stop_threads = True
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        port = client.data_socket.getsockname()[1]
        s.sendto(natnet.pack_packet(natnet.MessageId.NAT_UNRECOGNIZED_REQUEST), ('127.0.0.1',
                                                                                  port))
    for thread in (client.command_thread, client.data_thread):
        thread.join(timeout=5.0)
    client.shutdown()


@pytest.mark.parametrize('version', [(4, 1, 0, 0), (3, 1, 0, 0)])
def test_natnetsdk_client_gets_models_and_frames_and_stays(version):
    sdk = pytest.importorskip('natnetsdk.NatNetClient',
                              reason='PyPI natnetsdk (OptiTrack NatNet SDK client) not installed')
    cfg = EmulatorConfig(version=version, multicast=False, keepalive_timeout=KEEPALIVE_TIMEOUT)
    with NatNetEmulator(source, ['board', 'slider'], cfg) as emu:
        client = sdk.NatNetClient()
        client.set_use_multicast(False)
        client.set_print_level(0)
        client.command_port = emu.command_port
        arrivals, bodies, descriptions = [], {}, []
        client.new_frame_listener = lambda d: arrivals.append(time.monotonic())
        client.rigid_body_listener = lambda rb_id, pos, rot: bodies.__setitem__(rb_id, pos)
        parse = client._NatNetClient__unpack_data_descriptions  # observe its own parser

        def spy(data, packet_size, major, minor):
            offset, descs = parse(data, packet_size, major, minor)
            descriptions.append((offset, packet_size, descs))
            return offset, descs

        client._NatNetClient__unpack_data_descriptions = spy
        out = io.StringIO()
        with contextlib.redirect_stdout(out):  # the sample prints every frame
            assert client.run()
            try:
                end = time.monotonic() + 5.0
                while not client.connected() and time.monotonic() < end:
                    time.sleep(0.02)
                assert client.connected(), 'no server info'
                start = time.monotonic()
                client.send_request(client.command_socket, client.NAT_REQUEST_MODELDEF, '',
                                    (client.server_ip_address, client.command_port))
                while time.monotonic() < start + RUN_TIME:
                    time.sleep(0.05)
            finally:
                _stop_sdk_client(client)
        assert client.get_nat_net_version_server()[:2] == list(version[:2])
        assert len(descriptions) == 1, out.getvalue()[-2000:]
        offset, size, descs = descriptions[0]
        assert offset == size == len(emu.modeldef_packet()) - 4  # parsed to the last byte
        assert [rb.sz_name for rb in descs.rigid_body_list] == [b'board', b'slider']
        assert [rb.id_num for rb in descs.rigid_body_list] == [1, 2]
        # still streaming after several keep-alive timeouts: the keep-alives were accepted
        assert arrivals and arrivals[-1] > start + RUN_TIME - KEEPALIVE_TIMEOUT, \
            f'cut off after {arrivals[-1] - start if arrivals else 0:.2f} s'
        assert emu.stats.keepalives > 0 and emu.stats.bad_requests == 0
        x, y, z = SLIDER_REP103
        assert bodies[2] == pytest.approx((x, z, -y), abs=1e-6)  # streamed in Motive Y-up


# -- PyPI natnet (python-natnet-client) ------------------------------------------------------


@pytest.mark.parametrize('multicast, version', [(False, (4, 1, 0, 0)), (True, (3, 1, 0, 0))])
def test_natnet_client_gets_models_and_frames_and_stays(multicast, version):
    pypi_natnet = pytest.importorskip(
        'natnet', reason='PyPI natnet (python-natnet-client) not installed')
    data_port = free_udp_port()
    cfg = EmulatorConfig(version=version, multicast=multicast, data_port=data_port,
                         keepalive_timeout=KEEPALIVE_TIMEOUT)
    with NatNetEmulator(source, ['board', 'slider'], cfg) as emu:
        client = pypi_natnet.NatNetClient(command_port=emu.command_port, data_port=data_port,
                                          use_multicast=multicast)
        frames, arrivals, descriptions = [], [], []

        def on_frame(frame):
            frames.append(frame)
            arrivals.append(time.monotonic())

        client.on_data_frame_received_event.handlers.append(on_frame)
        client.on_data_description_received_event.handlers.append(descriptions.append)
        client.connect(timeout=5.0)
        try:
            start = time.monotonic()
            client.request_modeldef()
            client.run_async()
            while time.monotonic() < start + RUN_TIME:
                time.sleep(0.05)
        finally:
            client.shutdown()
        assert [rb.name for rb in descriptions[0].rigid_bodies] == ['board', 'slider']
        assert arrivals and arrivals[-1] > start + RUN_TIME - KEEPALIVE_TIMEOUT
        assert emu.stats.bad_requests == 0
        if not multicast:
            assert emu.stats.keepalives > 0
        last = frames[-1]
        capture, poses = emu.captures[last.prefix.frame_number]
        board = {rb.id_num: rb for rb in last.rigid_bodies}[1]
        x, y, z = poses['board'].position
        assert board.pos == pytest.approx((x, z, -y), abs=1e-6)
