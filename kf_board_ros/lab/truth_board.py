"""The hidden truth board: one simulation behind an EV3 emulator and a NatNet emulator.

``python -m kf_board_ros.lab.truth_board --truth FILE [options]`` serves, in one process:

* a virtual EV3 brick (``kf_board_ros.ev3.emulator.VirtualBrick`` + ``TcpEndpoint``): the
  crank motor of the truth board, over TCP on loopback (the WiFi protocol motor_driver_node's
  ev3 back end speaks);
* a fake Motive (``kf_board_ros.mocap.emulator.NatNetEmulator``): the board's and the
  slider's marker poses of the same truth, NatNet 4.1 on loopback (multicast by default).

Why one process: the two emulators must see ONE board. The crank torque reaches the plant only
through the brick (the power the driver sets), and the poses must come from the very state
that torque produced; two processes would each integrate their own board. So the lab hosts
both servers around one ``BoardStepper`` (wrapped by :class:`TruthPlant`, which keeps a short
history so the mocap can report the pose at its capture time, with the truth's
``sensor_latency`` and marker offsets and noise), using the emulators' library classes.

Pulley calibration takes (paper Eq. 20-21, ``--pulley-masses``): each SIGUSR1 locks the crank
and lets the next hanging mass pull the board along +x (:class:`PulleyTake`); the mocap then
shows the pulled board, ``pulley take N: W kg`` and ``pulley take N done`` are printed. SIGUSR2
repeats the last take's mass (an experimenter repeating a take the recording spoilt).

A board turned around (``--heading -1``, the take that separates a floor slope from a
direction-dependent friction): the same board on the same floor, walking along -x of the
mocap frame. The plant runs with the floor slope as the turned board meets it (the truth's
``floor_slope`` is along the lab's +x: in the turned board's frame it has the opposite sign;
a friction asymmetry is the board's own and stays), and the mocap shows the board and slider
rotated by pi about z (x, y mirrored, yaw pi). Pulley takes pull along the board's forward
direction either way.

Output lines (for the lab supervisor): ``ev3 tcp HOST:PORT``, ``natnet command port N data
port P group G``, then ``ready``. Runs until SIGINT/SIGTERM.
"""
from __future__ import annotations

import argparse
import bisect
import collections
import math
import random
import signal
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from kf_board_ros.lab.errors import LabError, TruthError
from kf_board_ros.lab.truth import LabHardware, Truth, load_truth

Clock = Callable[[], float]


#: pulley take requests (SIGUSR1: the next mass; SIGUSR2: the last take's mass again)
NEXT_MASS, SAME_MASS = 1, 2


class TruthPlant:
    """The truth's BoardStepper as the EV3 emulator's plant, with a pose history.

    Args:
        stepper: ``BoardStepper`` of the truth (its motor_torque_speed includes the motor's
            back-EMF slope, see VirtualBrick).
        origin: clock time [s] of the stepper's t = 0.
        history: seconds of (t, x1, x2, z2) kept for the mocap.
    Thread safety: the brick's lock serialises advance(); ``pose_at`` takes the history lock.
    """

    def __init__(self, stepper: Any, origin: float, history: float = 5.0,
                 substep: float = 1e-3, max_speed: float = 2.0) -> None:
        self.stepper = stepper
        self.max_speed = max_speed
        self.origin = origin
        self._lock = threading.Lock()
        size = int(history / substep) + 16
        self._t: collections.deque[float] = collections.deque(maxlen=size)
        self._x: collections.deque[tuple[float, float, float]] = collections.deque(maxlen=size)
        self._record()

    @property
    def theta(self) -> float:
        """Crank angle [rad]."""
        return float(self.stepper.theta)

    @property
    def omega(self) -> float:
        """Crank rate [rad/s]."""
        return float(self.stepper.omega)

    def advance(self, dt: float, torque: float) -> None:
        """Integrate ``dt`` [s] at crank torque [N m] (ValueError/RuntimeError from the core).

        A board faster than ``max_speed`` [m/s] (ten times what this board can walk) is a
        failed simulation, not a measurement: RuntimeError (the brick then freezes the crank
        and the process exits with the reason).
        """
        self.stepper.advance(dt, torque)
        self._record()
        if not abs(self.stepper.v) <= self.max_speed:
            raise RuntimeError(f'the truth board runs away: v = {self.stepper.v:.3f} m/s at '
                               f't = {self.stepper.t:.3f} s (a model core failure)')

    def _record(self) -> None:
        x2, z2 = self.stepper.slider_position()
        with self._lock:
            self._t.append(self.origin + float(self.stepper.t))
            self._x.append((float(self.stepper.x1), float(x2), float(z2)))

    def pose_at(self, t: float) -> tuple[float, float, float]:
        """(x1, x2, z2) [m] at clock time ``t`` [s], linear between recorded substeps
        (held at the ends of the history)."""
        with self._lock:
            times = list(self._t)
            states = list(self._x)
        i = bisect.bisect_right(times, t)
        if i <= 0:
            return states[0]
        if i >= len(times):
            return states[-1]
        t0, t1 = times[i - 1], times[i]
        w = (t - t0) / (t1 - t0) if t1 > t0 else 1.0
        a, b = states[i - 1], states[i]
        return (a[0] + w * (b[0] - a[0]), a[1] + w * (b[1] - a[1]), a[2] + w * (b[2] - a[2]))


class PulleyTake:
    """A calibration take (paper Eq. 20-21) on the truth board, at clock times [s].

    The crank is locked; a mass ``hanging_mass`` [kg] on a string over a pulley pulls the board
    along +x from ``release`` for ``pull`` seconds (the exact motion of the truth's point mass:
    Coulomb and viscous friction, floor slope, wheel inertia, static friction to break away,
    kf_board_ros.ident.calibration.pulley_motion); then the mass lands, the string goes slack
    and the board coasts to rest under friction. Raises TruthError if the mass cannot break the
    static friction.
    """

    def __init__(self, params: Any, hanging_mass: float, release: float, pull: float) -> None:
        from kf_board_ros.ident.calibration import pull_friction, pulley_motion
        from kf_board_ros.ident.errors import CalibrationError
        if not pull > 0:
            raise TruthError(f'pulley take: pull must be > 0 s, got {pull!r}')
        self.params, self.hanging_mass = params, hanging_mass
        self.release, self.pull = release, pull
        self._motion = pulley_motion
        h = 1e-5
        try:
            before, x_land, after = pulley_motion(params, hanging_mass, [pull - h, pull, pull + h])
        except CalibrationError as err:
            raise TruthError(f'pulley take: {err}') from err
        self.x_land, self.v_land = float(x_land), float(after - before) / (2 * h)
        inertial = params.M + params.m + params.wheel_inertia
        self.decel = max(pull_friction(params) / inertial, 1e-3)
        self.tau = inertial / params.viscous_friction if params.viscous_friction > 0 else math.inf
        if math.isinf(self.tau):
            self.coast = self.v_land / self.decel
        else:
            self.coast = self.tau * math.log(1.0 + self.v_land / (self.decel * self.tau))

    @property
    def end(self) -> float:
        """Clock time [s] the board is at rest again."""
        return self.release + self.pull + self.coast

    def displacement(self, t: float) -> float:
        """Board displacement [m] at clock time ``t`` [s] since the take began (0 before)."""
        s = t - self.release
        if s <= self.pull:
            return float(self._motion(self.params, self.hanging_mass, [s])[0])
        c = min(s - self.pull, self.coast)
        if math.isinf(self.tau):
            return self.x_land + self.v_land * c - 0.5 * self.decel * c * c
        a, tau = self.decel, self.tau
        return (self.x_land + (self.v_land + a * tau) * tau * (1.0 - math.exp(-c / tau))
                - a * tau * c)


class TruthPoseSource:
    """NatNet pose source: the truth's marker poses at a capture time.

    ``advance(now)`` brings the brick (and plant) up to clock time ``now`` first, so the board
    moves even between EV3 commands. The pose of capture time c is the truth's at
    c - ``latency`` (the truth's sensor_latency: mocap stamps lag the true time), markers at
    constant offsets [m] from the model points, Gaussian ``noise`` [m] per axis.
    ``origin``: clock time of the emulator's stream start (its t = 0).
    """

    def __init__(self, plant: TruthPlant, advance: Callable[[float], None], latency: float,
                 hardware: LabHardware, rng: random.Random, origin: float = 0.0,
                 heading: int = 1) -> None:
        if heading not in (1, -1):
            raise TruthError(f'heading must be +1 or -1, got {heading!r}')
        self.heading = heading
        self.plant = plant
        self.advance = advance
        self.latency = latency
        self.hw = hardware
        self.rng = rng
        self.origin = origin
        self.calls = 0
        # (the pulley take, the pose it started from), one object so a reader in the mocap
        # thread never sees a new take with an old start
        self._take: tuple[PulleyTake, tuple[float, float, float]] | None = None

    def start_take(self, take: PulleyTake, pose: tuple[float, float, float]) -> None:
        """From now on report the pulley take ``take`` starting from ``pose`` (x1, x2, z2)."""
        self._take = (take, pose)

    def pose_at(self, t: float) -> tuple[float, float, float]:
        """True (x1, x2, z2) [m] at clock time ``t`` [s]: the plant's, or once a pulley take
        has begun the take's (crank locked: board and slider move together)."""
        current = self._take
        if current is None:
            return self.plant.pose_at(t)
        take, (x1, x2, z2) = current
        dx = take.displacement(t)
        return x1 + dx, x2 + dx, z2

    def __call__(self, t: float) -> Mapping[str, Any]:
        from kf_board_ros.mocap.emulator import BodyPose
        capture = self.origin + t
        self.advance(capture)
        x1, x2, z2 = self.pose_at(capture - self.latency)
        self.calls += 1
        n = self.hw.mocap_noise
        bo, so = self.hw.board_marker_offset, self.hw.slider_marker_offset

        def noisy(p: Sequence[float]) -> tuple[float, float, float]:
            if n <= 0:
                return (float(p[0]), float(p[1]), float(p[2]))
            x, y, z = (float(v) + self.rng.gauss(0.0, n) for v in p)
            return (x, y, z)
        if self.heading > 0:
            return {'board': BodyPose(noisy((x1 + bo[0], bo[1], bo[2]))),
                    'slider': BodyPose(noisy((x2 + so[0], so[1], z2 + so[2])))}
        # turned around: the board frame rotated by pi about z in the mocap frame
        turned = (0.0, 0.0, 1.0, 0.0)
        return {'board': BodyPose(noisy((-(x1 + bo[0]), -bo[1], bo[2])), turned),
                'slider': BodyPose(noisy((-(x2 + so[0]), -so[1], z2 + so[2])), turned)}


class TruthBoard:
    """Both emulators around one truth board (see module doc).

    Args:
        truth: the hidden board and the lab hardware.
        clock: monotonic time [s], shared by the brick and the mocap.
        host: loopback address to serve on.
        ev3_port: TCP port of the brick (0 = pick a free one).
        natnet_command_port: UDP command port of the fake Motive (0 = pick).
        data_port: NatNet multicast data port; multicast / multicast_group as Motive's.
        heading: +1, or -1 for the board turned around (see module doc).
    """

    def __init__(self, truth: Truth, clock: Clock = time.monotonic, host: str = '127.0.0.1',
                 ev3_port: int = 0, natnet_command_port: int = 0, data_port: int = 1511,
                 multicast: bool = True, multicast_group: str = '239.255.42.99',
                 serial_number: str = '0016533F0C1E', heading: int = 1) -> None:
        from kf_board_ros.ev3.emulator import TcpEndpoint, VirtualBrick
        from kf_board_ros.ev3.motor import DcMotorModel
        # what a pulley take and a mocap frame import, imported before serving (not while the
        # brick's lock or the stream thread waits on it)
        from kf_board_ros.ident import calibration  # noqa: F401
        from kf_board_ros.mocap import natnet
        from kf_board_ros.mocap.emulator import EmulatorConfig, NatNetEmulator
        from kf_board_ros.model.simulator import BoardStepper
        hw = truth.hardware
        self.truth = truth
        self.heading = heading
        if heading not in (1, -1):
            raise TruthError(f'heading must be +1 or -1, got {heading!r}')
        #: the truth in the board's frame (the floor slope as this heading meets it)
        self.board_params = truth.params.replace(floor_slope=heading * truth.params.floor_slope)
        self.clock = clock
        self.motor = DcMotorModel(hw.motor_stall_torque, hw.motor_no_load_speed, 1.0)
        # The plant carries the motor's back-EMF slope (VirtualBrick's contract) plus the
        # truth's own motor_torque_speed effect (what the driver's motor model does not know).
        plant_params = self.board_params.replace(
            motor_torque_speed=self.motor.crank_damping() + truth.params.motor_torque_speed,
            sensor_latency=0.0)
        BoardStepper(plant_params).advance(1e-4, 0.0)   # compile (numba) before serving
        origin = clock()
        self.plant = TruthPlant(BoardStepper(plant_params), origin)
        self.brick = VirtualBrick(self.plant, self.motor, clock, 'A')
        self.brick.time = origin
        self.source = TruthPoseSource(self.plant, self.brick.advance_to,
                                      truth.params.sensor_latency, hw,
                                      random.Random(hw.noise_seed), heading=heading)
        config = EmulatorConfig(
            version=natnet.parse_version('4.1'), rate=hw.mocap_rate, address=host,
            command_port=natnet_command_port, data_port=data_port, multicast=multicast,
            multicast_group=multicast_group, unicast_target='command', client_data_port=data_port,
            up_axis='y', latency=hw.mocap_latency, seed=hw.noise_seed + 1)
        self.natnet = NatNetEmulator(self.source, ['board', 'slider'], config, clock=clock)
        # the emulator calls the source with (capture - its start time); its start is the
        # clock at construction (NatNetEmulator._start; ask mocap for a public name)
        self.source.origin = getattr(self.natnet, '_start', clock())
        try:
            self.ev3 = TcpEndpoint(self.brick, host, ev3_port, serial_number)
        except OSError:
            self.natnet.close()
            raise
        self.data_port = data_port
        self.multicast = multicast
        self.multicast_group = multicast_group

    def start(self) -> TruthBoard:
        """Start serving (brick accept thread, mocap command + stream threads)."""
        self.ev3.start()
        self.natnet.start()
        return self

    def close(self) -> None:
        """Stop both servers (bounded joins) and close their sockets."""
        self.natnet.close()
        self.ev3.stop()

    def start_pulley(self, hanging_mass: float, release: float = 0.3,
                     pull: float = 0.4) -> PulleyTake:
        """Begin a pulley calibration take ``release`` [s] from now (TruthError if the mass
        cannot break the static friction); the board's pose stays the take's from then on."""
        # The take is computed before the brick's lock is taken: building it integrates the
        # pull (and imported ident.calibration on first use, 1.2 s on a busy cold machine),
        # and under the lock that stalled every EV3 reply and every mocap frame meanwhile
        # (a 0.2-1.2 s gap in the first take of each lab run, fallen exactly on the pull).
        now = self.clock()
        take = PulleyTake(self.board_params, hanging_mass, now + release, pull)
        with self.brick.lock:
            self.brick.advance_to(now)
            # from where the board is now (after an earlier take: where that one left it)
            self.source.start_take(take, self.source.pose_at(now))
        return take

    def status(self) -> str:
        """One line of what the truth board is doing."""
        s = self.plant.stepper
        stats = self.natnet.stats
        return (f't {s.t:7.2f} s  x1 {s.x1 * 1e3:8.2f} mm  crank {s.omega:6.2f} rad/s  '
                f'applied {self.brick.applied_torque:+.3f} N m  ev3 commands '
                f'{self.brick.commands}  mocap frames {stats.frames}'
                + (f'  PLANT ERROR: {self.brick.plant_error}' if self.brick.plant_error else ''))


class TruthLogger:
    """Samples the true state every ``period`` [s] into a CSV (a thread; stop() joins it)."""

    def __init__(self, board: TruthBoard, path: str, period: float = 0.01) -> None:
        self.board = board
        self.period = period
        self._file = open(path, 'w', encoding='utf-8')  # noqa: SIM115 (closed in stop)
        self._file.write('t,x1,v,theta,omega,applied_torque\n')
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name='truth-log', daemon=True)

    def start(self) -> TruthLogger:
        """Start sampling."""
        self._thread.start()
        return self

    def _loop(self) -> None:
        brick = self.board.brick
        while not self._stop.wait(self.period):
            with brick.lock:
                brick.advance_to(self.board.clock())
                s = self.board.plant.stepper
                row = (f'{self.board.plant.origin + s.t:.6f},{s.x1:.7f},{s.v:.7f},'
                       f'{s.theta:.6f},{s.omega:.5f},{brick.applied_torque:.5f}\n')
            self._file.write(row)

    def stop(self) -> None:
        """Stop sampling and close the file."""
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._file.close()


def build_parser() -> argparse.ArgumentParser:
    """Command-line options."""
    ap = argparse.ArgumentParser(prog='truth_board', description=__doc__.splitlines()[0])
    ap.add_argument('--truth', required=True,
                    help='truth file (sections truth_board, virtual_lab)')
    ap.add_argument('--host', default='127.0.0.1', help='loopback address to serve on')
    ap.add_argument('--ev3-port', type=int, default=0, help='EV3 TCP port (0 = any free)')
    ap.add_argument('--natnet-command-port', type=int, default=0,
                    help='NatNet command port (0 = any free)')
    ap.add_argument('--data-port', type=int, default=1511, help='NatNet multicast data port')
    ap.add_argument('--unicast', action='store_true', help='NatNet unicast instead of multicast')
    ap.add_argument('--multicast-group', default='239.255.42.99')
    ap.add_argument('--truth-log', help='write the true state (t, x1, v, theta, omega, applied '
                    'torque) at 100 Hz to this CSV (for the report; never read by the pipeline)')
    ap.add_argument('--pulley-masses', default='',
                    help='hanging masses [kg], comma separated: each SIGUSR1 starts the next '
                         'pulley calibration take (crank locked, board pulled along +x)')
    ap.add_argument('--pulley-pull', type=float, default=0.4,
                    help='seconds the hanging mass pulls before it lands')
    ap.add_argument('--heading', type=int, choices=(1, -1), default=1,
                    help='+1, or -1: the board turned around (walks along -x of the mocap frame)')
    ap.add_argument('--status-period', type=float, default=2.0,
                    help='print a status line every S seconds (0: never)')
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status (2: bad truth or options, 1: sockets)."""
    args = build_parser().parse_args(argv)
    if args.host not in ('127.0.0.1', 'localhost', '::1'):
        print(f'truth_board: refusing to serve on {args.host}: the virtual lab is loopback only',
              file=sys.stderr)
        return 2
    try:
        masses = [float(v) for v in args.pulley_masses.split(',') if v.strip()]
    except ValueError:
        print(f'truth_board: --pulley-masses: expected kg values separated by commas, got '
              f'{args.pulley_masses!r}', file=sys.stderr)
        return 2
    if any(not (math.isfinite(w) and 0 < w < 5) for w in masses) or not 0 < args.pulley_pull < 5:
        print('truth_board: pulley masses must be in (0, 5) kg and the pull in (0, 5) s',
              file=sys.stderr)
        return 2
    try:
        truth = load_truth(args.truth)
        board = TruthBoard(truth, host='127.0.0.1', ev3_port=args.ev3_port,
                           natnet_command_port=args.natnet_command_port,
                           data_port=args.data_port, multicast=not args.unicast,
                           multicast_group=args.multicast_group, heading=args.heading)
    except (TruthError, ValueError) as err:
        print(f'truth_board: {err}', file=sys.stderr)
        return 2
    except (OSError, LabError) as err:
        print(f'truth_board: cannot open the emulators: {err}', file=sys.stderr)
        return 1
    done = threading.Event()
    take_requests: collections.deque[int] = collections.deque()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    signal.signal(signal.SIGUSR1, lambda *_: take_requests.append(NEXT_MASS))
    signal.signal(signal.SIGUSR2, lambda *_: take_requests.append(SAME_MASS))
    board.start()
    logger = None
    if args.truth_log:
        try:
            logger = TruthLogger(board, args.truth_log).start()
        except OSError as err:
            board.close()
            print(f'truth_board: cannot write {args.truth_log}: {err}', file=sys.stderr)
            return 1
    print(f'ev3 tcp {board.ev3.host}:{board.ev3.port}', flush=True)
    print(f'natnet command port {board.natnet.command_port} data port {board.data_port} '
          f'group {board.multicast_group} {"unicast" if not board.multicast else "multicast"}',
          flush=True)
    print('ready', flush=True)
    code = 0
    try:
        period = args.status_period if args.status_period > 0 else 3600.0
        last = time.monotonic()
        takes_done = 0            # takes started (repeats included)
        masses_used = 0           # masses of --pulley-masses taken so far
        running: PulleyTake | None = None
        while not done.wait(0.05):
            with board.brick.lock:
                board.brick.advance_to(board.clock())
            if running is not None and board.clock() >= running.end:
                print(f'pulley take {takes_done} done', flush=True)
                running = None
            if take_requests and running is None:
                repeat = take_requests.popleft() == SAME_MASS
                index = masses_used - 1 if repeat else masses_used
                if not 0 <= index < len(masses):
                    what = 'no take to repeat' if repeat else 'no pulley mass left'
                    print(f'truth_board: {what} for take {takes_done + 1} '
                          f'(--pulley-masses {args.pulley_masses!r})', file=sys.stderr, flush=True)
                else:
                    try:
                        running = board.start_pulley(masses[index], pull=args.pulley_pull)
                    except TruthError as err:
                        print(f'truth_board: {err}', file=sys.stderr, flush=True)
                        code = 1
                        break
                    takes_done += 1
                    masses_used = index + 1
                    print(f'pulley take {takes_done}: {masses[index]:g} kg'
                          f'{" (repeated)" if repeat else ""}', flush=True)
            if board.brick.plant_error:
                print(f'truth_board: {board.brick.plant_error}', file=sys.stderr, flush=True)
                code = 1
                break
            if time.monotonic() - last >= period:
                last = time.monotonic()
                print(board.status(), flush=True)
    finally:
        if logger is not None:
            logger.stop()
        board.close()
        print('truth_board: stopped; ' + board.status(), flush=True)
    return code


if __name__ == '__main__':
    sys.exit(main())

