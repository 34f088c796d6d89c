"""
NatNet codec: packers and parsers of the OptiTrack Motive streaming protocol (pure, no I/O).

Every NatNet packet is a little-endian ``uint16 message id, uint16 nDataBytes, payload``.
The layouts follow the NatNet SDK 4.x samples (PacketClient.cpp, NatNetClient.py), see
docs/mocap.md and /work/shared/research/drivers-natnet-ev3-rosbag.md:

* frame of data (NAT_FRAMEOFDATA, bitstream 3.0 .. 4.x): frame number, marker sets,
  unlabeled markers, rigid bodies, skeletons, assets (>= 4.1), labeled markers, force plates,
  devices, then the suffix (timecode, double timestamp, three u64 host-clock ticks
  [mid-exposure, data received, transmit], >= 4.1 two u32 precision-timestamp words, int16
  params, optionally an int32 end-of-data marker).  From 4.1 on every top-level section count
  is followed by an int32 byte size of the section.
* model definitions (NAT_MODELDEF): a list of datasets, each an int32 type and (>= 4.1) an
  int32 byte size, of which only rigid-body descriptions (type 1) are decoded.

All explicit struct formats use ``<`` (little-endian, standard sizes); in particular u64 is
``<Q`` (the PyPI ``natnet`` client reads u64 as native ``L``, 4 bytes on Windows).  Every
malformed input raises :class:`~kf_board_ros.mocap.errors.NatNetError`; nothing else escapes
the parsers.
"""
from __future__ import annotations

import enum
import math
import struct
from typing import Any, Iterable, NamedTuple, Sequence

from kf_board_ros.mocap.errors import NatNetError, UnsupportedVersionError

Version = tuple[int, int, int, int]
"""NatNet version as (major, minor, build, revision)."""

Marker = tuple[int, Sequence[float], float, int, float]
"""A labeled marker for the packer: (id, position [m], size [m], params, residual [m])."""

MAX_PACKET_SIZE = 65503
"""Largest NatNet packet (header included) the SDK sends/accepts [bytes]."""

MIN_VERSION: Version = (3, 0, 0, 0)
MAX_VERSION: Version = (4, 255, 255, 255)

#: Bound for a valid position coordinate [m]; anything larger is treated as corrupt.
MAX_ABS_POSITION = 1.0e4
#: Tolerance of a tracking-valid quaternion's norm.
QUATERNION_NORM_TOLERANCE = 1.0e-3

_HEADER = struct.Struct('<HH')
_I32 = struct.Struct('<i')
_I32x2 = struct.Struct('<ii')
_I32x3 = struct.Struct('<iii')
_F32 = struct.Struct('<f')
_U64 = struct.Struct('<Q')
_VEC3 = struct.Struct('<fff')
_RIGID_BODY = struct.Struct('<i3f4ffh')        # id, pos, quat, mean error, params: 38 bytes
_LABELED_MARKER = struct.Struct('<i3ffhf')     # id, pos, size, params, residual: 26 bytes
_SUFFIX_30 = struct.Struct('<IIdQQQh')         # 42 bytes
_SUFFIX_41 = struct.Struct('<IIdQQQIIh')       # 50 bytes
_SERVER_INFO_TAIL = struct.Struct('<QHB4s')    # clock frequency, data port, multicast, group
_NAME_LEN = 256


class MessageId(enum.IntEnum):
    """NatNet message ids (NatNetTypes.h)."""

    NAT_CONNECT = 0
    NAT_SERVERINFO = 1
    NAT_REQUEST = 2
    NAT_RESPONSE = 3
    NAT_REQUEST_MODELDEF = 4
    NAT_MODELDEF = 5
    NAT_REQUEST_FRAMEOFDATA = 6
    NAT_FRAMEOFDATA = 7
    NAT_MESSAGESTRING = 8
    NAT_DISCONNECT = 9
    NAT_KEEPALIVE = 10
    NAT_DISCONNECTBYTIMEOUT = 11
    NAT_ECHOREQUEST = 12
    NAT_ECHORESPONSE = 13
    NAT_DISCOVERY = 14
    NAT_UNRECOGNIZED_REQUEST = 100


class DatasetType(enum.IntEnum):
    """Dataset types of a NAT_MODELDEF packet."""

    MARKER_SET = 0
    RIGID_BODY = 1
    SKELETON = 2
    FORCE_PLATE = 3
    DEVICE = 4
    CAMERA = 5
    ASSET = 6


class ServerInfo(NamedTuple):
    """Content of NAT_SERVERINFO.

    clock_frequency is the Motive host's high-resolution clock rate [ticks/s].
    """

    app_name: str
    app_version: Version
    natnet_version: Version
    clock_frequency: int
    data_port: int
    multicast: bool
    multicast_group: str


class RigidBodyDescription(NamedTuple):
    """A rigid body of NAT_MODELDEF: streaming id <-> Motive name; offset [m] to the parent."""

    name: str
    id: int
    parent_id: int = -1
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    marker_offsets: tuple[tuple[float, float, float], ...] = ()


class RigidBodyData(NamedTuple):
    """One rigid body of a frame, in Motive's frame (positions [m], quaternion x, y, z, w)."""

    id: int
    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]
    mean_error: float
    tracking_valid: bool


class FrameOfData(NamedTuple):
    """The parts of NAT_FRAMEOFDATA the ingest needs.

    timestamp is Motive's software time since start [s]; *_ticks are host high-resolution clock
    ticks (divide by ServerInfo.clock_frequency for seconds); precision_* is the 4.1 PTP time
    (0 when absent).
    """

    frame_number: int
    rigid_bodies: tuple[RigidBodyData, ...]
    timecode: int = 0
    timecode_sub: int = 0
    timestamp: float = 0.0
    mid_exposure_ticks: int = 0
    data_received_ticks: int = 0
    transmit_ticks: int = 0
    precision_seconds: int = 0
    precision_fraction: int = 0
    params: int = 0

    @property
    def models_changed(self) -> bool:
        """True when Motive flags that the tracked models changed (re-request MODELDEF)."""
        return bool(self.params & 0x02)


# --------------------------------------------------------------------------------------------
# versions and packets


def parse_version(text: str | Sequence[int]) -> Version:
    """Turn ``'4.1'``, ``'3.1.0.0'`` or a sequence of ints into a 4-tuple version."""
    if isinstance(text, str):
        try:
            parts = [int(p) for p in text.strip().split('.') if p != '']
        except ValueError as err:
            raise UnsupportedVersionError(f'bad NatNet version {text!r}: {err}') from err
    else:
        parts = [int(p) for p in text]
    if not 1 <= len(parts) <= 4 or any(not 0 <= p <= 255 for p in parts):
        raise UnsupportedVersionError(f'bad NatNet version {text!r}')
    return tuple(parts + [0] * (4 - len(parts)))  # type: ignore[return-value]


def check_version(version: Version) -> Version:
    """Return version if the frame codec supports it (3.0 .. 4.x), else raise."""
    if not MIN_VERSION <= tuple(version) <= MAX_VERSION:
        raise UnsupportedVersionError(
            f'NatNet version {".".join(map(str, version))} not supported (3.0 .. 4.x)')
    return version


def pack_packet(message_id: int, payload: bytes = b'') -> bytes:
    """Frame payload with the NatNet header."""
    if len(payload) + _HEADER.size > MAX_PACKET_SIZE:
        raise NatNetError(f'payload of {len(payload)} bytes exceeds the NatNet packet size')
    return _HEADER.pack(int(message_id), len(payload)) + payload


def unpack_packet(data: bytes) -> tuple[int, bytes]:
    """Split a datagram into (message id, payload); checks the declared size exactly."""
    if len(data) < _HEADER.size:
        raise NatNetError(f'packet of {len(data)} bytes is shorter than the header')
    if len(data) > MAX_PACKET_SIZE:
        raise NatNetError(f'packet of {len(data)} bytes exceeds {MAX_PACKET_SIZE}')
    message_id, size = _HEADER.unpack_from(data, 0)
    if size != len(data) - _HEADER.size:
        raise NatNetError(
            f'packet declares {size} payload bytes but carries {len(data) - _HEADER.size}')
    return message_id, bytes(data[_HEADER.size:])


def unpack_request(data: bytes) -> tuple[int, bytes]:
    """Split a client request into (message id, payload), as Motive reads its command port.

    Like :func:`unpack_packet`, but NUL bytes after the declared payload are ignored: OptiTrack's
    NatNet SDK Python client (PyPI ``natnetsdk``) sends NAT_REQUEST_MODELDEF and NAT_KEEPALIVE
    with nDataBytes 0 followed by one NUL byte, and the PyPI ``natnet`` client declares that NUL
    (nDataBytes 1).  A payload shorter than declared, or extra bytes that are not NUL, are
    malformed.
    """
    if len(data) < _HEADER.size:
        raise NatNetError(f'request of {len(data)} bytes is shorter than the header')
    if len(data) > MAX_PACKET_SIZE:
        raise NatNetError(f'request of {len(data)} bytes exceeds {MAX_PACKET_SIZE}')
    message_id, size = _HEADER.unpack_from(data, 0)
    carried = len(data) - _HEADER.size
    if size > carried:
        raise NatNetError(f'request declares {size} payload bytes but carries {carried}')
    end = _HEADER.size + size
    if any(data[end:]):
        raise NatNetError(f'request carries {carried - size} bytes after its declared payload')
    return message_id, bytes(data[_HEADER.size:end])


def _cstring(buf: bytes, off: int, end: int) -> tuple[str, int]:
    """Read a NUL-terminated UTF-8 string at off; return (text, offset after the NUL)."""
    stop = buf.find(b'\0', off, end)
    if stop < 0:
        raise NatNetError(f'unterminated string at byte {off}')
    try:
        return buf[off:stop].decode('utf-8'), stop + 1
    except UnicodeDecodeError as err:
        raise NatNetError(f'string at byte {off} is not UTF-8: {err}') from err


def _pack_cstring(text: str) -> bytes:
    raw = text.encode('utf-8')
    if b'\0' in raw:
        raise NatNetError(f'name {text!r} contains NUL')
    return raw + b'\0'


def _fixed_name(text: str) -> bytes:
    raw = text.encode('utf-8')[:_NAME_LEN - 1]
    return raw + b'\0' * (_NAME_LEN - len(raw))


def _version_bytes(version: Sequence[int]) -> bytes:
    return bytes(parse_version(version))


# --------------------------------------------------------------------------------------------
# handshake


def pack_connect(client_name: str = 'kf_board_ros', natnet_version: Sequence[int] = (4, 1, 0, 0),
                 app_version: Sequence[int] = (0, 1, 0, 0)) -> bytes:
    """NAT_CONNECT packet as the SDK 4.x clients send it (sSender + sConnectionOptions)."""
    payload = (_fixed_name(client_name) + _version_bytes(app_version)
               + _version_bytes(natnet_version) + b'\0' + _version_bytes(natnet_version)
               + b'\0\0')
    return pack_packet(MessageId.NAT_CONNECT, payload)


def unpack_connect(payload: bytes) -> Version | None:
    """Requested bitstream version of a NAT_CONNECT payload, None for a legacy ``Ping``."""
    if len(payload) < 269:
        return None
    version = tuple(payload[265:269])
    return version if any(version) else None  # type: ignore[return-value]


def pack_server_info(info: ServerInfo) -> bytes:
    """NAT_SERVERINFO packet (the >= 3.0 tail with clock frequency and connection info)."""
    try:
        group = bytes(int(p) for p in info.multicast_group.split('.'))
    except ValueError as err:
        raise NatNetError(f'bad multicast group {info.multicast_group!r}: {err}') from err
    if len(group) != 4:
        raise NatNetError(f'bad multicast group {info.multicast_group!r}')
    payload = (_fixed_name(info.app_name) + _version_bytes(info.app_version)
               + _version_bytes(info.natnet_version)
               + _SERVER_INFO_TAIL.pack(info.clock_frequency, info.data_port,
                                        1 if info.multicast else 0, group))
    return pack_packet(MessageId.NAT_SERVERINFO, payload)


def unpack_server_info(payload: bytes) -> ServerInfo:
    """Parse a NAT_SERVERINFO payload; servers older than 3.0 are rejected."""
    if len(payload) < _NAME_LEN + 8:
        raise NatNetError(f'server info of {len(payload)} bytes is truncated')
    name = payload[:_NAME_LEN].split(b'\0', 1)[0].decode('utf-8', errors='replace')
    app_version = tuple(payload[_NAME_LEN:_NAME_LEN + 4])
    natnet_version = tuple(payload[_NAME_LEN + 4:_NAME_LEN + 8])
    check_version(natnet_version)  # type: ignore[arg-type]
    tail = payload[_NAME_LEN + 8:]
    if len(tail) < _SERVER_INFO_TAIL.size:
        raise NatNetError(f'server info tail of {len(tail)} bytes is truncated')
    frequency, port, multicast, group = _SERVER_INFO_TAIL.unpack_from(tail, 0)
    if frequency <= 0:
        raise NatNetError('server info reports a zero host clock frequency')
    return ServerInfo(name, app_version, natnet_version, frequency, port,  # type: ignore[arg-type]
                      bool(multicast), '.'.join(str(b) for b in group))


def pack_request(command: str) -> bytes:
    """NAT_REQUEST with a command string (e.g. ``FrameRate``)."""
    return pack_packet(MessageId.NAT_REQUEST, _pack_cstring(command))


def pack_keepalive() -> bytes:
    """NAT_KEEPALIVE (unicast clients send it periodically)."""
    return pack_packet(MessageId.NAT_KEEPALIVE)


def pack_request_modeldef() -> bytes:
    """NAT_REQUEST_MODELDEF."""
    return pack_packet(MessageId.NAT_REQUEST_MODELDEF)


# --------------------------------------------------------------------------------------------
# model definitions


def _pack_dataset(kind: int, body: bytes, sizes: bool) -> bytes:
    return _I32.pack(kind) + (_I32.pack(len(body)) if sizes else b'') + body


def _pack_rigid_body_description(desc: RigidBodyDescription, version: Version) -> bytes:
    out = [_pack_cstring(desc.name), _I32x2.pack(desc.id, desc.parent_id),
           _VEC3.pack(*desc.offset)]
    if version >= (4, 2):
        out.append(struct.pack('<4f', 0.0, 0.0, 0.0, 1.0))
    markers = desc.marker_offsets
    out.append(_I32.pack(len(markers)))
    out.extend(_VEC3.pack(*m) for m in markers)
    out.extend(_I32.pack(i + 1) for i in range(len(markers)))
    if version >= (4, 0):
        out.extend(_pack_cstring(f'Marker{i + 1}') for i in range(len(markers)))
    return b''.join(out)


def pack_modeldef(bodies: Sequence[RigidBodyDescription], version: Version, *,
                  marker_sets: Sequence[tuple[str, Sequence[str]]] = (),
                  extra_datasets: Sequence[tuple[int, bytes]] = ()) -> bytes:
    """NAT_MODELDEF packet: marker sets, rigid bodies, then raw extra datasets (type, body).

    extra_datasets lets tests put datasets the parser must skip (only meaningful >= 4.1, where
    their byte size is sent).
    """
    version = check_version(tuple(version))  # type: ignore[arg-type]
    sizes = version >= (4, 1)
    datasets = []
    for name, markers in marker_sets:
        body = (_pack_cstring(name) + _I32.pack(len(markers))
                + b''.join(_pack_cstring(m) for m in markers))
        datasets.append(_pack_dataset(DatasetType.MARKER_SET, body, sizes))
    for desc in bodies:
        datasets.append(_pack_dataset(DatasetType.RIGID_BODY,
                                      _pack_rigid_body_description(desc, version), sizes))
    for kind, body in extra_datasets:
        datasets.append(_pack_dataset(kind, body, sizes))
    return pack_packet(MessageId.NAT_MODELDEF, _I32.pack(len(datasets)) + b''.join(datasets))


def _count(buf: bytes, off: int, end: int, record: int, what: str) -> tuple[int, int]:
    """Read an int32 count at off and check count * record bytes still fit before end."""
    if off + 4 > end:
        raise NatNetError(f'{what} count truncated at byte {off}')
    (count,) = _I32.unpack_from(buf, off)
    off += 4
    if count < 0 or count * record > end - off:
        raise NatNetError(f'{what} count {count} does not fit in {end - off} bytes')
    return count, off


def _unpack_rigid_body_description(buf: bytes, off: int, end: int, version: Version
                                   ) -> tuple[RigidBodyDescription, int]:
    name, off = _cstring(buf, off, end)
    if off + 20 > end:
        raise NatNetError('rigid body description truncated')
    rb_id, parent = _I32x2.unpack_from(buf, off)
    offset = _VEC3.unpack_from(buf, off + 8)
    off += 20
    if version >= (4, 2):
        off += 16
    n, off = _count(buf, off, end, 16, 'rigid body marker')
    markers = tuple(_VEC3.unpack_from(buf, off + 12 * i) for i in range(n))
    off += 16 * n
    if version >= (4, 0):
        for _ in range(n):
            _, off = _cstring(buf, off, end)
    if not all(math.isfinite(v) for v in offset):
        raise NatNetError(f'rigid body {name!r} has a non-finite offset')
    return RigidBodyDescription(name, rb_id, parent, offset, markers), off


def _skip_dataset_pre41(buf: bytes, off: int, end: int, kind: int, version: Version) -> int:
    """Walk over a dataset whose byte size is not sent (< 4.1)."""
    if kind == DatasetType.MARKER_SET:
        _, off = _cstring(buf, off, end)
        n, off = _count(buf, off, end, 1, 'marker set marker')
        for _ in range(n):
            _, off = _cstring(buf, off, end)
        return off
    if kind == DatasetType.SKELETON:
        _, off = _cstring(buf, off, end)
        off += 4
        n, off = _count(buf, off, end, 21, 'skeleton rigid body')
        for _ in range(n):
            _, off = _unpack_rigid_body_description(buf, off, end, version)
        return off
    if kind == DatasetType.CAMERA:
        _, off = _cstring(buf, off, end)
        return off + 28
    raise NatNetError(f'cannot skip model dataset type {kind} without its byte size (< 4.1)')


def unpack_modeldef(payload: bytes, version: Version) -> tuple[RigidBodyDescription, ...]:
    """Rigid-body descriptions of a NAT_MODELDEF payload (other datasets are skipped)."""
    version = check_version(tuple(version))  # type: ignore[arg-type]
    sizes = version >= (4, 1)
    buf = bytes(payload)
    end = len(buf)
    try:
        count, off = _count(buf, 0, end, 8 if sizes else 4, 'dataset')
        bodies = []
        for _ in range(count):
            if off + 4 > end:
                raise NatNetError('dataset type truncated')
            (kind,) = _I32.unpack_from(buf, off)
            off += 4
            if sizes:
                size, off = _count(buf, off, end, 1, 'dataset byte')
                stop = off + size
                if kind == DatasetType.RIGID_BODY:
                    desc, used = _unpack_rigid_body_description(buf, off, stop, version)
                    bodies.append(desc)
                off = stop
            elif kind == DatasetType.RIGID_BODY:
                desc, off = _unpack_rigid_body_description(buf, off, end, version)
                bodies.append(desc)
            else:
                off = _skip_dataset_pre41(buf, off, end, kind, version)
            if off > end:
                raise NatNetError('dataset runs past the packet end')
        if off != end:
            raise NatNetError(f'{end - off} trailing bytes after the model definitions')
    except struct.error as err:
        raise NatNetError(f'truncated model definitions: {err}') from err
    ids = [b.id for b in bodies]
    if len(set(ids)) != len(ids):
        raise NatNetError(f'duplicate rigid body ids in model definitions: {ids}')
    return tuple(bodies)


# --------------------------------------------------------------------------------------------
# frames of data


def _section(count: int, body: bytes, sizes: bool) -> bytes:
    return _I32.pack(count) + (_I32.pack(len(body)) if sizes else b'') + body


def _pack_rigid_body(rb: RigidBodyData) -> bytes:
    return _RIGID_BODY.pack(rb.id, *rb.position, *rb.orientation, rb.mean_error,
                            1 if rb.tracking_valid else 0)


def pack_frame(frame: FrameOfData, version: Version, *,
               marker_sets: Sequence[tuple[str, Sequence[Sequence[float]]]] = (),
               unlabeled_markers: Sequence[Sequence[float]] = (),
               skeletons: Sequence[tuple[int, Sequence[RigidBodyData]]] = (),
               assets: Sequence[tuple[int, Sequence[RigidBodyData], Sequence[Marker]]] = (),
               labeled_markers: Sequence[Marker] = (),
               force_plates: Sequence[tuple[int, Sequence[Sequence[float]]]] = (),
               devices: Sequence[tuple[int, Sequence[Sequence[float]]]] = (),
               end_of_data: bool = True) -> bytes:
    """NAT_FRAMEOFDATA packet for bitstream version (3.0 .. 4.x).

    The optional sections are what Motive also streams (marker sets, legacy unlabeled
    markers, skeletons, assets, labeled markers (id, pos, size, params, residual), force plates
    and devices (id, channels of float samples)); parsers must step over them.
    """
    try:
        return _pack_frame(frame, check_version(tuple(version)), marker_sets, unlabeled_markers,
                           skeletons, assets, labeled_markers, force_plates, devices,
                           end_of_data)
    except (struct.error, TypeError, ValueError) as err:
        if isinstance(err, NatNetError):
            raise
        raise NatNetError(f'cannot pack frame {frame.frame_number}: {err}') from err


def _pack_frame(frame: FrameOfData, version: Version, marker_sets: Any, unlabeled_markers: Any,
                skeletons: Any, assets: Any, labeled_markers: Any, force_plates: Any,
                devices: Any, end_of_data: bool) -> bytes:
    sizes = version >= (4, 1)
    out = [_I32.pack(frame.frame_number)]
    body = b''.join(_pack_cstring(name) + _I32.pack(len(ms)) + b''.join(_VEC3.pack(*m) for m in ms)
                    for name, ms in marker_sets)
    out.append(_section(len(marker_sets), body, sizes))
    out.append(_section(len(unlabeled_markers),
                        b''.join(_VEC3.pack(*m) for m in unlabeled_markers), sizes))
    out.append(_section(len(frame.rigid_bodies),
                        b''.join(_pack_rigid_body(rb) for rb in frame.rigid_bodies), sizes))
    body = b''.join(_I32x2.pack(sk_id, len(rbs)) + b''.join(_pack_rigid_body(rb) for rb in rbs)
                    for sk_id, rbs in skeletons)
    out.append(_section(len(skeletons), body, sizes))
    if sizes:
        body = b''.join(
            _I32x2.pack(a_id, len(rbs)) + b''.join(_pack_rigid_body(rb) for rb in rbs)
            + _I32.pack(len(ms)) + b''.join(_LABELED_MARKER.pack(m[0], *m[1], m[2], m[3], m[4])
                                            for m in ms)
            for a_id, rbs, ms in assets)
        out.append(_section(len(assets), body, sizes))
    elif assets:
        raise NatNetError('assets exist only from NatNet 4.1 on')
    out.append(_section(len(labeled_markers),
                        b''.join(_LABELED_MARKER.pack(m[0], *m[1], m[2], m[3], m[4])
                                 for m in labeled_markers), sizes))
    for group in (force_plates, devices):
        body = b''.join(
            _I32x2.pack(g_id, len(chans)) + b''.join(
                _I32.pack(len(ch)) + struct.pack(f'<{len(ch)}f', *ch) for ch in chans)
            for g_id, chans in group)
        out.append(_section(len(group), body, sizes))
    if sizes:
        out.append(_SUFFIX_41.pack(frame.timecode, frame.timecode_sub, frame.timestamp,
                                   frame.mid_exposure_ticks, frame.data_received_ticks,
                                   frame.transmit_ticks, frame.precision_seconds,
                                   frame.precision_fraction, frame.params))
    else:
        out.append(_SUFFIX_30.pack(frame.timecode, frame.timecode_sub, frame.timestamp,
                                   frame.mid_exposure_ticks, frame.data_received_ticks,
                                   frame.transmit_ticks, frame.params))
    if end_of_data:
        out.append(_I32.pack(0))
    return pack_packet(MessageId.NAT_FRAMEOFDATA, b''.join(out))


def _walk_channels(buf: bytes, off: int, end: int, count: int, what: str) -> int:
    """Step over count force-plate/device records (id, nChannels, per channel nFrames floats)."""
    for _ in range(count):
        n_ch, off = _count(buf, off + 4, end, 4, f'{what} channel')
        for _ in range(n_ch):
            n_f, off = _count(buf, off, end, 4, f'{what} sample')
            off += 4 * n_f
    return off


def _check_body(rb_id: int, x: float, y: float, z: float, qx: float, qy: float, qz: float,
                qw: float, err: float) -> None:
    """Raise NatNetError if a tracking-valid body's pose is non-finite, absurd or non-unit."""
    if not (abs(x) < MAX_ABS_POSITION and abs(y) < MAX_ABS_POSITION
            and abs(z) < MAX_ABS_POSITION):
        raise NatNetError(f'rigid body {rb_id}: position ({x}, {y}, {z}) invalid')
    norm2 = qx * qx + qy * qy + qz * qz + qw * qw
    if not abs(norm2 - 1.0) < 2.0 * QUATERNION_NORM_TOLERANCE:
        raise NatNetError(f'rigid body {rb_id}: quaternion norm^2 {norm2} not 1')
    if not 0.0 <= err < MAX_ABS_POSITION:
        raise NatNetError(f'rigid body {rb_id}: mean error {err} invalid')


#: 4.1 sections after the rigid bodies: (name, minimum record size, exact record size or 0)
_TAIL_SECTIONS_41 = (('skeleton', 8, 0), ('asset', 12, 0), ('labeled marker', 26, 26),
                     ('force plate', 8, 0), ('device', 8, 0))


def _unpack_frame_41(buf: bytes) -> FrameOfData:
    """unpack_frame for bitstream >= 4.1: every section skipped by its byte size."""
    end = len(buf)
    unpack_ii = _I32x2.unpack_from
    try:
        frame_number, count, size = _I32x3.unpack_from(buf, 0)
        off = 12
        # marker sets: cstring + int32 + floats, at least 5 bytes each
        if count < 0 or size < 5 * count or size > end - off:
            raise NatNetError(f'marker set section: {count} sets in {size} bytes')
        off += size
        count, size = unpack_ii(buf, off)
        off += 8
        if count < 0 or size != 12 * count or size > end - off:
            raise NatNetError(f'unlabeled marker section: {count} markers in {size} bytes')
        off += size
        count, size = unpack_ii(buf, off)
        off += 8
        if count < 0 or size != 38 * count or size > end - off:
            raise NatNetError(f'rigid body section: {count} bodies in {size} bytes')
        bodies = []
        for rb_id, x, y, z, qx, qy, qz, qw, err, params in _RIGID_BODY.iter_unpack(
                buf[off:off + size]):
            valid = bool(params & 1)
            if valid:
                _check_body(rb_id, x, y, z, qx, qy, qz, qw, err)
            bodies.append(RigidBodyData(rb_id, (x, y, z), (qx, qy, qz, qw), err, valid))
        off += size
        if count > 1 and len({b.id for b in bodies}) != count:
            raise NatNetError('duplicate rigid body ids in frame')
        for what, least, exact in _TAIL_SECTIONS_41:
            count, size = unpack_ii(buf, off)
            off += 8
            if (count < 0 or size < least * count or size > end - off
                    or (exact and size != exact * count)):
                raise NatNetError(f'{what} section: {count} records in {size} bytes')
            off += size
        (timecode, timecode_sub, timestamp, mid, received, transmit, p_sec, p_frac,
         params) = _SUFFIX_41.unpack_from(buf, off)
        off += _SUFFIX_41.size
    except struct.error as err:
        raise NatNetError(f'truncated frame: {err}') from err
    return _checked_frame(end - off, frame_number, bodies, timecode, timecode_sub, timestamp,
                          mid, received, transmit, p_sec, p_frac, params)


def _checked_frame(rest: int, frame_number: int, bodies, timecode: int, timecode_sub: int,
                   timestamp: float, mid: int, received: int, transmit: int, p_sec: int,
                   p_frac: int, params: int) -> FrameOfData:
    """The parsed frame, after the checks common to every layout: at most the 4-byte
    end-of-data marker after the suffix, a finite timestamp."""
    if rest not in (0, 4):
        raise NatNetError(f'{rest} unexpected bytes after the frame suffix')
    if not math.isfinite(timestamp):
        raise NatNetError(f'frame {frame_number}: non-finite timestamp {timestamp}')
    return FrameOfData(frame_number, tuple(bodies), timecode, timecode_sub, timestamp, mid,
                       received, transmit, p_sec, p_frac, params)


def unpack_frame(payload: bytes, version: Version) -> FrameOfData:
    """Parse a NAT_FRAMEOFDATA payload of bitstream version (3.0 .. 4.x).

    Returns the frame number, the rigid bodies and the suffix timestamps; the other sections
    are stepped over (with the 4.1 byte sizes where sent).  Raises NatNetError on anything
    malformed: truncation, counts or sizes that do not fit, duplicate ids, trailing bytes, and
    non-finite, absurdly large or non-unit poses of tracking-valid bodies.
    """
    if not MIN_VERSION <= version <= MAX_VERSION:
        check_version(version)
    buf = payload if isinstance(payload, bytes) else bytes(payload)
    if version >= (4, 1):
        return _unpack_frame_41(buf)
    return _unpack_frame_30(buf)


def _unpack_frame_30(buf: bytes) -> FrameOfData:
    """unpack_frame for bitstream 3.0 .. 4.0: sections walked record by record."""
    end = len(buf)
    try:
        (frame_number,) = _I32.unpack_from(buf, 0)
        count, off = _count(buf, 4, end, 5, 'marker set')
        for _ in range(count):
            _, off = _cstring(buf, off, end)
            n, off = _count(buf, off, end, 12, 'marker set marker')
            off += 12 * n
        count, off = _count(buf, off, end, 12, 'unlabeled marker')
        off += 12 * count
        count, off = _count(buf, off, end, 38, 'rigid body')
        bodies = []
        for rb_id, x, y, z, qx, qy, qz, qw, err, params in _RIGID_BODY.iter_unpack(
                buf[off:off + 38 * count]):
            valid = bool(params & 1)
            if valid:
                _check_body(rb_id, x, y, z, qx, qy, qz, qw, err)
            bodies.append(RigidBodyData(rb_id, (x, y, z), (qx, qy, qz, qw), err, valid))
        off += 38 * count
        if count > 1 and len({b.id for b in bodies}) != count:
            raise NatNetError('duplicate rigid body ids in frame')
        count, off = _count(buf, off, end, 8, 'skeleton')
        for _ in range(count):
            n, off = _count(buf, off + 4, end, 38, 'skeleton rigid body')
            off += 38 * n
        count, off = _count(buf, off, end, 26, 'labeled marker')
        off += 26 * count
        for what in ('force plate', 'device'):
            count, off = _count(buf, off, end, 8, what)
            off = _walk_channels(buf, off, end, count, what)
        timecode, timecode_sub, timestamp, mid, received, transmit, params = \
            _SUFFIX_30.unpack_from(buf, off)
        off += _SUFFIX_30.size
    except struct.error as err:
        raise NatNetError(f'truncated frame: {err}') from err
    return _checked_frame(end - off, frame_number, bodies, timecode, timecode_sub, timestamp,
                          mid, received, transmit, 0, 0, params)


def valid_bodies(frame: FrameOfData) -> Iterable[RigidBodyData]:
    """The tracking-valid rigid bodies of a frame."""
    return (rb for rb in frame.rigid_bodies if rb.tracking_valid)
