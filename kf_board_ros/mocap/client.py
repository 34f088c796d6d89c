"""
NatNet client: handshake, model definitions, frames -> time-stamped REP-103 pose samples.

Split in three parts so each is testable alone:

* :class:`CaptureClock` maps Motive host-clock times to the local clock (min-delay offset).
* :class:`NatNetSession` is the protocol state machine without I/O: it says what to send
  (connect until NAT_SERVERINFO, model definitions until NAT_MODELDEF and again when Motive
  flags changed models, keep-alives in unicast) and turns received datagrams into
  :class:`PoseSample` s, counting every drop in :class:`ClientStats`.  It trusts nothing: with
  ``server`` set, only datagrams from the server's address count (server info and model
  definitions only from its command port, and only as the answer to a request of ours);
  server info with an implausible clock frequency is refused; every parsed frame passes the
  :class:`~kf_board_ros.mocap.guard.StreamGuard` (frame number, host ticks and body motion
  consistent with the stream so far) before anything is adopted; a run of malformed frames or
  a confirmed stream discontinuity re-requests the server description.
* :class:`UdpTransport` owns the sockets: the command socket (bound to local_address, an
  ephemeral port; unicast frames come back to it) and the data socket (port data_port, joined
  to the multicast group in multicast mode).  Frames are accepted on both.

Stamps are capture times: the camera mid-exposure host tick, divided by the host clock
frequency, mapped to the local clock.  The mapping offset is the minimum over frames of
(local arrival time - host transmit time), i.e. network delay is filtered out, never the
arrival time of a frame itself (mocap_optitrack PR #65 does the same with fTimestamp).
"""
from __future__ import annotations

import dataclasses
import errno
import select
import socket
from typing import Callable, NamedTuple

from kf_board_ros.mocap import guard as _guard
from kf_board_ros.mocap import natnet
from kf_board_ros.mocap.errors import NatNetError, NatNetTransportError
from kf_board_ros.mocap.frames import UpAxis, check_up_axis, motive_to_rep103
from kf_board_ros.mocap.guard import FrameFacts, GuardLimits, StreamGuard

Clock = Callable[[], float]
"""A clock callable returning seconds (the local time base the stamps are expressed in)."""

Address = tuple[str, int]
"""An IPv4 (address, port)."""

#: A frame whose reported system latency (transmit - mid-exposure) exceeds this is corrupt [s].
MAX_SYSTEM_LATENCY = 1.0
#: Plausible host clock frequencies [ticks/s] (Windows' QueryPerformanceFrequency: 3.58 MHz
#: ACPI, 10 MHz, or a few GHz TSC); anything else in NAT_SERVERINFO is refused.
MIN_CLOCK_FREQUENCY = 1.0e3
MAX_CLOCK_FREQUENCY = 1.0e11
#: This many consecutive malformed frames from the server re-request the server description
#: (the bitstream version may have changed).
MALFORMED_RESYNC = 10

#: Reasons a datagram is rejected (the keys of ClientStats.rejected).
FOREIGN_SOURCE = 'foreign_source'
UNSOLICITED = 'unsolicited'
IMPLAUSIBLE_SERVER_INFO = 'implausible_server_info'
MALFORMED = 'malformed'
DUPLICATE = _guard.DUPLICATE
NO_SERVER_INFO = 'no_server_info'
REJECT_REASONS = (FOREIGN_SOURCE, UNSOLICITED, IMPLAUSIBLE_SERVER_INFO, MALFORMED, DUPLICATE,
                  _guard.FRAME_JUMP, _guard.TICK_JUMP, _guard.IMPLAUSIBLE_MOTION,
                  NO_SERVER_INFO)


class PoseSample(NamedTuple):
    """One rigid-body pose in REP-103 axes.

    stamp: capture time on the local clock [s]; position [m]; orientation quaternion
    (x, y, z, w); mean_error: Motive's mean marker error [m]; frame: Motive frame number.
    """

    name: str
    stamp: float
    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]
    mean_error: float
    frame: int


class CaptureClock:
    """Map host-clock seconds to local-clock seconds with a min-delay offset filter.

    Each frame gives a sample local_arrival - host_transmit = offset + network delay >= offset.
    The estimate is the running minimum, allowed to creep up by drift_allowance [s/s] so that a
    local clock running faster than the host's is followed.  A sample more than max_step [s]
    below the estimate is held until the next frame confirms it (then the smaller of the two
    drops is taken): one forged or bit-flipped frame cannot shift the stamps of later frames.
    """

    def __init__(self, drift_allowance: float = 20e-6, max_step: float = 2e-3) -> None:
        if not 0.0 <= drift_allowance < 1e-2:
            raise ValueError(f'drift_allowance {drift_allowance} outside [0, 0.01)')
        if not 0.0 < max_step <= 1.0:
            raise ValueError(f'max_step {max_step} outside (0, 1]')
        self._drift = drift_allowance
        self._max_step = max_step
        self._offset: float | None = None
        self._pending: float | None = None
        self._last_arrival = 0.0

    @property
    def offset(self) -> float | None:
        """Current estimate of local minus host time [s], None before the first frame."""
        return self._offset

    def reset(self) -> None:
        """Forget the offset (new server, restarted host clock)."""
        self._offset = None
        self._pending = None

    def observe(self, host_transmit: float, local_arrival: float) -> None:
        """Feed one frame: its host transmit time and its local arrival time [s]."""
        sample = local_arrival - host_transmit
        if self._offset is None:
            self._offset = sample
        else:
            leaked = self._offset + self._drift * max(0.0, local_arrival - self._last_arrival)
            if sample >= leaked - self._max_step:
                self._offset = min(leaked, sample)
                self._pending = None
            elif self._pending is None:  # a sudden drop: wait for the next frame to agree
                self._offset = leaked
                self._pending = sample
            else:
                self._offset = max(self._pending, sample)
                self._pending = None
        self._last_arrival = local_arrival

    def to_local(self, host_time: float) -> float:
        """Local-clock time of a host time [s] (observe() must have been called)."""
        if self._offset is None:
            raise RuntimeError('CaptureClock.to_local before any observe()')
        return host_time + self._offset


@dataclasses.dataclass
class ClientStats:
    """Counters of a NatNet session (all since creation).

    rejected: dropped datagrams by reason (REJECT_REASONS); malformed, duplicates and
    waiting_for_server_info are also kept as fields of their own.
    """

    @property
    def rejected_total(self) -> int:
        """All rejected datagrams."""
        return sum(self.rejected.values())

    packets: int = 0
    frames: int = 0
    malformed: int = 0
    lost: int = 0
    duplicates: int = 0
    waiting_for_server_info: int = 0
    unnamed_bodies: int = 0
    invalid_bodies: int = 0
    stream_resets: int = 0
    server_info_requests: int = 0
    server_changes: int = 0
    rejected: dict[str, int] = dataclasses.field(
        default_factory=lambda: dict.fromkeys(REJECT_REASONS, 0))
    last_frame_number: int | None = None
    last_latency: float | None = None
    last_error: str = ''
    bodies_seen: set[str] = dataclasses.field(default_factory=set)


class NatNetSession:
    """The client side of NatNet without sockets (see module doc).

    up_axis: what Motive streams ('y' default, converted to Z-up; 'z' passes through).
    multicast: False sends keep-alives every keepalive_interval [s].
    retry_interval [s]: how often connect / model-definition requests are repeated until
    answered.  server: (address, command port) of Motive; datagrams from anywhere else are
    rejected (None: no source check, for feeding packets by hand).  limits: the stream guard's.
    """

    def __init__(self, *, up_axis: UpAxis = 'y', multicast: bool = True,
                 client_name: str = 'kf_board_ros',
                 requested_version: natnet.Version = (4, 1, 0, 0),
                 retry_interval: float = 1.0, keepalive_interval: float = 1.0,
                 capture_clock: CaptureClock | None = None, server: Address | None = None,
                 limits: GuardLimits | None = None) -> None:
        self.up_axis = check_up_axis(up_axis)
        if retry_interval <= 0 or keepalive_interval <= 0:
            raise ValueError('retry and keep-alive intervals must be > 0')
        self.multicast = multicast
        self.client_name = client_name
        self.requested_version = requested_version
        self.retry_interval = retry_interval
        self.keepalive_interval = keepalive_interval
        self.clock = capture_clock or CaptureClock()
        self.stats = ClientStats()
        self.server = None if server is None else (str(server[0]), int(server[1]))
        self.guard = StreamGuard(limits)
        self.server_info: natnet.ServerInfo | None = None
        self.names: dict[int, str] | None = None
        self._next_connect = float('-inf')
        self._next_modeldef = float('-inf')
        self._next_keepalive = float('-inf')
        self._want_info = True
        self._awaiting_info = False
        self._want_modeldef = True
        self._awaiting_modeldef = False
        self._malformed_run = 0

    @property
    def ready(self) -> bool:
        """True once server info and model definitions are known."""
        return self.server_info is not None and self.names is not None

    def outgoing(self, now: float) -> list[bytes]:
        """Packets to send to the server's command port at local time now [s]."""
        out = []
        if self._want_info and now >= self._next_connect:
            out.append(natnet.pack_connect(self.client_name, self.requested_version))
            self._next_connect = now + self.retry_interval
            self._awaiting_info = True
        if self.server_info is None:
            return out
        if self._want_modeldef and now >= self._next_modeldef:
            out.append(natnet.pack_request_modeldef())
            self._next_modeldef = now + self.retry_interval
            self._awaiting_modeldef = True
        if not self.multicast and now >= self._next_keepalive:
            out.append(natnet.pack_keepalive())
            self._next_keepalive = now + self.keepalive_interval
        return out

    def request_server_description(self) -> None:
        """Ask again for server info and model definitions (the stream looks inconsistent).

        At most one request per retry interval: a flood of garbage cannot turn the client
        into a request amplifier against Motive.
        """
        if self._want_info:
            return
        self._want_info = self._want_modeldef = True
        self._next_connect = self._next_modeldef = float('-inf')
        self.stats.server_info_requests += 1

    def _reject(self, reason: str, message: str) -> list[PoseSample]:
        stats = self.stats
        stats.rejected[reason] = stats.rejected.get(reason, 0) + 1
        if reason == MALFORMED:
            stats.malformed += 1
        elif reason == DUPLICATE:
            stats.duplicates += 1
        elif reason == NO_SERVER_INFO:
            stats.waiting_for_server_info += 1
        stats.last_error = f'{reason}: {message}'
        return []

    def handle(self, data: bytes, arrival: float,
               source: Address | None = None) -> list[PoseSample]:
        """Process one datagram from source that arrived at local time arrival [s].

        Returns its poses.  Rejected datagrams (foreign, unsolicited, implausible, malformed)
        are counted in stats.rejected by reason, yield nothing and change nothing that is
        published (a run of malformed frames from the server re-requests its description).
        """
        self.stats.packets += 1
        server = self.server
        if server is not None and (source is None or source[0] != server[0]):
            return self._reject(FOREIGN_SOURCE, f'datagram from {source}, not from the server '
                                                f'{server[0]}')
        try:
            message_id, payload = natnet.unpack_packet(data)
            if message_id == natnet.MessageId.NAT_FRAMEOFDATA:
                return self._handle_frame(payload, arrival)
            if message_id in (natnet.MessageId.NAT_SERVERINFO, natnet.MessageId.NAT_MODELDEF):
                if server is not None and source is not None and source[1] != server[1]:
                    return self._reject(FOREIGN_SOURCE, f'message {message_id} from port '
                                                        f'{source[1]}, not the command port')
                if message_id == natnet.MessageId.NAT_SERVERINFO:
                    return self._handle_server_info(payload)
                return self._handle_modeldef(payload)
            if message_id in (natnet.MessageId.NAT_RESPONSE, natnet.MessageId.NAT_MESSAGESTRING,
                              natnet.MessageId.NAT_UNRECOGNIZED_REQUEST,
                              natnet.MessageId.NAT_ECHORESPONSE):
                return []
            raise NatNetError(f'unexpected message id {message_id}')
        except NatNetError as err:
            return self._reject(MALFORMED, str(err))

    def _handle_server_info(self, payload: bytes) -> list[PoseSample]:
        info = natnet.unpack_server_info(payload)
        if not self._awaiting_info:
            if info == self.server_info:  # a late answer to an earlier retry
                return []
            return self._reject(UNSOLICITED, 'server info we did not ask for')
        if not MIN_CLOCK_FREQUENCY <= info.clock_frequency <= MAX_CLOCK_FREQUENCY:
            return self._reject(IMPLAUSIBLE_SERVER_INFO,
                                f'host clock frequency {info.clock_frequency} Hz')
        if self.server_info is not None and info != self.server_info:
            self.stats.server_changes += 1
            self.names = None
            self._want_modeldef = True
            self._next_modeldef = float('-inf')
            self.clock.reset()
            self.guard.reset()
            self.stats.last_frame_number = None
        self.server_info = info
        self._want_info = self._awaiting_info = False
        return []

    def _handle_modeldef(self, payload: bytes) -> list[PoseSample]:
        if self.server_info is None:
            raise NatNetError('model definitions before server info')
        if not self._awaiting_modeldef:
            return self._reject(UNSOLICITED, 'model definitions we did not ask for')
        bodies = natnet.unpack_modeldef(payload, self.server_info.natnet_version)
        self.names = {b.id: b.name for b in bodies}
        self._want_modeldef = self._awaiting_modeldef = False
        return []

    def _parse_frame(self, payload: bytes, info: natnet.ServerInfo
                     ) -> tuple[natnet.FrameOfData, float, float]:
        """The frame and its host capture and transmit times [s]; NatNetError if malformed."""
        frame = natnet.unpack_frame(payload, info.natnet_version)
        mid, received, transmit = (frame.mid_exposure_ticks, frame.data_received_ticks,
                                   frame.transmit_ticks)
        if mid and transmit:
            if not mid <= received <= transmit:
                raise NatNetError(f'frame {frame.frame_number}: host ticks out of order '
                                  f'({mid}, {received}, {transmit})')
            host_capture = mid / info.clock_frequency
            host_transmit = transmit / info.clock_frequency
        else:  # servers without host ticks: software timestamp for both
            host_capture = host_transmit = frame.timestamp
        latency = host_transmit - host_capture
        if not 0.0 <= latency <= MAX_SYSTEM_LATENCY:
            raise NatNetError(f'frame {frame.frame_number}: system latency {latency} s')
        return frame, host_capture, host_transmit

    def _handle_frame(self, payload: bytes, arrival: float) -> list[PoseSample]:
        info = self.server_info
        if info is None:
            return self._reject(NO_SERVER_INFO, 'frame before server info')
        try:
            frame, host_capture, host_transmit = self._parse_frame(payload, info)
        except NatNetError:
            self._malformed_run += 1
            if self._malformed_run >= MALFORMED_RESYNC:
                self._malformed_run = 0
                self.request_server_description()
            raise
        self._malformed_run = 0
        stats = self.stats
        facts = FrameFacts(frame.frame_number, host_capture, host_transmit, arrival,
                           {rb.id: rb.position for rb in frame.rigid_bodies
                            if rb.tracking_valid})
        verdict = self.guard.check(facts, self.clock.offset)
        if verdict == _guard.RESYNC:
            stats.stream_resets += 1
            self.clock.reset()
            self.request_server_description()
        elif verdict != _guard.ACCEPT:
            return self._reject(verdict, f'frame {frame.frame_number} (last accepted '
                                         f'{stats.last_frame_number})')
        else:
            last = stats.last_frame_number
            if last is not None and frame.frame_number - last > 1:
                stats.lost += frame.frame_number - last - 1
        latency = host_transmit - host_capture
        stats.frames += 1
        stats.last_frame_number = frame.frame_number
        stats.last_latency = latency
        if frame.models_changed:
            self._want_modeldef = True
            self._next_modeldef = float('-inf')
        self.clock.observe(host_transmit, arrival)
        stamp = self.clock.to_local(host_capture)
        names = self.names
        samples = []
        for rb in frame.rigid_bodies:
            if not rb.tracking_valid:
                stats.invalid_bodies += 1
                continue
            name = names.get(rb.id) if names is not None else None
            if name is None:
                stats.unnamed_bodies += 1
                continue
            position, orientation = motive_to_rep103(rb.position, rb.orientation, self.up_axis)
            stats.bodies_seen.add(name)
            samples.append(PoseSample(name, stamp, position, orientation, rb.mean_error,
                                      frame.frame_number))
        return samples


class UdpTransport:
    """The client's two UDP sockets (command + data), loopback or LAN.

    multicast: join multicast_group on local_address and receive frames on data_port;
    unicast: the data socket is bound to (local_address, data_port) as well (some servers send
    there), and frames sent back to the command socket are received too.  data_port 0 in
    unicast picks a free port.
    """

    def __init__(self, *, server_address: str, local_address: str, multicast: bool,
                 multicast_group: str = '239.255.42.99', command_port: int = 1510,
                 data_port: int = 1511, clock: Clock) -> None:
        self.server = (server_address, command_port)
        self._clock = clock
        self._sockets: list[socket.socket] = []
        try:
            command = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._sockets.append(command)
            command.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            command.bind((local_address, 0))
            data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._sockets.append(data)
            data.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            data.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            if multicast:
                data.bind((multicast_group, data_port))
                mreq = socket.inet_aton(multicast_group) + socket.inet_aton(local_address)
                data.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
            else:
                data.bind((local_address, data_port))
            for sock in self._sockets:
                sock.setblocking(False)
        except OSError as err:
            self.close()
            raise NatNetTransportError(
                f'cannot open NatNet sockets (local {local_address}, data port {data_port}, '
                f'{"multicast " + multicast_group if multicast else "unicast"}): {err}') from err
        self.command_address = command.getsockname()
        self.data_address = data.getsockname()

    def send(self, packet: bytes) -> None:
        """Send a packet to the server's command port."""
        try:
            self._sockets[0].sendto(packet, self.server)
        except OSError as err:
            raise NatNetTransportError(f'cannot send to {self.server}: {err}') from err

    def receive(self, timeout: float) -> list[tuple[bytes, float, Address]]:
        """Wait up to timeout [s]; return every pending datagram with its local arrival time
        and its sender's address."""
        if not self._sockets:
            raise NatNetTransportError('transport is closed')
        readable, _, _ = select.select(self._sockets, [], [], max(0.0, timeout))
        out = []
        for sock in readable:
            while True:
                try:
                    data, source = sock.recvfrom(65536)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError as err:  # e.g. ICMP port unreachable surfacing on the socket
                    if err.errno == errno.ECONNREFUSED:  # server not up yet
                        break
                    raise NatNetTransportError(f'receive failed: {err}') from err
                out.append((data, self._clock(), source))
        return out

    def close(self) -> None:
        """Close both sockets (idempotent)."""
        for sock in self._sockets:
            sock.close()
        self._sockets = []


class NatNetClient:
    """A session driven over a transport: call poll() in a loop.

    A session without a server address is given the transport's (address, command port), so
    datagrams from any other sender are rejected.
    """

    def __init__(self, session: NatNetSession, transport: UdpTransport, clock: Clock) -> None:
        if session.server is None:
            session.server = transport.server
        self.session = session
        self.transport = transport
        self._clock = clock

    @property
    def stats(self) -> ClientStats:
        """The session's counters."""
        return self.session.stats

    def poll(self, timeout: float) -> list[PoseSample]:
        """Send what is due, wait up to timeout [s] for datagrams, return their poses."""
        for packet in self.session.outgoing(self._clock()):
            self.transport.send(packet)
        samples: list[PoseSample] = []
        for data, arrival, source in self.transport.receive(timeout):
            samples.extend(self.session.handle(data, arrival, source))
        return samples

    def close(self) -> None:
        """Close the transport."""
        self.transport.close()
