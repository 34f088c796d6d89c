"""A virtual EV3 brick for hardware-free runs and tests.

:class:`VirtualBrick` executes direct commands (decoded by :mod:`protocol`) against a motor model
(:class:`DcMotorModel`) driving the crank of a plant, by default the twin's ``BoardStepper``.
:class:`TcpEndpoint` serves it like a WiFi brick (UDP beacon, ``GET /target`` unlock, TCP stream),
:class:`PtyEndpoint` like a Bluetooth serial port (a pseudo-terminal). :class:`Faults` injects
latency, dropped replies, garbage, wrong counters and error replies. Time comes from an injected
clock; the plant is advanced lazily up to the clock's time whenever a command arrives.
"""
from __future__ import annotations

import math
import os
import random
import select
import socket
import struct
import threading
import time
import tty
from dataclasses import dataclass
from typing import Callable, Protocol

from kf_board_ros.ev3 import protocol
from kf_board_ros.ev3.errors import ProtocolError
from kf_board_ros.ev3.motor import DcMotorModel
from kf_board_ros.ev3.transport import UNLOCK_ACCEPT, Beacon

Clock = Callable[[], float]


class Plant(Protocol):
    """What the emulator needs from the physics: crank angle/rate and a constant-torque step."""

    theta: float   # crank angle [rad]
    omega: float   # crank rate [rad/s]

    def advance(self, dt: float, torque: float) -> None:
        """Integrate ``dt`` [s] at constant crank ``torque`` [N m]."""


class BenchCrank:
    """The motor on the bench: crank inertia ``inertia`` [kg m^2] with viscous ``damping`` [N m s].

    Exact solution for constant torque over each step. For a run without the board.
    """

    def __init__(self, inertia: float = 2.0e-5, damping: float = 0.01) -> None:
        if not inertia > 0 or not damping > 0:
            raise ValueError(f'inertia and damping must be > 0, got {inertia}, {damping}')
        self.inertia = inertia
        self.damping = damping
        self.t = 0.0
        self.theta = 0.0
        self.omega = 0.0

    def advance(self, dt: float, torque: float) -> None:
        rate = self.damping / self.inertia
        final = torque / self.damping
        decay = math.exp(-rate * dt)
        self.theta += final * dt + (self.omega - final) * (1.0 - decay) / rate
        self.omega = final + (self.omega - final) * decay
        self.t += dt


def bench_plant(motor: DcMotorModel, inertia: float = 2.0e-5, damping: float = 0.01) -> BenchCrank:
    """A bench crank whose damping includes the motor's back-EMF damping (see VirtualBrick)."""
    return BenchCrank(inertia, damping + motor.crank_damping())


def board_plant(motor: DcMotorModel, params_file: str | None = None) -> Plant:
    """The twin's BoardStepper (model core) whose torque-speed slope is the motor's back-EMF.

    The board parameters come from ``params_file`` (a ROS parameters YAML) or the paper's
    Sec. 3.2 experiment; their ``motor_torque_speed`` is replaced by the motor's, so the same
    physics also drives the twin (sim_node) when it is given the same slope.
    Raises ImportError when the model core is not installed.
    """
    from kf_board_ros.model.params import BoardParams, load_params
    from kf_board_ros.model.simulator import BoardStepper
    params = load_params(params_file) if params_file else BoardParams.paper_experiment()
    params = params.replace(motor_torque_speed=motor.crank_damping(), torque_gain=1.0)
    BoardStepper(params).advance(1e-4, 0.0)     # compile (numba) now, not inside the first reply
    return BoardStepper(params)


@dataclass
class Faults:
    """Injected misbehaviour: reply ``latency`` + uniform ``jitter`` [s] and per-reply probabilities."""

    latency: float = 0.0
    jitter: float = 0.0
    drop: float = 0.0           # no reply at all
    garbage: float = 0.0        # random bytes instead of the reply
    wrong_counter: float = 0.0  # reply with a counter off by one
    error_status: float = 0.0   # DIRECT_REPLY_ERROR instead of the result
    seed: int | None = None

    def __post_init__(self) -> None:
        for name in ('drop', 'garbage', 'wrong_counter', 'error_status'):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f'fault probability {name} must be in [0, 1], got {value}')
        if self.latency < 0 or self.jitter < 0:
            raise ValueError('latency and jitter must be >= 0 s')
        self.rng = random.Random(self.seed)

    def delay(self) -> float:
        """Seconds to wait before answering."""
        return self.latency + (self.rng.uniform(0.0, self.jitter) if self.jitter else 0.0)

    def mangle(self, reply: bytes) -> bytes | None:
        """The reply as sent on the wire (None = dropped)."""
        draw = self.rng.random
        if self.drop and draw() < self.drop:
            return None
        if self.garbage and draw() < self.garbage:
            return bytes(self.rng.getrandbits(8) for _ in range(self.rng.randint(1, 12)))
        if self.wrong_counter and draw() < self.wrong_counter:
            counter = (struct.unpack_from('<H', reply, 2)[0] + 1) & 0xFFFF
            return reply[:2] + struct.pack('<H', counter) + reply[4:]
        if self.error_status and draw() < self.error_status:
            return reply[:4] + bytes([protocol.DIRECT_REPLY_ERROR]) + reply[5:]
        return reply


class _Output:
    """State of one output port."""

    def __init__(self) -> None:
        self.power = 0          # last opOUTPUT_POWER [%]
        self.running = False    # between START and STOP
        self.polarity = 1
        self.count_offset = 0.0   # motor angle [deg] at the last CLR_COUNT
        self.reset_offset = 0.0   # motor angle [deg] at the last RESET


class VirtualBrick:
    """Direct-command interpreter + motor + plant. Thread safe (one lock).

    Args:
        plant: crank physics driven by the motor on ``motor_port``.
        motor: motor model (its gear_ratio maps motor to crank).
        clock: time source [s].
        motor_port: 'A'..'D'; the other outputs have no motor attached.

    The motor's torque-speed curve T = T_drive - b w (b = motor.crank_damping()) is linear in the
    crank speed, so the back-EMF part b is integrated exactly as extra viscous crank damping that
    the plant must already contain (``bench_plant`` / ``board_plant`` add it). While the output is
    stopped (coasting, open circuit) the emulator cancels that damping with an explicit +b w.
        substep: plant integration step [s].
        battery_voltage: reported by GET_VBATT [V].
        uptime: how long the brick has been on [s] at construction: TIMER_READ_US counts
            microseconds since its boot, on its own clock (wraps at 2**32 us, 71.6 min).
    """

    def __init__(self, plant: Plant, motor: DcMotorModel, clock: Clock, motor_port: str = 'A',
                 substep: float = 1e-3,
                 battery_voltage: float = 7.8, uptime: float = 37.0) -> None:
        if motor_port not in protocol.PORT_INDEX:
            raise ValueError(f'motor port must be A..D, got {motor_port!r}')
        self.plant = plant
        self.motor = motor
        self.clock = clock
        self.motor_port = motor_port
        self.substep = substep
        self.battery_voltage = battery_voltage
        self.outputs = [_Output() for _ in range(4)]
        self.lock = threading.RLock()
        self.time = clock()
        self.boot_time = self.time - uptime
        self.commands = 0
        self.errors = 0
        self.applied_torque = 0.0
        self.plant_error: str | None = None   # set when the physics failed; the crank then freezes

    # physics -----------------------------------------------------------------------------------
    def _drive_power(self) -> float:
        out = self.outputs[protocol.PORT_INDEX[self.motor_port]]
        return float(out.power * out.polarity) if out.running else 0.0

    def _plant_torque(self) -> tuple[float, float]:
        """(torque handed to the plant, torque the motor really applies) [N m] for the next substep."""
        out = self.outputs[protocol.PORT_INDEX[self.motor_port]]
        cancel = self.motor.crank_damping() * self.plant.omega
        if not out.running:
            return cancel, 0.0                  # coasting: open circuit, no back-EMF torque
        drive = self.motor.crank_torque(self._drive_power(), 0.0)
        return drive, drive - cancel

    def advance_to(self, now: float) -> None:
        """Integrate the plant from the last time up to ``now`` [s]."""
        with self.lock:
            remaining = now - self.time
            if remaining > 60.0:                 # clock jump: do not freeze integrating an hour
                remaining = 60.0
            while remaining > 1e-12 and self.plant_error is None:
                dt = min(self.substep, remaining)
                torque, self.applied_torque = self._plant_torque()
                try:
                    self.plant.advance(dt, torque)
                except (ValueError, RuntimeError) as err:   # the model core's SimulationError
                    self.plant_error = f'plant stopped at t = {self.time:.3f} s: {err}'
                remaining -= dt
            self.time = max(self.time, now)

    def motor_angle_deg(self) -> float:
        """Motor shaft angle [deg] from the crank angle."""
        return math.degrees(self.plant.theta / self.motor.gear_ratio)

    def crank_angle(self) -> float:
        """Current crank angle [rad] (advanced to the clock)."""
        with self.lock:
            self.advance_to(self.clock())
            return float(self.plant.theta)

    # commands ----------------------------------------------------------------------------------
    def handle_frame(self, frame: bytes) -> bytes | None:
        """Execute one command frame; return the reply frame (None if no reply is due)."""
        try:
            command = protocol.parse_command(frame)
        except ProtocolError:
            self.errors += 1
            return None                          # not framed like a direct command: ignore
        with self.lock:
            self.advance_to(self.clock())
            self.commands += 1
            memory = bytearray(command.global_size)
            local = bytearray(command.local_size)
            ok = True
            try:
                for instruction in protocol.decode_ops(command.ops):
                    self._execute(instruction, memory, local)
            except ProtocolError:
                self.errors += 1
                ok = False
        if not command.reply:
            return None
        return protocol.build_reply(command.counter, bytes(memory), ok)

    def _outputs_of(self, layer: int, nos: int) -> list[_Output]:
        if layer != 0:
            raise ProtocolError(f'layer {layer}: no daisy-chained brick')
        if not 0 <= nos <= 0x0F:
            raise ProtocolError(f'output bit field 0x{nos:X} out of range')
        return [out for i, out in enumerate(self.outputs) if nos & (1 << i)]

    def _output_index(self, layer: int, no: int) -> int:
        if layer != 0 or not 0 <= no <= 3:
            raise ProtocolError(f'output layer {layer} index {no} out of range')
        return no

    def _store(self, kind: str, var: protocol.Param, value: float | int, memory: bytearray,
               local: bytearray) -> None:
        fmt = {'out8': '<b', 'out32': '<i', 'outf': '<f'}[kind]
        target = memory if var.kind == 'global' else local
        assert isinstance(var.value, int)
        size = struct.calcsize(fmt)
        if var.value + size > len(target):
            raise ProtocolError(f'{var.kind} address {var.value} + {size} beyond {len(target)} bytes')
        if fmt == '<b':
            value = max(-128, min(127, int(value)))
        elif fmt == '<i':
            value = max(-2**31, min(2**31 - 1, int(value)))
        struct.pack_into(fmt, target, var.value, value)

    def _count(self, index: int) -> float:
        if index != protocol.PORT_INDEX[self.motor_port]:
            return 0.0
        return self.motor_angle_deg()

    def _execute(self, ins: protocol.Instruction, memory: bytearray, local: bytearray) -> None:
        values = [p.value for p in ins.inputs]
        if any(not isinstance(v, int) for v in values):
            raise ProtocolError(f'{ins.name}: string argument not supported')
        op = ins.opcode
        if op == protocol.opNOP:
            return
        if op == protocol.opMOVE32_32:
            self._store('out32', ins.outputs[0][1], int(values[0]), memory, local)
        elif op in (protocol.opOUTPUT_POWER, protocol.opOUTPUT_SPEED):
            if not -100 <= values[2] <= 100:
                raise ProtocolError(f'{ins.name}: {values[2]} outside -100..100')
            for out in self._outputs_of(values[0], values[1]):
                out.power = int(values[2])
        elif op == protocol.opOUTPUT_START:
            for out in self._outputs_of(values[0], values[1]):
                out.running = True
        elif op == protocol.opOUTPUT_STOP:
            for out in self._outputs_of(values[0], values[1]):
                out.running = False
        elif op == protocol.opOUTPUT_POLARITY:
            for out in self._outputs_of(values[0], values[1]):
                out.polarity = -1 if values[2] < 0 else 1
        elif op == protocol.opOUTPUT_RESET:
            for out in self._outputs_of(values[0], values[1]):
                out.reset_offset = self._count(self.outputs.index(out))
        elif op == protocol.opOUTPUT_CLR_COUNT:
            for out in self._outputs_of(values[0], values[1]):
                out.count_offset = self._count(self.outputs.index(out))
        elif op == protocol.opOUTPUT_GET_COUNT:
            i = self._output_index(values[0], values[1])
            self._store('out32', ins.outputs[0][1],
                        math.floor(self._count(i) - self.outputs[i].count_offset), memory, local)
        elif op == protocol.opOUTPUT_READ:
            i = self._output_index(values[0], values[1])
            speed = 0.0
            if i == protocol.PORT_INDEX[self.motor_port]:
                speed = 100.0 * self.plant.omega / self.motor.gear_ratio / self.motor.no_load_speed
            self._store('out8', ins.outputs[0][1], round(speed), memory, local)
            self._store('out32', ins.outputs[1][1],
                        math.floor(self._count(i) - self.outputs[i].reset_offset), memory, local)
        elif op == protocol.opOUTPUT_TEST:
            outs = self._outputs_of(values[0], values[1])
            self._store('out8', ins.outputs[0][1], int(any(o.running for o in outs)), memory, local)
        elif op == protocol.opTIMER_READ_US:
            # free running since the brick booted; DATA32, so it wraps (stored as its bits)
            us = int(round((self.time - self.boot_time) * 1e6)) & 0xFFFFFFFF
            self._store('out32', ins.outputs[0][1], us - (1 << 32) if us >= 1 << 31 else us,
                        memory, local)
        elif op == protocol.opUI_READ:
            value = {protocol.GET_VBATT: self.battery_voltage, protocol.GET_IBATT: 0.15,
                     protocol.GET_LBATT: 80}[ins.subcode]
            kind = ins.outputs[0][0]
            self._store(kind, ins.outputs[0][1], value, memory, local)
        elif op == protocol.opINPUT_DEVICE:
            self._input_device(ins, values, memory, local)
        else:  # pragma: no cover - decode_ops only returns known opcodes
            raise ProtocolError(f'{ins.name} not implemented')

    def _input_device(self, ins: protocol.Instruction, values: list, memory: bytearray,
                      local: bytearray) -> None:
        if ins.subcode == protocol.CLR_ALL:
            return
        layer, no = values[0], values[1]
        if layer != 0 or not 0 <= no <= 19:
            raise ProtocolError(f'{ins.name}: input layer {layer} port {no} out of range')
        motor_no = protocol.MOTOR_INPUT_PORT[self.motor_port]
        attached = no == motor_no
        if ins.subcode == protocol.GET_TYPEMODE:
            self._store('out8', ins.outputs[0][1],
                        protocol.EV3_LARGE_MOTOR_TYPE if attached else 126, memory, local)
            self._store('out8', ins.outputs[1][1], 0, memory, local)
            return
        mode = values[3]
        index = no - 16 if no >= 16 else -1
        degrees = self._count(index) - self.outputs[index].count_offset if attached else 0.0
        if mode == 0:
            value = float(math.floor(degrees))
        elif mode == 1:
            value = math.floor(degrees) / 360.0
        elif mode == 2:
            value = self.outputs[index].power if attached else 0.0
        else:
            raise ProtocolError(f'{ins.name}: mode {mode} not emulated')
        for kind, var in ins.outputs:
            self._store(kind, var, value, memory, local)


class _Endpoint:
    """Common thread handling of the endpoints."""

    def __init__(self, brick: VirtualBrick, faults: Faults | None) -> None:
        self.brick = brick
        self.faults = faults or Faults()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.garbage_resyncs = 0

    def _spawn(self, target: Callable[[], None], name: str) -> None:
        thread = threading.Thread(target=target, name=name, daemon=True)
        thread.start()
        self._threads.append(thread)

    def _serve_frames(self, splitter: protocol.FrameSplitter, data: bytes,
                      write: Callable[[bytes], None]) -> None:
        splitter.feed(data)
        while True:
            try:
                frame = splitter.pop()
            except ProtocolError:
                splitter.clear()
                self.garbage_resyncs += 1
                return
            if frame is None:
                return
            reply = self.brick.handle_frame(frame)
            if reply is None:
                continue
            delay = self.faults.delay()
            if delay > 0:
                self._stop.wait(delay)
            wire = self.faults.mangle(reply)
            if wire is not None:
                write(wire)

    def stop(self) -> None:
        """Stop serving; joins the threads (bounded)."""
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=2.0)
        self._close()

    def _close(self) -> None:
        raise NotImplementedError


class TcpEndpoint(_Endpoint):
    """The brick over WiFi: TCP on ``host``:``port`` (0 = pick) and an optional UDP beacon.

    The beacon is sent every ``beacon_period`` [s] to ``beacon_target`` (host, port); a datagram
    back to the beacon socket is counted in ``beacon_replies``. One client at a time: a new
    connection replaces the old one.
    """

    def __init__(self, brick: VirtualBrick, host: str = '127.0.0.1', port: int = 0,
                 serial_number: str = '0016533F0C1E', name: str = 'EV3',
                 beacon_target: tuple[str, int] | None = None, beacon_period: float = 1.0,
                 faults: Faults | None = None) -> None:
        super().__init__(brick, faults)
        self.serial_number = serial_number
        self.name = name
        self.unlocks = 0
        self.beacon_replies = 0
        self._client: socket.socket | None = None
        self._server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._server.bind((host, port))
        self._server.listen(2)
        self._server.settimeout(0.1)
        self.host, self.port = self._server.getsockname()[:2]
        self._beacon: socket.socket | None = None
        self.beacon_target = beacon_target
        self.beacon_period = beacon_period
        if beacon_target is not None:
            self._beacon = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._beacon.bind((host, 0))
            self._beacon.settimeout(0.05)

    def start(self) -> TcpEndpoint:
        """Start the accept (and beacon) threads; returns self."""
        self._spawn(self._accept_loop, 'ev3-emu-tcp')
        if self._beacon is not None:
            self._spawn(self._beacon_loop, 'ev3-emu-beacon')
        return self

    def beacon(self) -> Beacon:
        """The beacon this endpoint sends."""
        return Beacon(self.serial_number, self.port, self.name, 'EV3')

    def _beacon_loop(self) -> None:
        assert self._beacon is not None and self.beacon_target is not None
        datagram = self.beacon().to_bytes()
        next_send = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            try:
                if now >= next_send:
                    self._beacon.sendto(datagram, self.beacon_target)
                    next_send = now + self.beacon_period
                self._beacon.recvfrom(64)
                self.beacon_replies += 1
            except socket.timeout:
                continue
            except OSError:
                if self._stop.is_set():
                    return
                self._stop.wait(0.1)    # e.g. ECONNREFUSED from a closed listener on loopback

    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._server.accept()
            except socket.timeout:
                continue
            except OSError:
                return
            old, self._client = self._client, conn
            if old is not None:
                old.close()
            self._spawn(lambda c=conn: self._serve(c), 'ev3-emu-client')

    def _handshake(self, conn: socket.socket) -> bytes | None:
        """Read the unlock request; answer Accept. Returns bytes read past it, None on failure."""
        data = b''
        conn.settimeout(0.05)
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline and not self._stop.is_set():
            if b'VMTP1.0' in data and b'Protocol: EV3' in data:
                break
            try:
                chunk = conn.recv(256)
            except socket.timeout:
                if b'VMTP1.0' in data:
                    break
                continue
            if not chunk:
                return None
            data += chunk
        if not data.startswith(b'GET /target?sn=') or b'VMTP1.0' not in data:
            return None
        conn.sendall(UNLOCK_ACCEPT + b'\r\n\r\n')
        self.unlocks += 1
        end = data.index(b'Protocol: EV3') + len(b'Protocol: EV3') if b'Protocol: EV3' in data \
            else data.index(b'VMTP1.0') + len(b'VMTP1.0')
        return data[end:]

    def _serve(self, conn: socket.socket) -> None:
        splitter = protocol.FrameSplitter(min_length=5)
        try:
            rest = self._handshake(conn)
            if rest is None:
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.settimeout(0.1)
            self._serve_frames(splitter, rest, conn.sendall)
            while not self._stop.is_set():
                try:
                    data = conn.recv(4096)
                except socket.timeout:
                    continue
                if not data:
                    return
                self._serve_frames(splitter, data, conn.sendall)
        except OSError:
            return
        finally:
            conn.close()

    def _close(self) -> None:
        for sock in (self._server, self._client, self._beacon):
            if sock is not None:
                try:
                    sock.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                sock.close()


class PtyEndpoint(_Endpoint):
    """The brick as a serial port: a pseudo-terminal whose slave path (``device``) a host opens.

    ``link`` optionally names a symlink to the slave, stable across emulator restarts.
    """

    def __init__(self, brick: VirtualBrick, link: str | None = None,
                 faults: Faults | None = None) -> None:
        super().__init__(brick, faults)
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        self.device = os.ttyname(self._slave)
        self.link = link
        if link:
            if os.path.islink(link):
                os.unlink(link)
            os.symlink(self.device, link)

    @property
    def path(self) -> str:
        """What a host should open: the symlink if any, else the slave device."""
        return self.link or self.device

    def start(self) -> PtyEndpoint:
        """Start the serving thread; returns self."""
        self._spawn(self._loop, 'ev3-emu-pty')
        return self

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            written = os.write(self._master, view)
            view = view[written:]

    def _loop(self) -> None:
        splitter = protocol.FrameSplitter(min_length=5)
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self._master], [], [], 0.1)
                if not ready:
                    continue
                data = os.read(self._master, 4096)
            except (OSError, ValueError):
                return
            if not data:
                return
            try:
                self._serve_frames(splitter, data, self._write)
            except OSError:
                return

    def _close(self) -> None:
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass
        if self.link and os.path.islink(self.link):
            try:
                os.unlink(self.link)
            except OSError:
                pass
