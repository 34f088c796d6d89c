"""The pure core never imports ROS: only kf_board_ros/ros/ may (so the core runs and tests
without rclpy, and the nodes stay thin shells)."""
import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / 'kf_board_ros'
ROS_MODULES = ('rclpy', 'std_msgs', 'geometry_msgs', 'sensor_msgs', 'nav_msgs', 'diagnostic_msgs',
               'lifecycle_msgs', 'rosgraph_msgs', 'std_srvs', 'builtin_interfaces',
               'visualization_msgs', 'tf2_ros', 'tf2_msgs', 'rcl_interfaces', 'launch',
               'launch_ros')
PURE = sorted(p for p in PKG.rglob('*.py') if 'ros' not in p.relative_to(PKG).parts[:1])


def _imports(path):
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module


# Adapters of the lab (the orchestrator, not the core) to ROS: they import ROS only inside
# their functions, so the lab's other modules import (and test) without it, and no core
# module imports them.
ADAPTERS = {'lab/graph.py': "the lab's probe node (readiness from the ROS graph)",
            'lab/launching.py': 'the launch layer (launch_ros actions from a process)'}
CORE = ('model', 'ident', 'doctor', 'mocap', 'ev3', 'bag', 'viz')


# Modules of kf_board_ros/ros/ that are ROS-free so the core may read them: each node's
# parameter names, which the model loader skips in shared parameters files (checked below).
ROS_FREE = {'kf_board_ros.ros.parameter_names': 'ros/parameter_names.py'}


def _is_ros(module):
    if module in ROS_FREE:
        return False
    return module.split('.')[0] in ROS_MODULES or module.startswith('kf_board_ros.ros')


def _top_level_imports(path):
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in tree.body:
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module


@pytest.mark.parametrize('path', PURE, ids=lambda p: str(p.relative_to(PKG)))
def test_pure_modules_do_not_import_ros(path):
    rel = str(path.relative_to(PKG))
    imports = _top_level_imports(path) if rel in ADAPTERS else _imports(path)
    bad = [m for m in imports if _is_ros(m)]
    assert not bad, f'{rel} imports {bad}'


@pytest.mark.parametrize('path', [p for p in PURE if p.relative_to(PKG).parts[0] in CORE],
                         ids=lambda p: str(p.relative_to(PKG)))
def test_core_modules_do_not_import_the_ros_adapters(path):
    adapters = {'kf_board_ros.' + a[:-3].replace('/', '.') for a in ADAPTERS}
    bad = [m for m in _imports(path) if m in adapters]
    assert not bad, f'{path.relative_to(PKG)} imports {bad}'


def test_there_are_pure_modules():
    assert len(PURE) >= 10


@pytest.mark.parametrize('rel', [*ROS_FREE.values(), 'ros/__init__.py'])
def test_ros_free_tables_of_the_nodes_import_nothing(rel):
    # the core imports them (and so the package kf_board_ros.ros): no ROS, no other module
    bad = [m for m in _imports(PKG / rel) if m != '__future__']
    assert not bad, f'{rel} imports {bad}'
