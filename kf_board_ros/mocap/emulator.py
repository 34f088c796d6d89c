"""
NatNet emulator: a fake Motive server on loopback for tests, demos and benchmarks.

It answers NAT_CONNECT (NAT_SERVERINFO), NAT_REQUEST_MODELDEF (NAT_MODELDEF, with marker sets
to skip), NAT_KEEPALIVE, NAT_REQUEST ``FrameRate`` and NAT_DISCONNECT on its command port, and
streams NAT_FRAMEOFDATA of a chosen bitstream version at a set rate, multicast (to the group,
TTL 0: never leaves the host) or unicast (to each connected client's command socket, or its data
port), from an injected pose source.  Jitter, loss and corruption can be injected.  Requests
are read like Motive reads them (:func:`natnet.unpack_request`: trailing NULs after the declared
payload, as OptiTrack's SDK Python client sends, are ignored); keep-alives get no reply.

Host-clock ticks are realistic: frames are captured (mid-exposure) on the camera grid, one
frame period apart, ``latency`` seconds before their nominal transmit time (a late send only
delays the transmit tick), data-received lies in between, all on a host clock with its own
epoch at ``clock_frequency`` ticks/s.  When the sender falls more than ten periods behind, the
missed camera frames are skipped (frame numbers and captures stay on the grid) and counted as
lost, as an overloaded Motive drops frames.  Every sent frame's capture time on the
emulator's clock is kept in :attr:`NatNetEmulator.captures` so a test can check the client's
stamps.
"""
from __future__ import annotations

import collections
import dataclasses
import math
import random
import select
import socket
import struct
import threading
import time
from typing import Callable, Mapping, NamedTuple, Protocol, Sequence

from kf_board_ros.mocap import natnet
from kf_board_ros.mocap.errors import NatNetError, NatNetTransportError
from kf_board_ros.mocap.frames import UpAxis, check_up_axis, rep103_to_motive

CORRUPTION_MODES = ('truncate', 'header', 'count', 'nan', 'size')


class BodyPose(NamedTuple):
    """A pose given by a source: position [m], quaternion (x, y, z, w), tracking valid."""

    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    valid: bool = True


class PoseSource(Protocol):
    """Anything that gives the rigid-body poses at time t [s] since the stream started."""

    def __call__(self, t: float) -> Mapping[str, BodyPose]:
        """Poses by Motive rigid-body name (missing names are streamed as not tracked)."""
        ...


class TwinPoseSource:
    """The board twin: board at (x1, 0, 0), slider at (x2, 0, z2), REP-103, level orientation.

    stepper: a ``kf_board_ros.model.simulator.BoardStepper`` (or anything with advance(dt,
    torque), t, x1 and slider_position()); torque [N m] is the constant crank torque; the stepper
    is advanced in steps of at most max_step [s].  Time must not run backwards.
    """

    def __init__(self, stepper: object, torque: float, max_step: float = 1e-3,
                 names: tuple[str, str] = ('board', 'slider')) -> None:
        if not (math.isfinite(torque) and 0.0 < max_step <= 0.1):
            raise ValueError(f'bad twin source torque {torque} / max_step {max_step}')
        self._stepper = stepper
        self._torque = torque
        self._max_step = max_step
        self._names = names
        self._t0 = float(stepper.t)  # type: ignore[attr-defined]

    @classmethod
    def from_params(cls, params_file: str | None, torque: float | None = None) -> TwinPoseSource:
        """Build from a ROS params YAML (default: the paper's simulation values)."""
        from kf_board_ros.model.params import BoardParams, load_params  # lazy: model core
        from kf_board_ros.model.simulator import BoardStepper
        params = load_params(params_file) if params_file else BoardParams.paper_simulation()
        if torque is None:
            torque = float(params.torque)
        return cls(BoardStepper(params), torque)

    def __call__(self, t: float) -> Mapping[str, BodyPose]:
        """Advance the twin to t and return the board and slider poses."""
        s = self._stepper
        target = self._t0 + t
        while s.t < target - 1e-12:  # type: ignore[attr-defined]
            step = min(self._max_step, target - s.t)  # type: ignore[attr-defined]
            s.advance(step, self._torque)  # type: ignore[attr-defined]
        x2, z2 = s.slider_position()  # type: ignore[attr-defined]
        return {self._names[0]: BodyPose((float(s.x1), 0.0, 0.0)),  # type: ignore[attr-defined]
                self._names[1]: BodyPose((float(x2), 0.0, float(z2)))}


class SamplePoseSource:
    """Replay time-ordered pose samples (e.g. a Motive CSV take), sample-and-hold, optional loop.

    samples: {name: (times [s] ascending, poses)}; a None pose is an occluded sample.
    """

    def __init__(self, samples: Mapping[str, tuple[Sequence[float], Sequence[BodyPose | None]]],
                 loop: bool = True) -> None:
        self._samples = {k: (list(t), list(p)) for k, (t, p) in samples.items()}
        starts = [t[0] for t, _ in self._samples.values() if t]
        ends = [t[-1] for t, _ in self._samples.values() if t]
        if not starts:
            raise ValueError('pose source has no samples')
        self._start = min(starts)
        self._length = max(ends) - self._start
        self._loop = loop

    def __call__(self, t: float) -> Mapping[str, BodyPose]:
        """Poses at t [s] after the first sample (held; looped over the take's length)."""
        import bisect
        if self._loop and self._length > 0:
            t = t % self._length
        out = {}
        for name, (times, poses) in self._samples.items():
            i = bisect.bisect_right(times, self._start + t) - 1
            pose = poses[max(i, 0)]
            out[name] = pose if pose is not None else BodyPose((0.0, 0.0, 0.0), valid=False)
        return out


@dataclasses.dataclass
class EmulatorConfig:
    """Settings of the emulator (ports 0 pick free ones; times in s, rate in Hz).

    up_axis: 'y' converts the REP-103 poses of the source to Motive's Y-up (what Motive streams
    by default); 'z' streams the source's poses unchanged.  latency: capture -> transmit.
    jitter: extra random send delay, uniform in [0, jitter].  loss / corruption: probabilities
    per frame.  unicast_target: 'command' sends frames to the client's command socket (SDK
    behaviour), 'data' to (client ip, client_data_port).
    """

    version: natnet.Version = (4, 1, 0, 0)
    rate: float = 120.0
    address: str = '127.0.0.1'
    command_port: int = 0
    data_port: int = 1511
    multicast: bool = True
    multicast_group: str = '239.255.42.99'
    unicast_target: str = 'command'
    client_data_port: int = 1511
    up_axis: UpAxis = 'y'
    latency: float = 0.004
    jitter: float = 0.0
    loss: float = 0.0
    corruption: float = 0.0
    corruption_modes: tuple[str, ...] = CORRUPTION_MODES
    clock_frequency: int = 10_000_000
    keepalive_timeout: float = 10.0
    extra_sections: bool = True
    seed: int | None = None
    app_name: str = 'Motive (kf_board_ros emulator)'

    def validate(self) -> None:
        """Raise ValueError on an impossible setting."""
        natnet.check_version(tuple(self.version))  # type: ignore[arg-type]
        check_up_axis(self.up_axis)
        checks = [
            (0.0 < self.rate <= 2000.0, f'rate {self.rate} Hz outside (0, 2000]'),
            (0 <= self.command_port <= 65535 and 0 <= self.data_port <= 65535, 'bad port'),
            (0.0 <= self.latency <= 0.5, f'latency {self.latency} s outside [0, 0.5]'),
            (0.0 <= self.jitter <= 0.5, f'jitter {self.jitter} s outside [0, 0.5]'),
            (0.0 <= self.loss <= 1.0 and 0.0 <= self.corruption <= 1.0, 'bad probability'),
            (set(self.corruption_modes) <= set(CORRUPTION_MODES) and self.corruption_modes,
             f'corruption modes must be among {CORRUPTION_MODES}'),
            (self.clock_frequency > 0, 'clock frequency must be > 0'),
            (self.unicast_target in ('command', 'data'), "unicast_target: 'command' | 'data'"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)
        if self.multicast and self.data_port == 0:
            raise ValueError('multicast needs an explicit data_port')


@dataclasses.dataclass
class EmulatorStats:
    """What the emulator did."""

    frames: int = 0
    sent: int = 0
    lost: int = 0
    corrupted: int = 0
    bad_requests: int = 0
    connects: int = 0
    modeldefs: int = 0
    keepalives: int = 0


class NatNetEmulator:
    """Fake Motive server (see module doc).  Use as a context manager or start()/stop().

    bodies: Motive rigid-body names, streamed with ids 1..n in this order.
    clock: local time [s] (also the base of the captures log); sleep: blocking sleep [s].
    """

    def __init__(self, source: PoseSource, bodies: Sequence[str], config: EmulatorConfig,
                 clock: Callable[[], float] = time.time,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        config.validate()
        if not bodies or len(set(bodies)) != len(bodies):
            raise ValueError(f'bodies must be unique non-empty names, got {bodies!r}')
        self.config = config
        self.version: natnet.Version = tuple(config.version)  # type: ignore[assignment]
        self.bodies = list(bodies)
        self.source = source
        self.stats = EmulatorStats()
        self.captures: collections.OrderedDict[int, tuple[float, dict[str, BodyPose]]] = \
            collections.OrderedDict()
        self._clock = clock
        self._sleep = sleep
        self._rng = random.Random(config.seed)
        self._lock = threading.Lock()
        self._clients: dict[tuple[str, int], float] = {}
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._host_epoch = clock() - 10_000.0 * self._rng.random() - 1000.0  # > 2**32 ticks
        self._start = clock()
        self.frame_number = 1000 + int(self._rng.random() * 1000)
        try:
            self._command = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._command.bind((config.address, config.command_port))
            self._data.bind((config.address, 0))
            self._data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF,
                                  socket.inet_aton(config.address))
            self._data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
            self._data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        except OSError as err:
            self.close()
            raise NatNetTransportError(f'emulator cannot open sockets on {config.address}: '
                                       f'{err}') from err

    # -- properties ---------------------------------------------------------------------------
    @property
    def command_port(self) -> int:
        """The bound command port."""
        return self._command.getsockname()[1]

    @property
    def server_info(self) -> natnet.ServerInfo:
        """What NAT_SERVERINFO answers."""
        c = self.config
        return natnet.ServerInfo(c.app_name, (3, 1, 0, 0), self.version, c.clock_frequency,
                                 c.data_port, c.multicast, c.multicast_group)

    @property
    def clients(self) -> list[tuple[str, int]]:
        """Connected unicast clients (command socket addresses)."""
        with self._lock:
            return list(self._clients)

    def host_ticks(self, local_time: float) -> int:
        """Host-clock ticks of a local time [s]."""
        return int(round((local_time - self._host_epoch) * self.config.clock_frequency))

    # -- command channel ----------------------------------------------------------------------
    def modeldef_packet(self) -> bytes:
        """NAT_MODELDEF for the configured bodies (plus marker sets and, >= 4.1, a camera)."""
        markers = ((0.01, 0.0, 0.0), (0.0, 0.01, 0.0), (0.0, 0.0, 0.01))
        descs = [natnet.RigidBodyDescription(name, i + 1, -1, (0.0, 0.0, 0.0), markers)
                 for i, name in enumerate(self.bodies)]
        marker_sets = [(name, ('m1', 'm2', 'm3')) for name in self.bodies] + [('all', ())]
        extra = []
        if self.version >= (4, 1):
            extra.append((natnet.DatasetType.CAMERA,
                          b'Cam1\0' + struct.pack('<7f', 0, 2, 0, 0, 0, 0, 1)))
        return natnet.pack_modeldef(descs, self.version, marker_sets=marker_sets,
                                    extra_datasets=extra)

    def handle_command(self, data: bytes, source: tuple[str, int]) -> bytes | None:
        """Answer one command datagram (None: no reply)."""
        try:
            message_id, payload = natnet.unpack_request(data)
        except NatNetError:
            self.stats.bad_requests += 1
            return None
        now = self._clock()
        if message_id == natnet.MessageId.NAT_CONNECT:
            self.stats.connects += 1
            with self._lock:
                self._clients[source] = now
            return natnet.pack_server_info(self.server_info)
        if message_id == natnet.MessageId.NAT_REQUEST_MODELDEF:
            self.stats.modeldefs += 1
            return self.modeldef_packet()
        if message_id == natnet.MessageId.NAT_KEEPALIVE:
            self.stats.keepalives += 1
            with self._lock:
                if source in self._clients:
                    self._clients[source] = now
            return None
        if message_id == natnet.MessageId.NAT_DISCONNECT:
            with self._lock:
                self._clients.pop(source, None)
            return None
        if message_id == natnet.MessageId.NAT_REQUEST:
            if payload.split(b'\0', 1)[0] == b'FrameRate':
                return natnet.pack_packet(natnet.MessageId.NAT_RESPONSE,
                                          struct.pack('<f', self.config.rate))
            return natnet.pack_packet(natnet.MessageId.NAT_UNRECOGNIZED_REQUEST)
        self.stats.bad_requests += 1
        return natnet.pack_packet(natnet.MessageId.NAT_UNRECOGNIZED_REQUEST)

    def _command_loop(self) -> None:
        while not self._stop.is_set():
            readable, _, _ = select.select([self._command], [], [], 0.05)
            if not readable:
                continue
            try:
                data, source = self._command.recvfrom(65536)
            except OSError:
                continue
            reply = self.handle_command(data, source)
            if reply is not None:
                try:
                    self._command.sendto(reply, source)
                except OSError:
                    self.stats.bad_requests += 1

    # -- data channel -------------------------------------------------------------------------
    def _motive_pose(self, pose: BodyPose) -> BodyPose:
        p, q = rep103_to_motive(pose.position, pose.orientation, self.config.up_axis)
        return BodyPose(p, q, pose.valid)

    def build_frame(self, capture: float, transmit: float) -> tuple[bytes, dict[str, BodyPose]]:
        """Pack the next frame captured at local time capture, sent at transmit [s]."""
        poses = dict(self.source(capture - self._start))
        bodies = []
        for i, name in enumerate(self.bodies):
            pose = poses.get(name)
            if pose is None:
                bodies.append(natnet.RigidBodyData(i + 1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0),
                                                   0.0, False))
                continue
            m = self._motive_pose(pose)
            bodies.append(natnet.RigidBodyData(i + 1, m.position, m.orientation,
                                               0.0002 if m.valid else 0.0, m.valid))
        mid = self.host_ticks(capture)
        tx = max(self.host_ticks(transmit), mid + 2)
        received = mid + max(1, (tx - mid) * 2 // 3)
        frame = natnet.FrameOfData(
            self.frame_number, tuple(bodies), 0, 0, capture - self._start, mid, received, tx,
            int(capture) if self.version >= (4, 1) else 0, 0, 0)
        extra: dict[str, object] = {}
        if self.config.extra_sections:
            extra = {
                'marker_sets': [(name, [(0.0, 0.0, 0.0)] * 3)
                                for name in self.bodies],
                'labeled_markers': [((b.id << 16) | k, (0.0, 0.0, 0.0), 0.014, 0, 0.0001)
                                    for b in bodies for k in range(1, 4)],
            }
        return natnet.pack_frame(frame, self.version, **extra), poses  # type: ignore[arg-type]

    def corrupt(self, packet: bytes) -> bytes:
        """Damage a frame packet in a way a correct parser must detect."""
        mode = self._rng.choice(self.config.corruption_modes)
        raw = bytearray(packet)
        if mode == 'truncate':
            return bytes(raw[:self._rng.randrange(0, len(raw) - 1)])
        if mode == 'header':
            struct.pack_into('<H', raw, 2, (len(raw) - 4 + 1 + self._rng.randrange(100)) & 0xFFFF)
            return bytes(raw)
        if mode == 'count':  # marker-set count absurd
            struct.pack_into('<i', raw, 8, 0x7FFF0000)
            return bytes(raw)
        if mode == 'size' and self.version >= (4, 1):  # marker-set byte size wrong
            struct.pack_into('<i', raw, 12, struct.unpack_from('<i', raw, 12)[0] + 3)
            return bytes(raw)
        # nan (also 'size' below 4.1): find the first rigid body x by re-packing with NaN
        message_id, payload = natnet.unpack_packet(packet)
        frame = natnet.unpack_frame(payload, self.version)
        bodies = list(frame.rigid_bodies)
        b0 = bodies[0]
        bodies[0] = b0._replace(position=(float('nan'),) + b0.position[1:], tracking_valid=True,
                                orientation=(0.0, 0.0, 0.0, 1.0))
        return natnet.pack_frame(frame._replace(rigid_bodies=tuple(bodies)), self.version)

    def _targets(self) -> list[tuple[socket.socket, tuple[str, int]]]:
        c = self.config
        if c.multicast:
            return [(self._data, (c.multicast_group, c.data_port))]
        now = self._clock()
        with self._lock:
            for addr, seen in list(self._clients.items()):
                if now - seen > c.keepalive_timeout:
                    del self._clients[addr]
            clients = list(self._clients)
        if c.unicast_target == 'command':
            return [(self._command, addr) for addr in clients]
        return [(self._data, (addr[0], c.client_data_port)) for addr in clients]

    def step(self, now: float) -> None:
        """Capture, build and send one frame (now = nominal send time on the local clock)."""
        c = self.config
        self.frame_number += 1
        self.stats.frames += 1
        if c.jitter > 0.0:
            self._sleep(self._rng.uniform(0.0, c.jitter))
        transmit = max(self._clock(), now)
        capture = now - c.latency
        packet, poses = self.build_frame(capture, transmit)
        if self._rng.random() < c.loss:
            self.stats.lost += 1
            return
        if self._rng.random() < c.corruption:
            packet = self.corrupt(packet)
            self.stats.corrupted += 1
        else:
            self.captures[self.frame_number] = (capture, poses)
            while len(self.captures) > 100_000:
                self.captures.popitem(last=False)
        for sock, addr in self._targets():
            try:
                sock.sendto(packet, addr)
                self.stats.sent += 1
            except OSError:
                self.stats.bad_requests += 1

    def _stream_loop(self) -> None:
        period = 1.0 / self.config.rate
        next_time = self._clock()
        while not self._stop.is_set():
            self.step(next_time)
            next_time += period
            delay = next_time - self._clock()
            if delay < -10 * period:  # fell far behind (suspended): skip the missed frames
                missed = int(-delay / period)
                next_time += missed * period
                self.frame_number += missed
                self.stats.frames += missed
                self.stats.lost += missed
            elif delay > 0:
                self._stop.wait(delay)

    # -- lifecycle ----------------------------------------------------------------------------
    def start(self, stream: bool = True) -> NatNetEmulator:
        """Start the command thread and (stream=True) the frame thread."""
        self._stop.clear()
        loops = [self._command_loop] + ([self._stream_loop] if stream else [])
        for loop in loops:
            thread = threading.Thread(target=loop, name=f'natnet-emulator-{loop.__name__}',
                                      daemon=True)
            thread.start()
            self._threads.append(thread)
        return self

    def stop(self) -> None:
        """Stop the threads (sockets stay open until close())."""
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=2.0)
        self._threads = []

    def close(self) -> None:
        """Stop and close the sockets."""
        self.stop()
        for name in ('_command', '_data'):
            sock = getattr(self, name, None)
            if sock is not None:
                sock.close()

    def __enter__(self) -> NatNetEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
