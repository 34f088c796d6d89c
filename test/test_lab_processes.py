"""The one description of the lab's processes (kf_board_ros.lab.processes), run through the
virtual lab's supervisor: argv, readiness from the ROS graph (a topic's first message, a
lifecycle state, a node's subscriptions) and a TCP port, and the launch layer where launch is
installed."""
import importlib.util
import time
from pathlib import Path

import pytest

from kf_board_ros.lab import processes
from kf_board_ros.lab.errors import ChildTimeoutError
from kf_board_ros.lab.netutil import free_tcp_port
from kf_board_ros.lab.processes import Process, Ready
from kf_board_ros.lab.supervisor import Supervisor

ROOT = Path(__file__).resolve().parent.parent


def test_argv_keeps_types_as_rcl_reads_them():
    proc = processes.sim_node(name='twin_a', namespace='/twin/a', params_file='p.yaml',
                              parameters={'torque': 0.0, 'rate': 120.0, 'sim_time': False},
                              remaps={'motor/applied_torque': '/kf_board/motor/torque_command'})
    assert proc.argv() == [
        '--ros-args', '-r', '__ns:=/twin/a', '-r', '__node:=twin_a', '--params-file', 'p.yaml',
        '-p', 'torque:=0.0', '-p', 'rate:=120.0', '-p', 'sim_time:=false',
        '-r', 'motor/applied_torque:=/kf_board/motor/torque_command']
    mocap = processes.mocap(command_port=1510, multicast=True)
    assert "up_axis:='y'" in mocap.argv()             # YAML 1.1 would read y as true
    assert 'command_port:=1510' in mocap.argv() and 'multicast:=true' in mocap.argv()
    rec = processes.recorder('r', '/tmp/b', topics=['/x/a', '/x/b'])
    assert "topics:=['/x/a', '/x/b']" in rec.argv()
    assert [r.kind for r in mocap.readiness] == ['lifecycle', 'topic']
    assert mocap.readiness[0].target == '/kf_board/mocap_node'
    rig = processes.truth_board('t.yaml', ev3_port=5555, natnet_command_port=1510,
                                data_port=1511, pulley_masses=(0.05,))
    assert not rig.ros and '--ros-args' not in rig.argv()
    assert rig.argv()[-2:] == ['--pulley-masses', '0.05']
    with pytest.raises(ValueError, match='not finite'):
        processes.sim_node(parameters={'torque': float('nan')}).argv()
    with pytest.raises(ValueError, match='readiness kind'):
        Process('x', 'x', 'x', readiness=(Ready('log-line'),))


def test_tcp_readiness_of_a_plain_server():
    port = free_tcp_port()
    server = Process('web', 'web', 'http.server', ros=False,
                     arguments=(port, '--bind', '127.0.0.1'),
                     readiness=(Ready('tcp', port=port),))
    with Supervisor() as sup:
        sup.start_process(server)
        sup.wait_ready(server, 30)
        assert sup.alive('web')
    never = Process('idle', 'idle', 'http.server', ros=False,
                    arguments=(free_tcp_port(), '--bind', '127.0.0.1'),
                    readiness=(Ready('tcp', port=free_tcp_port()),))
    with Supervisor() as sup:
        sup.start_process(never)
        with pytest.raises(ChildTimeoutError, match=r"'idle' .*not ready within 2 s: no TCP"):
            sup.wait_ready(never, 2)


@pytest.mark.ros
def test_the_described_twin_driver_and_recorder_are_ready_from_the_graph(tmp_path):
    bag = tmp_path / 'bag'
    twin = processes.sim_node(params_file=ROOT / 'config' / 'paper_experiment.yaml')
    driver = processes.motor_driver_sim()
    rec = processes.recorder('check', bag, wait_for=('board/pose', 'joint_states'))
    # a lifecycle node left unconfigured never reaches 'active': the wait names that condition
    idle = processes.motor_driver_sim(namespace='/idle', extra={'autostart': False})
    idle = Process(**{**idle.__dict__, 'name': 'idle_driver'})
    with Supervisor(log_dir=tmp_path / 'logs', cwd=str(ROOT)) as sup:
        for proc in (twin, driver, rec, idle):
            sup.start_process(proc)
        t0 = time.monotonic()
        for proc in (twin, driver, rec):
            sup.wait_ready(proc, 120)
        print(f'twin, driver, recorder ready after {time.monotonic() - t0:.1f} s')
        assert sup.probe.lifecycle_state('/kf_board/motor_driver_node') == 'active'
        assert sup.probe.subscribes('/recorder_check', '/kf_board/board/pose')
        with pytest.raises(ChildTimeoutError,
                           match=r"/idle/motor_driver_node in lifecycle state 'active'"):
            sup.wait_ready(idle, 5)
        assert sup.probe.lifecycle_state('/idle/motor_driver_node') == 'unconfigured'
        # ready means recording: a recorder stopped the moment it is ready holds a message of
        # each waited-for topic (a pulley take of 2 s once ran before the first pose matched)
        quick = processes.recorder('quick', tmp_path / 'quick', wait_for=('board/pose',
                                                                         'joint_states'))
        assert [r.kind for r in quick.readiness] == ['topic']
        sup.start_process(quick)
        sup.wait_ready(quick, 120)
        assert sup.stop(quick.name) == 0
        sup.watch(1.0)
        assert sup.stop(rec.name) == 0
    from kf_board_ros.bag.reader import read_experiment
    exp = read_experiment(bag, '/kf_board')
    assert len(exp.series('board/pose')) > 20 and len(exp.series('joint_states')) > 20
    first = read_experiment(tmp_path / 'quick', '/kf_board')
    assert len(first.series('board/pose')) >= 1 and len(first.series('joint_states')) >= 1


def _launch_files():
    return sorted((ROOT / 'launch').glob('*.launch.py'))


def test_launch_files_are_installed_and_built_from_the_description():
    names = {p.name for p in _launch_files()}
    assert names == {'twin.launch.py', 'lab.launch.py', 'virtual_rig.launch.py'}
    assert "glob('launch/*.launch.py')" in (ROOT / 'setup.py').read_text()
    for path in _launch_files():
        text = path.read_text()
        compile(text, str(path), 'exec')
        # the thin mapping: processes from the description, actions from the launch layer
        assert 'from kf_board_ros.lab import processes' in text and 'to_action(' in text
        assert 'Node(' not in text and 'ExecuteProcess(' not in text


@pytest.mark.skipif(importlib.util.find_spec('launch_ros') is None,
                    reason='launch / launch_ros come with a ROS 2 install, not from PyPI')
def test_launch_descriptions_build():
    import runpy
    for path in _launch_files():
        description = runpy.run_path(str(path))['generate_launch_description']()
        assert description.get_launch_arguments(), path
