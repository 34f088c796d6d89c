"""One description of the lab's processes: executables, parameters, remaps, readiness.

Every process of the lab (real or virtual) is a :class:`Process`. The virtual lab's
:class:`~kf_board_ros.lab.supervisor.Supervisor` starts them (``start_process``) and waits until
they are ready from the ROS graph (``wait_ready``: a lifecycle state, a topic's first message,
a service, a node's subscriptions; a TCP port for the non-ROS truth board), so CI runs this
description. The launch files in ``launch/`` map the same builders to ``launch_ros`` actions
(:mod:`kf_board_ros.lab.launching`) with the launch arguments as the values.

The builders take plain values or anything the launch layer substitutes later (a
``LaunchConfiguration``): they never compute with their arguments, they only place them.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

PACKAGE = 'kf_board_ros'
NAMESPACE = '/kf_board'
POSE = 'geometry_msgs/msg/PoseStamped'
JOINTS = 'sensor_msgs/msg/JointState'


@dataclasses.dataclass(frozen=True)
class Ready:
    """A readiness condition of a process.

    kind:
        ``lifecycle``: the node ``target`` (fully qualified) reports lifecycle ``state``;
        ``topic``: a first message on topic ``target`` of ``msg_type``;
        ``service``: service ``target`` of ``msg_type`` (srv type) is available;
        ``subscribed``: node ``target`` (fully qualified) subscribes each of ``topics``;
        ``tcp``: ``host``:``port`` accepts a TCP connection (non-ROS servers).
    """

    kind: str
    target: str = ''
    msg_type: str = ''
    state: str = 'active'
    topics: tuple[str, ...] = ()
    host: str = '127.0.0.1'
    port: Any = 0

    def describe(self) -> str:
        """What is waited for, in words (for messages)."""
        return {
            'lifecycle': f'{self.target} in lifecycle state {self.state!r}',
            'topic': f'a first message on {self.target}',
            'service': f'service {self.target}',
            'subscribed': f'{self.target} subscribing {", ".join(self.topics)}',
            'tcp': f'TCP {self.host}:{self.port} accepting',
        }.get(self.kind, self.kind)


KINDS = ('lifecycle', 'topic', 'service', 'subscribed', 'tcp')


@dataclasses.dataclass(frozen=True)
class Process:
    """One process of the lab.

    Attributes:
        name: unique name of the process (the child's name, the node's name by default).
        executable: the package's executable (``ros2 run kf_board_ros EXECUTABLE``).
        module: the same as ``python -m MODULE`` (how the supervisor starts it).
        namespace: ROS namespace ('' for none).
        node_name: ROS node name (None: the node's own default).
        parameters: ROS parameters (name -> value).
        params_files: ROS parameters files, applied before ``parameters``.
        remaps: topic remappings (from -> to).
        arguments: non-ROS command-line arguments (before ``--ros-args``).
        ros: a ROS node (False: a plain program, no ``--ros-args``).
        lifecycle: a managed node (brought to ``active`` by its ``autostart`` parameter).
        readiness: the conditions that make it ready, in order.
        role: what it is, for messages.
        runs_to_completion: exits by itself when its job is done (an experiment, a tool).
    """

    name: str
    executable: str
    module: str
    namespace: Any = ''
    node_name: Any = None
    parameters: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    params_files: tuple[Any, ...] = ()
    remaps: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    arguments: tuple[Any, ...] = ()
    ros: bool = True
    lifecycle: bool = False
    readiness: tuple[Ready, ...] = ()
    role: str = ''
    runs_to_completion: bool = False

    def __post_init__(self) -> None:
        for ready in self.readiness:
            if ready.kind not in KINDS:
                raise ValueError(f'process {self.name}: readiness kind {ready.kind!r} not in '
                                 f'{KINDS}')

    def argv(self) -> list[str]:
        """The command-line arguments after the executable (concrete values only)."""
        out = [str(a) for a in self.arguments]
        if not self.ros:
            return out
        out.append('--ros-args')
        if self.namespace:
            out += ['-r', f'__ns:={self.namespace}']
        if self.node_name:
            out += ['-r', f'__node:={self.node_name}']
        for path in self.params_files:
            out += ['--params-file', str(path)]
        for key, value in self.parameters.items():
            out += ['-p', f'{key}:={ros_value(value)}']
        for src, dst in self.remaps.items():
            out += ['-r', f'{src}:={dst}']
        return out

    @property
    def fqn(self) -> str:
        """Fully qualified node name (namespace + node name, or + name)."""
        ns = str(self.namespace or '').rstrip('/')
        return f'{ns}/{self.node_name or self.name}'


def ros_value(value: Any) -> str:
    """A parameter value as ``-p name:=VALUE`` text (YAML, as rcl reads it).

    Floats keep their type (``1.0``, not ``1``); strings are quoted so YAML never reads them
    as something else (``'y'`` is a string, ``y`` a boolean in YAML 1.1).
    """
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f'parameter value {value!r} is not finite')
        return repr(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, (list, tuple)):
        return '[' + ', '.join(ros_value(v) for v in value) + ']'
    text = str(value)
    if "'" in text:
        raise ValueError(f'parameter value {text!r} holds a single quote')
    return f"'{text}'"


def _ns_topic(namespace: Any, topic: str) -> str:
    return f'{str(namespace).rstrip("/")}/{topic}'


# -- the builders: one per process kind of the lab --------------------------------------------

def truth_board(truth: Any, *, ev3_port: Any, natnet_command_port: Any, data_port: Any,
                multicast_group: Any = '239.255.42.99', truth_log: Any = None,
                pulley_masses: Sequence[float] = (), unicast: bool = False,
                heading: int = 1) -> Process:
    """The virtual rig: the hidden truth board behind an EV3 and a NatNet emulator (loopback);
    ``heading`` -1: the board turned around (walks along -x of the mocap frame).

    Ready once the brick's TCP port accepts (the NatNet sockets are bound before it).
    """
    args: list[Any] = ['--truth', truth, '--ev3-port', ev3_port,
                       '--natnet-command-port', natnet_command_port, '--data-port', data_port,
                       '--multicast-group', multicast_group]
    if truth_log is not None:
        args += ['--truth-log', truth_log]
    if pulley_masses:
        args += ['--pulley-masses', ','.join(repr(float(w)) for w in pulley_masses)]
    if unicast:
        args.append('--unicast')
    if heading != 1:
        args += ['--heading', int(heading)]
    return Process('truth_board', 'truth_board', 'kf_board_ros.lab.truth_board',
                   arguments=tuple(args), ros=False,
                   readiness=(Ready('tcp', port=ev3_port),),
                   role='the EV3 emulator + NatNet emulator serving the hidden truth board')


def motor_driver_ev3(*, namespace: Any = NAMESPACE, transport: Any = 'tcp',
                     host: Any = '127.0.0.1', port: Any = 5555, serial_device: Any = None,
                     motor_port: Any = None, extra: Mapping[str, Any] | None = None) -> Process:
    """motor_driver_node with the ev3 back end (a real brick, or the rig's emulated one).

    Ready when active and the brick's crank state arrives on ``joint_states``."""
    params: dict[str, Any] = {'backend': 'ev3', 'transport': transport, 'host': host,
                              'port': port, 'autostart': True}
    if serial_device is not None:
        params['serial_device'] = serial_device
    if motor_port is not None:
        params['motor_port'] = motor_port
    params.update(extra or {})
    proc = Process('motor_driver_node', 'motor_driver_node', 'kf_board_ros.ros.motor_driver_node',
                   namespace=namespace, parameters=params, lifecycle=True,
                   role='the EV3 bridge, ev3 back end')
    return dataclasses.replace(proc, readiness=(
        Ready('lifecycle', proc.fqn), Ready('topic', _ns_topic(namespace, 'joint_states'),
                                            JOINTS)))


def motor_driver_sim(*, namespace: Any = NAMESPACE,
                     extra: Mapping[str, Any] | None = None) -> Process:
    """motor_driver_node with the sim back end (feeds sim_node's ``motor/applied_torque``)."""
    proc = Process('motor_driver_node', 'motor_driver_node', 'kf_board_ros.ros.motor_driver_node',
                   namespace=namespace, parameters={'backend': 'sim', 'autostart': True,
                                                    **(extra or {})},
                   lifecycle=True, role='the motor driver, sim back end')
    return dataclasses.replace(proc, readiness=(Ready('lifecycle', proc.fqn),))


def mocap(*, namespace: Any = NAMESPACE, server_address: Any = '127.0.0.1',
          local_address: Any = '127.0.0.1', command_port: Any = 1510, data_port: Any = 1511,
          multicast: Any = True, multicast_group: Any = '239.255.42.99',
          extra: Mapping[str, Any] | None = None) -> Process:
    """mocap_node (NatNet client). Ready when active and the first board pose arrives."""
    params = {'server_address': server_address, 'local_address': local_address,
              'command_port': command_port, 'data_port': data_port, 'multicast': multicast,
              'multicast_group': multicast_group, 'up_axis': 'y', 'autostart': True,
              **(extra or {})}
    proc = Process('mocap_node', 'mocap_node', 'kf_board_ros.ros.mocap_node',
                   namespace=namespace, parameters=params, lifecycle=True,
                   role='the OptiTrack/NatNet ingest')
    return dataclasses.replace(proc, readiness=(
        Ready('lifecycle', proc.fqn), Ready('topic', _ns_topic(namespace, 'board/pose'), POSE)))


def recorder(name: str, output: Any, *, plant_namespace: Any = NAMESPACE,
             topics: Sequence[str] = (),
             wait_for: Sequence[str] = ('board/pose', 'joint_states')) -> Process:
    """A recorder of the plant topics (+ ``topics``) into bag ``output``.

    Ready when its ``~/ready`` topic says it has recorded a message of each topic of
    ``wait_for`` (relative: under ``plant_namespace``). Its subscription in the graph is not
    enough: matching it with the publisher takes seconds more on a busy machine, and a run
    (a pulley take of 2 s) started before that was recorded without a single pose."""
    params: dict[str, Any] = {'output': output, 'plant_namespace': plant_namespace}
    if topics:
        params['topics'] = list(topics)
    node = f'recorder_{name}'
    waited = [t if t.startswith('/') else _ns_topic(plant_namespace, t) for t in wait_for]
    if waited:
        params['ready_topics'] = waited
    ready = (Ready('topic', f'/{node}/ready', 'std_msgs/msg/Empty'),) if waited else ()
    return Process(node, 'recorder', 'kf_board_ros.ros.recorder_node', node_name=node,
                   parameters=params, readiness=ready, role=f'the recorder of {name}')


def torque_profile(name: str, params_file: Any, *, namespace: Any = NAMESPACE,
                   wait_for_subscribers: Any = 2, start_delay: Any = 0.0) -> Process:
    """The experiment: torque_profile_node publishing a staircase, exits when done."""
    node = f'experiment_{name}'
    return Process(node, 'torque_profile_node', 'kf_board_ros.ros.torque_profile_node',
                   namespace=namespace, node_name=node, params_files=(params_file,),
                   parameters={'wait_for_subscribers': wait_for_subscribers,
                               'start_delay': start_delay},
                   role=f'the torque profile of the {name} run', runs_to_completion=True)


def sim_node(*, name: str = 'sim_node', namespace: Any = NAMESPACE,
             params_file: Any = None, parameters: Mapping[str, Any] | None = None,
             remaps: Mapping[str, Any] | None = None, role: str = 'the twin') -> Process:
    """The twin. Ready when its first board pose arrives."""
    return Process(name, 'sim_node', 'kf_board_ros.ros.sim_node', namespace=namespace,
                   node_name=name if name != 'sim_node' else None,
                   params_files=(params_file,) if params_file is not None else (),
                   parameters=dict(parameters or {}), remaps=dict(remaps or {}),
                   readiness=(Ready('topic', _ns_topic(namespace, 'board/pose'), POSE),),
                   role=role)


def replayer(bag: Any, *, restamp: bool = True, delay: float = 2.0) -> Process:
    """The replayer of a recorded bag (runs to the end of the bag)."""
    return Process('replayer', 'replayer', 'kf_board_ros.ros.replayer_node',
                   parameters={'bag': bag, 'restamp': restamp, 'delay': delay},
                   role='the replayer', runs_to_completion=True)
