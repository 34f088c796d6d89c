"""The hidden truth: truth files, seeded effect draws, the truth board's plant and pose source,
and the truth_board process over real loopback sockets (EV3 protocol + NatNet)."""
import contextlib
import dataclasses
import math
import random
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import given, settings, strategies as st

from kf_board_ros.lab.errors import TruthError
from kf_board_ros.lab.truth import (
    EFFECT_FIELDS, EFFECT_IDS, EFFECT_RANGES, LabHardware, active_effects, draw_truth, load_truth,
    truth_yaml)
from kf_board_ros.model.params import BoardParams, load_params

ROOT = Path(__file__).resolve().parents[1]
INTERFACE_IDS = {'static_friction', 'viscous_friction', 'direction_dependent_friction',
                 'floor_slope', 'sensor_latency', 'wheel_inertia', 'rod_mass',
                 'slider_guide_friction', 'motor_torque_speed'}


def test_effect_ids_are_those_of_interfaces_md():
    text = open('docs/interfaces.md').read()
    section = text.split('Effect ids:')[1].split('\n## ')[0]
    listed = set(re.findall(r'`([a-z_]+)`\s+\(', section))
    assert set(EFFECT_IDS) == INTERFACE_IDS == listed


def test_shipped_truth_is_not_the_twin():
    truth = load_truth('config/lab_truth.yaml')
    twin = load_params('config/paper_experiment.yaml')
    assert truth.effects == ['viscous_friction']
    assert active_effects(twin) == []
    for key in ('M', 'm', 'mu'):
        assert getattr(truth.params, key) != getattr(twin, key)
    assert truth.hardware.motor_stall_torque == 0.3
    assert truth.hardware.board_marker_offset == (0.04, 0.0, 0.06)


@pytest.mark.parametrize('effect', EFFECT_IDS)
def test_draw_truth_one_effect_in_range(effect):
    base = BoardParams.paper_experiment()
    truth = draw_truth(effect, 7, base)
    assert truth.effects == [effect]
    field = EFFECT_FIELDS[effect]
    low, high = EFFECT_RANGES[effect]
    # static friction: the relative excess (mu_s - mu) / mu, as the doctor's magnitude
    value = (truth.params.mu_static - truth.params.mu) / truth.params.mu \
        if effect == 'static_friction' else abs(getattr(truth.params, field))
    assert low <= value <= high
    for key in ('M', 'm', 'mu'):
        ratio = getattr(truth.params, key) / getattr(base, key)
        assert 0.75 < ratio < 1.25 and ratio != 1.0
    assert draw_truth(effect, 7, base) == truth           # seeded
    assert draw_truth(effect, 8, base) != truth


def test_draw_random_effect_is_seeded_and_covers_ids():
    base = BoardParams.paper_experiment()
    seen = {draw_truth('random', seed, base).effects[0] for seed in range(60)}
    assert seen == set(EFFECT_IDS)
    assert draw_truth('random', 3, base) == draw_truth('random', 3, base)
    with pytest.raises(TruthError, match="unknown effect id 'gremlins'"):
        draw_truth('gremlins', 0, base)


def test_draw_resets_other_effects_of_the_base():
    base = BoardParams.paper_experiment().replace(floor_slope=0.01, mu_s=0.2)
    assert draw_truth('wheel_inertia', 1, base).effects == ['wheel_inertia']


def test_truth_yaml_round_trip(tmp_path):
    truth = draw_truth('static_friction', 5, BoardParams.paper_experiment())
    path = tmp_path / 'truth.yaml'
    path.write_text(truth_yaml(truth, header='test'))
    again = load_truth(path)
    assert again.params == truth.params and again.hardware == truth.hardware


@pytest.mark.parametrize('body, message', [
    ('truth_board:\n  ros__parameters:\n    M: -1.0\n', 'M'),
    ('truth_board:\n  ros__parameters:\n    warp: 9\n', 'warp'),
    ('virtual_lab:\n  ros__parameters:\n    mocap_rate: 120.0\n', 'no truth_board section'),
    ('truth_board:\n  ros__parameters:\n    M: 0.1\nvirtual_lab:\n  ros__parameters:\n'
     '    mocap_noise: .nan\n', 'mocap_noise'),
    ('truth_board:\n  ros__parameters:\n    M: 0.1\nvirtual_lab:\n  ros__parameters:\n'
     '    board_marker_offset: [1, 2]\n', 'board_marker_offset'),
    ('truth_board:\n  ros__parameters:\n    M: 0.1\nvirtual_lab:\n  ros__parameters:\n'
     '    lasers: true\n', 'lasers'),
    ('truth_board: [1, 2\n', 'truth'),
    ('- just a list\n', 'truth'),
])
def test_bad_truth_files_are_clear_errors(tmp_path, body, message):
    path = tmp_path / 'bad.yaml'
    path.write_text(body)
    with pytest.raises(TruthError, match=message):
        load_truth(path)


@settings(max_examples=60, deadline=None)
@given(st.dictionaries(st.sampled_from(['motor_stall_torque', 'mocap_rate', 'mocap_noise',
                                        'mocap_latency', 'noise_seed', 'motor_no_load_rpm',
                                        'slider_marker_offset']),
                       st.one_of(st.floats(allow_nan=True), st.integers(), st.text(max_size=3),
                                 st.booleans(), st.lists(st.floats(), max_size=4)), max_size=4))
def test_lab_hardware_garbage_never_crashes(values):
    try:
        hw = LabHardware.from_mapping(values)
    except TruthError:
        return
    assert hw.motor_stall_torque > 0 and math.isfinite(hw.mocap_rate)


@contextlib.contextmanager
def _offline_truth_board(effect: str, seed: int, t0: float):
    """(a TruthBoard of a drawn truth on a hand-driven clock, its clock cell now[0] = t0); the
    servers on free ports, no multicast; closed on exit."""
    pytest.importorskip('kf_board_ros.ev3.emulator')
    pytest.importorskip('kf_board_ros.mocap.emulator')
    from kf_board_ros.lab.truth_board import TruthBoard
    now = [t0]
    board = TruthBoard(draw_truth(effect, seed, BoardParams.paper_experiment()),
                       clock=lambda: now[0], ev3_port=0, natnet_command_port=0, data_port=0,
                       multicast=False)
    try:
        yield board, now
    finally:
        board.close()


def test_truth_plant_history_and_pose_source():
    with _offline_truth_board('sensor_latency', 2, 100.0) as (board, now):
        brick = board.brick
        out = brick.outputs[0]
        out.running, out.power = True, 60
        for _ in range(300):          # 3 s of motion in 10 ms command ticks
            now[0] += 0.01
            brick.advance_to(now[0])
        s = board.plant.stepper
        assert s.x1 > 0.01 and s.omega > 5.0
        # the pose of a capture is the truth's at capture - sensor_latency, plus marker offsets
        latency = board.truth.params.sensor_latency
        x_then = board.plant.pose_at(now[0] - latency)
        board.source.hw = LabHardware(mocap_noise=1e-12)
        poses = board.source(now[0] - board.source.origin)
        assert poses['board'].position[0] == pytest.approx(x_then[0] + 0.04, abs=1e-9)
        assert poses['board'].position[2] == pytest.approx(0.06, abs=1e-9)
        assert poses['slider'].position[2] == pytest.approx(x_then[2] + 0.012, abs=1e-9)
        assert poses['board'].position[0] < s.x1 + 0.04     # lagging, the board moves forward
        assert board.plant.pose_at(-1e9) == board.plant.pose_at(0.0)   # held at the ends


def _read_until(proc, pattern, timeout=60.0):
    deadline = time.monotonic() + timeout
    lines = []
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line.rstrip())
        m = re.search(pattern, line)
        if m:
            return m, lines
    raise AssertionError(f'no /{pattern}/ in {lines}')


def test_truth_board_process_serves_ev3_and_natnet_from_one_board(tmp_path):
    """Drive the crank over the EV3 protocol; the NatNet stream shows that same board move."""
    pytest.importorskip('kf_board_ros.ev3.link')
    pytest.importorskip('kf_board_ros.mocap.client')
    from kf_board_ros.ev3.link import Ev3Link
    from kf_board_ros.ev3.transport import make_transport
    from kf_board_ros.mocap.client import NatNetClient, NatNetSession, UdpTransport
    truth = draw_truth('viscous_friction', 4, BoardParams.paper_experiment())
    path = tmp_path / 'truth.yaml'
    path.write_text(truth_yaml(truth))
    log = tmp_path / 'state.csv'
    proc = subprocess.Popen(
        [sys.executable, '-u', '-m', 'kf_board_ros.lab.truth_board', '--truth', str(path),
         '--unicast', '--truth-log', str(log), '--status-period', '0.5'],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    link = client = None
    try:
        ev3, _ = _read_until(proc, r'^ev3 tcp 127\.0\.0\.1:(\d+)')
        nat, _ = _read_until(proc, r'^natnet command port (\d+)')
        _read_until(proc, '^ready$')
        transport = make_transport('tcp', host='127.0.0.1', port=int(ev3.group(1)),
                                   connect_timeout=2.0)
        link = Ev3Link(transport, 'A', time.monotonic, 0.5)
        assert link.connect()
        udp = UdpTransport(server_address='127.0.0.1', local_address='127.0.0.1',
                           multicast=False, command_port=int(nat.group(1)), data_port=0,
                           clock=time.monotonic)
        client = NatNetClient(NatNetSession(up_axis='y', multicast=False), udp, time.monotonic)

        def board_x(seconds):
            xs = []
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                xs += [s.position[0] for s in client.poll(0.05) if s.name == 'board']
            return xs
        rest = board_x(1.0)
        assert len(rest) > 30, 'no NatNet frames'
        counts = []
        end = time.monotonic() + 2.0
        while time.monotonic() < end:          # 60 % power for 2 s, 100 Hz ticks
            counts.append(link.exchange(60).count)
            client.poll(0.0)
            time.sleep(0.01)
        link.exchange(None)
        moved = board_x(0.5)
    finally:
        if link is not None:
            link.close()
        if client is not None:
            client.close()
        proc.terminate()
        out, _ = proc.communicate(timeout=10)
    assert proc.returncode == 0, out
    assert 'truth_board: stopped' in out
    # the board marker sits 4 cm ahead of the crank axis; at rest it reads x1 + 0.04
    assert sum(rest) / len(rest) == pytest.approx(0.04, abs=1e-3)
    assert counts[-1] > 360 * 3, f'crank turned only {counts[-1]} deg'
    assert max(moved) > 0.04 + 0.01, 'the mocap did not see the board the EV3 drove'
    rows = log.read_text().splitlines()
    assert rows[0] == 't,x1,v,theta,omega,applied_torque' and len(rows) > 100
    last = [float(v) for v in rows[-1].split(',')]
    assert last[1] == pytest.approx(max(moved) - 0.04, abs=0.005)   # the same board


def test_truth_board_refuses_non_loopback_and_bad_truth(tmp_path):
    r = subprocess.run([sys.executable, '-m', 'kf_board_ros.lab.truth_board', '--truth',
                        'config/lab_truth.yaml', '--host', '0.0.0.0'],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and 'loopback only' in r.stderr
    bad = tmp_path / 'bad.yaml'
    bad.write_text('truth_board:\n  ros__parameters:\n    r: 0.5\n')
    r = subprocess.run([sys.executable, '-m', 'kf_board_ros.lab.truth_board', '--truth',
                        str(bad)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and 'crank length' in r.stderr


def test_free_udp_port_is_bindable():
    from kf_board_ros.lab.netutil import free_udp_port
    port = free_udp_port()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(('127.0.0.1', port))
    assert random.Random(0).random() < 1


class _RunawayStepper:
    """A stepper whose board accelerates without bound (what a missed friction event gives)."""

    def __init__(self):
        self.t = self.x1 = self.v = self.theta = self.omega = 0.0

    def advance(self, dt, torque):
        self.t += dt
        self.v += 100.0 * dt
        self.x1 += self.v * dt

    def slider_position(self):
        return (self.x1 + 0.1, 0.03)


def test_a_runaway_truth_is_a_plant_error_not_data():
    pytest.importorskip('kf_board_ros.ev3.emulator')
    from kf_board_ros.ev3.emulator import VirtualBrick
    from kf_board_ros.ev3.motor import DcMotorModel
    from kf_board_ros.lab.truth_board import TruthPlant
    now = [0.0]
    plant = TruthPlant(_RunawayStepper(), 0.0)
    brick = VirtualBrick(plant, DcMotorModel(0.3, 100.0, 1.0), lambda: now[0])
    now[0] = 1.0
    brick.advance_to(now[0])
    assert brick.plant_error is not None and 'runs away' in brick.plant_error
    assert plant.stepper.v <= 2.1


def test_a_drawn_truth_is_measured_with_the_truth_files_instruments(tmp_path):
    from kf_board_ros.lab.pipeline import LabOptions, LabPipeline
    options = LabOptions(run_dir=tmp_path, truth_file=ROOT / 'config' / 'lab_truth.yaml',
                         effect='floor_slope', seed=3,
                         twin_params=ROOT / 'config' / 'paper_experiment.yaml')
    truth = LabPipeline(options, supervisor=None, say=lambda _line: None).stage_truth()
    shipped = load_truth(ROOT / 'config' / 'lab_truth.yaml')
    assert truth.effects == ['floor_slope']
    assert truth.hardware == dataclasses.replace(shipped.hardware, noise_seed=3)
    assert load_truth(tmp_path / 'truth' / 'truth.yaml').hardware == truth.hardware


def test_pulley_take_is_the_point_mass_pull_then_a_coast_to_rest():
    from kf_board_ros.ident.calibration import pulley_motion
    from kf_board_ros.lab.truth_board import PulleyTake
    for viscous in (0.0, 0.45):
        p = BoardParams.paper_experiment().replace(viscous_friction=viscous, floor_slope=0.005)
        take = PulleyTake(p, 0.06, release=10.0, pull=0.4)
        assert take.displacement(9.0) == 0.0 and take.displacement(10.0) == 0.0
        assert take.displacement(10.3) == pytest.approx(float(pulley_motion(p, 0.06, [0.3])[0]))
        # continuous at the landing, then slower and slower, at rest after the coast
        x = [take.displacement(10.4 + d) for d in (-1e-6, 1e-6, 0.5 * take.coast, take.coast,
                                                   take.coast + 1.0)]
        assert x[1] - x[0] == pytest.approx(take.v_land * 2e-6, rel=1e-3)
        assert x[0] < x[2] < x[3] == pytest.approx(x[4])
        h = 1e-4
        v_end = (take.displacement(take.end) - take.displacement(take.end - h)) / h
        assert abs(v_end) < 0.01 * take.v_land
    with pytest.raises(TruthError, match='static'):
        PulleyTake(BoardParams.paper_experiment().replace(mu_s=0.5), 0.01, 0.0, 0.4)


def test_truth_board_refuses_bad_pulley_masses():
    for masses in ('abc', '-0.1', '0.05,nan'):
        r = subprocess.run([sys.executable, '-m', 'kf_board_ros.lab.truth_board', '--truth',
                            'config/lab_truth.yaml', '--pulley-masses', masses],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and 'pulley' in r.stderr, (masses, r.stderr)


def test_pulley_takes_on_the_truth_board_continue_from_where_the_board_is():
    with _offline_truth_board('wheel_inertia', 3, 50.0) as (board, now):
        at_rest = board.plant.pose_at(now[0])
        first = board.start_pulley(0.06)
        assert board.source.pose_at(now[0]) == pytest.approx(at_rest)
        now[0] = first.end + 0.5
        moved = board.source.pose_at(now[0])
        assert moved[0] - at_rest[0] == pytest.approx(first.displacement(now[0]))
        assert moved[1] - at_rest[1] == pytest.approx(moved[0] - at_rest[0])   # slider rides along
        assert moved[2] == pytest.approx(at_rest[2])
        second = board.start_pulley(0.08)
        assert board.source.pose_at(now[0]) == pytest.approx(moved)      # no jump at the start
        now[0] = second.end + 0.5
        assert board.source.pose_at(now[0])[0] > moved[0] + 0.05


def test_a_pulley_take_is_built_without_the_bricks_lock(monkeypatch):
    """Building a take (its integration, formerly a first heavy import) must not hold the
    brick's lock: while it did, EV3 replies and mocap frames stalled and the first pull of a
    lab run fell into a 0.2-1.2 s gap of the stream (issue 12.5)."""
    import threading

    from kf_board_ros.lab import truth_board as tb
    with _offline_truth_board('wheel_inertia', 3, 50.0) as (board, now):
        # the board imported what a take needs before it served anything
        assert 'kf_board_ros.ident.calibration' in sys.modules
        held: list[bool] = []

        class WatchedTake(tb.PulleyTake):
            def __init__(self, *args, **kwargs):
                got = []

                def try_lock():          # as the EV3 server or the mocap thread would
                    got.append(board.brick.lock.acquire(timeout=2.0))
                    if got[0]:
                        board.brick.lock.release()
                probe = threading.Thread(target=try_lock)
                probe.start()
                probe.join()
                held.append(not got[0])
                super().__init__(*args, **kwargs)

        monkeypatch.setattr(tb, 'PulleyTake', WatchedTake)
        take = board.start_pulley(0.06)
        assert held == [False]
        assert take.end > now[0]


def test_truth_board_repeats_the_last_mass_on_sigusr2():
    """SIGUSR1 takes the next mass, SIGUSR2 the last take's again (a take the recording spoilt
    is repeated with its own mass, not the next one); nothing to repeat or none left: said."""
    import queue
    import signal
    import threading
    proc = subprocess.Popen(
        [sys.executable, '-u', '-m', 'kf_board_ros.lab.truth_board', '--truth',
         'config/lab_truth.yaml', '--pulley-masses', '0.05,0.08', '--unicast',
         '--data-port', '0', '--status-period', '0'],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    # a reader thread, not select() on the pipe: the three start-up lines often arrive in one
    # chunk, the first readline() buffers all of them and select() then waits on an empty
    # pipe (how this test failed on a busy machine)
    inbox: queue.Queue = queue.Queue()
    reader = threading.Thread(target=lambda: [inbox.put(line) for line in proc.stdout],
                              daemon=True)
    reader.start()

    def wait_for(text, timeout=60.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                line = inbox.get(timeout=0.5)
            except queue.Empty:
                continue
            lines.append(line.rstrip())
            if text in line:
                return
        raise AssertionError(f'no {text!r} in {lines}')
    try:
        wait_for('ready')
        proc.send_signal(signal.SIGUSR2)
        wait_for('no take to repeat for take 1')
        for sig, said in ((signal.SIGUSR1, 'pulley take 1: 0.05 kg'),
                          (signal.SIGUSR2, 'pulley take 2: 0.05 kg (repeated)'),
                          (signal.SIGUSR1, 'pulley take 3: 0.08 kg'),
                          (signal.SIGUSR2, 'pulley take 4: 0.08 kg (repeated)')):
            proc.send_signal(sig)
            wait_for(said)
            wait_for(said.split(':')[0] + ' done')
        proc.send_signal(signal.SIGUSR1)
        wait_for('no pulley mass left for take 5')
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
