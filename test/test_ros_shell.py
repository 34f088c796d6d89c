"""The node shell of every kf_board_ros node (ros/_shell.py), as a ROS user meets it.

Per node: ``-p <double>:=<int>`` starts the node (a real process, seen on the ROS graph, stopped
by SIGTERM without a traceback), an unknown parameter is refused naming it (exit 1), and an
INTEGER set at run time through the SetParameters service (what ``ros2 param set NODE rate 50``
sends) is taken for the declared double. A lifecycle node whose autostart configure fails
exits 1 without a traceback. Params files shared by several nodes (``/**``) still work.
"""
import os
from pathlib import Path
import signal
import socket
import time

import numpy as np
import pytest

rclpy = pytest.importorskip('rclpy')
from rcl_interfaces.msg import Parameter as ParameterMsg  # noqa: E402
from rcl_interfaces.msg import ParameterType, ParameterValue  # noqa: E402
from rcl_interfaces.srv import SetParameters  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from kf_board_ros.bag.experiment import Experiment, PoseSeries  # noqa: E402
from kf_board_ros.bag.writer import write_experiment  # noqa: E402
from kf_board_ros.ros._shell import (  # noqa: E402
    as_double, given_parameter_names, package_parameter_names)

pytestmark = pytest.mark.ros
STARTUP_TIMEOUT = 90.0   # first start of a fresh checkout compiles the numba kernels
T0 = 1_700_000_000.0


def free_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


@pytest.fixture
def bag(tmp_path):
    t = T0 + np.arange(0.0, 1.0, 0.01)
    board = PoseSeries.from_arrays(t, np.c_[0.01 * (t - T0), 0 * t, 0 * t], recv=t + 0.001)
    return str(write_experiment(tmp_path / 'src', Experiment(board=board)))


def nodes(tmp_path, bag):
    """name -> (module, extra parameters, a double parameter, an integer for it)."""
    return {
        'sim_node': ('kf_board_ros.ros.sim_node', [], 'rate', 50),
        'motor_driver_node': ('kf_board_ros.ros.motor_driver_node', [], 'max_torque', 1),
        'mocap_node': ('kf_board_ros.ros.mocap_node',
                       ['multicast:=false', 'data_port:=0', f'command_port:={free_port()}'],
                       None, None),
        'recorder': ('kf_board_ros.ros.recorder_node', [f'output:={tmp_path / "rec"}'],
                     'flush_period', 1),
        'replayer': ('kf_board_ros.ros.replayer_node', [f'bag:={bag}', 'loop:=true'],
                     'rate', 2),
        'identification_node': ('kf_board_ros.ros.identification_node', [], 'window', 10),
        'torque_profile_node': ('kf_board_ros.ros.torque_profile_node',
                                ['wait_for_subscribers:=0', 'torque_profile_times:=[0, 1]',
                                 'torque_profile_values:=[0, 0]'], 'duration', 2),
        'board_viz_node': ('kf_board_ros.ros.board_viz_node', [], 'spacing', 1),
    }


NODE_NAMES = ('sim_node', 'motor_driver_node', 'mocap_node', 'recorder', 'replayer',
              'identification_node', 'torque_profile_node', 'board_viz_node')


def ros_args(extra):
    out = ['--ros-args']
    for item in extra:
        out += ['-p', item]
    return out


def output(proc, timeout=30):
    out, _ = proc.communicate(timeout=timeout)
    return out.decode(errors='replace')


# ------------------------------------------------------------------------------- the helpers
def test_integers_become_doubles_only_where_a_double_is_declared():
    assert as_double(Parameter('a', value=50), Parameter.Type.DOUBLE).value == 50.0
    assert as_double(Parameter('a', value=50), Parameter.Type.DOUBLE).type_ == \
        Parameter.Type.DOUBLE
    arr = as_double(Parameter('a', value=[0, 4]), Parameter.Type.DOUBLE_ARRAY)
    assert arr.type_ == Parameter.Type.DOUBLE_ARRAY and list(arr.value) == [0.0, 4.0]
    for declared in (Parameter.Type.INTEGER, Parameter.Type.STRING, None):
        assert as_double(Parameter('a', value=50), declared).type_ == Parameter.Type.INTEGER
    assert as_double(Parameter('a', value=True), Parameter.Type.DOUBLE).type_ == \
        Parameter.Type.BOOL


def test_names_given_for_the_node_are_those_of_p_and_of_node_sections(tmp_path):
    shared = tmp_path / 'p.yaml'
    shared.write_text('/**:\n  ros__parameters:\n    M: 0.1\n'
                      'motor_driver_node:\n  ros__parameters:\n    rate: 50\n'
                      '    gains: {kp: 1}\n'
                      '/kf_board:\n  sim_node:\n    ros__parameters:\n      mu: 0.1\n')
    names = given_parameter_names(['prog', 'x', '--ros-args', '-p', 'max_torque:=1',
                                   '--param', 'motor_driver_node:port:=1', '--params-file',
                                   str(shared), '--', '-p', 'not_ros:=1'])
    assert names == {'max_torque', 'port', 'rate', 'gains.kp', 'mu'}
    assert 'M' not in names


# ------------------------------------------------------------------------ a real process each
@pytest.mark.parametrize('name', NODE_NAMES)
def test_node_starts_with_an_integer_for_a_double_and_stops_on_sigterm(
        name, ros_context, spawn, tmp_path, bag):
    module, extra, double, integer = nodes(tmp_path, bag)[name]
    given = [*extra, f'{double}:={integer}'] if double else extra
    proc = spawn(module, *ros_args(given))
    if name == 'torque_profile_node':          # runs its 2 s profile and exits by itself
        text = output(proc, STARTUP_TIMEOUT)
        assert proc.returncode == 0 and 'profile done' in text, text
        assert 'Traceback' not in text, text
        return
    probe = rclpy.create_node('shell_probe', context=ros_context)
    try:
        deadline = time.monotonic() + STARTUP_TIMEOUT
        while time.monotonic() < deadline and proc.poll() is None:
            if name in probe.get_node_names():
                break
            time.sleep(0.1)
        seen = name in probe.get_node_names()
    finally:
        probe.destroy_node()
    assert seen and proc.poll() is None, output(proc, 5) if proc.poll() is not None else name
    os.killpg(proc.pid, signal.SIGTERM)
    text = output(proc)
    assert proc.returncode == 0, text
    assert 'Traceback' not in text and 'context is invalid' not in text, text


@pytest.mark.parametrize('name', NODE_NAMES)
def test_node_refuses_an_unknown_parameter_naming_it(name, spawn, tmp_path, bag):
    module, extra, _, _ = nodes(tmp_path, bag)[name]
    proc = spawn(module, *ros_args([*extra, 'rat:=50']))
    text = output(proc, STARTUP_TIMEOUT)
    assert proc.returncode == 1, text
    assert "unknown parameter 'rat'" in text and 'Traceback' not in text, text
    lines = [line for line in text.splitlines() if line.strip()]
    assert len(lines) == 1, text


def test_a_parameter_of_another_node_is_refused_on_the_command_line(spawn):
    proc = spawn('kf_board_ros.ros.motor_driver_node', '--ros-args', '-p', 'mu:=0.1')
    text = output(proc, STARTUP_TIMEOUT)
    assert proc.returncode == 1 and "unknown parameter 'mu'" in text, text


def test_a_shared_params_file_serves_several_nodes(ros_context, tmp_path):
    """/** sections name parameters of several nodes: each takes its own, ignores the rest;
    a name in the section of this node must be one of its parameters."""
    from kf_board_ros.ros.motor_driver_node import MotorDriverNode
    from kf_board_ros.ros._shell import UnknownParameterError
    shared = tmp_path / 'lab.yaml'
    shared.write_text('/**:\n  ros__parameters:\n    mu: 0.08\n    rate: 50\n'
                      '    torque_profile_times: [0, 4]\n')
    node = MotorDriverNode(context=ros_context, cli_args=[
        '--ros-args', '-p', 'autostart:=false', '--params-file', str(shared)])
    try:
        assert node.get_parameter('rate').value == 50.0
    finally:
        node.destroy_node()
    typo = tmp_path / 'typo.yaml'
    typo.write_text('/**:\n  ros__parameters:\n    rtae: 50\n')
    with pytest.raises(UnknownParameterError, match="'rtae'"):
        MotorDriverNode(context=ros_context, cli_args=['--ros-args', '--params-file', str(typo)])
    own = tmp_path / 'own.yaml'
    own.write_text('motor_driver_node:\n  ros__parameters:\n    mu: 0.08\n')
    with pytest.raises(UnknownParameterError, match="'mu'"):
        MotorDriverNode(context=ros_context, cli_args=['--ros-args', '--params-file', str(own)])


def test_every_declared_parameter_is_known_package_wide(ros_context, tmp_path, bag):
    """Shared files rely on each node's table (ros/parameter_names.py); every node checks at
    start-up that it declared exactly its table, and each node is built here under the name
    its table is filed under."""
    from kf_board_ros.ros.parameter_names import NODES
    from kf_board_ros.ros.identification_node import IdentificationNode
    from kf_board_ros.ros.mocap_node import MocapNode
    from kf_board_ros.ros.motor_driver_node import MotorDriverNode
    from kf_board_ros.ros.recorder_node import RecorderNode
    from kf_board_ros.ros.replayer_node import ReplayerNode
    from kf_board_ros.ros.sim_node import SimNode
    from kf_board_ros.ros.torque_profile_node import TorqueProfileNode
    known = package_parameter_names()
    built = [
        SimNode(context=ros_context),
        MotorDriverNode(context=ros_context, parameter_overrides=[
            Parameter('autostart', value=False)]),
        MocapNode(context=ros_context, parameter_overrides=[Parameter('autostart', value=False)]),
        RecorderNode(context=ros_context, parameter_overrides=[
            Parameter('output', value=str(tmp_path / 'r'))]),
        ReplayerNode(context=ros_context, parameter_overrides=[Parameter('bag', value=bag)]),
        IdentificationNode(context=ros_context),
        TorqueProfileNode(context=ros_context),
    ]
    try:
        missing = {node.get_name(): sorted(set(node._parameters) - known) for node in built}
        assert not any(missing.values()), missing
        for node in built:
            assert NODES[node.get_name()] is type(node).parameter_names
    finally:
        for node in built:
            node.destroy_node()


def test_a_node_declaring_other_parameters_than_its_table_does_not_start(ros_context):
    """The table cannot drift from the node: a declared name missing from it (or a name of it
    the node does not declare) stops the node at start-up, naming the difference."""
    from kf_board_ros.ros.torque_profile_node import TorqueProfileNode

    class Drifted(TorqueProfileNode):
        parameter_names = (*TorqueProfileNode.parameter_names[1:], 'gone_parameter')

    with pytest.raises(RuntimeError, match=r"not in the table \['torque_profile_times'\], "
                                           r"not declared \['gone_parameter'\]"):
        Drifted(context=ros_context)


# ------------------------------------------------------------------ run time: ros2 param set
RUNTIME = {   # node -> (double parameter, integer, accepted)
    'sim_node': ('rate', 50, True),
    'motor_driver_node': ('rate', 50, True),
    'recorder': ('flush_period', 1, True),
    'replayer': ('rate', 2, False),             # every replayer parameter is read-only
    'identification_node': ('window', 10, True),
    'torque_profile_node': ('rate', 50, True),
}


def _build(name, ros_context, tmp_path, bag):
    if name == 'sim_node':
        from kf_board_ros.ros.sim_node import SimNode
        return SimNode(context=ros_context)
    if name == 'motor_driver_node':
        from kf_board_ros.ros.motor_driver_node import MotorDriverNode
        return MotorDriverNode(context=ros_context)
    if name == 'recorder':
        from kf_board_ros.ros.recorder_node import RecorderNode
        return RecorderNode(context=ros_context, parameter_overrides=[
            Parameter('output', value=str(tmp_path / 'r'))])
    if name == 'replayer':
        from kf_board_ros.ros.replayer_node import ReplayerNode
        return ReplayerNode(context=ros_context, parameter_overrides=[
            Parameter('bag', value=bag), Parameter('loop', value=True)])
    if name == 'identification_node':
        from kf_board_ros.ros.identification_node import IdentificationNode
        return IdentificationNode(context=ros_context)
    from kf_board_ros.ros.torque_profile_node import TorqueProfileNode
    return TorqueProfileNode(context=ros_context)


@pytest.mark.parametrize('name', sorted(RUNTIME))
def test_runtime_integer_set_is_taken_for_the_double(name, ros_context, tmp_path, bag):
    node = _build(name, ros_context, tmp_path, bag)
    client_node = rclpy.create_node('param_client', context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    executor.add_node(client_node)
    double, integer, accepted = RUNTIME[name]
    try:
        client = client_node.create_client(SetParameters, f'/{name}/set_parameters')
        assert client.wait_for_service(timeout_sec=30.0)
        request = SetParameters.Request(parameters=[ParameterMsg(
            name=double, value=ParameterValue(type=ParameterType.PARAMETER_INTEGER,
                                              integer_value=integer))])
        future = client.call_async(request)
        executor.spin_until_future_complete(future, timeout_sec=30.0)
        result = future.result().results[0]
        if accepted:
            assert result.successful, result.reason
            value = node.get_parameter(double).value
            assert value == float(integer) and isinstance(value, float)
        else:
            assert not result.successful and 'read-only' in result.reason, result.reason
        assert 'Wrong parameter type' not in result.reason
    finally:
        executor.remove_node(node)
        executor.remove_node(client_node)
        node.destroy_node()
        client_node.destroy_node()
        executor.shutdown()


# ------------------------------------------------------------------- lifecycle autostart
@pytest.mark.parametrize('module, given, reason', [
    ('kf_board_ros.ros.motor_driver_node', ['gear_ratio:=0.0'], 'gear_ratio must not be 0'),
    ('kf_board_ros.ros.mocap_node', ['server_address:=nowhere'], 'not an IPv4 address'),
])
def test_autostart_configure_failure_exits_nonzero(module, given, reason, spawn):
    proc = spawn(module, *ros_args(given))
    text = output(proc, STARTUP_TIMEOUT)
    assert proc.returncode == 1, text
    assert reason in text and 'Traceback' not in text, text
    lines = [line for line in text.splitlines() if line.strip()]
    assert len(lines) == 1, text     # the node's reason, then exit status 1


RAISING_NODE = """
import sys
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from kf_board_ros.ros._shell import run, ShellNode


class Raising(ShellNode, LifecycleNode):
    def __init__(self, **kwargs):
        super().__init__('raising_node', **kwargs)
        self.declare_parameter('autostart', True)
        self.refuse_unknown_parameters()
        if self.trigger_configure() == TransitionCallbackReturn.SUCCESS:
            self.trigger_activate()

    def on_configure(self, state):
        raise RuntimeError('a bug in configure')


sys.exit(run(Raising, name='raising_node'))
"""


def test_autostart_configure_that_raises_exits_nonzero_saying_so(tmp_path):
    """rclpy swallows an exception in a transition callback without a word: the shell says it."""
    import subprocess
    import sys
    r = subprocess.run([sys.executable, '-c', RAISING_NODE], capture_output=True, text=True,
                       timeout=STARTUP_TIMEOUT, cwd=tmp_path,
                       env={**os.environ, 'PYTHONPATH': str(Path(__file__).parents[1])})
    text = r.stdout + r.stderr
    assert r.returncode == 1, text
    assert 'not running unconfigured' in text and 'Traceback' not in text, text
