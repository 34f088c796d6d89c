"""The pure core never imports ROS: only kf_board_ros/ros/ may (so the core runs and tests
without rclpy, and the nodes stay thin shells)."""
import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / 'kf_board_ros'
ROS_MODULES = ('rclpy', 'std_msgs', 'geometry_msgs', 'sensor_msgs', 'nav_msgs', 'diagnostic_msgs',
               'lifecycle_msgs', 'rosgraph_msgs', 'std_srvs', 'builtin_interfaces')
PURE = sorted(p for p in PKG.rglob('*.py') if 'ros' not in p.relative_to(PKG).parts[:1])


def _imports(path):
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module


@pytest.mark.parametrize('path', PURE, ids=lambda p: str(p.relative_to(PKG)))
def test_pure_modules_do_not_import_ros(path):
    bad = [m for m in _imports(path) if m.split('.')[0] in ROS_MODULES
           or m.startswith('kf_board_ros.ros')]
    assert not bad, f'{path.relative_to(PKG)} imports {bad}'


def test_there_are_pure_modules():
    assert len(PURE) >= 10
