"""Pre-flight checks of a real rig (or anything reached like one): the EV3 brick and Motive.

Each check talks to the hardware with the project's own protocol code (EV3 direct commands,
the NatNet client) and returns a :class:`Check`: what was measured, whether it passes, and
what to do when it does not. Nothing here needs ROS; the clock check of the ROS side is in
:mod:`kf_board_ros.lab.real`.

Checks:
  * brick reachable (a direct command answered, round trip);
  * battery voltage >= a minimum (EV3: 7.2 V nominal for 6 AA cells, the motor weakens below
    about 7 V);
  * the motor on the configured port turns (a short pulse at low power moves the tacho);
  * Motive streaming (frames arrive at a rate) with the named rigid bodies defined;
  * the board tracked (its pose valid in the frames).
"""
from __future__ import annotations

import dataclasses
import struct
import time
from collections.abc import Callable, Sequence

Clock = Callable[[], float]


@dataclasses.dataclass(frozen=True)
class Check:
    """One pre-flight result: ``name``, ``ok``, what was ``measured``, ``advice`` if not ok."""

    name: str
    ok: bool
    measured: str
    advice: str = ''

    def line(self) -> str:
        """One line for the console."""
        mark = 'ok  ' if self.ok else 'FAIL'
        tail = f' -> {self.advice}' if not self.ok and self.advice else ''
        return f'  [{mark}] {self.name}: {self.measured}{tail}'


@dataclasses.dataclass(frozen=True)
class BrickAddress:
    """How the EV3 is reached (the motor_driver_node parameters of the same names)."""

    transport: str = 'tcp'
    host: str = '127.0.0.1'
    port: int = 5555
    serial_device: str = '/dev/rfcomm0'
    serial_number: str = ''
    motor_port: str = 'A'

    def describe(self) -> str:
        """The link in words."""
        if self.transport == 'tcp':
            return f'tcp {self.host}:{self.port}'
        if self.transport == 'serial':
            return f'serial {self.serial_device}'
        return 'usb'


@dataclasses.dataclass(frozen=True)
class MotiveAddress:
    """How Motive is reached (the mocap_node parameters of the same names)."""

    server_address: str = '127.0.0.1'
    local_address: str = '127.0.0.1'
    command_port: int = 1510
    data_port: int = 1511
    multicast: bool = True
    multicast_group: str = '239.255.42.99'
    bodies: tuple[str, ...] = ('board', 'slider')


class _Brick:
    """Direct commands with replies over one transport (the checks' small client)."""

    def __init__(self, address: BrickAddress, clock: Clock, timeout: float) -> None:
        from kf_board_ros.ev3.transport import make_transport
        self.transport = make_transport(address.transport, host=address.host,
                                        port=address.port, serial_device=address.serial_device,
                                        serial_number=address.serial_number,
                                        connect_timeout=timeout, clock=clock)
        self.timeout = timeout
        self.counter = 0x4B00

    def call(self, ops: bytes, global_size: int) -> bytes:
        from kf_board_ros.ev3 import protocol
        self.counter = (self.counter + 1) & 0xFFFF
        self.transport.send(protocol.build_command(self.counter, ops, global_size))
        reply = protocol.parse_reply(self.transport.receive_frame(self.timeout), self.counter,
                                     global_size)
        return reply.data


def check_brick(address: BrickAddress, *, min_battery: float = 7.0, turn_power: int = 25,
                turn_time: float = 0.4, min_turn: float = 10.0, timeout: float = 2.0,
                clock: Clock = time.monotonic,
                sleep: Callable[[float], None] = time.sleep) -> list[Check]:
    """Brick reachable, battery, motor turns. Stops at the first failure (later checks need
    the earlier ones); the motor is stopped on every path."""
    from kf_board_ros.ev3 import protocol
    from kf_board_ros.ev3.errors import Ev3Error
    checks: list[Check] = []
    where = address.describe()
    try:
        brick = _Brick(address, clock, timeout)
        t0 = clock()
        brick.transport.open()
        brick.call(protocol.op_nop(), 0)
        rtt = clock() - t0
    except (Ev3Error, OSError, ValueError) as err:
        return [Check('brick reachable', False, f'{where}: {err}',
                      'is the brick on, the link up (USB cable, Bluetooth pairing, WiFi '
                      'address) and no other program connected?')]
    checks.append(Check('brick reachable', True, f'{where}, connect + first reply '
                                                 f'{rtt * 1e3:.0f} ms'))
    port = address.motor_port
    try:
        (volts,) = struct.unpack('<f', brick.call(protocol.op_ui_read_vbatt(0), 4))
        checks.append(Check('battery', volts >= min_battery, f'{volts:.2f} V (min '
                            f'{min_battery:g} V)', 'charge or replace the batteries'))
        if volts < min_battery:
            return checks
        (before,) = struct.unpack('<i', brick.call(protocol.op_output_get_count(port, 0), 4))
        brick.call(protocol.op_output_power(port, turn_power) + protocol.op_output_start(port),
                   0)
        sleep(turn_time)
        brick.call(protocol.op_output_stop(port, brake=True), 0)
        (after,) = struct.unpack('<i', brick.call(protocol.op_output_get_count(port, 0), 4))
        turned = abs(after - before)
        checks.append(Check(f'motor on port {port} turns', turned >= min_turn,
                            f'{turned} deg in {turn_time:g} s at {turn_power} % power',
                            f'is the crank motor plugged into port {port} and free to turn?'))
    except (Ev3Error, OSError, ValueError, struct.error) as err:
        checks.append(Check('brick answers', False, f'{where}: {err}',
                            'the brick stopped answering: check the link'))
    finally:
        try:
            brick.call(protocol.op_output_stop(port), 0)
        except (Ev3Error, OSError, ValueError):
            pass                       # the link is gone: the brick's watchdog stops it
        brick.transport.close()
    return checks


def check_motive(address: MotiveAddress, *, seconds: float = 1.5, min_rate: float = 30.0,
                 min_tracked: float = 0.9, timeout: float = 5.0,
                 clock: Clock = time.monotonic) -> list[Check]:
    """Motive streaming with the named bodies, the board tracked."""
    from kf_board_ros.mocap.client import NatNetClient, NatNetSession, UdpTransport
    from kf_board_ros.mocap.errors import NatNetError
    where = f'{address.server_address}:{address.command_port}'
    try:
        transport = UdpTransport(server_address=address.server_address,
                                 local_address=address.local_address,
                                 multicast=address.multicast,
                                 multicast_group=address.multicast_group,
                                 command_port=address.command_port,
                                 data_port=address.data_port, clock=clock)
    except NatNetError as err:
        return [Check('Motive streaming', False, str(err),
                      "local_address must be this PC's address on the Motive LAN")]
    session = NatNetSession(multicast=address.multicast)
    client = NatNetClient(session, transport, clock)
    try:
        deadline = clock() + timeout
        while not session.ready and clock() < deadline:
            client.poll(0.05)
        if not session.ready:
            what = 'no server info' if session.server_info is None else 'no model definitions'
            return [Check('Motive streaming', False, f'{where}: {what} within {timeout:g} s',
                          'Motive running with Broadcast Frame Data on, the command port and '
                          'the firewall open?')]
        names = sorted((session.names or {}).values())
        missing = [b for b in address.bodies if b not in names]
        checks = [Check('rigid bodies named', not missing,
                        f'Motive defines {names or "none"}',
                        f'create (or rename) the rigid bodies {missing} in Motive')]
        tracked: dict[str, set[int]] = {b: set() for b in address.bodies}
        first = client.stats.frames
        t0 = clock()
        while clock() - t0 < seconds:
            for sample in client.poll(0.05):
                if sample.name in tracked:
                    tracked[sample.name].add(sample.frame)
        seen = client.stats.frames - first
        rate = seen / seconds
        checks.append(Check('Motive streaming', rate >= min_rate,
                            f'{rate:.0f} frames/s over {seconds:g} s',
                            'frames do not arrive: multicast group / IGMP snooping, '
                            'the data port, or unicast mode'))
        board = address.bodies[0]
        share = len(tracked[board]) / seen if seen else 0.0
        checks.append(Check(f'{board} tracked', share >= min_tracked,
                            f'valid in {share * 100:.0f} % of the frames',
                            f'the {board} markers must be visible to the cameras'))
        return checks
    finally:
        client.close()


def all_ok(checks: Sequence[Check]) -> bool:
    """Whether every check passed."""
    return all(c.ok for c in checks)
