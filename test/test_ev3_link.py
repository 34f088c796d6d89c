"""EV3 link, transports, motor model and sim actuator against the emulator on loopback (no ROS)."""
import math
import socket
import threading
import time

import numpy as np
import pytest

from kf_board_ros.ev3 import protocol as P
from kf_board_ros.ev3.driver import CommandWatchdog, Ev3Driver, SimActuator, VelocityFilter
from kf_board_ros.ev3.emulator import bench_plant, Faults, PtyEndpoint, TcpEndpoint, VirtualBrick
from kf_board_ros.ev3.errors import (
    CounterMismatchError, Ev3Error, LinkError, ProtocolError, ReplyStatusError, TransportError,
    TransportTimeoutError, TransportUnavailableError)
from kf_board_ros.ev3.link import Backoff, BrickClock, Ev3Link
from kf_board_ros.ev3.motor import DcMotorModel
from kf_board_ros.ev3.transport import (
    Beacon, HidTransport, SerialTransport, TcpTransport, hid_available, listen_for_beacon)

MOTOR = DcMotorModel()


@pytest.fixture
def endpoints():
    started = []

    def _start(endpoint):
        started.append(endpoint.start())
        return endpoint
    yield _start
    for endpoint in started:
        endpoint.stop()


def make_brick(**kwargs):
    motor = DcMotorModel(**kwargs)
    return VirtualBrick(bench_plant(motor), motor, time.monotonic)


def tcp_link(endpoint, **kwargs):
    link = Ev3Link(TcpTransport('127.0.0.1', endpoint.port, connect_timeout=1.0), 'A',
                   time.monotonic, **kwargs)
    assert link.connect(), link.stats.last_error
    return link


# --- motor model ---------------------------------------------------------------------------------
def test_motor_model_curve_and_inverse():
    assert MOTOR.crank_torque(100, 0.0) == pytest.approx(0.4)
    assert MOTOR.crank_torque(100, MOTOR.no_load_speed) == pytest.approx(0.0, abs=1e-12)
    assert MOTOR.no_load_speed == pytest.approx(170 * 2 * math.pi / 60)
    for torque, speed in [(0.1, 0.0), (-0.2, 5.0), (0.05, -3.0)]:
        power = MOTOR.power_for_crank_torque(torque, speed)
        assert MOTOR.crank_torque(power, speed) == pytest.approx(torque)
    assert MOTOR.power_for_crank_torque(1.0, 0.0) == 100.0          # saturates
    assert MOTOR.power_for_crank_torque(0.1, 10.0,
                                        compensate_back_emf=False) == pytest.approx(25.0)


def test_gear_ratio_scales_torque_speed_and_angle():
    geared = DcMotorModel(gear_ratio=0.5)                 # crank turns half per motor turn
    assert geared.max_crank_torque == pytest.approx(0.8)
    assert geared.crank_no_load_speed == pytest.approx(MOTOR.no_load_speed / 2)
    assert geared.count_to_crank_angle(360) == pytest.approx(math.pi)
    assert geared.crank_angle_to_count(math.pi) == 360
    assert DcMotorModel(gear_ratio=-1).count_to_crank_angle(90) == pytest.approx(-math.pi / 2)
    with pytest.raises(ValueError):
        DcMotorModel(gear_ratio=0.0)


# --- sim back end core ---------------------------------------------------------------------------
def test_sim_actuator_clamps_and_watchdog():
    watchdog = CommandWatchdog(0.2)
    actuator = SimActuator(MOTOR, 0.3, watchdog)
    assert actuator.applied_torque(0.0) == 0.0                      # no command yet
    watchdog.update(1.0, 10.0)
    assert actuator.applied_torque(10.1) == 0.3                     # clamped
    watchdog.update(-5.0, 10.1)
    assert actuator.applied_torque(10.2) == -0.3
    assert actuator.applied_torque(10.31) == 0.0                    # stale after 0.2 s
    assert not watchdog.update(math.nan, 11.0) and watchdog.rejected == 1


def test_sim_actuator_torque_speed_curve():
    watchdog = CommandWatchdog(1.0)
    actuator = SimActuator(MOTOR, 0.4, watchdog, torque_speed_curve=True)
    watchdog.update(0.4, 0.0)
    half = MOTOR.no_load_speed / 2
    assert actuator.applied_torque(0.0, 0.0) == pytest.approx(0.4)
    assert actuator.applied_torque(0.0, half) == pytest.approx(0.2)
    # back-EMF brakes
    assert actuator.applied_torque(0.0, 2 * MOTOR.no_load_speed) == pytest.approx(-0.4)
    watchdog.update(-0.4, 0.0)
    assert actuator.applied_torque(0.0, half) == pytest.approx(-0.4)   # braking side has headroom


def test_velocity_filter_converges():
    filt = VelocityFilter(0.02)
    for k in range(200):
        value = filt.update(k * 0.01, 3.0 * k * 0.01)
    assert value == pytest.approx(3.0, rel=1e-6)
    assert filt.raw == pytest.approx(3.0) and filt.speed == pytest.approx(3.0)   # baseline 0


def test_baseline_speed_bounds_the_count_quantisation_of_short_ticks():
    # 3 rad/s on a 1-degree encoder, ticks of 5 ms +- 2 ms (a busy host): one tick holds 0, 1
    # or 2 counts, so the raw difference is off by up to a count per tick (3.5 rad/s at 5 ms);
    # the speed over >= 20 ms is off by at most a count per 20 ms (0.87 rad/s)
    rng = np.random.default_rng(7)
    count = math.radians(1.0)
    filt = VelocityFilter(0.02, baseline=0.02)
    t, times, speeds, raws = 0.0, [], [], []
    for _ in range(400):
        t += 0.005 + rng.uniform(-0.002, 0.002)
        filt.update(t, math.floor(3.0 * t / count) * count)
        times.append(t)
        speeds.append(filt.speed)
        raws.append(filt.raw)
    speeds, raws = np.array(speeds[10:]), np.array(raws[10:])
    assert np.max(np.abs(raws - 3.0)) > 2.0                       # what one tick gives
    assert np.max(np.abs(speeds - 3.0)) <= count / 0.02 + 1e-9     # what the baseline bounds
    # the errors telescope: the angle integrated from the speed follows the crank's
    integrated = np.sum(np.array(speeds[:-1]) * np.diff(times[10:]))
    travelled = 3.0 * (times[-1] - times[10])
    assert abs(integrated - travelled) < 2 * count
    filt.reset()
    assert filt.speed == 0.0 and filt.update(1.0, 5.0) == 0.0 and filt.speed == 0.0


# --- link over TCP and pty -----------------------------------------------------------------------
def test_link_tcp_drives_emulated_motor(endpoints):
    brick = make_brick()
    endpoint = endpoints(TcpEndpoint(brick))
    link = tcp_link(endpoint)
    for _ in range(30):
        sample = link.exchange(80)
        time.sleep(0.002)
    assert endpoint.unlocks == 1
    assert sample.count > 0 and sample.battery_voltage == pytest.approx(7.8, abs=1e-5)
    assert abs(math.floor(brick.motor_angle_deg()) - sample.count) <= 60
    assert link.stats.replies == 31 and link.stats.drops == 0
    assert 0 < link.stats.rtt_percentile(0.5) <= link.stats.rtt_percentile(0.99) < 0.1
    link.exchange(None)
    assert not brick.outputs[0].running


def test_link_over_pty(endpoints):
    brick = make_brick()
    endpoint = endpoints(PtyEndpoint(brick))
    link = Ev3Link(SerialTransport(endpoint.device), 'A', time.monotonic)
    samples = [link.exchange(-60) for _ in range(20)]
    assert samples[-1].count < 0 and link.stats.drops == 0
    assert brick.outputs[0].power == -60 and brick.outputs[0].running


def test_driver_applies_torque_and_reports_angle(endpoints):
    # steady at 3 rad/s
    brick = VirtualBrick(bench_plant(MOTOR, damping=0.1), MOTOR, time.monotonic)
    endpoint = endpoints(TcpEndpoint(brick))
    watchdog = CommandWatchdog(0.5)
    # the emulator answers from a thread of this process: at load 20 a reply took > 0.1 s
    driver = Ev3Driver(tcp_link(endpoint, reply_timeout=1.0), MOTOR, 0.3, watchdog)
    samples = []
    for _ in range(60):
        # a command stream (clamped to 0.3 N m) with each tick: 60 ticks of 5 ms took longer
        # than the 0.5 s command timeout on a loaded machine, and the last ticks stopped
        watchdog.update(1.0, time.monotonic())
        samples.append(driver.tick(time.monotonic(), drive=True))
        time.sleep(0.005)
    sample = samples[-1]
    # the effort and the brick's torque: one tick's back-EMF speed was quantised to a count
    # per tick (3.5 rad/s, 0.08 N m at 5 ms) and the brick's torque failed the 0.05 bound on a
    # busy CI machine; the driver now measures the speed over >= 20 ms (a count is 20 mN m)
    last = samples[-20:]
    mean_power = sum(s.power for s in last) / len(last)
    mean_effort = sum(s.effort for s in last) / len(last)
    assert 75 < mean_power < 100 and mean_effort == pytest.approx(0.3, abs=0.025)
    assert brick.applied_torque == pytest.approx(0.3, abs=0.05)     # back-EMF compensated
    assert sample.angle == pytest.approx(brick.crank_angle(), abs=0.3)
    stopped = driver.tick(time.monotonic() + 1.0, drive=True)        # command now stale
    assert stopped.power is None and stopped.effort == 0.0 and not brick.outputs[0].running


@pytest.mark.parametrize('fault, error', [
    (Faults(garbage=1.0, seed=1), ProtocolError),
    (Faults(wrong_counter=1.0), CounterMismatchError),
    (Faults(error_status=1.0), ReplyStatusError),
    (Faults(drop=1.0), TransportTimeoutError),
])
def test_bad_replies_are_counted_drops_and_stop_the_motor(endpoints, fault, error):
    brick = make_brick()
    endpoint = endpoints(TcpEndpoint(brick, faults=Faults()))
    link = tcp_link(endpoint, reply_timeout=0.05)
    link.exchange(50)
    assert brick.outputs[0].running
    endpoint.faults = fault
    with pytest.raises(error):
        link.exchange(50)
    assert link.stats.drops == 1 and isinstance(link.stats.last_error, str)
    deadline = time.monotonic() + 2.0
    while brick.outputs[0].running and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not brick.outputs[0].running                                # stop got through


def test_link_recovers_after_transient_faults(endpoints):
    brick = make_brick()
    endpoint = endpoints(TcpEndpoint(brick, faults=Faults(drop=0.2, garbage=0.1, seed=3)))
    link = Ev3Link(TcpTransport('127.0.0.1', endpoint.port, connect_timeout=1.0), 'A',
                   time.monotonic, reply_timeout=0.03, backoff=Backoff(initial=0.01, maximum=0.05))
    good = errors = 0
    deadline = time.monotonic() + 3.0
    while good < 100 and time.monotonic() < deadline:
        try:
            link.exchange(20)
            good += 1
        except Ev3Error:
            errors += 1
    assert good == 100 and errors > 0
    assert link.stats.drops + link.stats.connect_failures >= 1 and link.stats.drops <= errors


def test_late_reply_is_discarded_not_misread(endpoints):
    brick = make_brick()
    endpoint = endpoints(TcpEndpoint(brick, faults=Faults(latency=0.08)))
    link = tcp_link(endpoint, reply_timeout=0.5)
    link.reply_timeout = 0.02
    with pytest.raises(TransportTimeoutError):
        link.exchange(10)
    endpoint.faults = Faults()
    link.reply_timeout = 0.5
    time.sleep(0.1)                                                     # late reply arrives
    sample = link.exchange(10)
    assert sample.count >= 0 and link.stats.drops == 1


def _one_shot_server(behaviour):
    """A TCP server that unlocks, reads one command and then does ``behaviour(conn, frame)``."""
    server = socket.socket()
    server.bind(('127.0.0.1', 0))
    server.listen(1)

    def run():
        conn, _ = server.accept()
        with conn:
            conn.recv(256)
            conn.sendall(b'Accept:EV340\r\n\r\n')
            conn.settimeout(2.0)
            try:
                while True:
                    data = conn.recv(1024)
                    if not data:
                        return
                    if data[0] == 0x10 or data[4] == 0x00:        # a reply-wanted command
                        if behaviour(conn, data):
                            return
            except OSError:
                return
    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return server, thread


def test_socket_closed_mid_reply_is_a_transport_error():
    calls = []

    def behaviour(conn, frame):
        calls.append(frame)
        counter = frame[2:4]
        if len(calls) == 1:                                             # the connect probe
            conn.sendall(P.build_reply(int.from_bytes(counter, 'little'),
                                       bytes(P.TICK_GLOBAL_SIZE)))
            return False
        conn.sendall(P.build_reply(int.from_bytes(counter, 'little'),
                                bytes(P.TICK_GLOBAL_SIZE))[:6])
        return True                                                      # close mid-reply
    server, thread = _one_shot_server(behaviour)
    try:
        link = Ev3Link(TcpTransport('127.0.0.1', server.getsockname()[1], connect_timeout=1.0),
                       'A', time.monotonic, reply_timeout=1.0)
        assert link.connect()
        t0 = time.monotonic()
        with pytest.raises(TransportError, match='closed'):
            link.exchange(30)
        assert time.monotonic() - t0 < 0.9 and not link.connected and link.stats.drops == 1
        with pytest.raises(LinkError):                            # backoff: no instant retry
            link.exchange(30)
    finally:
        server.close()
        thread.join(2)


def test_reconnect_with_backoff_after_emulator_restart():
    brick = make_brick()
    endpoint = TcpEndpoint(brick).start()
    port = endpoint.port
    link = Ev3Link(TcpTransport('127.0.0.1', port, connect_timeout=0.5), 'A', time.monotonic,
                   reply_timeout=0.1, backoff=Backoff(initial=0.05, maximum=0.2))
    try:
        assert link.connect()
        link.exchange(40)
        endpoint.stop()
        failures = 0
        t_end = time.monotonic() + 0.6
        while time.monotonic() < t_end:
            try:
                link.exchange(40)
            except Ev3Error:
                failures += 1
            time.sleep(0.01)
        assert failures > 0 and not link.connected
        assert link.stats.connect_failures < failures                    # backoff skipped attempts
        endpoint = TcpEndpoint(brick, port=port).start()
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            try:
                link.exchange(40)
                break
            except Ev3Error:
                time.sleep(0.02)
        assert link.connected and link.stats.reconnects == 1
    finally:
        endpoint.stop()


def test_unlock_refused_and_connect_refused_are_transport_errors():
    server = socket.socket()
    server.bind(('127.0.0.1', 0))
    server.listen(1)

    def refuse():
        conn, _ = server.accept()
        conn.recv(256)
        conn.sendall(b'HTTP/1.0 404\r\n\r\n')
        conn.close()
    thread = threading.Thread(target=refuse, daemon=True)
    thread.start()
    try:
        with pytest.raises(TransportError, match='refused the unlock'):
            TcpTransport('127.0.0.1', server.getsockname()[1], connect_timeout=1.0).open()
    finally:
        server.close()
        thread.join(2)
    free = socket.socket()
    free.bind(('127.0.0.1', 0))
    port = free.getsockname()[1]
    free.close()
    with pytest.raises(TransportError):
        TcpTransport('127.0.0.1', port, connect_timeout=0.5).open()


def test_wifi_beacon_discovery_and_unlock(endpoints):
    listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listener.bind(('127.0.0.1', 0))
    beacon_port = listener.getsockname()[1]
    listener.close()
    brick = make_brick()
    endpoint = endpoints(TcpEndpoint(brick, serial_number='0016533F0C1E', name='Hugo',
                                     beacon_target=('127.0.0.1', beacon_port), beacon_period=0.05))
    transport = TcpTransport('', 0, serial_number='00:16:53:3F:0C:1E', connect_timeout=2.0,
                             discover=True, beacon_bind='127.0.0.1', beacon_port=beacon_port)
    link = Ev3Link(transport, 'A', time.monotonic)
    assert link.connect(), link.stats.last_error
    assert transport.port == endpoint.port and endpoint.unlocks == 1
    deadline = time.monotonic() + 1.0
    while endpoint.beacon_replies == 0 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert endpoint.beacon_replies >= 1
    link.close()


def test_beacon_parse():
    beacon = Beacon.parse(b'Serial-Number: 0016533f0c1e\r\nPort: 5555\r\nName: EV3\r\n'
                          b'Protocol: EV3\r\n',
                          ('127.0.0.1', 1))
    assert (beacon.serial_number, beacon.port, beacon.name) == ('0016533F0C1E', 5555, 'EV3')
    assert Beacon.parse(beacon.to_bytes()).port == 5555
    for bad in (b'', b'\xff\xfe', b'Serial-Number: xyz\r\n',
                b'Serial-Number: 0016533F0C1E\r\nPort: 99999\r\n'
                b'Name: a\r\nProtocol: EV3'):
        with pytest.raises(ProtocolError):
            Beacon.parse(bad)
    with pytest.raises(TransportTimeoutError):
        listen_for_beacon('127.0.0.1', 0, 0.05)


def test_serial_open_missing_device_and_vanishing_pty():
    with pytest.raises(TransportError):
        SerialTransport('/nonexistent/rfcomm9').open()
    brick = make_brick()
    endpoint = PtyEndpoint(brick).start()
    link = Ev3Link(SerialTransport(endpoint.device), 'A', time.monotonic, reply_timeout=0.1)
    link.exchange(10)
    endpoint.stop()
    with pytest.raises(Ev3Error):
        for _ in range(5):
            link.exchange(10)


def test_usb_hid_transport():
    if not hid_available():
        with pytest.raises(TransportUnavailableError):
            HidTransport().open()
        pytest.skip('hidapi not installed: USB transport reports unavailable cleanly')
    with pytest.raises(TransportError):          # no brick on the CI machine
        HidTransport(vendor_id=0x0694, product_id=0xFFFF).open()


def test_pty_reconnect_through_stable_link(tmp_path):
    brick = make_brick()
    path = str(tmp_path / 'ev3-rfcomm')
    endpoint = PtyEndpoint(brick, link=path).start()
    link = Ev3Link(SerialTransport(path), 'A', time.monotonic, reply_timeout=0.1,
                   backoff=Backoff(initial=0.02, maximum=0.1))
    try:
        link.exchange(30)
        endpoint.stop()
        assert not (tmp_path / 'ev3-rfcomm').exists()
        with pytest.raises(Ev3Error):
            for _ in range(5):
                link.exchange(30)
        endpoint = PtyEndpoint(brick, link=path).start()
        assert wait_until(lambda: _try(link, 30), 3.0)
        assert link.stats.reconnects == 1 and brick.outputs[0].power == 30
    finally:
        endpoint.stop()
        link.close()


def _try(link, power):
    try:
        link.exchange(power)
    except Ev3Error:
        return False
    return True


def wait_until(predicate, timeout):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return False


@pytest.mark.parametrize('argv', [
    ['--port', '0', '--drop', '2'],
    ['--port', '0', '--gear-ratio', '0'],
    ['--port', '0', '--plant', 'board', '--params', '/nonexistent/params.yaml'],
])
def test_emulator_cli_rejects_bad_arguments(argv, capsys):
    from kf_board_ros.ev3.emulator_cli import main
    assert main(argv) == 2
    assert 'ev3_emulator:' in capsys.readouterr().err


def test_emulator_board_plant_from_params_file():
    pytest.importorskip('kf_board_ros.model.simulator')
    from kf_board_ros.ev3.emulator import board_plant
    plant = board_plant(MOTOR, 'config/paper_experiment.yaml')
    assert plant.params.motor_torque_speed == pytest.approx(MOTOR.crank_damping())
    now = [0.0]
    brick = VirtualBrick(plant, MOTOR, lambda: now[0])
    brick.outputs[0].power, brick.outputs[0].running = 60, True
    now[0] = 0.5
    assert brick.crank_angle() == plant.theta
    assert brick.plant_error is None and plant.theta > 0.5 and plant.omega > 0


# --- brick clock: the count's time from the brick's timer, not from the reply's arrival --------
def _exchanges(n, offset, rng, start=10.0, period=0.01, stall=0.3):
    """(t_send, t_recv, raw_us, t_brick_host) of n exchanges: one-way delays of 0.1-0.4 ms and,
    with probability ``stall``, a reply held up 2-15 ms (scheduler, radio) after the reading."""
    out = []
    for k in range(n):
        t_send = start + k * period + rng.uniform(0.0, 0.002)
        t_read = t_send + rng.uniform(1e-4, 4e-4)
        t_recv = t_read + rng.uniform(1e-4, 4e-4)
        if rng.random() < stall:
            t_recv += rng.uniform(0.002, 0.015)
        raw = int(round((t_read - offset) * 1e6)) % (1 << 32)
        out.append((t_send, t_recv, raw, t_read))
    return out


def test_brick_clock_stamps_survive_held_up_replies():
    import random
    rng = random.Random(3)
    clock = BrickClock()
    errors, mid_errors = [], []
    # the brick booted 4294.9 s before: its 32-bit microsecond timer wraps during the run
    for t_send, t_recv, raw, t_read in _exchanges(600, 10.0 - 4294.9, rng):
        errors.append(clock.update(t_send, t_recv, raw) - t_read)
        mid_errors.append(0.5 * (t_send + t_recv) - t_read)
    late = [abs(e) for e in errors[20:]]
    assert max(late) < 3e-4, max(late)                  # within the fastest exchanges' spread
    assert max(abs(e) for e in mid_errors) > 5e-3       # what mid-RTT stamping would have given
    assert clock.resets == 0 and 0 < clock.bound < 3e-4


def test_brick_clock_restarts_after_a_reboot_and_rejects_bad_times():
    import random
    rng = random.Random(4)
    clock = BrickClock()
    for t_send, t_recv, raw, _ in _exchanges(50, 5.0, rng, start=10.0):
        clock.update(t_send, t_recv, raw)
    # rebooted: the timer restarts near zero (runs backwards), host time goes on
    for t_send, t_recv, raw, t_read in _exchanges(50, 10.6, rng, start=10.7):
        t = clock.update(t_send, t_recv, raw)
        assert t_send <= t <= t_recv
    assert clock.resets == 1
    assert abs(t - t_read) < 3e-4
    with pytest.raises(ValueError, match='ordered'):
        clock.update(2.0, 1.0, 0)
    with pytest.raises(ValueError, match='ordered'):
        clock.update(math.nan, 1.0, 0)


def test_emulated_brick_timer_counts_microseconds_since_boot():
    now = [100.0]
    brick = VirtualBrick(bench_plant(MOTOR), MOTOR, lambda: now[0], uptime=4294.967)
    frame = P.build_tick_command(1, 'A', None)
    first = P.parse_tick_reply(brick.handle_frame(frame), 1).brick_us
    now[0] += 0.25
    second = P.parse_tick_reply(brick.handle_frame(P.build_tick_command(2, 'A', None)), 2).brick_us
    assert first == 4294967000 and second == (first + 250000) % (1 << 32)   # wrapped


def test_link_stamps_are_the_bricks_reading_times_over_a_slow_link(endpoints):
    reads = []

    class LoggingBrick(VirtualBrick):
        def handle_frame(self, frame):
            reply = super().handle_frame(frame)
            reads.append(self.time)
            return reply
    brick = LoggingBrick(bench_plant(MOTOR), MOTOR, time.monotonic)
    endpoint = endpoints(TcpEndpoint(brick, faults=Faults(latency=0.001, jitter=0.008, seed=2)))
    link = tcp_link(endpoint, reply_timeout=0.5)
    samples, bounds = [], []
    for _ in range(60):
        samples.append(link.exchange(20))
        bounds.append(link.brick_clock.bound)
    errors = [abs(s.time - t) for s, t in zip(samples, reads[-60:])]
    # the replies wait 1-9 ms after the reading: mid-RTT stamps would be 0.5-4.5 ms late. The
    # stamp is within the clock's stated bound (half the narrowest send/receive interval seen:
    # about the one-way latency quiet, wider when a busy machine delays every request; CI once
    # saw 1.25 ms there), and that bound is what the minimum-delay idea buys over mid-RTT
    over = [e - b for e, b in zip(errors[10:], bounds[10:])]
    assert max(over) <= 1e-4, (max(over), max(errors[10:]), min(bounds[10:]))
    assert min(bounds[10:]) < 5e-3, bounds[10:]


@pytest.mark.parametrize('dither', [True, False])
def test_whole_percent_power_averages_to_the_command_with_dither(dither):
    watchdog = CommandWatchdog(10.0)
    driver = Ev3Driver(link=None, motor=MOTOR, max_torque=0.3, watchdog=watchdog, dither=dither)
    torque = 0.1234                                      # 30.85 % of the 0.4 N m stall torque
    watchdog.update(torque, 0.0)
    powers = [driver.power_for(0.001 * k, drive=True) for k in range(200)]
    exact = 100.0 * torque / MOTOR.stall_torque
    assert set(powers) <= {30, 31}
    mean_torque = MOTOR.stall_torque * sum(powers) / len(powers) / 100.0
    if dither:
        assert mean_torque == pytest.approx(torque, abs=MOTOR.stall_torque * 0.01 / 100)
    else:       # plain rounding: 31 % every tick, 0.6 mN m (0.5 %) too much on average
        assert powers == [round(exact)] * 200 and mean_torque - torque > 5e-4
    assert driver.power_for(1.0, drive=False) is None    # a stop clears the carried error:
    assert [driver.power_for(1.0, drive=True) for _ in range(10)] == powers[:10]   # starts afresh
