"""Linear scan of an MCAP file that may have no summary/footer (a recorder killed hard).

rosbags' McapReader needs the footer (it seeks to the end first), so an unfinished file from
``SIGKILL`` cannot be opened with it. This scanner walks the records from the start and stops at
the first incomplete or invalid one; every complete chunk before it is used. It reads the file,
never writes it.

MCAP record layout (https://mcap.dev/spec): opcode u8, length u64 LE, body. Bodies used here:
Schema 0x03 (id u16, name str, encoding str, data u32-bytes), Channel 0x04 (id u16, schema_id
u16, topic str, message_encoding str, metadata map), Message 0x05 (channel_id u16, sequence u32,
log_time u64, publish_time u64, data...), Chunk 0x06 (start u64, end u64, uncompressed_size u64,
uncompressed_crc u32, compression str, records u64-bytes), Footer 0x02.
"""
from __future__ import annotations

import struct
import sys
from binascii import crc32
from dataclasses import dataclass, field
from pathlib import Path

MAGIC = b'\x89MCAP0\r\n'


class McapScanError(ValueError):
    """The data is not an MCAP file (bad magic or header)."""


@dataclass
class ScanResult:
    """What a scan found.

    Attributes:
        schemas: schema id -> (name, encoding, definition text).
        channels: channel id -> (topic, schema id, message encoding, metadata dict).
        messages: (log_time [ns], channel id, data) in file order.
        complete: a footer was reached (the file was closed properly).
        good_bytes: offset after the last complete top-level record.
        size: file size [bytes].
        problem: why the scan stopped early ('' if complete).
    """

    schemas: dict[int, tuple[str, str, str]] = field(default_factory=dict)
    channels: dict[int, tuple[str, int, str, dict[str, str]]] = field(default_factory=dict)
    messages: list[tuple[int, int, bytes]] = field(default_factory=list)
    complete: bool = False
    good_bytes: int = 0
    size: int = 0
    problem: str = ''


class _Body:
    """Cursor over a record body; struct.error / IndexError / ValueError on overrun."""

    def __init__(self, data: bytes | memoryview) -> None:
        self.data = data
        self.pos = 0

    def take(self, n: int) -> bytes:
        if n < 0 or self.pos + n > len(self.data):
            raise ValueError('field runs past the end of its record')
        out = bytes(self.data[self.pos:self.pos + n])
        self.pos += n
        return out

    def u16(self) -> int:
        return struct.unpack('<H', self.take(2))[0]

    def u32(self) -> int:
        return struct.unpack('<I', self.take(4))[0]

    def u64(self) -> int:
        return struct.unpack('<Q', self.take(8))[0]

    def string(self) -> str:
        return self.take(self.u32()).decode('utf8')

    def rest(self) -> bytes:
        return self.take(len(self.data) - self.pos)


def _decompress(data: bytes, compression: str, size: int) -> bytes:
    if compression == '':
        return data
    if compression == 'zstd':
        if sys.version_info >= (3, 14):  # pragma: no cover
            from compression import zstd  # noqa: PLC0415
        else:
            from backports import zstd  # noqa: PLC0415
        return zstd.decompress(data)
    if compression == 'lz4':
        from lz4.frame import decompress  # noqa: PLC0415
        return decompress(data)
    raise ValueError(f'unsupported chunk compression {compression!r}')


def _records(data: bytes | memoryview, start: int):
    """Yield (opcode, body, end offset) of complete records; stop silently at an incomplete one."""
    pos = start
    n = len(data)
    while pos + 9 <= n:
        op = data[pos]
        (length,) = struct.unpack_from('<Q', data, pos + 1)
        end = pos + 9 + length
        if end > n:
            return
        yield op, memoryview(data)[pos + 9:end], end
        pos = end


def _handle(op: int, body: memoryview, result: ScanResult) -> None:
    b = _Body(body)
    if op == 0x03:
        sid = b.u16()
        result.schemas[sid] = (b.string(), b.string(), b.take(b.u32()).decode('utf8', 'replace'))
    elif op == 0x04:
        cid, sid = b.u16(), b.u16()
        topic, encoding = b.string(), b.string()
        meta: dict[str, str] = {}
        mb = _Body(b.take(b.u32()))
        while mb.pos < len(mb.data):
            key = mb.string()
            meta[key] = mb.string()
        result.channels[cid] = (topic, sid, encoding, meta)
    elif op == 0x05:
        cid = b.u16()
        b.u32()
        log_time = b.u64()
        b.u64()
        result.messages.append((log_time, cid, b.rest()))


def scan_mcap(path: str | Path) -> ScanResult:
    """Scan ``path`` record by record, as far as it is intact.

    Raises:
        McapScanError: the file does not start with the MCAP magic and a ros2 header.
        OSError: the file cannot be read.
    """
    data = Path(path).read_bytes()
    result = ScanResult(size=len(data))
    if data[:8] != MAGIC:
        raise McapScanError('not an MCAP file (bad magic)')
    first = True
    result.good_bytes = 8
    for op, body, end in _records(data, 8):
        if first:
            if op != 0x01:
                raise McapScanError('not an MCAP file (no header record)')
            try:
                profile = _Body(body).string()
            except (ValueError, struct.error) as err:
                raise McapScanError(f'bad MCAP header: {err}') from err
            if profile != 'ros2':
                raise McapScanError(f'MCAP profile is {profile!r}, not ros2')
            first = False
            result.good_bytes = end
            continue
        try:
            if op == 0x06:
                b = _Body(body)
                b.u64(), b.u64()
                usize, crc = b.u64(), b.u32()
                compression = b.string()
                inner = _decompress(b.take(b.u64()), compression, usize)
                if len(inner) != usize or (crc and crc32(inner) != crc):
                    raise ValueError('chunk size or CRC mismatch')
                staged = ScanResult()
                staged.schemas, staged.channels = result.schemas, result.channels
                pos = 0
                for iop, ibody, iend in _records(inner, 0):
                    _handle(iop, ibody, staged)
                    pos = iend
                if pos != len(inner):
                    raise ValueError('chunk records are incomplete')
                result.messages.extend(staged.messages)
            elif op == 0x02:
                result.complete = True
                result.good_bytes = end
                break
            else:
                _handle(op, body, result)
        except (ValueError, struct.error, UnicodeDecodeError) as err:
            result.problem = (f'invalid record (opcode 0x{op:02x}) at byte '
                              f'{result.good_bytes}: {err}')
            return result
        result.good_bytes = end
    if first:
        raise McapScanError('not an MCAP file (no header record)')
    if not result.complete and not result.problem:
        result.problem = (f'no MCAP footer: file ends after {result.size} bytes, the last '
                          f'complete record ends at byte {result.good_bytes}')
    return result


def has_footer(path: str | Path) -> bool:
    """True if the file ends with the MCAP footer + magic (a properly closed file)."""
    p = Path(path)
    size = p.stat().st_size
    if size < 8 + 37:
        return False
    with p.open('rb') as f:
        f.seek(-37, 2)
        tail = f.read(37)
    return tail[-8:] == MAGIC and tail[0] == 0x02
