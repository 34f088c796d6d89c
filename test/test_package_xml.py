"""package.xml declares what the code imports (a rosdep install must give working tools)."""
import ast
from pathlib import Path
import sys
import xml.etree.ElementTree as ET

ROOT = Path(__file__).resolve().parents[1]
#: import name -> rosdep key, where they differ (ROS packages are imported by their name)
KEYS = {'numpy': 'python3-numpy', 'scipy': 'python3-scipy', 'yaml': 'python3-yaml',
        'matplotlib': 'python3-matplotlib', 'serial': 'python3-serial',
        'numba': 'python3-numba',
        'rosbags': 'python3-rosbags-pip',
        'ruamel': 'python3-ruamel.yaml',
        'lz4': 'python3-rosbags-pip',            # no rosdep key: a dependency of rosbags
        'backports': 'python3-rosbags-pip',      # backports.zstd, a dependency of rosbags
        'pytest': 'python3-pytest', 'hypothesis': 'python3-hypothesis'}
#: imported inside ``try: ... except ImportError`` only: used when present
OPTIONAL = {'apsw', 'hid', 'dask', 'threadpoolctl'}
#: the non-ROS keys of package.xml that rosdep resolves, as ros/rosdistro rosdep/python.yaml
#: listed them (checked 2026-12-17 against its 2026-08-22 head; python3-lz4 and
#: python3-threadpoolctl are not keys there, so they must not be declared)
ROSDEP_PYTHON_KEYS = {'python3-numpy', 'python3-scipy', 'python3-yaml', 'python3-matplotlib',
                      'python3-serial', 'python3-numba', 'python3-rosbags-pip',
                      'python3-ruamel.yaml', 'python3-pytest', 'python3-pytest-timeout',
                      'python3-hypothesis'}
STDLIB = set(sys.stdlib_module_names) | {'compression'}   # compression.zstd: Python 3.14


def imported(paths):
    """Top-level names of every absolute import (module level or inside functions)."""
    names = {}
    for path in paths:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                found = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                found = [node.module]
            else:
                continue
            for name in found:
                top = name.split('.')[0]
                if top not in STDLIB and top != 'kf_board_ros':
                    names.setdefault(top, str(path.relative_to(ROOT)))
    return names


def declared(*tags):
    root = ET.parse(ROOT / 'package.xml').getroot()
    return {e.text.strip() for tag in tags for e in root.iter(tag)}


def test_every_import_of_the_package_is_an_exec_depend():
    deps = declared('exec_depend', 'depend')
    found = imported([*(ROOT / 'kf_board_ros').rglob('*.py'), *(ROOT / 'launch').glob('*.py')])
    missing = {name: where for name, where in found.items()
               if name not in OPTIONAL and KEYS.get(name, name) not in deps}
    assert not missing, f'imported but not in package.xml: {missing}'


def test_bags_need_rosbags_from_pip():
    assert 'python3-rosbags-pip' in declared('exec_depend')
    assert 'rosbags' in (ROOT / 'requirements.txt').read_text()


def test_every_python_key_is_a_rosdep_key():
    """An unknown key makes `rosdep install --from-paths src` fail for the whole workspace."""
    keys = {k for k in declared('exec_depend', 'depend', 'test_depend')
            if k.startswith('python3-')}
    assert keys <= ROSDEP_PYTHON_KEYS, f'not rosdep keys: {sorted(keys - ROSDEP_PYTHON_KEYS)}'
