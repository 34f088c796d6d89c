"""Torque profiles (the experiment's input) and torque_profile_node."""
import math
import subprocess
import sys
import time

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from kf_board_ros.lab.compare import RunData, gain, predict
from kf_board_ros.lab.errors import StageError
from kf_board_ros.model.profile import ProfileError, TorqueProfile, profile_arrays


def test_profile_zero_order_hold_and_end():
    p = TorqueProfile.from_file('config/lab_experiment.yaml')
    assert p.times == (0.0, 4.0, 8.0) and p.duration == 12.0
    assert p.value_at(-0.1) == 0.0
    assert p.value_at(0.0) == 0.16 and p.value_at(3.999) == 0.16
    assert p.value_at(4.0) == 0.20 and p.value_at(11.99) == 0.13
    assert p.value_at(12.0) == 0.0
    half = p.scaled(0.5)
    assert half.times == (0.0, 2.0, 4.0) and half.duration == 6.0 and half.values == p.values
    assert profile_arrays(p) == ([0.0, 4.0, 8.0, 12.0], [0.16, 0.2, 0.13, 0.0])
    assert TorqueProfile.from_file('config/lab_validation.yaml').duration == 9.0


def test_default_duration():
    p = TorqueProfile.from_values({'torque_profile_times': [0, 2, 4],
                                   'torque_profile_values': [0.1, 0.2, 0.1]})
    assert p.duration == 6.0


@pytest.mark.parametrize('values, message', [
    ({'torque_profile_values': [0.1]}, 'missing parameter torque_profile_times'),
    ({'torque_profile_times': [0.0, 1.0], 'torque_profile_values': [0.1]}, 'same length'),
    ({'torque_profile_times': [1.0], 'torque_profile_values': [0.1]}, 'start at 0'),
    ({'torque_profile_times': [0.0, 2.0, 1.0], 'torque_profile_values': [0, 0, 0]},
     'increase strictly'),
    ({'torque_profile_times': [0.0], 'torque_profile_values': [float('nan')]}, 'finite'),
    ({'torque_profile_times': [0.0], 'torque_profile_values': [50.0]}, '10 N m'),
    ({'torque_profile_times': [0.0, 5.0], 'torque_profile_values': [0.1, 0.1], 'duration': 4.0},
     'after the last step'),
    ({'torque_profile_times': 3, 'torque_profile_values': [0.1]}, 'lists of numbers'),
    ({'torque_profile_times': ['a'], 'torque_profile_values': [0.1]}, 'not a finite number'),
])
def test_bad_profiles(values, message):
    with pytest.raises(ProfileError, match=message):
        TorqueProfile.from_values(values)


def test_bad_profile_file(tmp_path):
    path = tmp_path / 'p.yaml'
    path.write_text('/**:\n  ros__parameters:\n    torque_profile_times: [0.0]\n')
    with pytest.raises(ProfileError, match=f'{path}: missing parameter torque_profile_values'):
        TorqueProfile.from_file(path)
    with pytest.raises(ProfileError, match='cannot read'):
        TorqueProfile.from_file(tmp_path / 'none.yaml')


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=5),
       st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=5),
       st.one_of(st.none(), st.floats()))
def test_profile_garbage_is_refused_or_valid(times, values, duration):
    try:
        p = TorqueProfile.from_values({'torque_profile_times': times,
                                       'torque_profile_values': values, 'duration': duration})
    except ProfileError:
        return
    assert p.times[0] == 0.0 and all(math.isfinite(v) for v in p.values)
    assert p.value_at(p.duration) == 0.0


def _synthetic_run(params, t_end=3.0, noise=0.0):
    """A RunData from the model itself (the twin that made it must score ~0)."""
    from kf_board_ros.model.simulator import simulate
    t = np.arange(0.0, t_end, 1 / 120)
    tu, uu = np.array([0.0, 1.5]), np.array([0.17, 0.2])
    traj = simulate(params.replace(torque=0.0), t_end, t_out=t, torque=(tu, uu))
    x = traj.x1 + np.random.default_rng(0).normal(0, noise, t.size)
    return RunData(100.0, t, x, tu, uu, t, traj.theta, traj.omega, float(t[-1]))


def test_predict_scores_the_true_model_best():
    from kf_board_ros.model.params import BoardParams
    truth = BoardParams.paper_experiment().replace(viscous_friction=0.4)
    data = _synthetic_run(truth, noise=2e-4)
    right = predict(truth, data)
    wrong = predict(BoardParams.paper_experiment(), data)
    assert right.rmse < 4e-4 < wrong.rmse
    assert gain(wrong.rmse, right.rmse) > 0.5
    assert math.isnan(gain(0.0, 1.0))


def test_predict_latency_shift():
    from kf_board_ros.model.params import BoardParams
    base = BoardParams.paper_experiment()
    data = _synthetic_run(base)
    lagged = RunData(data.t0, data.t_board + 0.03, data.x_board, data.t_cmd, data.u_cmd,
                     data.t_crank, data.theta, data.omega, data.duration)
    assert predict(base.replace(sensor_latency=0.03), lagged).rmse < \
        0.2 * predict(base, lagged).rmse


def test_run_data_refuses_empty_or_idle_recordings():
    from kf_board_ros.bag.experiment import Experiment, JointSeries, PoseSeries, ScalarSeries
    from kf_board_ros.lab.compare import run_data
    with pytest.raises(StageError, match='no /kf_board/board/pose messages'):
        run_data(Experiment())
    t = np.arange(5.0)
    idle = Experiment(board=PoseSeries.from_arrays(t, np.zeros((5, 3))),
                      crank=JointSeries.from_arrays(t, np.zeros(5)),
                      torque_command=ScalarSeries.from_arrays(t, np.zeros(5)))
    with pytest.raises(StageError, match='every torque command is 0'):
        run_data(idle)


@pytest.mark.ros
def test_torque_profile_node_publishes_the_staircase_and_exits(ros_context, tmp_path):
    import rclpy
    from std_msgs.msg import Float64
    path = tmp_path / 'p.yaml'
    path.write_text('/**:\n  ros__parameters:\n    torque_profile_times: [0.0, 0.5]\n'
                    '    torque_profile_values: [0.1, 0.2]\n    duration: 1.0\n')
    node = rclpy.create_node('probe', namespace='/kf_board', context=ros_context)
    got = []
    node.create_subscription(Float64, 'motor/torque_command',
                             lambda m: got.append((time.monotonic(), m.data)), 10)
    proc = subprocess.Popen([sys.executable, '-m', 'kf_board_ros.ros.torque_profile_node',
                             '--ros-args', '--params-file', str(path), '-r', '__ns:=/kf_board'],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        executor = rclpy.executors.SingleThreadedExecutor(context=ros_context)
        executor.add_node(node)
        deadline = time.monotonic() + 30
        while proc.poll() is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        for _ in range(10):
            executor.spin_once(timeout_sec=0.02)
    finally:
        if proc.poll() is None:
            proc.kill()
        out = proc.communicate(timeout=10)[0]
        node.destroy_node()
    assert proc.returncode == 0, out
    assert 'profile started' in out and 'profile done' in out
    values = [v for _, v in got]
    assert 0.1 in values and 0.2 in values and values[-1] == 0.0
    first_02 = next(t for t, v in got if v == 0.2)
    first = got[0][0]
    assert 0.4 < first_02 - first < 0.7                  # the step at 0.5 s
    assert values.index(0.2) > values.index(0.1)


def test_torque_profile_node_refuses_a_bad_profile(tmp_path):
    path = tmp_path / 'p.yaml'
    path.write_text('/**:\n  ros__parameters:\n    torque_profile_times: [0.0, 0.5]\n'
                    '    torque_profile_values: [0.1]\n')
    r = subprocess.run([sys.executable, '-m', 'kf_board_ros.ros.torque_profile_node',
                        '--ros-args', '--params-file', str(path)], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and 'same length' in r.stderr


def test_no_ros_node_imports_the_lab_that_starts_it():
    """The lab starts the ros nodes; a node importing kf_board_ros.lab made a process-level
    cycle (issue 13): the profile lives in the model core."""
    code = ('import sys, pkgutil, importlib, kf_board_ros.ros as r\n'
            'for m in pkgutil.iter_modules(r.__path__):\n'
            '    importlib.import_module("kf_board_ros.ros." + m.name)\n'
            'print(sorted(n for n in sys.modules if n.startswith("kf_board_ros.lab")))\n')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == '[]'
