"""Byte links to an EV3 brick behind one interface: TCP (WiFi), serial (Bluetooth RFCOMM, pty),
USB HID.

All calls take or use finite timeouts; failures raise :class:`TransportError` subclasses only.
A transport carries whole frames: ``send(frame)`` and ``receive_frame(timeout)``.

WiFi flow (LEGO EV3 Communication Developer Kit, sec. 5; ev3_dc ``connect_wifi``): the brick
broadcasts a UDP beacon to port 3015 (``Serial-Number: ...\\r\\nPort: 5555\\r\\nName: ...\\r\\n
Protocol: EV3\\r\\n``); the host answers with one UDP datagram to the beacon's source, connects by
TCP to the announced port, sends ``GET /target?sn=<serial> VMTP1.0\\nProtocol: EV3`` and reads
``Accept:EV340\\r\\n\\r\\n``; from then on the stream carries framed direct commands.
"""
from __future__ import annotations

import abc
import re
import socket
import time
from dataclasses import dataclass
from typing import Any, Callable

from kf_board_ros.ev3.errors import (
    ProtocolError, TransportError, TransportTimeoutError, TransportUnavailableError)
from kf_board_ros.ev3.protocol import MAX_FRAME_SIZE, FrameSplitter

Clock = Callable[[], float]

EV3_USB_VENDOR_ID = 0x0694
EV3_USB_PRODUCT_ID = 0x0005
HID_REPORT_SIZE = 1024
BEACON_PORT = 3015
EV3_TCP_PORT = 5555
UNLOCK_ACCEPT = b'Accept:EV340'


class Transport(abc.ABC):
    """A frame link to one brick. Not thread safe: one owner (the link) calls it."""

    @abc.abstractmethod
    def open(self) -> None:
        """Connect (with the transport's connect timeout). Raises TransportError."""

    @abc.abstractmethod
    def close(self) -> None:
        """Disconnect; never raises, safe to call twice."""

    @property
    @abc.abstractmethod
    def is_open(self) -> bool:
        """True between a successful open() and close() / a detected failure."""

    @abc.abstractmethod
    def send(self, frame: bytes) -> None:
        """Write one frame completely. Raises TransportError (and closes) on failure."""

    @abc.abstractmethod
    def receive_frame(self, timeout: float) -> bytes:
        """Return one complete frame within ``timeout`` [s].

        Raises TransportTimeoutError when nothing complete arrived, TransportError when the link
        closed, ProtocolError when the bytes cannot be framed (then the input is flushed).
        """

    @abc.abstractmethod
    def flush_input(self) -> None:
        """Discard everything received but not yet returned (resynchronise after an error)."""

    @abc.abstractmethod
    def describe(self) -> str:
        """Human-readable endpoint, e.g. 'tcp://127.0.0.1:5555'."""


class StreamTransport(Transport):
    """Common framing over a byte stream; subclasses implement the raw reads and writes."""

    def __init__(self, clock: Clock = time.monotonic) -> None:
        self._clock = clock
        self._splitter = FrameSplitter(min_length=3)

    @abc.abstractmethod
    def _read_some(self, timeout: float) -> bytes:
        """Read at least one byte within ``timeout``; b'' on timeout; TransportError on close."""

    def receive_frame(self, timeout: float) -> bytes:
        deadline = self._clock() + timeout
        while True:
            try:
                frame = self._splitter.pop()
            except ProtocolError:
                self.flush_input()
                raise
            if frame is not None:
                return frame
            remaining = deadline - self._clock()
            if remaining <= 0.0:
                raise TransportTimeoutError(
                    f'{self.describe()}: no complete frame within {timeout * 1e3:.1f} ms '
                    f'({self._splitter.pending} bytes pending)')
            self._splitter.feed(self._read_some(remaining))

    def flush_input(self) -> None:
        self._splitter.clear()
        if self.is_open:
            try:
                while self._read_some(0.0):
                    pass
            except TransportError:
                pass


# ---------------------------------------------------------------------------------------------
# WiFi / TCP

@dataclass(frozen=True)
class Beacon:
    """A parsed EV3 WiFi beacon: serial number (12 hex digits), TCP port, brick name, protocol."""

    serial_number: str
    port: int
    name: str
    protocol: str
    address: tuple[str, int] = ('', 0)

    _PATTERN = re.compile(
        r'Serial-Number: (?P<sn>[0-9A-Fa-f]{12})\s*\r?\n'
        r'Port: (?P<port>\d{1,5})\s*\r?\n'
        r'Name: (?P<name>[^\r\n]*)\r?\n'
        r'Protocol: (?P<proto>[^\r\n]*)')

    @classmethod
    def parse(cls, datagram: bytes, address: tuple[str, int] = ('', 0)) -> Beacon:
        """Parse a beacon datagram; ProtocolError if it is not one."""
        try:
            text = datagram.decode('ascii')
        except UnicodeDecodeError as err:
            raise ProtocolError(f'beacon is not ASCII: {err}') from err
        match = cls._PATTERN.search(text)
        if match is None:
            raise ProtocolError(f'not an EV3 beacon: {datagram[:80]!r}')
        port = int(match['port'])
        if not 0 < port < 65536:
            raise ProtocolError(f'beacon announces port {port}')
        return cls(match['sn'].upper(), port, match['name'].strip(), match['proto'].strip(),
                   address)

    def to_bytes(self) -> bytes:
        """The datagram as the brick sends it."""
        return (f'Serial-Number: {self.serial_number}\r\nPort: {self.port}\r\n'
                f'Name: {self.name}\r\nProtocol: {self.protocol}\r\n').encode('ascii')


def listen_for_beacon(bind_host: str, port: int, timeout: float, serial_number: str = '',
                      clock: Clock = time.monotonic) -> Beacon:
    """Wait up to ``timeout`` [s] for a beacon (of ``serial_number`` if given) on UDP ``port``.

    Answers it with one datagram to its source, which makes the brick accept a TCP connection.
    """
    wanted = serial_number.replace(':', '').upper()
    deadline = clock() + timeout
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind((bind_host, port))
            while True:
                remaining = deadline - clock()
                if remaining <= 0:
                    raise TransportTimeoutError(
                        f'no EV3 beacon{" of " + wanted if wanted else ""} on udp '
                        f'{bind_host}:{port} '
                        f'within {timeout:.1f} s')
                sock.settimeout(remaining)
                try:
                    data, address = sock.recvfrom(1024)
                except socket.timeout:
                    continue
                try:
                    beacon = Beacon.parse(data, address)
                except ProtocolError:
                    continue                           # someone else's datagram on the port
                if wanted and beacon.serial_number != wanted:
                    continue
                sock.sendto(b' ', address)
                return beacon
    except OSError as err:
        if isinstance(err, TransportError):
            raise
        raise TransportError(f'beacon listener on udp {bind_host}:{port}: {err}') from err


class TcpTransport(StreamTransport):
    """EV3 over WiFi (or the emulator): TCP stream after the ``GET /target`` unlock.

    With ``discover`` the endpoint comes from a beacon heard on ``beacon_bind``:``beacon_port``;
    otherwise it is ``host``:``port`` directly.
    """

    def __init__(self, host: str, port: int = EV3_TCP_PORT, serial_number: str = '',
                 connect_timeout: float = 2.0, discover: bool = False, beacon_bind: str = '',
                 beacon_port: int = BEACON_PORT, clock: Clock = time.monotonic) -> None:
        super().__init__(clock)
        self.host = host
        self.port = port
        self.serial_number = serial_number.replace(':', '').upper()
        self.connect_timeout = connect_timeout
        self.discover = discover
        self.beacon_bind = beacon_bind
        self.beacon_port = beacon_port
        self._sock: socket.socket | None = None

    def describe(self) -> str:
        return f'tcp://{self.host}:{self.port}'

    @property
    def is_open(self) -> bool:
        return self._sock is not None

    def open(self) -> None:
        self.close()
        serial = self.serial_number or '0016533F0C1E'
        if self.discover:
            beacon = listen_for_beacon(self.beacon_bind, self.beacon_port, self.connect_timeout,
                                       self.serial_number, self._clock)
            self.host, self.port, serial = beacon.address[0], beacon.port, beacon.serial_number
        try:
            sock = socket.create_connection((self.host, self.port), timeout=self.connect_timeout)
        except OSError as err:
            raise TransportError(f'{self.describe()}: connect failed: {err}') from err
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.sendall(f'GET /target?sn={serial} VMTP1.0\nProtocol: EV3'.encode('ascii'))
            answer = b''
            deadline = self._clock() + self.connect_timeout
            while b'\r\n\r\n' not in answer and len(answer) < 64:
                remaining = deadline - self._clock()
                if remaining <= 0:
                    raise TransportTimeoutError(f'{self.describe()}: no unlock answer '
                                                f'(got {answer!r})')
                sock.settimeout(remaining)
                chunk = sock.recv(64 - len(answer))
                if not chunk:
                    break
                answer += chunk
            if not answer.startswith(UNLOCK_ACCEPT):
                raise TransportError(f'{self.describe()}: brick refused the unlock: {answer!r}')
        except OSError as err:
            sock.close()
            if isinstance(err, TransportError):
                raise
            raise TransportError(f'{self.describe()}: unlock failed: {err}') from err
        self._splitter.clear()
        self._splitter.feed(answer.split(b'\r\n\r\n', 1)[1] if b'\r\n\r\n' in answer else b'')
        self._sock = sock

    def close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            try:
                sock.close()
            except OSError:
                pass
        self._splitter.clear()

    def send(self, frame: bytes) -> None:
        if self._sock is None:
            raise TransportError(f'{self.describe()}: not connected')
        try:
            self._sock.settimeout(self.connect_timeout)
            self._sock.sendall(frame)
        except OSError as err:
            self.close()
            raise TransportError(f'{self.describe()}: send failed: {err}') from err

    def _read_some(self, timeout: float) -> bytes:
        if self._sock is None:
            raise TransportError(f'{self.describe()}: not connected')
        try:
            self._sock.settimeout(timeout if timeout > 0 else 0.0)
            data = self._sock.recv(4096)
        except (socket.timeout, BlockingIOError):
            return b''
        except OSError as err:
            self.close()
            raise TransportError(f'{self.describe()}: receive failed: {err}') from err
        if not data:
            self.close()
            raise TransportError(f'{self.describe()}: connection closed by the brick')
        return data


# ---------------------------------------------------------------------------------------------
# serial byte streams: Bluetooth RFCOMM (/dev/rfcomm0), pty (emulator)

class SerialTransport(StreamTransport):
    """EV3 over a serial device via pyserial: Bluetooth SPP (``rfcomm bind`` -> /dev/rfcomm0) or
    a pty."""

    def __init__(self, device: str, baudrate: int = 115200, connect_timeout: float = 2.0,
                 clock: Clock = time.monotonic) -> None:
        super().__init__(clock)
        self.device = device
        self.baudrate = baudrate
        self.connect_timeout = connect_timeout
        self._serial: Any = None

    def describe(self) -> str:
        return f'serial://{self.device}'

    @property
    def is_open(self) -> bool:
        return self._serial is not None

    def open(self) -> None:
        self.close()
        try:
            import serial   # pyserial
        except ImportError as err:
            raise TransportUnavailableError(f'pyserial is not installed: {err}') from err
        try:
            self._serial = serial.Serial(self.device, self.baudrate, timeout=0.0,
                                         write_timeout=self.connect_timeout, exclusive=True)
        except (OSError, ValueError, serial.SerialException) as err:
            raise TransportError(f'{self.describe()}: open failed: {err}') from err
        self._splitter.clear()

    def close(self) -> None:
        port, self._serial = self._serial, None
        if port is not None:
            try:
                port.close()
            except OSError:   # serial.SerialException subclasses OSError
                pass
        self._splitter.clear()

    def send(self, frame: bytes) -> None:
        import serial
        if self._serial is None:
            raise TransportError(f'{self.describe()}: not open')
        try:
            self._serial.write(frame)
        except (OSError, serial.SerialException) as err:
            self.close()
            raise TransportError(f'{self.describe()}: write failed: {err}') from err

    def _read_some(self, timeout: float) -> bytes:
        import serial
        if self._serial is None:
            raise TransportError(f'{self.describe()}: not open')
        try:
            self._serial.timeout = max(timeout, 0.0)
            waiting = self._serial.in_waiting
            return self._serial.read(max(1, waiting))
        except (OSError, serial.SerialException) as err:
            self.close()
            raise TransportError(f'{self.describe()}: read failed (device gone?): {err}') from err


# ---------------------------------------------------------------------------------------------
# USB HID

def hid_available() -> bool:
    """True when the ``hid`` module (PyPI ``hidapi``) imports."""
    try:
        import hid  # noqa: F401
    except ImportError:
        return False
    return True


class HidTransport(Transport):
    """EV3 over USB HID (VID 0x0694, PID 0x0005, 1024-byte reports) through ``hidapi``.

    Linux needs read/write access to the hidraw node, see docs/ev3.md for the udev rule.
    """

    def __init__(self, vendor_id: int = EV3_USB_VENDOR_ID, product_id: int = EV3_USB_PRODUCT_ID,
                 path: bytes | None = None, clock: Clock = time.monotonic) -> None:
        self.vendor_id = vendor_id
        self.product_id = product_id
        self.path = path
        self._clock = clock
        self._device: Any = None

    def describe(self) -> str:
        return f'usb://{self.vendor_id:04x}:{self.product_id:04x}'

    @property
    def is_open(self) -> bool:
        return self._device is not None

    def open(self) -> None:
        self.close()
        try:
            import hid
        except ImportError as err:
            raise TransportUnavailableError(
                f'USB needs the hidapi module (pip install hidapi): {err}') from err
        try:
            device = hid.device()
            if self.path is not None:
                device.open_path(self.path)
            else:
                device.open(self.vendor_id, self.product_id)
        except (OSError, IOError, ValueError) as err:
            raise TransportError(
                f'{self.describe()}: no EV3 on USB or no permission: {err}') from err
        self._device = device

    def close(self) -> None:
        device, self._device = self._device, None
        if device is not None:
            try:
                device.close()
            except (OSError, ValueError):
                pass

    def send(self, frame: bytes) -> None:
        if self._device is None:
            raise TransportError(f'{self.describe()}: not open')
        if len(frame) > HID_REPORT_SIZE:
            raise ProtocolError(f'frame of {len(frame)} bytes exceeds one HID report')
        report = b'\x00' + frame + bytes(HID_REPORT_SIZE - len(frame))   # report id 0 + payload
        try:
            written = self._device.write(report)
        except (OSError, IOError, ValueError) as err:
            self.close()
            raise TransportError(f'{self.describe()}: write failed: {err}') from err
        if written is not None and written < 0:
            self.close()
            raise TransportError(f'{self.describe()}: write failed (hidapi returned {written})')

    def receive_frame(self, timeout: float) -> bytes:
        if self._device is None:
            raise TransportError(f'{self.describe()}: not open')
        try:
            data = bytes(self._device.read(HID_REPORT_SIZE, max(1, int(timeout * 1000))))
        except (OSError, IOError, ValueError) as err:
            self.close()
            raise TransportError(f'{self.describe()}: read failed: {err}') from err
        if not data:
            raise TransportTimeoutError(
                f'{self.describe()}: no report within {timeout * 1e3:.1f} ms')
        if len(data) < 2:
            raise ProtocolError(f'HID report of {len(data)} bytes')
        length = int.from_bytes(data[:2], 'little')
        if length < 3 or length + 2 > min(len(data), MAX_FRAME_SIZE):
            raise ProtocolError(
                f'HID report with frame length {length} (report {len(data)} bytes)')
        return data[:length + 2]

    def flush_input(self) -> None:
        if self._device is None:
            return
        try:
            while self._device.read(HID_REPORT_SIZE, 1):
                pass
        except (OSError, IOError, ValueError):
            self.close()


def make_transport(kind: str, *, host: str = '127.0.0.1', port: int = EV3_TCP_PORT,
                   serial_device: str = '/dev/rfcomm0', serial_number: str = '',
                   connect_timeout: float = 2.0, discover: bool = False, beacon_bind: str = '',
                   beacon_port: int = BEACON_PORT, clock: Clock = time.monotonic) -> Transport:
    """Build the transport named ``kind`` ('tcp', 'serial', 'usb')."""
    if kind == 'tcp':
        return TcpTransport(host, port, serial_number, connect_timeout, discover, beacon_bind,
                            beacon_port, clock)
    if kind == 'serial':
        return SerialTransport(serial_device, connect_timeout=connect_timeout, clock=clock)
    if kind == 'usb':
        return HidTransport(clock=clock)
    raise ValueError(f"transport must be 'tcp', 'serial' or 'usb', got {kind!r}")
