"""The virtual lab end to end (the README's main job), and its failure handling.

* the whole run with a short experiment: every stage produces its output, the report names
  the cause the lab hid (an effect id drawn at random at test time, seeded and printed), and the
  twin after identification tracks the held-out run better than before (RMSE printed);
* killing the emulators mid-run stops the run cleanly with a message naming what died;
* SIGINT to the lab stops every child.
"""
import importlib.util
import json
import math
import os
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from kf_board_ros.lab.truth import EFFECT_IDS

# A whole lab run took 6-9 min on 2 cores at load 15-20 (3 min quiet): the suite's 300 s
# default stopped the run's fixture mid-doctor. The run itself bounds its children's times.
pytestmark = [pytest.mark.ros, pytest.mark.slow, pytest.mark.timeout(1500)]

ROOT = Path(__file__).resolve().parent.parent


def _children_of(pid: int) -> dict[int, str]:
    """pid -> cmdline of the live direct children of ``pid``."""
    out = {}
    for entry in os.listdir('/proc'):
        if not entry.isdigit():
            continue
        try:
            with open(f'/proc/{entry}/stat') as f:
                fields = f.read().rsplit(')', 1)[1].split()
            if int(fields[1]) != pid or fields[0] == 'Z':
                continue
            with open(f'/proc/{entry}/cmdline', 'rb') as f:
                out[int(entry)] = f.read().replace(b'\0', b' ').decode()
        except (FileNotFoundError, ProcessLookupError, IndexError):
            continue
    return out


def _gone(pid: int) -> bool:
    try:
        with open(f'/proc/{pid}/stat') as f:
            return f.read().rsplit(')', 1)[1].split()[0] == 'Z'
    except FileNotFoundError:
        return True


def _start_lab(tmp_path, *args):
    env = dict(os.environ)
    env.pop('ROS_DOMAIN_ID', None)          # the lab leases its own
    return subprocess.Popen(
        [sys.executable, '-u', '-m', 'kf_board_ros.lab.cli', '--no-figures', '--out',
         str(tmp_path / 'out'), '--run-dir', str(tmp_path / 'run'), *args],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        start_new_session=True)


def _read_until(proc, pattern, timeout, seen):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        seen.append(line.rstrip())
        print(line.rstrip())
        if re.search(pattern, line):
            return
    raise AssertionError(f'no /{pattern}/ in the lab output:\n' + '\n'.join(seen))


def _finish(proc, timeout, seen):
    try:
        rest, _ = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    seen.extend(rest.splitlines())
    print(rest)
    return '\n'.join(seen)


def test_killing_the_emulators_mid_run_stops_cleanly(tmp_path):
    proc = _start_lab(tmp_path, '--time-scale', '0.5', '--until', 'experiments')
    seen: list[str] = []
    try:
        _read_until(proc, r'identification run +\d', 120, seen)
        children = _children_of(proc.pid)
        truth = [p for p, cmd in children.items() if 'kf_board_ros.lab.truth_board' in cmd]
        assert len(truth) == 1, children
        assert any('motor_driver_node' in c for c in children.values())
        assert any('mocap_node' in c for c in children.values())
        os.kill(truth[0], signal.SIGKILL)
        text = _finish(proc, 60, seen)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 3, text
    assert ("virtual_lab: FAILED: child 'truth_board' (the EV3 emulator + NatNet emulator "
            "serving the hidden truth board) died unexpectedly while running the "
            "identification experiment (killed by SIGKILL)") in text
    assert 'last output of truth_board:' in text and '| ready' in text
    assert text.count('FAILED') == 1                         # one clear message
    for pid in children:
        deadline = time.monotonic() + 10
        while not _gone(pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert _gone(pid), f'{children[pid]} left behind'


def test_sigint_stops_the_lab_and_every_child(tmp_path):
    proc = _start_lab(tmp_path, '--time-scale', '0.5', '--until', 'experiments')
    seen: list[str] = []
    try:
        _read_until(proc, r'motor_driver_node and mocap_node active', 120, seen)
        children = _children_of(proc.pid)
        assert len(children) >= 3, children
        proc.send_signal(signal.SIGINT)
        text = _finish(proc, 60, seen)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, text
    assert 'virtual_lab: interrupted by SIGINT: stopping every child' in text
    for pid in children:
        deadline = time.monotonic() + 10
        while not _gone(pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert _gone(pid), f'{children[pid]} left behind'


def test_twin_only_is_the_old_main_job(tmp_path):
    r = subprocess.run([sys.executable, '-m', 'kf_board_ros.lab.cli', '--twin-only',
                        '--no-figures', '--out', str(tmp_path)], cwd=ROOT, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert re.search(r'Sec\. 3\.2 LEGO  : crank  18\.1\d rad/s  gait  2\.8\d Hz', r.stdout)


def test_bad_options_are_clear(tmp_path):
    r = subprocess.run([sys.executable, '-m', 'kf_board_ros.lab.cli', '--no-figures',
                        '--effect', 'gremlins', '--run-dir', str(tmp_path / 'r')], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "unknown effect id 'gremlins'" in r.stderr


@pytest.fixture(scope='module')
def lab_run(tmp_path_factory):
    """One whole lab run (the README's main job, profiles at half length) for the tests below."""
    tmp_path = tmp_path_factory.mktemp('lab')
    seed = int(os.environ.get('KF_LAB_SEED', time.time_ns() % 100000))
    effect = random.Random(seed).choice(EFFECT_IDS)
    print(f'lab test: hidden effect {effect!r} (seed {seed}; rerun with KF_LAB_SEED={seed})')
    doctor_ready = importlib.util.find_spec('kf_board_ros.doctor.cli') is not None
    until = [] if doctor_ready else ['--until', 'identify']
    proc = _start_lab(tmp_path, '--effect', effect, '--seed', str(seed), '--time-scale', '0.5',
                      *until)
    text = _finish(proc, 1500, [])
    return {'proc': proc, 'text': text, 'run': tmp_path / 'run', 'effect': effect,
            'seed': seed, 'doctor_ready': doctor_ready}


def test_whole_lab_run_produces_every_stage(lab_run):
    proc, text, run, effect = (lab_run[k] for k in ('proc', 'text', 'run', 'effect'))
    assert proc.returncode == 0, text
    # every stage produced its output
    truth = run / 'truth' / 'truth.yaml'
    assert truth.exists() and (run / 'truth' / 'state.csv').exists()
    for bag in ('identification', 'validation'):
        assert (run / 'bags' / bag / 'metadata.yaml').exists()
    assert (run / 'identify' / 'identified.yaml').exists()
    assert 'params' in json.loads((run / 'identify' / 'report.json').read_text())
    for name in ('truth_board', 'motor_driver_node', 'mocap_node', 'recorder_identification',
                 'experiment_identification', 'identify'):
        assert (run / 'logs' / f'{name}.log').exists()
    if not lab_run['doctor_ready']:
        pytest.skip('the doctor CLI (kf_board_ros.doctor.cli) does not exist: stages doctor, '
                    'score, replay and report were not run')
    doctor = json.loads((run / 'doctor' / 'report.json').read_text())
    assert {'discrepancy_detected', 'cause', 'baseline', 'ranking'} <= set(doctor)
    assert (run / 'doctor' / 'extended.yaml').exists()
    assert (run / 'bags' / 'replay' / 'metadata.yaml').exists()
    report = json.loads((run / 'report.json').read_text())
    md = (run / 'report.md').read_text()
    assert (run / 'report_validation.png').stat().st_size > 10_000
    assert f'report: {(run / "report.md").resolve()}' in text
    rmse = report['heldout_rmse_m']
    print(f'held-out RMSE of board x: before {rmse["before"] * 1e3:.2f} mm, identified '
          f'{rmse["identified"] * 1e3:.2f} mm, identified + extended '
          f'{rmse["extended"] * 1e3:.2f} mm; live twins {report["live_rmse_m"]}; doctor named '
          f'{doctor["cause"]!r}, the lab hid {effect!r}')
    assert report['hidden_effects'] == [effect]
    assert f"Hidden cause (the lab's truth): **{effect}**" in md
    assert f'Cause named by the doctor: **{doctor["cause"]}**' in md
    assert set(report['live_rmse_m']) == {'before', 'identified', 'extended'}
    assert all(np.isfinite(v) for v in rmse.values())


def test_whole_lab_run_improves_the_twin(lab_run):
    """The twin after identification (and the doctor's extension) predicts the held-out
    validation run better than the twin before (its own parameters file)."""
    run = lab_run['run']
    if not lab_run['doctor_ready'] or lab_run['proc'].returncode != 0:
        pytest.skip('no complete lab run')
    from kf_board_ros.bag.reader import read_experiment
    from kf_board_ros.lab.compare import predict, run_data
    from kf_board_ros.lab.truth import load_truth
    rmse = json.loads((run / 'report.json').read_text())['heldout_rmse_m']
    # the limit of an open-loop prediction of this run: the hidden board's own parameters.
    # Where stick phases dominate, whether the board slips back in a cycle turns on a few
    # per cent of torque (the driver's back-EMF compensation ripples by +-2.5 %), and the
    # truth itself predicted a validation run worse than the twin before (3.8 vs 2.2 mm,
    # static friction, seed 6714): "better than before" is then luck, not identification
    validation = run_data(read_experiment(run / 'bags' / 'validation', '/kf_board'))
    oracle = predict(load_truth(run / 'truth' / 'truth.yaml').params, validation).rmse
    print(f'held-out RMSE of board x: before {rmse["before"] * 1e3:.2f} mm, identified '
          f'{rmse["identified"] * 1e3:.2f} mm, extended {rmse["extended"] * 1e3:.2f} mm; the '
          f"truth's own parameters {oracle * 1e3:.2f} mm")
    assert rmse['extended'] < max(rmse['before'], 1.25 * oracle)


def test_whole_lab_run_names_the_hidden_cause(lab_run):
    """Never a wrong cause (issue 11's rule): the doctor names the effect the lab hid, or
    reports it as explaining the recording equally well (BIC within its tie margin, listed in
    the report), or names none ('unexplained' / no discrepancy) and the report says MISSED.

    The effect is drawn at random per run (seed printed): how often the lab's hidden effect is
    named is a measured rate (docs/doctor.md), not something one draw can assert; a wrong cause
    presented as found fails on any draw."""
    run, effect, seed = lab_run['run'], lab_run['effect'], lab_run['seed']
    if not lab_run['doctor_ready'] or lab_run['proc'].returncode != 0:
        pytest.skip('no complete lab run')
    doctor = json.loads((run / 'doctor' / 'report.json').read_text())
    report = json.loads((run / 'report.json').read_text())
    md = (run / 'report.md').read_text()
    ties = doctor.get('equally_explained_by') or []
    cause = doctor['cause']
    print(f'doctor named {cause!r} (equally explained by {ties}), the lab hid {effect!r} '
          f'(KF_LAB_SEED={seed})')
    named = cause == effect or effect in ties
    assert named or cause in (None, 'unexplained'), \
        f'a wrong cause: doctor named {cause!r} (ties {ties}), the lab hid {effect!r} ' \
        f'(KF_LAB_SEED={seed})'
    if named:
        assert report['match'] and '**MATCH' in md
    else:
        assert report['match'] is False and '**MISSED**' in md


# --------------------------------------------------------------------------- separating takes
def _tie_report(**changes):
    rep = {'discrepancy_detected': True, 'cause': 'floor_slope',
           'equally_explained_by': ['direction_dependent_friction'], 'confounded': [],
           'recommendations': [{'effect': 'floor_slope', 'experiment': 'a take with the board '
                                'turned around (heading reversed)', 'why': 'nearly equivalent'}]}
    rep.update(changes)
    return rep


def test_separating_takes_asks_for_the_board_turned_around_on_the_heading_tie():
    from kf_board_ros.lab.pipeline import separating_takes
    assert separating_takes(_tie_report()) == ['turned']
    # one of the pair confounded (with its separating experiment advised) asks as well
    assert separating_takes(_tie_report(cause='direction_dependent_friction',
                                        equally_explained_by=[])) == ['turned']
    # named apart, another tie, nothing found, or both headings already there: nothing
    assert separating_takes(_tie_report(equally_explained_by=[], recommendations=[])) == []
    assert separating_takes(_tie_report(cause='viscous_friction',
                                        equally_explained_by=['rod_mass'],
                                        recommendations=[])) == []
    assert separating_takes(_tie_report(discrepancy_detected=False)) == []
    assert separating_takes(_tie_report(takes=[{'heading': 1}, {'heading': -1}])) == []
    assert separating_takes({}) == []


def _drive(board, now, seconds):
    out = board.brick.outputs[0]
    out.running, out.power = True, 60
    for _ in range(int(seconds / 0.01)):
        now[0] += 0.01
        board.brick.advance_to(now[0])


def test_truth_board_turned_around_mirrors_the_poses_and_meets_the_opposite_slope():
    """truth_board --heading -1: the same board on the same floor turned around: the plant
    meets the floor slope with the opposite sign in its frame, the mocap sees the board
    mirrored along x with yaw pi (what the doctor's heading comes from)."""
    pytest.importorskip('kf_board_ros.ev3.emulator')
    pytest.importorskip('kf_board_ros.mocap.emulator')
    from kf_board_ros.ident.measurement import board_yaw
    from kf_board_ros.lab.truth import LabHardware, draw_truth
    from kf_board_ros.lab.truth_board import TruthBoard
    from kf_board_ros.model.params import BoardParams
    truth = draw_truth('floor_slope', 3, BoardParams.paper_experiment())
    assert truth.params.floor_slope != 0
    x_end = {}
    for heading in (1, -1):
        now = [50.0]
        board = TruthBoard(truth, clock=lambda: now[0], ev3_port=0, natnet_command_port=0,
                           data_port=0, multicast=False, heading=heading)
        try:
            assert board.board_params.floor_slope == pytest.approx(
                heading * truth.params.floor_slope)
            _drive(board, now, 2.0)
            x_end[heading] = board.plant.stepper.x1
            board.source.hw = LabHardware(mocap_noise=1e-12)
            poses = board.source(now[0] - board.source.origin)
            x1 = board.plant.pose_at(now[0] - truth.params.sensor_latency)[0]
            assert poses['board'].position[0] == pytest.approx(heading * (x1 + 0.04), abs=1e-9)
            yaw = board_yaw(np.array([poses['board'].orientation]))
            assert math.cos(yaw) == pytest.approx(heading)
        finally:
            board.close()
    # the board walks forward either way, up the slope one way and down it the other
    assert x_end[1] > 0.005 and x_end[-1] > 0.005
    assert abs(x_end[1] - x_end[-1]) > 1e-4


def test_lab_records_the_turned_take_and_diagnoses_both_on_a_tie(tmp_path):
    """stage_doctor: a tie of the heading pair -> the one-take diagnosis kept, the lab
    restarted with the board turned around, the identification profile recorded again, the
    doctor on both bags; no tie -> nothing more."""
    from kf_board_ros.lab.pipeline import LabOptions, LabPipeline
    calls = []

    class FakeTruth:
        class params:   # noqa: N801
            M, m = 0.1, 0.05

    def make(first_report, name):
        pipe = LabPipeline(LabOptions(run_dir=tmp_path / name), supervisor=None,
                           say=lambda s: None)
        pipe.result.truth = FakeTruth
        pipe.result.bags['identification'] = tmp_path / 'identification'

        def doctor(bags, out):
            calls.append(('doctor', [Path(b).name for b in bags]))
            out.mkdir(parents=True)
            rep = first_report if len(bags) == 1 else {
                'discrepancy_detected': True, 'cause': 'floor_slope',
                'equally_explained_by': [], 'takes': [{'heading': 1}, {'heading': -1}]}
            (out / 'report.json').write_text(json.dumps(rep))
            return rep
        pipe._doctor = doctor
        pipe._start_lab = lambda heading=1: calls.append(('lab', heading))
        pipe.stop_lab = lambda: calls.append(('stop',))

        def experiment(name, source):
            calls.append(('record', name))
            pipe.result.bags[name] = tmp_path / name
        pipe.run_experiment = experiment
        pipe._write_extended = lambda report: None
        return pipe
    pipe = make(_tie_report(), 'tie')
    pipe.stage_doctor()
    assert calls == [('doctor', ['identification']), ('lab', -1), ('record', 'turned'),
                     ('stop',), ('doctor', ['identification', 'turned'])]
    assert pipe.result.doctor_one_take['equally_explained_by'] == \
        ['direction_dependent_friction']
    assert pipe.result.doctor_report['cause'] == 'floor_slope'
    assert (pipe.o.run_dir / 'doctor_one_take' / 'report.json').exists()
    assert (pipe.o.run_dir / 'doctor' / 'report.json').exists()
    calls.clear()
    pipe = make(_tie_report(cause='viscous_friction', equally_explained_by=[],
                            recommendations=[]), 'apart')
    pipe.stage_doctor()
    assert calls == [('doctor', ['identification'])] and pipe.result.doctor_one_take is None
