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

from kf_board_ros.lab.processes import PACKAGE, Process


def to_action(process: Process, condition: Any = None) -> Any:
    """The launch action of ``process`` (``condition``: a launch condition or None)."""
    from launch.actions import ExecuteProcess
    from launch_ros.actions import LifecycleNode, Node
    from launch_ros.substitutions import ExecutableInPackage
    if not process.ros:
        return ExecuteProcess(
            cmd=[ExecutableInPackage(process.executable, PACKAGE), *process.arguments],
            name=process.name, output='screen', condition=condition)
    from launch_ros.parameter_descriptions import ParameterValue
    parameters: list[Any] = [*process.params_files]
    if process.parameters:
        # a plain string stays a string (launch would read 'y' or '1e-3' as YAML); launch
        # arguments are read as YAML, so '5555' is an int and 'true' a bool as on the command line
        parameters.append({k: ParameterValue(v, value_type=str) if isinstance(v, str) else v
                           for k, v in process.parameters.items()})
    common = dict(package=PACKAGE, executable=process.executable,
                  namespace=process.namespace or '', parameters=parameters,
                  remappings=list(process.remaps.items()),
                  arguments=list(process.arguments) or None, output='screen',
                  condition=condition)
    if process.lifecycle:
        return LifecycleNode(name=process.node_name or process.name, **common)
    return Node(name=process.node_name, **common)
