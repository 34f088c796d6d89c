"""Codec of the LEGO EV3 stock-firmware direct-command protocol (pure, no I/O).

Frames (all little endian), LEGO EV3 Communication Developer Kit ch. 4 and firmware lms2012:

    command: u16 length | u16 counter | u8 type (0x00 reply wanted, 0x80 no reply)
             | u16 header (local_size * 1024 + global_size) | opcodes with parameters
    reply:   u16 length | u16 counter (echo) | u8 status (0x02 ok, 0x04 error) | global memory

``length`` counts the bytes after itself. Parameters are encoded as LC0 (one byte, 6-bit signed),
LC1/LC2/LC4 (0x81/0x82/0x83 + i8/i16/i32), LCS (0x84 + bytes + NUL), LV0/GV0 (0x40|a, 0x60|a) and
LV1/2/4, GV1/2/4 (0xC1..0xC3, 0xE1..0xE3 + u8/u16/u32 address).

Besides the encoder (host side) this module holds a decoder of commands, used by the emulator,
and the reply builder. Every malformed input raises :class:`ProtocolError` (or a subclass),
never anything else.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Iterator, Sequence

from kf_board_ros.ev3.errors import CounterMismatchError, ProtocolError, ReplyStatusError

# message types / reply status
DIRECT_COMMAND_REPLY = 0x00
DIRECT_COMMAND_NO_REPLY = 0x80
SYSTEM_COMMAND_REPLY = 0x01
SYSTEM_COMMAND_NO_REPLY = 0x81
DIRECT_REPLY = 0x02
DIRECT_REPLY_ERROR = 0x04
SYSTEM_REPLY = 0x03
SYSTEM_REPLY_ERROR = 0x05

#: Largest frame (length prefix included) the brick buffers; the firmware's USB/BT buffers are
#: 1024 bytes.
MAX_FRAME_SIZE = 1024
MAX_GLOBAL_SIZE = 1023   # 10 bits of the header
MAX_LOCAL_SIZE = 63      # 6 bits of the header

# opcodes (firmware bytecodes.h)
opNOP = 0x01
opMOVE32_32 = 0x3A
opUI_READ = 0x81
opTIMER_READ_US = 0x8F    # the brick's free-running microsecond timer (DATA32)
opINPUT_DEVICE = 0x99
opOUTPUT_RESET = 0xA2
opOUTPUT_STOP = 0xA3
opOUTPUT_POWER = 0xA4
opOUTPUT_SPEED = 0xA5
opOUTPUT_START = 0xA6
opOUTPUT_POLARITY = 0xA7
opOUTPUT_READ = 0xA8
opOUTPUT_TEST = 0xA9
opOUTPUT_CLR_COUNT = 0xB2
opOUTPUT_GET_COUNT = 0xB3

# sub codes
GET_VBATT = 0x01     # opUI_READ: battery voltage [V], DATAF
GET_IBATT = 0x02     # opUI_READ: battery current [A], DATAF
GET_LBATT = 0x12     # opUI_READ: battery level [%], DATA8
GET_TYPEMODE = 0x05  # opINPUT_DEVICE
CLR_ALL = 0x0A       # opINPUT_DEVICE
READY_RAW = 0x1C     # opINPUT_DEVICE
READY_SI = 0x1D      # opINPUT_DEVICE

#: Output port bit fields (NOS) and indices (NO) of the motor ports.
PORT_BITS = {'A': 0x01, 'B': 0x02, 'C': 0x04, 'D': 0x08}
PORT_INDEX = {'A': 0, 'B': 1, 'C': 2, 'D': 3}
#: Motor ports seen as input devices (opINPUT_DEVICE NO): A..D = 16..19.
MOTOR_INPUT_PORT = {'A': 16, 'B': 17, 'C': 18, 'D': 19}
EV3_LARGE_MOTOR_TYPE = 7
EV3_MEDIUM_MOTOR_TYPE = 8


# ---------------------------------------------------------------------------------------------
# parameter encoding

def lc(value: int) -> bytes:
    """Encode an integer constant in the shortest form: LC0, LC1, LC2 or LC4.

    LC1 and LC2 avoid -128 and -32768, which the firmware reads as DATA8_NAN / DATA16_NAN.
    """
    if isinstance(value, bool) or not isinstance(value, int):
        raise ProtocolError(f'constant must be an int, got {value!r}')
    if -32 <= value <= 31:
        return bytes([value & 0x3F])
    if -127 <= value <= 127:
        return b'\x81' + struct.pack('<b', value)
    if -32767 <= value <= 32767:
        return b'\x82' + struct.pack('<h', value)
    if -2**31 <= value < 2**31:
        return b'\x83' + struct.pack('<i', value)
    raise ProtocolError(f'constant {value} does not fit LC4 (int32)')


def lcs(text: str) -> bytes:
    """Encode a zero-terminated string constant (LCS)."""
    data = text.encode('ascii', errors='strict') if isinstance(text, str) else None
    if data is None or b'\x00' in data:
        raise ProtocolError(f'LCS needs an ASCII string without NUL, got {text!r}')
    return b'\x84' + data + b'\x00'


def _variable(address: int, short_flag: int, long_base: int, what: str) -> bytes:
    if isinstance(address, bool) or not isinstance(address, int) or address < 0:
        raise ProtocolError(f'{what} address must be a non-negative int, got {address!r}')
    if address < 32:
        return bytes([short_flag | address])
    if address < 256:
        return bytes([long_base | 1]) + struct.pack('<B', address)
    if address < 65536:
        return bytes([long_base | 2]) + struct.pack('<H', address)
    if address < 2**32:
        return bytes([long_base | 3]) + struct.pack('<I', address)
    raise ProtocolError(f'{what} address {address} too large')


def gv(address: int) -> bytes:
    """Encode a global-memory variable (reply buffer offset in bytes): GV0, GV1, GV2 or GV4."""
    return _variable(address, 0x60, 0xE0, 'global')


def lv(address: int) -> bytes:
    """Encode a local-memory variable (offset in bytes): LV0, LV1, LV2 or LV4."""
    return _variable(address, 0x40, 0xC0, 'local')


@dataclass(frozen=True)
class Param:
    """A decoded parameter: ``kind`` 'const', 'string', 'local' or 'global'; value int or str."""

    kind: str
    value: int | str


def decode_param(buf: bytes, pos: int) -> tuple[Param, int]:
    """Decode one parameter of ``buf`` at ``pos``; return it and the position after it."""
    if pos >= len(buf):
        raise ProtocolError(f'parameter expected at byte {pos}, command ends at {len(buf)}')
    first = buf[pos]
    if not first & 0x80:                    # short format
        if first & 0x40:
            kind = 'global' if first & 0x20 else 'local'
            return Param(kind, first & 0x1F), pos + 1
        value = first & 0x3F
        return Param('const', value - 64 if value & 0x20 else value), pos + 1
    size_code = first & 0x07
    if first & 0x40:                        # long variable
        if first & 0x10:
            raise ProtocolError(f'handle parameters (0x{first:02X}) are not supported')
        kind = 'global' if first & 0x20 else 'local'
        fmt = {1: '<B', 2: '<H', 3: '<I'}.get(size_code)
    else:
        if first & 0x20:
            raise ProtocolError(f'label parameters (0x{first:02X}) are not supported')
        if first == 0x84:
            end = buf.find(b'\x00', pos + 1)
            if end < 0:
                raise ProtocolError(f'LCS at byte {pos} has no terminating NUL')
            try:
                return Param('string', buf[pos + 1:end].decode('ascii')), end + 1
            except UnicodeDecodeError as err:
                raise ProtocolError(f'LCS at byte {pos} is not ASCII: {err}') from err
        kind = 'const'
        fmt = {1: '<b', 2: '<h', 3: '<i'}.get(size_code)
    if fmt is None or first & 0x18:
        raise ProtocolError(f'unknown parameter encoding 0x{first:02X} at byte {pos}')
    size = struct.calcsize(fmt)
    if pos + 1 + size > len(buf):
        raise ProtocolError(f'parameter 0x{first:02X} at byte {pos} truncated')
    (value,) = struct.unpack_from(fmt, buf, pos + 1)
    return Param(kind, value), pos + 1 + size


# ---------------------------------------------------------------------------------------------
# opcode builders (host side). LAYER 0 = the brick the host talks to.

def _port_bits(port: str) -> int:
    try:
        return PORT_BITS[port]
    except KeyError as err:
        raise ProtocolError(f'motor port must be one of A, B, C, D, got {port!r}') from err


def _port_index(port: str) -> int:
    try:
        return PORT_INDEX[port]
    except KeyError as err:
        raise ProtocolError(f'motor port must be one of A, B, C, D, got {port!r}') from err


def op_nop() -> bytes:
    """opNOP: do nothing (link test)."""
    return bytes([opNOP])


def op_output_power(port: str, power: int, layer: int = 0) -> bytes:
    """opOUTPUT_POWER: unregulated duty cycle ``power`` in percent, -100..100."""
    if isinstance(power, bool) or not isinstance(power, int) or not -100 <= power <= 100:
        raise ProtocolError(f'power must be an int in -100..100, got {power!r}')
    return bytes([opOUTPUT_POWER]) + lc(layer) + lc(_port_bits(port)) + lc(power)


def op_output_start(port: str, layer: int = 0) -> bytes:
    """opOUTPUT_START: switch the output on with the last power/speed."""
    return bytes([opOUTPUT_START]) + lc(layer) + lc(_port_bits(port))


def op_output_stop(port: str, brake: bool = False, layer: int = 0) -> bytes:
    """opOUTPUT_STOP: switch the output off, coasting (brake False) or braking."""
    return bytes([opOUTPUT_STOP]) + lc(layer) + lc(_port_bits(port)) + lc(1 if brake else 0)


def op_output_reset(port: str, layer: int = 0) -> bytes:
    """opOUTPUT_RESET: reset the tacho count used by OUTPUT_READ and step/time commands."""
    return bytes([opOUTPUT_RESET]) + lc(layer) + lc(_port_bits(port))


def op_output_clr_count(port: str, layer: int = 0) -> bytes:
    """opOUTPUT_CLR_COUNT: clear the tacho sensor count read by OUTPUT_GET_COUNT."""
    return bytes([opOUTPUT_CLR_COUNT]) + lc(layer) + lc(_port_bits(port))


def op_output_get_count(port: str, address: int, layer: int = 0) -> bytes:
    """opOUTPUT_GET_COUNT: tacho sensor count [deg] as int32 at global ``address`` (port INDEX)."""
    return bytes([opOUTPUT_GET_COUNT]) + lc(layer) + lc(_port_index(port)) + gv(address)


def op_output_read(port: str, speed_address: int, tacho_address: int, layer: int = 0) -> bytes:
    """opOUTPUT_READ: speed [%] (int8) and tacho counts since reset (int32) to global memory."""
    return (bytes([opOUTPUT_READ]) + lc(layer) + lc(_port_index(port)) + gv(speed_address)
            + gv(tacho_address))


def op_input_ready_si(port_no: int, address: int, type_: int = 0, mode: int = 0,
                      layer: int = 0) -> bytes:
    """opINPUT_DEVICE READY_SI: one SI value (float32) of input ``port_no`` (motors 16..19)."""
    return (bytes([opINPUT_DEVICE]) + lc(READY_SI) + lc(layer) + lc(port_no) + lc(type_) + lc(mode)
            + lc(1) + gv(address))


def op_timer_read_us(address: int) -> bytes:
    """opTIMER_READ_US: the brick's free-running timer [us] as 32 bits at global ``address``."""
    return bytes([opTIMER_READ_US]) + gv(address)


def op_ui_read_vbatt(address: int) -> bytes:
    """opUI_READ GET_VBATT: battery voltage [V] as float32 at global ``address``."""
    return bytes([opUI_READ]) + lc(GET_VBATT) + gv(address)


# ---------------------------------------------------------------------------------------------
# frames

def build_command(counter: int, ops: bytes, global_size: int = 0, local_size: int = 0,
                  reply: bool = True) -> bytes:
    """Frame the opcodes ``ops`` as a direct command with message ``counter`` (0..65535)."""
    if not 0 <= counter <= 0xFFFF:
        raise ProtocolError(f'message counter must be 0..65535, got {counter}')
    if not 0 <= global_size <= MAX_GLOBAL_SIZE or not 0 <= local_size <= MAX_LOCAL_SIZE:
        raise ProtocolError(f'memory sizes out of range: global {global_size} (0..1023), '
                            f'local {local_size} (0..63)')
    body = struct.pack('<HBH', counter, DIRECT_COMMAND_REPLY if reply else DIRECT_COMMAND_NO_REPLY,
                       local_size * 1024 + global_size) + bytes(ops)
    if len(body) + 2 > MAX_FRAME_SIZE:
        raise ProtocolError(f'command of {len(body) + 2} bytes exceeds {MAX_FRAME_SIZE}')
    return struct.pack('<H', len(body)) + body


@dataclass(frozen=True)
class DirectCommand:
    """A decoded direct command (emulator side)."""

    counter: int
    reply: bool
    global_size: int
    local_size: int
    ops: bytes


def parse_command(frame: bytes) -> DirectCommand:
    """Decode the framing of one complete direct command (length prefix included)."""
    frame = bytes(frame)
    if len(frame) < 7:
        raise ProtocolError(f'command frame of {len(frame)} bytes is shorter than 7')
    (length,) = struct.unpack_from('<H', frame)
    if length != len(frame) - 2:
        raise ProtocolError(f'length field {length} does not match {len(frame) - 2} bytes')
    counter, type_, header = struct.unpack_from('<HBH', frame, 2)
    if type_ not in (DIRECT_COMMAND_REPLY, DIRECT_COMMAND_NO_REPLY):
        raise ProtocolError(f'unsupported command type 0x{type_:02X}')
    return DirectCommand(counter, type_ == DIRECT_COMMAND_REPLY, header & 0x3FF, header >> 10,
                         frame[7:])


def build_reply(counter: int, data: bytes = b'', ok: bool = True) -> bytes:
    """Frame a direct reply carrying the global memory ``data``."""
    body = struct.pack('<HB', counter, DIRECT_REPLY if ok else DIRECT_REPLY_ERROR) + bytes(data)
    return struct.pack('<H', len(body)) + body


@dataclass(frozen=True)
class Reply:
    """A decoded direct reply: counter echo, status ok, global memory bytes."""

    counter: int
    ok: bool
    data: bytes


def parse_reply(frame: bytes, expected_counter: int | None = None,
                global_size: int | None = None) -> Reply:
    """Decode one complete reply frame and check it against the command it answers.

    Raises :class:`ProtocolError` on a wrong length, :class:`CounterMismatchError` on a foreign
    counter, :class:`ReplyStatusError` on an error/unknown status.
    """
    try:
        frame = bytes(frame)
    except (TypeError, ValueError) as err:
        raise ProtocolError(f'reply is not bytes: {err}') from err
    if len(frame) < 5:
        raise ProtocolError(f'reply frame of {len(frame)} bytes is shorter than 5')
    (length,) = struct.unpack_from('<H', frame)
    if length != len(frame) - 2:
        raise ProtocolError(f'reply length field {length} does not match {len(frame) - 2} bytes')
    counter, status = struct.unpack_from('<HB', frame, 2)
    if expected_counter is not None and counter != expected_counter:
        raise CounterMismatchError(expected_counter, counter)
    if status != DIRECT_REPLY:
        raise ReplyStatusError(counter, status)
    data = frame[5:]
    if global_size is not None and len(data) != global_size:
        raise ProtocolError(f'reply carries {len(data)} bytes of global memory, '
                            f'expected {global_size}')
    return Reply(counter, True, data)


class FrameSplitter:
    """Cut a byte stream into length-prefixed frames (TCP, Bluetooth RFCOMM, pty).

    ``feed`` bytes in, ``pop`` complete frames out. A length outside ``min_length``..``max_frame``
    means the stream lost sync: :class:`ProtocolError`, after which the caller should ``clear``.
    """

    def __init__(self, min_length: int = 3, max_frame: int = MAX_FRAME_SIZE) -> None:
        self._buffer = bytearray()
        self._min_length = min_length
        self._max_frame = max_frame

    def feed(self, data: bytes) -> None:
        """Append received bytes."""
        self._buffer.extend(data)

    def clear(self) -> None:
        """Drop everything buffered (resynchronise after garbage)."""
        self._buffer.clear()

    @property
    def pending(self) -> int:
        """Number of buffered bytes not yet returned as a frame."""
        return len(self._buffer)

    def pop(self) -> bytes | None:
        """Return the next complete frame (length prefix included), or None if incomplete."""
        if len(self._buffer) < 2:
            return None
        (length,) = struct.unpack_from('<H', self._buffer)
        if length < self._min_length or length + 2 > self._max_frame:
            raise ProtocolError(f'frame length field {length} outside {self._min_length}..'
                                f'{self._max_frame - 2}: stream out of sync or garbage')
        if len(self._buffer) < length + 2:
            return None
        frame = bytes(self._buffer[:length + 2])
        del self._buffer[:length + 2]
        return frame

    def frames(self) -> Iterator[bytes]:
        """Iterate over all complete frames buffered."""
        while (frame := self.pop()) is not None:
            yield frame


# ---------------------------------------------------------------------------------------------
# opcode decoding (emulator side)

#: Parameter kinds of the opcode tables, named after the firmware's PAR8/PAR16/PAR32/PARF.
#: Inputs ('in*') may be constants or variables; outputs ('out*') must be variables. OUTS is a
#: string output whose size is the value of the parameter before it (the firmware's LENGTH).
IN, IN16, IN32, INF = 'in', 'in16', 'in32', 'inf'
OUT8, OUT16, OUT32, OUTF, OUTS = 'out8', 'out16', 'out32', 'outf', 'outs'
SUB, NVALUES = 'sub', 'nvalues'

# VM opcodes the emulator interprets (firmware bytecodes.h / bytecodes.c parameter lists)
opADD32, opADDF, opSUB32, opSUBF = 0x12, 0x13, 0x16, 0x17
opMUL32, opMULF, opDIV32, opDIVF = 0x1A, 0x1B, 0x1E, 0x1F
opMOVE8_8, opMOVE8_32, opMOVE8_F = 0x30, 0x32, 0x33
opMOVE32_8, opMOVE32_F, opMOVEF_8, opMOVEF_32, opMOVEF_F = 0x38, 0x3B, 0x3C, 0x3E, 0x3F
opJR, opJR_GTEQ32 = 0x40, 0x7A
opINFO = 0x7C
opMATH = 0x8D
opOUTPUT_READY = 0xAA
opOUTPUT_STEP_POWER, opOUTPUT_TIME_POWER = 0xAC, 0xAD
opOUTPUT_STEP_SPEED, opOUTPUT_TIME_SPEED = 0xAE, 0xAF
opMEMORY_USAGE = 0xC5
opCOM_GET, opCOM_SET = 0xD3, 0xD4

# sub codes of opINFO, opUI_READ, opCOM_GET/SET, opMATH
GET_VOLUME, SET_VOLUME, GET_MINUTES, SET_MINUTES = 0x04, 0x05, 0x06, 0x07
GET_OS_VERS, GET_HW_VERS, GET_FW_VERS, GET_FW_BUILD, GET_OS_BUILD = 0x03, 0x09, 0x0A, 0x0B, 0x0C
GET_BRICKNAME, GET_NETWORK, SET_BRICKNAME = 0x0D, 0x0E, 0x08
ABS = 0x06

_STEP = (IN, IN, IN, IN32, IN32, IN32, IN)   # LAYER NOS SPEED|POWER STEP1 STEP2 STEP3 BRAKE

#: opcode -> (name, parameter kinds). Output parameters name the stored data type.
OPCODES: dict[int, tuple[str, tuple[str, ...]]] = {
    opNOP: ('opNOP', ()),
    opADD32: ('opADD32', (IN32, IN32, OUT32)),
    opADDF: ('opADDF', (INF, INF, OUTF)),
    opSUB32: ('opSUB32', (IN32, IN32, OUT32)),
    opSUBF: ('opSUBF', (INF, INF, OUTF)),
    opMUL32: ('opMUL32', (IN32, IN32, OUT32)),
    opMULF: ('opMULF', (INF, INF, OUTF)),
    opDIV32: ('opDIV32', (IN32, IN32, OUT32)),
    opDIVF: ('opDIVF', (INF, INF, OUTF)),
    opMOVE8_8: ('opMOVE8_8', (IN, OUT8)),
    opMOVE8_32: ('opMOVE8_32', (IN, OUT32)),
    opMOVE8_F: ('opMOVE8_F', (IN, OUTF)),
    opMOVE32_8: ('opMOVE32_8', (IN32, OUT8)),
    opMOVE32_32: ('opMOVE32_32', (IN32, OUT32)),
    opMOVE32_F: ('opMOVE32_F', (IN32, OUTF)),
    opMOVEF_8: ('opMOVEF_8', (INF, OUT8)),
    opMOVEF_32: ('opMOVEF_32', (INF, OUT32)),
    opMOVEF_F: ('opMOVEF_F', (INF, OUTF)),
    opJR: ('opJR', (IN32,)),
    opJR_GTEQ32: ('opJR_GTEQ32', (IN32, IN32, IN32)),
    opINFO: ('opINFO', (SUB,)),
    opUI_READ: ('opUI_READ', (SUB,)),
    opMATH: ('opMATH', (SUB,)),
    opTIMER_READ_US: ('opTIMER_READ_US', (OUT32,)),
    opINPUT_DEVICE: ('opINPUT_DEVICE', (SUB,)),
    opOUTPUT_RESET: ('opOUTPUT_RESET', (IN, IN)),
    opOUTPUT_STOP: ('opOUTPUT_STOP', (IN, IN, IN)),
    opOUTPUT_POWER: ('opOUTPUT_POWER', (IN, IN, IN)),
    opOUTPUT_SPEED: ('opOUTPUT_SPEED', (IN, IN, IN)),
    opOUTPUT_START: ('opOUTPUT_START', (IN, IN)),
    opOUTPUT_POLARITY: ('opOUTPUT_POLARITY', (IN, IN, IN)),
    opOUTPUT_READ: ('opOUTPUT_READ', (IN, IN, OUT8, OUT32)),
    opOUTPUT_TEST: ('opOUTPUT_TEST', (IN, IN, OUT8)),
    opOUTPUT_STEP_POWER: ('opOUTPUT_STEP_POWER', _STEP),
    opOUTPUT_TIME_POWER: ('opOUTPUT_TIME_POWER', _STEP),
    opOUTPUT_STEP_SPEED: ('opOUTPUT_STEP_SPEED', _STEP),
    opOUTPUT_TIME_SPEED: ('opOUTPUT_TIME_SPEED', _STEP),
    opOUTPUT_CLR_COUNT: ('opOUTPUT_CLR_COUNT', (IN, IN)),
    opOUTPUT_GET_COUNT: ('opOUTPUT_GET_COUNT', (IN, IN, OUT32)),
    opMEMORY_USAGE: ('opMEMORY_USAGE', (OUT32, OUT32)),
    opCOM_GET: ('opCOM_GET', (SUB,)),
    opCOM_SET: ('opCOM_SET', (SUB,)),
}
SUBCODES: dict[tuple[int, int], tuple[str, tuple[str, ...]]] = {
    (opINFO, GET_VOLUME): ('GET_VOLUME', (OUT8,)),
    (opINFO, SET_VOLUME): ('SET_VOLUME', (IN,)),
    (opINFO, GET_MINUTES): ('GET_MINUTES', (OUT8,)),
    (opINFO, SET_MINUTES): ('SET_MINUTES', (IN,)),
    (opUI_READ, GET_VBATT): ('GET_VBATT', (OUTF,)),
    (opUI_READ, GET_IBATT): ('GET_IBATT', (OUTF,)),
    (opUI_READ, GET_LBATT): ('GET_LBATT', (OUT8,)),
    (opUI_READ, GET_OS_VERS): ('GET_OS_VERS', (IN, OUTS)),
    (opUI_READ, GET_HW_VERS): ('GET_HW_VERS', (IN, OUTS)),
    (opUI_READ, GET_FW_VERS): ('GET_FW_VERS', (IN, OUTS)),
    (opUI_READ, GET_FW_BUILD): ('GET_FW_BUILD', (IN, OUTS)),
    (opUI_READ, GET_OS_BUILD): ('GET_OS_BUILD', (IN, OUTS)),
    (opCOM_GET, GET_BRICKNAME): ('GET_BRICKNAME', (IN, OUTS)),
    (opCOM_GET, GET_NETWORK): ('GET_NETWORK', (IN, IN, OUTS, OUTS, OUTS)),
    (opCOM_SET, SET_BRICKNAME): ('SET_BRICKNAME', (IN,)),
    (opMATH, ABS): ('ABS', (INF, OUTF)),
    (opINPUT_DEVICE, READY_SI): ('READY_SI', (IN, IN, IN, IN, NVALUES)),     # + n x OUTF
    (opINPUT_DEVICE, READY_RAW): ('READY_RAW', (IN, IN, IN, IN, NVALUES)),   # + n x OUT32
    (opINPUT_DEVICE, GET_TYPEMODE): ('GET_TYPEMODE', (IN, IN, OUT8, OUT8)),
    (opINPUT_DEVICE, CLR_ALL): ('CLR_ALL', (IN,)),
}


@dataclass(frozen=True)
class Instruction:
    """One decoded opcode: its byte, name, sub code (or None), inputs and output variables.

    ``input_kinds`` gives the data type of each input (IN = DATA8, IN16, IN32, INF; NVALUES is a
    DATA8 count); ``offset`` and ``end`` are its byte positions in the command (``end`` is where
    the next instruction starts, the base of a relative jump).
    """

    opcode: int
    name: str
    subcode: int | None
    inputs: tuple[Param, ...]
    outputs: tuple[tuple[str, Param], ...]   # (data type 'out8'|'out32'|'outf'|..., variable)
    input_kinds: tuple[str, ...] = ()
    offset: int = 0
    end: int = 0


def _const(param: Param, what: str) -> int:
    if param.kind != 'const':
        raise ProtocolError(f'{what} must be a constant, got {param.kind} {param.value!r}')
    assert isinstance(param.value, int)
    return param.value


def _output(name: str, param: Param) -> Param:
    if param.kind not in ('global', 'local'):
        raise ProtocolError(f'{name}: output parameter must be a variable, got {param}')
    return param


def decode_op(ops: bytes, pos: int) -> Instruction:
    """Decode the one opcode with its parameters at byte ``pos`` of ``ops``.

    Unknown opcodes and sub codes raise ProtocolError (the firmware's opERROR, which fails the
    command: DIRECT_REPLY_ERROR).
    """
    if not isinstance(ops, bytes):
        ops = bytes(ops)
    if not 0 <= pos < len(ops):
        raise ProtocolError(f'no opcode at byte {pos} of {len(ops)}')
    opcode = ops[pos]
    start = pos
    pos += 1
    if opcode not in OPCODES:
        raise ProtocolError(f'unsupported opcode 0x{opcode:02X} at byte {start}')
    name, kinds = OPCODES[opcode]
    subcode = None
    if kinds == (SUB,):
        param, pos = decode_param(ops, pos)
        subcode = _const(param, f'{name} sub code')
        if (opcode, subcode) not in SUBCODES:
            raise ProtocolError(f'unsupported sub code 0x{subcode & 0xFF:02X} of {name}')
        sub_name, kinds = SUBCODES[(opcode, subcode)]
        name = f'{name}.{sub_name}'
    inputs: list[Param] = []
    input_kinds: list[str] = []
    outputs: list[tuple[str, Param]] = []
    for kind in kinds:
        param, pos = decode_param(ops, pos)
        if kind.startswith('in') or kind == NVALUES:
            inputs.append(param)
            input_kinds.append(IN if kind == NVALUES else kind)
        else:
            outputs.append((kind, _output(name, param)))
        if kind == NVALUES:
            count = _const(param, f'{name} VALUES')
            if not 1 <= count <= 8:
                raise ProtocolError(f'{name}: VALUES must be 1..8, got {count}')
            out_kind = OUTF if subcode == READY_SI else OUT32
            for _ in range(count):
                param, pos = decode_param(ops, pos)
                outputs.append((out_kind, _output(name, param)))
    return Instruction(opcode, name, subcode, tuple(inputs), tuple(outputs), tuple(input_kinds),
                       start, pos)


def decode_ops(ops: bytes) -> list[Instruction]:
    """Decode a sequence of opcodes with their parameters; unknown opcodes raise ProtocolError."""
    ops = bytes(ops)
    pos = 0
    result: list[Instruction] = []
    while pos < len(ops):
        instruction = decode_op(ops, pos)
        result.append(instruction)
        pos = instruction.end
    return result


# ---------------------------------------------------------------------------------------------
# the per-tick command of the motor driver

#: Global memory layout of the tick command: tacho count int32 at 0, battery voltage float32 at 4,
#: the brick's microsecond timer (32 bits, wraps every 71.6 min) at 8, read right after the count.
TICK_GLOBAL_SIZE = 12


def build_tick_command(counter: int, port: str, power: int | None) -> bytes:
    """One combined command: set power + start (or stop when ``power`` is None) + read count +
    brick timer + battery.

    The reply carries 12 bytes of global memory, see :func:`parse_tick_reply`. The timer is
    read next to the count, so the count's time is known on the brick's clock, whatever the
    link's delays (see kf_board_ros.ev3.link.BrickClock).
    """
    drive = (op_output_stop(port) if power is None
             else op_output_power(port, power) + op_output_start(port))
    ops = drive + op_output_get_count(port, 0) + op_timer_read_us(8) + op_ui_read_vbatt(4)
    return build_command(counter, ops, global_size=TICK_GLOBAL_SIZE)


def build_stop_command(counter: int, port: str, reply: bool = False) -> bytes:
    """opOUTPUT_STOP (coast) alone; by default without reply (it cannot desynchronise a stream)."""
    return build_command(counter, op_output_stop(port), reply=reply)


@dataclass(frozen=True)
class TickSample:
    """What one tick reply says: tacho count [deg], battery voltage [V] (NaN if implausible) and
    the brick's timer at the count [us] (unsigned 32 bits)."""

    count: int
    battery_voltage: float
    brick_us: int


def parse_tick_reply(frame: bytes, expected_counter: int) -> TickSample:
    """Decode and check the reply of :func:`build_tick_command`."""
    reply = parse_reply(frame, expected_counter, TICK_GLOBAL_SIZE)
    count, volts, brick_us = struct.unpack('<ifI', reply.data)
    if not math.isfinite(volts) or not 0.0 <= volts <= 20.0:
        volts = math.nan
    return TickSample(count, volts, brick_us)


def hexdump(data: Sequence[int]) -> str:
    """Bytes as space-separated upper-case hex, for logs and error messages."""
    return ' '.join(f'{b:02X}' for b in data)
