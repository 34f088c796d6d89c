"""NatNet codec: byte-exact frames from the protocol description, fuzzing, handshake, modeldef."""
import math
import struct

from hypothesis import given, settings, strategies as st
import pytest

from kf_board_ros.mocap import natnet
from kf_board_ros.mocap.errors import NatNetError, UnsupportedVersionError

V31, V40, V41 = (3, 1, 0, 0), (4, 0, 0, 0), (4, 1, 0, 0)

# Two rigid bodies as in the protocol description: id, pos, quat (x y z w), mean error, params.
RB1 = (1, (0.10, 0.20, 0.30), (0.0, 0.0, 0.0, 1.0), 0.0005, 1)
S15, C15 = math.sin(math.radians(15)), math.cos(math.radians(15))
RB2 = (7, (-1.5, 0.05, 2.25), (0.0, S15, 0.0, C15), 0.0010, 0)   # not tracked
MID, RECV, TX = 0x1_2345_6789, 0x1_2345_9999, 0x1_2346_0000       # > 2**32: needs '<Q'
FREQ = 10_000_000


def rb_bytes(rb):
    rb_id, pos, quat, err, params = rb
    return (struct.pack('<i', rb_id) + struct.pack('<fff', *pos) + struct.pack('<ffff', *quat)
            + struct.pack('<f', err) + struct.pack('<h', params))


def handmade_frame(version):
    """NAT_FRAMEOFDATA written out field by field from the layout in the research notes."""
    v41 = version >= (4, 1)

    def section(count, body):
        return struct.pack('<i', count) + (struct.pack('<i', len(body)) if v41 else b'') + body

    p = struct.pack('<i', 4242)                                     # frameNumber
    ms = b'board\0' + struct.pack('<i', 2) + struct.pack('<6f', 1, 2, 3, 4, 5, 6)
    p += section(1, ms)                                             # marker sets
    p += section(1, struct.pack('<3f', 9, 9, 9))                    # legacy other markers
    p += section(2, rb_bytes(RB1) + rb_bytes(RB2))                  # rigid bodies
    sk = struct.pack('<ii', 3, 1) + rb_bytes((30, (0, 0, 0), (0, 0, 0, 1), 0.0, 1))
    p += section(1, sk)                                             # skeletons
    if v41:
        asset = (struct.pack('<ii', 5, 1) + rb_bytes((50, (1, 1, 1), (0, 0, 0, 1), 0.0, 1))
                 + struct.pack('<i', 1) + struct.pack('<i3ffhf', 77, 0, 0, 0, 0.01, 0, 0.0))
        p += section(1, asset)                                      # assets (4.1+)
    lm = struct.pack('<i3ffhf', (1 << 16) | 2, 0.1, 0.2, 0.3, 0.014, 0x04, 0.0002)
    p += section(1, lm)                                             # labeled markers
    fp = struct.pack('<ii', 1, 2) + struct.pack('<i2f', 2, 1.0, 2.0) + struct.pack('<if', 1, 3.0)
    p += section(1, fp)                                             # force plates
    p += section(0, b'')                                            # devices
    p += struct.pack('<II', 0x01020304, 5)                          # timecode, subframe
    p += struct.pack('<d', 12.3456789)                              # fTimestamp
    p += struct.pack('<QQQ', MID, RECV, TX)                         # host ticks
    if v41:
        p += struct.pack('<II', 1_700_000_000, 0x8000_0000)          # precision timestamp
    p += struct.pack('<h', 0x03)                                    # params: recording|models
    p += struct.pack('<i', 0)                                       # end of data
    return struct.pack('<HH', 7, len(p)) + p


def pack_like_handmade(version):
    bodies = tuple(natnet.RigidBodyData(i, p, q, e, bool(f)) for i, p, q, e, f in (RB1, RB2))
    frame = natnet.FrameOfData(4242, bodies, 0x01020304, 5, 12.3456789, MID, RECV, TX,
                               1_700_000_000 if version >= (4, 1) else 0,
                               0x8000_0000 if version >= (4, 1) else 0, 0x03)
    sk_rb = natnet.RigidBodyData(30, (0, 0, 0), (0, 0, 0, 1), 0.0, True)
    asset_rb = natnet.RigidBodyData(50, (1, 1, 1), (0, 0, 0, 1), 0.0, True)
    return natnet.pack_frame(
        frame, version, marker_sets=[('board', [(1, 2, 3), (4, 5, 6)])],
        unlabeled_markers=[(9, 9, 9)], skeletons=[(3, [sk_rb])],
        assets=[(5, [asset_rb], [(77, (0, 0, 0), 0.01, 0, 0.0)])] if version >= (4, 1) else (),
        labeled_markers=[((1 << 16) | 2, (0.1, 0.2, 0.3), 0.014, 0x04, 0.0002)],
        force_plates=[(1, [[1.0, 2.0], [3.0]])])


@pytest.mark.parametrize('version', [V31, V40, V41])
def test_handmade_frame_parses_exactly(version):
    message_id, payload = natnet.unpack_packet(handmade_frame(version))
    assert message_id == natnet.MessageId.NAT_FRAMEOFDATA
    frame = natnet.unpack_frame(payload, version)
    assert frame.frame_number == 4242
    assert [rb.id for rb in frame.rigid_bodies] == [1, 7]
    b1, b2 = frame.rigid_bodies
    assert b1.position == pytest.approx(RB1[1], abs=1e-7)
    assert b1.orientation == pytest.approx(RB1[2])
    assert b1.mean_error == pytest.approx(0.0005)
    assert b1.tracking_valid and not b2.tracking_valid
    assert b2.orientation == pytest.approx(RB2[2], abs=1e-7)
    assert (frame.timecode, frame.timecode_sub) == (0x01020304, 5)
    assert frame.timestamp == 12.3456789
    assert (frame.mid_exposure_ticks, frame.data_received_ticks, frame.transmit_ticks) == \
        (MID, RECV, TX)
    if version >= (4, 1):
        assert (frame.precision_seconds, frame.precision_fraction) == (1_700_000_000, 0x8000_0000)
    else:
        assert (frame.precision_seconds, frame.precision_fraction) == (0, 0)
    assert frame.params == 0x03 and frame.models_changed


@pytest.mark.parametrize('version', [V31, V40, V41])
def test_packer_is_byte_exact(version):
    assert pack_like_handmade(version) == handmade_frame(version)


def test_version_layouts_are_not_interchangeable():
    """A 4.1 frame read as 4.0 (the mocap_optitrack #80 bug) and vice versa must not parse."""
    _, p41 = natnet.unpack_packet(handmade_frame(V41))
    _, p40 = natnet.unpack_packet(handmade_frame(V40))
    with pytest.raises(NatNetError):
        natnet.unpack_frame(p41, V40)
    with pytest.raises(NatNetError):
        natnet.unpack_frame(p40, V41)


def test_u64_ticks_are_eight_bytes_little_endian():
    """'<Q' not native 'L': the three ticks occupy 24 bytes right after the double timestamp."""
    raw = handmade_frame(V40)
    at = raw.index(struct.pack('<d', 12.3456789)) + 8
    assert struct.unpack_from('<QQQ', raw, at) == (MID, RECV, TX)
    frame = natnet.unpack_frame(natnet.unpack_packet(raw)[1], V40)
    assert frame.transmit_ticks - frame.mid_exposure_ticks == TX - MID


def test_end_of_data_marker_optional():
    frame = natnet.unpack_frame(natnet.unpack_packet(handmade_frame(V41))[1], V41)
    bare = natnet.pack_frame(frame, V41, end_of_data=False)
    assert natnet.unpack_frame(natnet.unpack_packet(bare)[1], V41) == frame


@pytest.mark.parametrize('version', [V31, V40, V41])
def test_every_truncation_is_rejected(version):
    raw = handmade_frame(version)
    payload = natnet.unpack_packet(raw)[1]
    for cut in range(len(payload)):
        if cut == len(payload) - 4:  # only the optional end-of-data marker missing: valid
            continue
        with pytest.raises(NatNetError):
            natnet.unpack_frame(payload[:cut], version)
    for cut in range(len(raw)):
        with pytest.raises(NatNetError):
            natnet.unpack_packet(raw[:cut])


@pytest.mark.parametrize('version', [V31, V41])
def test_trailing_garbage_and_header_mismatch_rejected(version):
    raw = handmade_frame(version)
    with pytest.raises(NatNetError):
        natnet.unpack_frame(natnet.unpack_packet(raw)[1] + b'\x01\x02', version)
    with pytest.raises(NatNetError):
        natnet.unpack_packet(raw + b'\0')
    with pytest.raises(NatNetError):
        natnet.unpack_packet(b'\x07\x00' + struct.pack('<H', 65000) + b'\0' * 70000)


def replace_rb1(version, **changes):
    raw = bytearray(handmade_frame(version))
    at = raw.index(rb_bytes(RB1))
    fields = dict(zip(('id', 'pos', 'quat', 'err', 'params'), RB1))
    fields.update(changes)
    raw[at:at + 38] = rb_bytes(tuple(fields.values()))
    return natnet.unpack_packet(bytes(raw))[1]


@pytest.mark.parametrize('changes', [
    {'pos': (math.nan, 0.0, 0.0)}, {'pos': (0.0, math.inf, 0.0)}, {'pos': (0.0, 0.0, 1e6)},
    {'quat': (0.0, 0.0, 0.0, 0.0)}, {'quat': (0.5, 0.5, 0.5, 0.9)},
    {'quat': (math.nan, 0.0, 0.0, 1.0)}, {'err': math.nan}, {'err': -1.0}, {'id': 7},
])
def test_bad_valid_bodies_rejected(changes):
    for version in (V31, V41):
        with pytest.raises(NatNetError):
            natnet.unpack_frame(replace_rb1(version, **changes), version)


def test_untracked_body_may_hold_nan():
    frame = natnet.unpack_frame(replace_rb1(V41, pos=(math.nan,) * 3, params=0), V41)
    assert not frame.rigid_bodies[0].tracking_valid
    assert list(natnet.valid_bodies(frame)) == []


@pytest.mark.parametrize('offset, value', [(4, -1), (4, 1_000_000), (8, 10**6)])
def test_wrong_counts_and_sizes_rejected(offset, value):
    payload = bytearray(natnet.unpack_packet(handmade_frame(V41))[1])
    struct.pack_into('<i', payload, offset, value)
    with pytest.raises(NatNetError):
        natnet.unpack_frame(bytes(payload), V41)


def test_41_section_sizes_checked():
    payload = bytearray(natnet.unpack_packet(handmade_frame(V41))[1])
    rb_count_at = bytes(payload).index(struct.pack('<ii', 2, 76))
    struct.pack_into('<i', payload, rb_count_at + 4, 75)
    with pytest.raises(NatNetError):
        natnet.unpack_frame(bytes(payload), V41)


def test_unsupported_versions():
    with pytest.raises(UnsupportedVersionError):
        natnet.unpack_frame(b'\0' * 100, (2, 9, 0, 0))
    with pytest.raises(UnsupportedVersionError):
        natnet.parse_version('four')
    assert natnet.parse_version('4.1') == V41


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=600), st.sampled_from([V31, V40, V41]))
def test_fuzz_random_payloads_only_raise_natnet_error(data, version):
    try:
        frame = natnet.unpack_frame(data, version)
    except NatNetError:
        return
    for rb in natnet.valid_bodies(frame):
        assert all(math.isfinite(v) for v in rb.position + rb.orientation)
        assert abs(sum(q * q for q in rb.orientation) - 1.0) < 3e-3


@settings(max_examples=300, deadline=None)
@given(st.data(), st.sampled_from([V31, V40, V41]))
def test_fuzz_mutated_frames(data, version):
    raw = bytearray(natnet.unpack_packet(handmade_frame(version))[1])
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(raw) - 1))
        raw[i] = data.draw(st.integers(0, 255))
    try:
        frame = natnet.unpack_frame(bytes(raw), version)
    except NatNetError:
        return
    for rb in natnet.valid_bodies(frame):
        assert all(math.isfinite(v) for v in rb.position + rb.orientation)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(-2**31, 2**31 - 1),
                          st.tuples(*[st.floats(-100, 100, width=32)] * 3),
                          st.booleans()), max_size=25, unique_by=lambda b: b[0]),
       st.integers(0, 2**64 - 1), st.sampled_from([V31, V40, V41]))
def test_roundtrip_random_frames(bodies, ticks, version):
    rbs = tuple(natnet.RigidBodyData(i, p, (0.0, 0.0, 0.0, 1.0), 0.0, v) for i, p, v in bodies)
    frame = natnet.FrameOfData(5, rbs, 1, 2, 3.5, ticks, ticks, ticks, 0, 0, 0)
    parsed = natnet.unpack_frame(natnet.unpack_packet(natnet.pack_frame(frame, version))[1],
                                 version)
    assert parsed == frame


# -- handshake and model definitions ------------------------------------------------------------

def test_connect_layout_matches_sdk_4x():
    raw = natnet.pack_connect('client', (4, 2, 0, 0))
    message_id, payload = natnet.unpack_packet(raw)
    assert message_id == natnet.MessageId.NAT_CONNECT and len(payload) == 271
    assert payload[264] == 0 and tuple(payload[265:269]) == (4, 2, 0, 0)
    assert natnet.unpack_connect(payload) == (4, 2, 0, 0)
    assert natnet.unpack_connect(b'Ping\0') is None


def test_server_info_roundtrip_and_layout():
    info = natnet.ServerInfo('Motive', (3, 1, 0, 0), V41, 10_000_000, 1511, True, '239.255.42.99')
    raw = natnet.pack_server_info(info)
    payload = natnet.unpack_packet(raw)[1]
    assert len(payload) == 256 + 4 + 4 + 8 + 2 + 1 + 4
    assert payload[:7] == b'Motive\0' and tuple(payload[260:264]) == V41
    assert struct.unpack_from('<QHB4B', payload, 264) == (10_000_000, 1511, 1, 239, 255, 42, 99)
    assert natnet.unpack_server_info(payload) == info
    with pytest.raises(NatNetError):
        natnet.unpack_server_info(payload[:270])


def handmade_modeldef(version):
    v41 = version >= (4, 1)

    def dataset(kind, body):
        return struct.pack('<i', kind) + (struct.pack('<i', len(body)) if v41 else b'') + body

    ms = b'board\0' + struct.pack('<i', 2) + b'board_1\0board_2\0'
    rb = b'board\0' + struct.pack('<ii', 1, -1) + struct.pack('<3f', 0, 0, 0)
    rb += struct.pack('<i', 2) + struct.pack('<6f', 0.01, 0, 0, 0, 0.01, 0)
    rb += struct.pack('<ii', 1, 2)
    if version >= (4, 0):
        rb += b'Marker1\0Marker2\0'
    rb2 = b'slider\0' + struct.pack('<ii', 2, -1) + struct.pack('<3f', 0, 0, 0)
    rb2 += struct.pack('<i', 0)
    parts = [dataset(0, ms), dataset(1, rb)]
    if v41:
        parts.append(dataset(5, b'Cam1\0' + struct.pack('<7f', 0, 2, 0, 0, 0, 0, 1)))
        parts.append(dataset(42, b'future dataset type'))
    parts.append(dataset(1, rb2))
    p = struct.pack('<i', len(parts)) + b''.join(parts)
    return struct.pack('<HH', 5, len(p)) + p


@pytest.mark.parametrize('version', [V31, V40, V41])
def test_modeldef_names(version):
    payload = natnet.unpack_packet(handmade_modeldef(version))[1]
    bodies = natnet.unpack_modeldef(payload, version)
    assert [(b.name, b.id) for b in bodies] == [('board', 1), ('slider', 2)]
    flat = [v for m in bodies[0].marker_offsets for v in m]
    assert flat == pytest.approx([0.01, 0, 0, 0, 0.01, 0])
    for cut in range(len(payload)):
        with pytest.raises(NatNetError):
            natnet.unpack_modeldef(payload[:cut], version)


@pytest.mark.parametrize('version', [V31, V40, V41, (4, 2, 0, 0)])
def test_modeldef_packer_roundtrip(version):
    descs = [natnet.RigidBodyDescription('board', 1, -1, (0.0, 0.0, 0.0), ((0.5, 0.0, 0.25),)),
             natnet.RigidBodyDescription('slider', 2)]
    raw = natnet.pack_modeldef(descs, version, marker_sets=[('board', ('a',))])
    assert natnet.unpack_modeldef(natnet.unpack_packet(raw)[1], version) == tuple(descs)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300), st.sampled_from([V31, V40, V41]))
def test_fuzz_modeldef_and_server_info(data, version):
    for parse in (lambda d: natnet.unpack_modeldef(d, version), natnet.unpack_server_info):
        try:
            parse(data)
        except NatNetError:
            pass
