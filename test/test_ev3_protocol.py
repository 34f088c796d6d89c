"""EV3 direct-command codec: byte-exact frames from the LEGO / ev3_dc documentation, round trips,
fuzz, and the emulator's firmware semantics."""
import math
import struct

import pytest
from hypothesis import given, settings, strategies as st

from kf_board_ros.ev3 import protocol as P
from kf_board_ros.ev3.emulator import bench_plant, VirtualBrick
from kf_board_ros.ev3.errors import CounterMismatchError, ProtocolError, ReplyStatusError
from kf_board_ros.ev3.motor import DcMotorModel


def hx(text):
    return bytes.fromhex(text.replace(':', ' ').replace('|', ' '))


def brick(clock=None):
    return VirtualBrick(bench_plant(DcMotorModel()), DcMotorModel(), clock or (lambda: 0.0))


# --- byte-exact frames -------------------------------------------------------------------------
# ev3_dc docs (examples_ev3.rst, "The art of doing nothing"):
#   Sent 06:00|2A:00|00|00:00|01 Recv 03:00|2A:00|02
def test_nop_frame_and_reply_byte_exact():
    assert P.build_command(42, P.op_nop()) == hx('06 00 2A 00 00 00 00 01')
    reply = P.parse_reply(hx('03 00 2A 00 02'), expected_counter=42, global_size=0)
    assert reply == P.Reply(42, True, b'')
    assert brick().handle_frame(hx('06 00 2A 00 00 00 00 01')) == hx('03 00 2A 00 02')


# ev3_dc docs (battery property): Sent 0E:00|2A:00|00|09:00|81:01:60:81:02:64:81:12:68
#                                 Recv 0C:00|2A:00|02|7C:03:F1:40:40:07:3B:3E:64
def test_battery_frame_byte_exact():
    ops = (P.op_ui_read_vbatt(0) + bytes([P.opUI_READ]) + P.lc(P.GET_IBATT) + P.gv(4)
           + bytes([P.opUI_READ]) + P.lc(P.GET_LBATT) + P.gv(8))
    frame = P.build_command(42, ops, global_size=9)
    assert frame == hx('0E 00 2A 00 00 09 00 81 01 60 81 02 64 81 12 68')
    names = [i.name for i in P.decode_ops(P.parse_command(frame).ops)]
    assert names == ['opUI_READ.GET_VBATT', 'opUI_READ.GET_IBATT', 'opUI_READ.GET_LBATT']
    reply = P.parse_reply(hx('0C 00 2A 00 02 7C 03 F1 40 40 07 3B 3E 64'), 42, 9)
    volts, amps, level = struct.unpack('<ffb', reply.data)
    assert 7.5 < volts < 7.6 and 0.18 < amps < 0.19 and level == 100
    emulated = brick().handle_frame(frame)
    assert emulated[:5] == hx('0C 00 2A 00 02') and len(emulated) == 14
    assert struct.unpack_from('<f', emulated, 5)[0] == pytest.approx(7.8, abs=1e-6)


# ev3_dc docs (touch sensor): Sent 0D:00|2A:00|00|04:00|99:1D:00:00:10:00:01:60
#                             Recv 07:00|2A:00|02|00:00:80:3F
def test_ready_si_frame_byte_exact():
    frame = P.build_command(42, P.op_input_ready_si(0, 0, type_=16, mode=0), global_size=4)
    assert frame == hx('0D 00 2A 00 00 04 00 99 1D 00 00 10 00 01 60')
    reply = P.parse_reply(hx('07 00 2A 00 02 00 00 80 3F'), 42, 4)
    assert struct.unpack('<f', reply.data) == (1.0,)


# LEGO firmware doc, communication test case 1: opMOVE32_32 LC4(1) GV0(0)
#   send 0C00xxxx0004003A830100000060, receive 0700xxxx0201000000
def test_firmware_testcase_move32_byte_exact_through_emulator():
    ops = bytes([P.opMOVE32_32]) + b'\x83' + struct.pack('<i', 1) + P.gv(0)
    frame = P.build_command(0x1234, ops, global_size=4)
    assert frame == hx('0C 00 34 12 00 04 00 3A 83 01 00 00 00 60')
    assert brick().handle_frame(frame) == hx('07 00 34 12 02 01 00 00 00')


# ev3_dc docs (brick name, no reply): Sent 0E:00|2A:00|80|00:00|D4:08:84:6D:79:45:56:33:00
def test_lcs_no_reply_frame_byte_exact():
    frame = P.build_command(42, bytes([0xD4, 0x08]) + P.lcs('myEV3'), reply=False)
    assert frame == hx('0E 00 2A 00 80 00 00 D4 08 84 6D 79 45 56 33 00')
    assert P.decode_param(P.lcs('myEV3'), 0) == (P.Param('string', 'myEV3'), 7)


def test_unknown_opcode_gets_error_reply_with_zero_memory():
    # ev3_dc docs LED example, opUI_WRITE 0x82 is not emulated -> DIRECT_REPLY_ERROR
    reply = brick().handle_frame(P.build_command(7, hx('82 1B 05'), global_size=2))
    assert reply == hx('05 00 07 00 04 00 00')
    with pytest.raises(ReplyStatusError):
        P.parse_reply(reply, 7, 2)


def test_no_reply_command_gets_no_reply():
    assert brick().handle_frame(P.build_command(9, P.op_nop(), reply=False)) is None


def test_tick_command_layout():
    frame = P.build_tick_command(1, 'A', 50)
    # 12 bytes of globals: count at 0, battery at 4, TIMER_READ_US (0x8F, GV8 = 0x68) at 8
    assert frame == hx('16 00 01 00 00 0C 00 A4 00 01 81 32 A6 00 01 B3 00 00 60 8F 68 81 01 64')
    stop = P.build_tick_command(2, 'D', None)
    assert stop == hx('12 00 02 00 00 0C 00 A3 00 08 00 B3 00 03 60 8F 68 81 01 64')
    names = [i.name for i in P.decode_ops(P.parse_command(frame).ops)]
    assert names == ['opOUTPUT_POWER', 'opOUTPUT_START', 'opOUTPUT_GET_COUNT', 'opTIMER_READ_US',
                     'opUI_READ.GET_VBATT']


# --- parameter encodings -------------------------------------------------------------------------
@pytest.mark.parametrize('value, encoded', [
    (0, '00'), (31, '1F'), (-1, '3F'), (-32, '20'), (32, '81 20'), (-33, '81 DF'), (127, '81 7F'),
    (-127, '81 81'), (128, '82 80 00'), (-128, '82 80 FF'), (32767, '82 FF 7F'),
    (32768, '83 00 80 00 00'), (-2**31, '83 00 00 00 80')])
def test_lc_encodings(value, encoded):
    assert P.lc(value) == hx(encoded)
    assert P.decode_param(hx(encoded), 0) == (P.Param('const', value), len(hx(encoded)))


@pytest.mark.parametrize('address, g, loc', [
    (0, '60', '40'), (31, '7F', '5F'), (32, 'E1 20', 'C1 20'), (255, 'E1 FF', 'C1 FF'),
    (256, 'E2 00 01', 'C2 00 01'), (70000, 'E3 70 11 01 00', 'C3 70 11 01 00')])
def test_variable_encodings(address, g, loc):
    assert P.gv(address) == hx(g) and P.lv(address) == hx(loc)
    assert P.decode_param(hx(g), 0)[0] == P.Param('global', address)
    assert P.decode_param(hx(loc), 0)[0] == P.Param('local', address)


@pytest.mark.parametrize('bad', [2**31, True, 1.5, '3'])
def test_lc_rejects(bad):
    with pytest.raises(ProtocolError):
        P.lc(bad)


@given(st.integers(-2**31, 2**31 - 1))
def test_lc_round_trip(value):
    encoded = P.lc(value)
    assert P.decode_param(encoded, 0) == (P.Param('const', value), len(encoded))


@given(st.integers(0, 0xFFFF), st.binary(max_size=200), st.integers(0, 1023), st.integers(0, 63),
       st.booleans())
def test_command_round_trip(counter, ops, global_size, local_size, reply):
    frame = P.build_command(counter, ops, global_size, local_size, reply)
    assert P.parse_command(frame) == P.DirectCommand(counter, reply, global_size, local_size, ops)


@given(st.integers(0, 0xFFFF), st.binary(max_size=300))
def test_reply_round_trip(counter, data):
    reply = P.parse_reply(P.build_reply(counter, data), counter, len(data))
    assert reply == P.Reply(counter, True, data)


def test_reply_checks():
    good = P.build_reply(5, b'\x01\x02\x03\x04')
    with pytest.raises(CounterMismatchError):
        P.parse_reply(good, 6, 4)
    with pytest.raises(ProtocolError, match='global memory'):
        P.parse_reply(good, 5, 8)
    with pytest.raises(ProtocolError, match='length'):
        P.parse_reply(good[:-1], 5, 4)
    with pytest.raises(ReplyStatusError):
        P.parse_reply(P.build_reply(5, b'', ok=False), 5)
    with pytest.raises(ReplyStatusError):
        P.parse_reply(good[:4] + b'\x77' + good[5:], 5)


def test_tick_reply_parses_count_battery_and_timer():
    reply = P.build_reply(3, struct.pack('<ifI', -1234567, 7.25, 0xFFFFFFF0))
    assert P.parse_tick_reply(reply, 3) == P.TickSample(-1234567, 7.25, 0xFFFFFFF0)
    assert math.isnan(P.parse_tick_reply(P.build_reply(3, struct.pack('<ifI', 1, math.inf, 0)), 3)
                      .battery_voltage)
    with pytest.raises(ProtocolError, match='expected 12'):      # an 8-byte (timer-less) reply
        P.parse_tick_reply(P.build_reply(3, struct.pack('<if', 1, 7.0)), 3)


def test_splitter_cuts_stream_and_detects_garbage():
    frames = [P.build_reply(i, bytes(i)) for i in range(5)]
    splitter = P.FrameSplitter()
    stream = b''.join(frames)
    for i in range(0, len(stream), 3):
        splitter.feed(stream[i:i + 3])
    assert list(splitter.frames()) == frames
    splitter.feed(b'\xff\xff\x00')
    with pytest.raises(ProtocolError):
        splitter.pop()


# --- fuzz: only ProtocolError may escape the codec ------------------------------------------
@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=64), st.one_of(st.none(), st.integers(0, 0xFFFF)),
       st.one_of(st.none(), st.integers(0, 40)))
def test_fuzz_parse_reply(data, counter, size):
    try:
        reply = P.parse_reply(data, counter, size)
    except ProtocolError:
        return
    assert reply.ok and (size is None or len(reply.data) == size)


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 0xFFFF), st.binary(min_size=12, max_size=12), st.integers(0, 17),
       st.binary(max_size=4))
def test_fuzz_truncated_and_extended_tick_replies(counter, payload, cut, tail):
    frame = P.build_reply(counter, payload)
    for candidate in (frame[:cut], frame + tail, frame[:cut] + tail):
        try:
            P.parse_tick_reply(candidate, counter)
        except ProtocolError:
            pass


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=80))
def test_fuzz_splitter_and_decoders(data):
    splitter = P.FrameSplitter()
    splitter.feed(data)
    try:
        for frame in splitter.frames():
            P.parse_reply(frame)
    except ProtocolError:
        pass
    try:
        P.decode_ops(data)
    except ProtocolError:
        pass
    try:
        P.parse_command(data)
    except ProtocolError:
        pass


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=60), st.integers(0, 20), st.integers(0, 0xFFFF))
def test_fuzz_emulator_never_crashes(ops, global_size, counter):
    reply = brick().handle_frame(P.build_command(counter, ops, global_size))
    parsed_status = reply[4]
    assert reply[:2] == struct.pack('<H', 3 + global_size) and parsed_status in (2, 4)


# --- the firmware's VM semantics -------------------------------------------------------------
def test_failed_command_keeps_the_effect_of_earlier_instructions():
    # lms2012 runs a direct command instruction by instruction; opERROR (unknown opcode) ends it
    # with DIRECT_REPLY_ERROR, the outputs already started stay on, the globals already written
    # are in the reply
    b = brick()
    ops = (P.op_output_power('A', 30) + P.op_output_start('A') + P.op_output_get_count('A', 0)
           + bytes([0xFE]))
    reply = b.handle_frame(P.build_command(5, ops, global_size=4))
    assert reply[4] == P.DIRECT_REPLY_ERROR and len(reply) == 9
    assert b.outputs[0].running and b.outputs[0].power == 30
    assert b.errors == 1 and 'unsupported opcode 0xFE' in b.last_error


def test_vm_arithmetic_jump_and_endless_loop():
    # ev3_dc's move_to program in small: 7 - 10 < 0 -> the jump is not taken, then MOVEF_8 of NaN
    ops = (bytes([P.opMOVE32_32]) + P.lc(7) + P.lv(0) + bytes([P.opSUB32]) + P.lv(0) + P.lc(10)
           + P.lv(0) + bytes([P.opJR_GTEQ32]) + P.lv(0) + P.lc(0) + P.lc(3)
           + bytes([P.opMOVE32_32]) + P.lv(0) + P.gv(0)
           + bytes([P.opDIVF]) + P.lc(0) + P.lc(0) + P.lv(4) + bytes([P.opMOVEF_8]) + P.lv(4)
           + P.gv(4))
    reply = brick().handle_frame(P.build_command(6, ops, global_size=5, local_size=8))
    assert reply[4] == P.DIRECT_REPLY
    assert struct.unpack('<ib', reply[5:]) == (-3, -128)              # DATA8_NAN
    loop = bytes([P.opJR]) + P.lc(-2)                                 # jumps onto itself
    b = brick()
    assert b.handle_frame(P.build_command(7, loop))[4] == P.DIRECT_REPLY_ERROR
    assert 'endless loop' in b.last_error
