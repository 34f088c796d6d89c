"""ev3_emulator driven by the real host library ``ev3_dc`` (PyPI ev3-dc, stock-firmware direct
commands), as a user would drive a WiFi brick: beacon, unlock, introspection, Motor calls.

The only thing changed in ev3_dc is where its beacon listener binds: it binds ('', 3015), all
interfaces, a fixed port that parallel test sessions would fight over; here it binds loopback and
a free port, and the emulator sends its beacon there. Everything else (beacon parsing, the answer
datagram, TCP connect, unlock, framing, reply matching, the Motor logic) is ev3_dc's own code.
"""
import math
import random
import socket
import threading
import time
import types

import pytest

ev3_dc = pytest.importorskip('ev3_dc', reason='ev3-dc (requirements.txt) is not installed')
from ev3_dc import ev3 as ev3_dc_ev3  # noqa: E402

from kf_board_ros.ev3 import protocol as P  # noqa: E402
from kf_board_ros.ev3.emulator import TcpEndpoint, VirtualBrick, board_plant  # noqa: E402
from kf_board_ros.ev3.motor import DcMotorModel  # noqa: E402

SERIAL = '0016533F0C1E'
HOST = ':'.join(SERIAL[i:i + 2] for i in range(0, 12, 2))   # how ev3_dc names the brick


def _free_udp_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(('127.0.0.1', 0))
        return sock.getsockname()[1]


def _loopback_socket_module(beacon_port):
    """ev3_dc's ``socket`` module with its beacon bind ('', 3015) moved to loopback."""
    class LoopbackSocket(socket.socket):
        def bind(self, address):
            if tuple(address) == ('', 3015):
                address = ('127.0.0.1', beacon_port)
            return super().bind(address)

    shim = types.ModuleType('socket')
    shim.__dict__.update(socket.__dict__)
    shim.socket = LoopbackSocket
    return shim


def _endpoint(brick, beacon_port):
    """A TcpEndpoint on a 4-digit port (ev3_dc's beacon regex takes exactly four digits)."""
    rng = random.Random()
    for _ in range(50):
        try:
            return TcpEndpoint(brick, '127.0.0.1', rng.randint(2000, 9999), SERIAL,
                               beacon_target=('127.0.0.1', beacon_port),
                               beacon_period=0.2).start()
        except OSError:
            continue
    pytest.skip('no free 4-digit TCP port on loopback')


@pytest.fixture
def rig(monkeypatch):
    """(brick, endpoint, connected ev3_dc.EV3, log of the brick's refusals); all closed after."""
    motor = DcMotorModel()
    log = []
    brick = VirtualBrick(board_plant(motor), motor, time.monotonic, 'A', log=log.append)
    beacon_port = _free_udp_port()
    monkeypatch.setattr(ev3_dc_ev3, 'socket', _loopback_socket_module(beacon_port))
    endpoint = _endpoint(brick, beacon_port)
    try:
        with ev3_dc.EV3(protocol=ev3_dc.WIFI, host=HOST) as ev3:
            yield brick, endpoint, ev3, log
    finally:
        endpoint.stop()


@pytest.mark.timeout(60)
def test_connect_and_introspection(rig):
    brick, endpoint, ev3, _ = rig
    assert endpoint.unlocks == 1
    deadline = time.monotonic() + 2.0
    while endpoint.beacon_replies < 1 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert endpoint.beacon_replies >= 1                     # ev3_dc's answer datagram arrived
    assert ev3.name == 'EV3'
    battery = ev3.battery
    assert battery.voltage == pytest.approx(7.8, abs=1e-5) and battery.percentage == 80
    assert 0 < battery.current < 1
    system = ev3.system
    assert system.os_version == 'Linux 2.6.33-rc'           # LENGTH 16 with the NUL, as a brick
    assert system.fw_version == 'V1.09H' and system.hw_version == 'V0.60'
    assert ev3.memory.total > ev3.memory.free > 0
    assert ev3.sensors.Port_A == 7 and ev3.sensors.Port_B is None and ev3.sensors.Port_1 is None
    assert 0 <= ev3.volume <= 100 and 0 <= ev3.sleep <= 120
    assert ev3.network.name == ''                           # no WiFi network name to report


@pytest.mark.timeout(60)
def test_set_name_volume_sleep_without_reply_take_effect(rig):
    brick, endpoint, ev3, log = rig
    ev3.name = 'kfboard'            # opCOM_SET SET_BRICKNAME, sent without reply (STD mode)
    ev3.volume = 10
    ev3.sleep = 0
    ev3.send_direct_cmd(P.op_nop(), global_mem=1)           # a reply orders us after them
    assert brick.name == 'kfboard' and brick.volume == 10 and brick.sleep_minutes == 0
    assert endpoint.beacon().name == 'kfboard'
    assert log == [] and brick.errors == 0


@pytest.mark.timeout(60)
def test_unsupported_opcode_answers_direct_reply_error(rig):
    brick, _, ev3, log = rig
    with pytest.raises(ev3_dc.exceptions.DirCmdError):
        ev3.send_direct_cmd(bytes([0xFE]), global_mem=4)    # no such opcode in lms2012
    # the same without reply: the brick stays silent, the emulator says what it refused
    ev3.send_direct_cmd(bytes([0xFE]))
    ev3.send_direct_cmd(P.op_nop(), global_mem=1)
    assert brick.no_reply_errors == 1 and len(log) == 2
    assert 'unsupported opcode 0xFE' in log[1] and 'no reply' in log[1]
    assert ev3.name == 'EV3'                                # the link is still in sync
    # system commands (files) are not emulated: a clear error, not a client waiting forever
    with pytest.raises(ev3_dc.exceptions.SysCmdError):
        ev3.send_system_cmd(bytes([0x99, 0x00]))            # LIST_FILES
    assert 'system command 0x99 refused' in log[-1]


def _wait(predicate, timeout):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


@pytest.mark.timeout(90)
def test_motor_start_move_stop_position_drive_the_board(rig):
    brick, _, ev3, log = rig
    with ev3_dc.Motor(ev3_dc.PORT_A, ev3_obj=ev3) as motor:
        assert motor.position == 0 and motor.motor_type == 7
        theta0 = brick.crank_angle()
        motor.start_move(speed=40)                          # OUTPUT_TIME_SPEED, no reply
        t0, p0 = time.monotonic(), motor.position
        assert _wait(lambda: motor.position > p0 + 90, 10.0)
        time.sleep(0.5)
        t1, p1 = time.monotonic(), motor.position
        time.sleep(0.5)
        t2, p2 = time.monotonic(), motor.position
        out = brick.outputs[0]
        assert out.running and out.busy and motor.busy
        motor.stop()                                        # OUTPUT_STOP, no reply
        assert _wait(lambda: not motor.busy, 2.0)
        assert not out.running
        # the crank turned with the motor (the emulator wraps the board)
        turned = math.degrees(brick.crank_angle() - theta0)
        assert turned == pytest.approx(motor.position, abs=2.0)
        # regulated speed: 40 % of the no-load speed (17.8 rad/s = 1020 deg/s); the board's
        # slider load makes it ripple over a turn, so compare the mean over ~1 s generously
        speed = (p2 - p1) / (t2 - t1)
        assert 0.25 * 1020 < speed < 0.55 * 1020, speed
        assert p1 > p0 and t1 > t0
    assert log == [] and brick.errors == 0


@pytest.mark.timeout(120)
def test_motor_move_to_and_move_by_reach_the_target(rig):
    brick, _, ev3, log = rig
    with ev3_dc.Motor(ev3_dc.PORT_A, ev3_obj=ev3, speed=30) as motor:
        motor.move_to(360).start().join()                   # STEP_SPEED via the VM program
        assert not motor.busy
        assert motor.position == pytest.approx(360, abs=15)
        assert not brick.outputs[0].running                 # it ended by itself (coasting)
        motor.move_by(-180, brake=True).start().join()
        assert motor.position == pytest.approx(180, abs=15)
        assert brick.outputs[0].braked
        done = threading.Event()
        task = motor.move_to(0)
        task.start()
        assert _wait(lambda: motor.position < 170, 10.0)   # moving back
        task.join()
        done.set()
        assert motor.position == pytest.approx(0, abs=15)
    assert log == [] and brick.errors == 0


def _read_until(proc, marker, timeout):
    """Lines of the child's output up to the one containing ``marker`` (None on timeout)."""
    import selectors
    lines = []
    with selectors.DefaultSelector() as sel:
        sel.register(proc.stdout, selectors.EVENT_READ)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if not sel.select(timeout=0.1):
                continue
            line = proc.stdout.readline().decode(errors='replace')
            if not line:
                return None
            lines.append(line)
            if marker in line:
                return lines
    return None


@pytest.mark.timeout(120)
def test_ev3_dc_against_the_emulator_process(spawn, monkeypatch):
    """The CLI as a user starts it, reached over loopback as a brick; its refusals on stderr."""
    beacon_port = _free_udp_port()
    monkeypatch.setattr(ev3_dc_ev3, 'socket', _loopback_socket_module(beacon_port))
    rng = random.Random()
    for _ in range(20):
        proc = spawn('kf_board_ros.ev3.emulator_cli', '--plant', 'bench',
                     '--port', rng.randint(2000, 9999), '--beacon-port', beacon_port,
                     '--name', 'rig7')
        lines = _read_until(proc, 'ready', 60.0)
        if lines is not None:
            break
        proc.kill()
    else:
        pytest.skip('the emulator found no free 4-digit TCP port')
    with ev3_dc.EV3(protocol=ev3_dc.WIFI, host=HOST) as ev3:
        assert ev3.name == 'rig7'
        with ev3_dc.Motor(ev3_dc.PORT_A, ev3_obj=ev3) as motor:
            motor.move_to(90, speed=40).start().join()
            assert motor.position == pytest.approx(90, abs=15)
        ev3.send_direct_cmd(bytes([0xFE]))                  # refused without reply
        ev3.send_direct_cmd(P.op_nop(), global_mem=1)
    lines = _read_until(proc, 'unsupported opcode 0xFE', 10.0)
    assert lines is not None and 'no reply requested' in lines[-1], lines
