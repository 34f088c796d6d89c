"""The launch layer: a :class:`~kf_board_ros.lab.processes.Process` as a ``launch_ros`` action.

The only code of the launch files beyond their arguments: a ROS process becomes a
``launch_ros.actions.Node`` (a ``LifecycleNode`` for managed nodes, which bring themselves to
``active`` through their ``autostart`` parameter), a plain program an ``ExecuteProcess`` of the
package's executable. Values may be launch substitutions (``LaunchConfiguration``): they are
placed, never computed with, by the process builders.

``launch`` and ``launch_ros`` come with a ROS 2 install (they are not on PyPI); this module
imports them only when called.
"""
from __future__ import annotations

from typing import Any

from kf_board_ros.lab.processes import PACKAGE, Process, ros_value


def _plain(value: Any) -> bool:
    if isinstance(value, (list, tuple)):
        return all(_plain(v) for v in value)
    return isinstance(value, (bool, int, float, str))


def ros_arguments(process: Process) -> list[Any]:
    """``--params-file F`` and ``-p name:=value`` exactly as the supervisor passes them
    (:meth:`Process.argv`); a launch substitution's text is placed after ``name:=`` and read
    by rcl as YAML, as on the command line (``5555`` an int, ``true`` a bool).

    Not launch_ros' ``parameters=``: it writes a YAML file where the string ``y`` comes out
    unquoted, which rcl reads as a boolean (mocap_node then refused ``up_axis``).
    """
    out: list[Any] = []
    for path in process.params_files:
        out += ['--params-file', path]
    for key, value in process.parameters.items():
        out += ['-p', f'{key}:={ros_value(value)}' if _plain(value) else [f'{key}:=', value]]
    return out


def to_action(process: Process, condition: Any = None) -> Any:
    """The launch action of ``process`` (``condition``: a launch condition or None)."""
    from launch.actions import ExecuteProcess
    from launch_ros.actions import LifecycleNode, Node
    from launch_ros.substitutions import ExecutableInPackage
    if not process.ros:
        return ExecuteProcess(
            cmd=[ExecutableInPackage(process.executable, PACKAGE), *process.arguments],
            name=process.name, output='screen', condition=condition)
    common = dict(package=PACKAGE, executable=process.executable,
                  namespace=process.namespace or '', ros_arguments=ros_arguments(process),
                  remappings=list(process.remaps.items()),
                  arguments=list(process.arguments) or None, output='screen',
                  condition=condition)
    if process.lifecycle:
        return LifecycleNode(name=process.node_name or process.name, **common)
    return Node(name=process.node_name, **common)
