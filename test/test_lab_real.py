"""real_lab (the real experiment in one command) against emulators started as SEPARATE
processes, reached by address as a real rig would be: the truth board (an EV3 emulator and a
NatNet emulator around one board) is started by the test, not by the lab."""
import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from kf_board_ros.lab.graph import tcp_accepts
from kf_board_ros.lab.netutil import free_tcp_port, free_udp_port

pytestmark = [pytest.mark.ros]

ROOT = Path(__file__).resolve().parent.parent


@contextlib.contextmanager
def _rig(tmp_path):
    """A truth_board process on free loopback ports; yields the real_lab address options."""
    ev3, command, data = free_tcp_port(), free_udp_port(), free_udp_port()
    log = open(tmp_path / 'rig.log', 'w')
    proc = subprocess.Popen(
        [sys.executable, '-u', '-m', 'kf_board_ros.lab.truth_board', '--truth',
         'config/lab_truth.yaml', '--ev3-port', str(ev3), '--natnet-command-port', str(command),
         '--data-port', str(data)], cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
        start_new_session=True)
    try:
        deadline = time.monotonic() + 90
        while not tcp_accepts('127.0.0.1', ev3):        # the rig is up, as a powered brick
            assert proc.poll() is None and time.monotonic() < deadline, \
                (tmp_path / 'rig.log').read_text()
            time.sleep(0.2)
        yield ['--ev3-transport', 'tcp', '--ev3-host', '127.0.0.1', '--ev3-port', str(ev3),
               '--natnet-server', '127.0.0.1', '--local-address', '127.0.0.1',
               '--command-port', str(command), '--data-port', str(data)]
    finally:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        log.close()


def _real_lab(tmp_path, *args, timeout=300):
    env = dict(os.environ)
    env.pop('ROS_DOMAIN_ID', None)
    r = subprocess.run([sys.executable, '-u', '-m', 'kf_board_ros.lab.real', '--out',
                        str(tmp_path / 'out'), '--total-mass', '0.17', *args], cwd=ROOT,
                       env=env, capture_output=True, text=True, timeout=timeout)
    print(r.stdout, r.stderr)
    return r


def test_dry_run_checks_everything_and_records_nothing(tmp_path):
    with _rig(tmp_path) as rig:
        r = _real_lab(tmp_path, *rig, '--dry-run', '--run-dir', str(tmp_path / 'run'))
        assert r.returncode == 0, r.stderr
        for name in ('brick reachable', 'battery', 'motor on port A turns',
                     'rigid bodies named', 'Motive streaming', 'board tracked', 'clocks'):
            assert f'[ok  ] {name}:' in r.stdout, name
        assert 'dry run: every check passed' in r.stdout
        assert not (tmp_path / 'run' / 'bags').exists()
        # the wrong motor port and an unknown body: exit 4, each failed check with its advice
        r = _real_lab(tmp_path, *rig, '--dry-run', '--motor-port', 'B',
                      '--run-dir', str(tmp_path / 'run_b'))
        assert r.returncode == 4
        assert '[FAIL] motor on port B turns: 0 deg' in r.stdout
        assert 'plugged into port B' in r.stdout and 'pre-flight failed' in r.stderr
        r = _real_lab(tmp_path, *rig, '--dry-run', '--bodies', 'plank,slider',
                      '--run-dir', str(tmp_path / 'run_c'))
        assert r.returncode == 4 and "rigid bodies ['plank']" in r.stdout
    # nothing listening any more: the brick is the first thing named
    r = _real_lab(tmp_path, *rig, '--dry-run', '--run-dir', str(tmp_path / 'run_d'))
    assert r.returncode == 4 and '[FAIL] brick reachable' in r.stdout


def test_bad_options_exit_2(tmp_path):
    r = _real_lab(tmp_path, '--total-mass', '-1', '--dry-run', timeout=60)
    assert r.returncode == 2 and '--total-mass' in r.stderr
    r = _real_lab(tmp_path, '-p', 'stall_torque', '--dry-run', timeout=60)
    assert r.returncode == 2 and 'NAME:=VALUE' in r.stderr


@pytest.mark.slow
@pytest.mark.timeout(1500)          # a whole run: identify and doctor, minutes on a busy machine
def test_the_real_experiment_against_the_rig_identifies_and_reports(tmp_path):
    with _rig(tmp_path) as rig:
        r = _real_lab(tmp_path, *rig, '--time-scale', '0.5', '--run-dir',
                      str(tmp_path / 'run'), '-p', 'stall_torque:=0.3',
                      '-p', 'no_load_speed:=188.49555921538757', timeout=1500)
    assert r.returncode == 0, r.stderr
    run = tmp_path / 'run'
    for path in ('bags/identification/metadata.yaml', 'bags/validation/metadata.yaml',
                 'identify/identified.yaml', 'doctor/report.json', 'report.md'):
        assert (run / path).exists(), path
    assert 'held-out RMSE of board x' in r.stdout


@contextlib.contextmanager
def _two_emulators(tmp_path, battery):
    """ev3_emulator and natnet_emulator as two separate processes (two boards: fine for the
    checks, which look at each instrument alone)."""
    ev3, command, data = free_tcp_port(), free_udp_port(), free_udp_port()
    procs = [subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.DEVNULL,
                              stderr=subprocess.STDOUT, start_new_session=True) for argv in (
        [sys.executable, '-m', 'kf_board_ros.ev3.emulator_cli', '--port', str(ev3),
         '--battery', str(battery)],
        [sys.executable, '-m', 'kf_board_ros.mocap.emulator_cli', '--command-port',
         str(command), '--data-port', str(data), '--multicast', '--rate', '120'])]
    try:
        deadline = time.monotonic() + 90
        while not tcp_accepts('127.0.0.1', ev3):
            assert all(p.poll() is None for p in procs) and time.monotonic() < deadline
            time.sleep(0.2)
        yield ['--ev3-transport', 'tcp', '--ev3-port', str(ev3), '--command-port',
               str(command), '--data-port', str(data)]
    finally:
        for p in procs:
            os.killpg(p.pid, signal.SIGINT)
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()


def test_dry_run_against_ev3_emulator_and_natnet_emulator_processes(tmp_path):
    with _two_emulators(tmp_path, 6.4) as rig:
        r = _real_lab(tmp_path, *rig, '--dry-run', '--run-dir', str(tmp_path / 'low'))
    assert r.returncode == 4
    assert '[FAIL] battery: 6.40 V (min 7 V) -> charge or replace the batteries' in r.stdout
    with _two_emulators(tmp_path, 7.9) as rig:
        r = _real_lab(tmp_path, *rig, '--dry-run', '--run-dir', str(tmp_path / 'ok'))
    assert r.returncode == 0, r.stderr
    assert '[ok  ] battery: 7.90 V' in r.stdout and '[ok  ] clocks:' in r.stdout
