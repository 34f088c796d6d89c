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
    """Injected misbehaviour: reply ``latency`` + uniform ``jitter`` [s], reply fault odds."""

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


#: Firmware NaN codes and limits of the integer types (lms2012 lmstypes.h).
DATA8_NAN, DATA32_NAN = -128, -2**31
DATA8_MAX, DATA32_MAX = 127, 2**31 - 1
_FORMATS = {protocol.IN: '<b', protocol.IN16: '<h', protocol.IN32: '<i', protocol.INF: '<f',
            protocol.OUT8: '<b', protocol.OUT16: '<h', protocol.OUT32: '<i', protocol.OUTF: '<f'}
#: Most instructions one direct command may execute (a jump loop would hang the brick's VM).
MAX_INSTRUCTIONS = 10_000

#: Speed regulation of the emulated firmware (OUTPUT_SPEED, STEP/TIME_SPEED): power [%] =
#: target speed [%] + KP * error + KI * integral of the error [% s]. The speed in % is
#: 100 * motor speed / no-load speed, so at no load the feed-forward alone is exact.
SPEED_KP, SPEED_KI = 2.0, 40.0
#: A step/time ramp does not go below this speed/power [%], or a ramp-down would never end.
RAMP_MIN = 5.0


def _to_int(value: float, bits: int) -> int:
    """The firmware's float to DATA8/DATA32 conversion: NaN code, saturation, truncation."""
    nan, high = (DATA8_NAN, DATA8_MAX) if bits == 8 else (DATA32_NAN, DATA32_MAX)
    if math.isnan(value):
        return nan
    return int(max(-high, min(high, value)))


def _wrap32(value: int) -> int:
    return (value + 2**31) % 2**32 - 2**31


@dataclass
class _Program:
    """A running STEP_/TIME_ POWER/SPEED command of one output (firmware d_pwm semantics).

    ``regulated``: speed (True) or power; ``by_time``: steps in ms (True) or degrees.
    ``target`` [%] is signed; the steps are taken in its direction.
    """

    regulated: bool
    by_time: bool
    target: float
    step1: float
    step2: float
    step3: float
    brake: bool
    start: float          # motor angle [deg] or time [s] at the command


class _Output:
    """State of one output port."""

    def __init__(self) -> None:
        self.power = 0          # last opOUTPUT_POWER [%]
        self.speed = 0          # last opOUTPUT_SPEED [%]
        self.regulated = False  # the last of POWER/SPEED was SPEED
        self.running = False    # between START (or a STEP/TIME command) and STOP
        self.braked = False     # stopped with BRAKE 1 (shorted windings)
        self.program: _Program | None = None   # running STEP/TIME command: busy
        self.integral = 0.0     # speed regulator state [% s]
        self.polarity = 1
        self.count_offset = 0.0   # motor angle [deg] at the last CLR_COUNT
        self.reset_offset = 0.0   # motor angle [deg] at the last RESET

    @property
    def busy(self) -> bool:
        """What opOUTPUT_TEST reports: a STEP/TIME command is running."""
        return self.program is not None

    def stop(self, brake: bool) -> None:
        self.running = False
        self.braked = brake
        self.program = None
        self.integral = 0.0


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
    stopped (coasting, open circuit) the emulator cancels that damping with an explicit +b w; a
    braked output (shorted windings) keeps it.
        substep: plant integration step [s]; the speed regulator and the STEP/TIME commands
            are evaluated once per substep.
        battery_voltage: reported by GET_VBATT [V].
        uptime: how long the brick has been on [s] at construction: TIMER_READ_US counts
            microseconds since its boot, on its own clock (wraps at 2**32 us, 71.6 min).
        name: the brick name (opCOM_GET GET_BRICKNAME, opCOM_SET SET_BRICKNAME).
        log: called with a message for every failed command, also one without reply (a real
            brick gives no sign then; the emulator says what it refused).

    Commands are run as the firmware's VM runs them: instruction by instruction, so those before
    a failing one keep their effect, and the reply (if one is due) is DIRECT_REPLY_ERROR with the
    global memory as far as it was written.
    """

    def __init__(self, plant: Plant, motor: DcMotorModel, clock: Clock, motor_port: str = 'A',
                 substep: float = 1e-3,
                 battery_voltage: float = 7.8, uptime: float = 37.0, name: str = 'EV3',
                 log: Callable[[str], None] | None = None) -> None:
        if motor_port not in protocol.PORT_INDEX:
            raise ValueError(f'motor port must be A..D, got {motor_port!r}')
        self.plant = plant
        self.motor = motor
        self.clock = clock
        self.motor_port = motor_port
        self.substep = substep
        self.battery_voltage = battery_voltage
        self.name = name
        self.volume = 50
        self.sleep_minutes = 30
        self.log = log
        self.outputs = [_Output() for _ in range(4)]
        self.lock = threading.RLock()
        self.time = clock()
        self.boot_time = self.time - uptime
        self.commands = 0
        self.errors = 0
        self.no_reply_errors = 0
        self.last_error: str | None = None
        self.applied_torque = 0.0
        self.plant_error: str | None = None   # set when the physics failed; the crank then freezes

    # physics -----------------------------------------------------------------------------------
    @property
    def _out(self) -> _Output:
        return self.outputs[protocol.PORT_INDEX[self.motor_port]]

    def _speed_pct(self) -> float:
        """Motor speed in % of the no-load speed (the firmware's speed unit)."""
        return 100.0 * self.plant.omega / self.motor.gear_ratio / self.motor.no_load_speed

    def _regulate(self, out: _Output, target: float, dt: float) -> float:
        """Power [%] of the speed regulator for ``target`` speed [%] (PI with anti-windup)."""
        error = target - self._speed_pct() * out.polarity
        power = target + SPEED_KP * error + SPEED_KI * out.integral
        if -100.0 < power < 100.0 or power * error < 0:
            out.integral += error * dt
        return max(-100.0, min(100.0, power))

    def _program_target(self, out: _Output, program: _Program) -> float | None:
        """Speed/power [%] the running program asks for now; None when it has ended."""
        if program.by_time:
            done = (self.time - program.start) * 1000.0
        else:
            done = (self.motor_angle_deg() * out.polarity - program.start) * math.copysign(
                1.0, program.target)
        total = program.step1 + program.step2 + program.step3
        if done >= total:
            return None
        magnitude = abs(program.target)
        if done < program.step1:
            magnitude *= max(done, 0.0) / program.step1
        elif done > program.step1 + program.step2 and program.step3 > 0:
            magnitude *= (total - done) / program.step3
        return math.copysign(max(magnitude, min(RAMP_MIN, abs(program.target))), program.target)

    def _drive(self, out: _Output, dt: float) -> float | None:
        """Power [%] (polarity applied) for the next substep; None when the output is off."""
        if out.program is not None:
            target = self._program_target(out, out.program)
            if target is None:
                out.stop(out.program.brake)
                return None
            power = self._regulate(out, target, dt) if out.program.regulated else target
        elif not out.running:
            return None
        elif out.regulated:
            power = self._regulate(out, float(out.speed), dt)
        else:
            power = float(out.power)
        return power * out.polarity

    def _plant_torque(self, dt: float) -> tuple[float, float]:
        """(torque handed to the plant, torque the motor applies) [N m] for the next substep."""
        out = self._out
        damping = self.motor.crank_damping() * self.plant.omega
        power = self._drive(out, dt)
        if power is None:
            if out.braked:
                return 0.0, -damping            # shorted windings: the back-EMF torque stays
            return damping, 0.0                 # coasting: open circuit, no back-EMF torque
        drive = self.motor.crank_torque(power, 0.0)
        return drive, drive - damping

    def advance_to(self, now: float) -> None:
        """Integrate the plant from the last time up to ``now`` [s]."""
        with self.lock:
            remaining = now - self.time
            if remaining > 60.0:                 # clock jump: do not freeze integrating an hour
                self.time = now - 60.0
                remaining = 60.0
            while remaining > 1e-12 and self.plant_error is None:
                dt = min(self.substep, remaining)
                torque, self.applied_torque = self._plant_torque(dt)
                try:
                    self.plant.advance(dt, torque)
                except (ValueError, RuntimeError) as err:   # the model core's SimulationError
                    self.plant_error = f'plant stopped at t = {self.time:.3f} s: {err}'
                remaining -= dt
                self.time += dt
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
        if len(frame) >= 6 and frame[4] in (protocol.SYSTEM_COMMAND_REPLY,
                                             protocol.SYSTEM_COMMAND_NO_REPLY):
            return self._system_command(frame)
        try:
            command = protocol.parse_command(frame)
        except ProtocolError as err:
            self._fail(f'frame refused: {err}', False)
            return None                          # not framed like a direct command: ignore
        with self.lock:
            self.advance_to(self.clock())
            self.commands += 1
            memory = bytearray(command.global_size)
            local = bytearray(command.local_size)
            ok = True
            try:
                self._run(command.ops, memory, local)
            except ProtocolError as err:
                ok = False
                self._fail(f'command {command.counter} failed: {err}', not command.reply)
        if not command.reply:
            return None
        return protocol.build_reply(command.counter, bytes(memory), ok)

    def _system_command(self, frame: bytes) -> bytes | None:
        """System commands (files, mailboxes, firmware) are not emulated: the brick has no file
        system. One with a reply gets SYSTEM_REPLY_ERROR, the command echoed, status
        UNKNOWN_ERROR (0x0A), so a client fails at once instead of waiting for an answer."""
        counter, type_, cmd = struct.unpack_from('<HBB', frame, 2)
        with self.lock:
            self.commands += 1
            self._fail(f'system command 0x{cmd:02X} refused: not emulated',
                       type_ == protocol.SYSTEM_COMMAND_NO_REPLY)
        if type_ == protocol.SYSTEM_COMMAND_NO_REPLY:
            return None
        body = struct.pack('<HBBB', counter, protocol.SYSTEM_REPLY_ERROR, cmd, 0x0A)
        return struct.pack('<H', len(body)) + body

    def _fail(self, message: str, silent: bool) -> None:
        self.errors += 1
        if silent:
            self.no_reply_errors += 1
            message += ' (no reply requested, so the host does not know)'
        self.last_error = message
        if self.log is not None:
            self.log(message)

    def _run(self, ops: bytes, memory: bytearray, local: bytearray) -> None:
        """Run the instructions of one command in order, following relative jumps."""
        pos = 0
        for _ in range(MAX_INSTRUCTIONS):
            if pos == len(ops):
                return
            instruction = protocol.decode_op(ops, pos)
            jump = self._execute(instruction, memory, local)
            pos = instruction.end + jump
            if not 0 <= pos <= len(ops):
                raise ProtocolError(f'{instruction.name} jumps to byte {pos}, outside the '
                                    f'{len(ops)} bytes of the command')
        raise ProtocolError(f'more than {MAX_INSTRUCTIONS} instructions: endless loop?')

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

    @staticmethod
    def _target(var: protocol.Param, size: int, memory: bytearray,
                local: bytearray) -> bytearray:
        target = memory if var.kind == 'global' else local
        assert isinstance(var.value, int)
        if var.value + size > len(target):
            raise ProtocolError(f'{var.kind} address {var.value} + {size} beyond '
                                f'{len(target)} bytes')
        return target

    def _store(self, kind: str, var: protocol.Param, value: float | int | str, memory: bytearray,
               local: bytearray, size: int = 0) -> None:
        assert isinstance(var.value, int)
        if kind == protocol.OUTS:             # zero-terminated, at most size bytes with the NUL
            if size < 1:
                raise ProtocolError(f'string LENGTH {size} must be >= 1')
            data = str(value).encode('ascii', errors='replace')[:size - 1] + b'\x00'
            target = self._target(var, len(data), memory, local)
            target[var.value:var.value + len(data)] = data
            return
        fmt = _FORMATS[kind]
        target = self._target(var, struct.calcsize(fmt), memory, local)
        if fmt == '<b':
            value = max(-128, min(127, int(value)))
        elif fmt == '<h':
            value = max(-32768, min(32767, int(value)))
        elif fmt == '<i':
            value = max(-2**31, min(2**31 - 1, int(value)))
        struct.pack_into(fmt, target, var.value, value)

    def _inputs(self, ins: protocol.Instruction, memory: bytearray,
                local: bytearray) -> list:
        """The input values: constants as given, variables read with the parameter's type."""
        values: list = []
        for param, kind in zip(ins.inputs, ins.input_kinds):
            if param.kind == 'const':
                values.append(float(param.value) if kind == protocol.INF else param.value)
            elif param.kind == 'string':
                values.append(param.value)
            else:
                fmt = _FORMATS[kind]
                target = self._target(param, struct.calcsize(fmt), memory, local)
                assert isinstance(param.value, int)
                values.append(struct.unpack_from(fmt, target, param.value)[0])
        return values

    def _count(self, index: int) -> float:
        if index != protocol.PORT_INDEX[self.motor_port]:
            return 0.0
        return self.motor_angle_deg()

    #: opcode -> function of the inputs, for the arithmetic and move instructions.
    _ARITHMETIC: dict[int, Callable[..., float | int]] = {
        protocol.opADD32: lambda x, y: _wrap32(x + y),
        protocol.opSUB32: lambda x, y: _wrap32(x - y),
        protocol.opMUL32: lambda x, y: _wrap32(x * y),
        protocol.opDIV32: lambda x, y: (_wrap32(int(math.copysign(abs(x) // abs(y), x * y)))
                                        if y else DATA32_MAX if x > 0 else
                                        -DATA32_MAX if x < 0 else 0),
        protocol.opADDF: lambda x, y: x + y,
        protocol.opSUBF: lambda x, y: x - y,
        protocol.opMULF: lambda x, y: x * y,
        protocol.opDIVF: lambda x, y: (x / y if y else
                                       math.nan if x == 0 or math.isnan(x) else
                                       math.copysign(math.inf, x)),
        protocol.opMOVE8_8: lambda x: x, protocol.opMOVE8_32: lambda x: x,
        protocol.opMOVE8_F: float, protocol.opMOVE32_8: lambda x: max(-127, min(127, x)),
        protocol.opMOVE32_32: lambda x: x, protocol.opMOVE32_F: float,
        protocol.opMOVEF_8: lambda x: _to_int(x, 8), protocol.opMOVEF_32: lambda x: _to_int(x, 32),
        protocol.opMOVEF_F: lambda x: x,
    }

    def _execute(self, ins: protocol.Instruction, memory: bytearray, local: bytearray) -> int:
        """Execute one instruction; returns the relative jump [bytes] (0 = none)."""
        values = self._inputs(ins, memory, local)
        op = ins.opcode
        if op == protocol.opNOP:
            return 0
        if op in self._ARITHMETIC:
            if any(isinstance(v, str) for v in values):
                raise ProtocolError(f'{ins.name}: string argument')
            kind, var = ins.outputs[0]
            self._store(kind, var, self._ARITHMETIC[op](*values), memory, local)
            return 0
        if op == protocol.opJR:
            return int(values[0])
        if op == protocol.opJR_GTEQ32:
            return int(values[2]) if values[0] >= values[1] else 0
        if ins.subcode is not None:
            self._sub_instruction(ins, values, memory, local)
            return 0
        if op == protocol.opTIMER_READ_US:
            # free running since the brick booted; DATA32, so it wraps (stored as its bits)
            us = int(round((self.time - self.boot_time) * 1e6)) & 0xFFFFFFFF
            self._store('out32', ins.outputs[0][1], us - (1 << 32) if us >= 1 << 31 else us,
                        memory, local)
        elif op == protocol.opMEMORY_USAGE:
            self._store('out32', ins.outputs[0][1], 6144, memory, local)    # [KB], as a brick
            self._store('out32', ins.outputs[1][1], 4963, memory, local)
        else:
            self._output_instruction(ins, values, memory, local)
        return 0

    def _output_instruction(self, ins: protocol.Instruction, values: list, memory: bytearray,
                            local: bytearray) -> None:
        if any(isinstance(v, str) for v in values):
            raise ProtocolError(f'{ins.name}: string argument not supported')
        op = ins.opcode
        if op in (protocol.opOUTPUT_POWER, protocol.opOUTPUT_SPEED):
            if not -100 <= values[2] <= 100:
                raise ProtocolError(f'{ins.name}: {values[2]} outside -100..100')
            for out in self._outputs_of(values[0], values[1]):
                out.program = None
                out.regulated = op == protocol.opOUTPUT_SPEED
                if out.regulated:
                    out.speed = int(values[2])
                else:
                    out.power = int(values[2])
        elif op in (protocol.opOUTPUT_STEP_POWER, protocol.opOUTPUT_TIME_POWER,
                    protocol.opOUTPUT_STEP_SPEED, protocol.opOUTPUT_TIME_SPEED):
            self._start_program(ins, values)
        elif op == protocol.opOUTPUT_START:
            for out in self._outputs_of(values[0], values[1]):
                out.running = True
                out.braked = False
        elif op == protocol.opOUTPUT_STOP:
            for out in self._outputs_of(values[0], values[1]):
                out.stop(bool(values[2]))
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
            speed = self._speed_pct() if i == protocol.PORT_INDEX[self.motor_port] else 0.0
            self._store('out8', ins.outputs[0][1], round(speed), memory, local)
            self._store('out32', ins.outputs[1][1],
                        math.floor(self._count(i) - self.outputs[i].reset_offset), memory, local)
        elif op == protocol.opOUTPUT_TEST:
            outs = self._outputs_of(values[0], values[1])
            self._store('out8', ins.outputs[0][1], int(any(o.busy for o in outs)), memory, local)
        else:  # pragma: no cover - every opcode of protocol.OPCODES is handled
            raise ProtocolError(f'{ins.name} not implemented')

    def _start_program(self, ins: protocol.Instruction, values: list) -> None:
        """opOUTPUT_STEP/TIME_POWER/SPEED (LAYER, NOS, SPEED|POWER, STEP1, STEP2, STEP3, BRAKE).

        As the firmware (d_pwm.c): steps with the wrong sign are flipped to the power's sign,
        the motor starts at once (no START needed), OUTPUT_TEST reports busy until the last
        step ends, then the output brakes (BRAKE 1) or coasts.
        """
        layer, nos, target, step1, step2, step3, brake = values
        if not -100 <= target <= 100:
            raise ProtocolError(f'{ins.name}: {target} outside -100..100')
        by_time = ins.opcode in (protocol.opOUTPUT_TIME_POWER, protocol.opOUTPUT_TIME_SPEED)
        regulated = ins.opcode in (protocol.opOUTPUT_STEP_SPEED, protocol.opOUTPUT_TIME_SPEED)
        for i, out in enumerate(self.outputs):
            if out not in self._outputs_of(layer, nos):
                continue
            start = self.time if by_time else self._count(i) * out.polarity
            out.program = _Program(regulated, by_time, float(target), float(abs(step1)),
                                   float(abs(step2)), float(abs(step3)), bool(brake), start)
            out.running = True
            out.braked = False
            out.integral = 0.0

    def _sub_instruction(self, ins: protocol.Instruction, values: list, memory: bytearray,
                         local: bytearray) -> None:
        op, sub = ins.opcode, ins.subcode
        if op == protocol.opINPUT_DEVICE:
            self._input_device(ins, values, memory, local)
        elif op == protocol.opMATH:                                   # ABS
            self._store('outf', ins.outputs[0][1], abs(values[0]), memory, local)
        elif op == protocol.opINFO:
            if sub == protocol.SET_VOLUME:
                self.volume = max(0, min(100, int(values[0])))
            elif sub == protocol.SET_MINUTES:
                self.sleep_minutes = max(0, min(120, int(values[0])))
            else:
                value = self.volume if sub == protocol.GET_VOLUME else self.sleep_minutes
                self._store('out8', ins.outputs[0][1], value, memory, local)
        elif op == protocol.opCOM_SET:                                # SET_BRICKNAME
            name = values[0]
            if not isinstance(name, str) or not 0 < len(name) <= 30:
                raise ProtocolError(f'{ins.name}: a name of 1..30 characters, got {name!r}')
            self.name = name
        elif op == protocol.opCOM_GET and sub == protocol.GET_NETWORK:
            size = int(values[1])
            for (kind, var), text in zip(ins.outputs, ('', '', '')):   # no WiFi network: empty
                self._store(kind, var, text, memory, local, size)
        elif op in (protocol.opCOM_GET, protocol.opUI_READ) and ins.outputs[0][0] == protocol.OUTS:
            text = {protocol.GET_BRICKNAME: self.name, **FIRMWARE_STRINGS}[sub]
            self._store(protocol.OUTS, ins.outputs[0][1], text, memory, local, int(values[0]))
        elif op == protocol.opUI_READ:
            value = {protocol.GET_VBATT: self.battery_voltage, protocol.GET_IBATT: 0.15,
                     protocol.GET_LBATT: 80}[sub]
            self._store(ins.outputs[0][0], ins.outputs[0][1], value, memory, local)
        else:  # pragma: no cover - every sub code of protocol.SUBCODES is handled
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
            value = self._speed_pct() if attached else 0.0
        else:
            raise ProtocolError(f'{ins.name}: mode {mode} not emulated')
        for kind, var in ins.outputs:
            self._store(kind, var, value, memory, local)


#: What opUI_READ answers for the firmware strings: those of a brick with the last official
#: firmware (ev3_dc's documented example; the OS version is cut to its LENGTH 16 with the NUL).
FIRMWARE_STRINGS = {
    protocol.GET_OS_VERS: 'Linux 2.6.33-rc4',
    protocol.GET_HW_VERS: 'V0.60',
    protocol.GET_FW_VERS: 'V1.09H',
    protocol.GET_OS_BUILD: '1212211430',
    protocol.GET_FW_BUILD: '1803051258',
}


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

    The beacon is sent every ``beacon_period`` [s] to ``beacon_target`` (host, port), as the
    firmware sends it to the broadcast address, port 3015. Its UDP socket is bound to the TCP
    port number when that is free, so the host's answer datagram arrives whether it goes back to
    the beacon's source (LEGO's developer kit) or to the announced port (ev3_dc); answers are
    counted in ``beacon_replies``. The unlock is accepted for any serial number, as the firmware
    does (it only looks for ``ET /target?sn=``). ``name`` (default the brick's name) is announced.
    One client at a time: a new connection replaces the old one.
    """

    def __init__(self, brick: VirtualBrick, host: str = '127.0.0.1', port: int = 0,
                 serial_number: str = '0016533F0C1E', name: str | None = None,
                 beacon_target: tuple[str, int] | None = None, beacon_period: float = 1.0,
                 faults: Faults | None = None) -> None:
        super().__init__(brick, faults)
        self.serial_number = serial_number
        if name is not None:
            brick.name = name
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
            try:
                self._beacon.bind((host, self.port))
            except OSError:                      # that UDP port is taken: any port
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
        return Beacon(self.serial_number, self.port, self.brick.name, 'EV3')

    def _beacon_loop(self) -> None:
        assert self._beacon is not None and self.beacon_target is not None
        next_send = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            try:
                if now >= next_send:     # the name may have changed (SET_BRICKNAME)
                    self._beacon.sendto(self.beacon().to_bytes(), self.beacon_target)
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
        if b'ET /target?sn=' not in data or b'VMTP1.0' not in data:
            return None
        self.unlocks += 1
        conn.sendall(UNLOCK_ACCEPT + b'\r\n\r\n')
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
