"""Every command README.md shows runs after the set-up, as written there.

The README is parsed, not copied: the lines of its ``bash`` blocks and the inline code that
starts with a command. Each executable must be a console script of setup.py (table and
commands), installed in the venv's bin (scripts/bootstrap.sh puts them there; in a venv
without them the run tests are skipped, saying so). Then each command runs: the ROS nodes for
real (started with the README's arguments, seen on the ROS graph, stopped by SIGINT, exit 0),
the tools with ``--help`` (exit 0, and every option the README uses is one they take), the
emulator pair for real (the driver connects to the emulator), the Python example as is.
Commands that need a ROS install (``ros2 run``, ``colcon``) run as the installed executable
they start; the set-up commands themselves (``bash run.sh``, ``bash test.sh``) are checked
through the program they run.
"""
import ast
import os
from pathlib import Path
import re
import shlex
import signal
import socket
import subprocess
import sys
import time

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / 'README.md').read_text()
BIN = Path(sys.executable).parent
SHELL_WORDS = {'mkdir', 'cd', 'git', 'source', 'export', 'colcon'}
STARTUP_TIMEOUT = 120.0   # a fresh install compiles the numba kernels on first start


def entry_points():
    """console_scripts of setup.py: name -> module."""
    tree = ast.parse((ROOT / 'setup.py').read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Dict):
            for key, value in zip(node.keys, node.values):
                if isinstance(key, ast.Constant) and key.value == 'console_scripts':
                    entries = [ast.literal_eval(e) for e in value.elts]
                    return {n.strip(): target.split(':')[0].strip()
                            for n, target in (e.split('=') for e in entries)}
    raise AssertionError('no console_scripts in setup.py')


SCRIPTS = entry_points()


def readme_commands():
    """Every command line of the README (bash blocks, inline code starting with a command)."""
    commands = []
    for block in re.findall(r'```bash\n(.*?)```', README, re.S):
        for line in block.splitlines():
            line = line.split('#')[0].strip()
            commands += [part.strip() for part in line.split('&&') if part.strip()]
    for span in re.findall(r'`([^`\n]+)`', re.sub(r'```.*?```', '', README, flags=re.S)):
        words = span.split()
        if len(words) > 1 and (words[0] in SCRIPTS or words[0] in ('bash', 'python')
                               or words[0].startswith('benchmarks/')):
            commands.append(span.strip())
    return list(dict.fromkeys(commands))


COMMANDS = readme_commands()


def program(command):
    """The executable a README command runs and its arguments (None: a shell builtin).

    ``ros2 run kf_board_ros EXE`` and ``python -m MODULE`` give the console script they run.
    """
    words = shlex.split(command.replace('<this repo>', 'REPO'))
    if words[:3] == ['ros2', 'run', 'kf_board_ros']:
        words = words[3:]
    if words[:3] == ['ros2', 'launch', 'kf_board_ros']:
        return 'ros2 launch', words[3:]
    if words[0] in SHELL_WORDS:
        return None
    if words[:2] == ['python', '-m']:
        if words[2].isupper():                  # `python -m MODULE`: the pattern itself
            return None
        by_module = {module: name for name, module in SCRIPTS.items()}
        assert words[2] in by_module, f'README: python -m {words[2]}: no such executable'
        return by_module[words[2]], words[3:]
    return words[0], words[1:]


def launch_arguments(name):
    """The arguments a launch file of launch/ declares: DeclareLaunchArgument('NAME', ...)
    calls and the names of its module-level ``ARGUMENTS`` table (name, default, text, ...)."""
    path = ROOT / 'launch' / name
    assert path.is_file(), f'README: no launch file {name}'
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and getattr(node.func, 'id', None) == \
                'DeclareLaunchArgument' and node.args and isinstance(node.args[0], ast.Constant):
            names.add(node.args[0].value)
        if isinstance(node, ast.Assign) and any(getattr(t, 'id', None) == 'ARGUMENTS'
                                                for t in node.targets):
            names |= {row.elts[0].value for row in node.value.elts}
    return names


def options(command):
    """The --options a command line uses."""
    return re.findall(r'(?<![\w-])--[a-z][a-z-]*', command)


def test_the_readme_shows_the_commands_the_issue_named():
    shown = {program(c)[0] for c in COMMANDS if program(c)}
    assert {'identify', 'doctor', 'ev3_emulator', 'motor_driver_node', 'sim_node'} <= shown


def test_every_command_is_an_installed_executable_or_the_set_up():
    for command in COMMANDS:
        prog = program(command)
        if prog is None:
            continue
        name, args = prog
        if name == 'bash':
            assert args[0] in ('run.sh', 'test.sh'), command
        elif name == 'ros2 launch':
            assert launch_arguments(args[0]) >= {a.split(':=')[0] for a in args[1:]}, command
        elif name.startswith('benchmarks/'):
            assert (ROOT / name).is_file(), command
        else:
            assert name in SCRIPTS, f'README command {command!r}: {name} is not a console script'


def test_the_executable_table_is_setup_py():
    """Table rows: executables and their modules are the console scripts of setup.py."""
    rows = re.findall(r'^\| (`[^|]+`) \| (`[^|]+`) \|', README, re.M)
    table = {}
    for names, modules in rows:
        names = re.findall(r'`([^`]+)`', names)
        modules = re.findall(r'`([^`]+)`', modules)
        if len(names) == len(modules) and all(m.startswith('kf_board_ros.') for m in modules):
            table.update(zip(names, modules))
    assert table == SCRIPTS


def test_every_module_of_the_table_runs_with_python_m():
    import importlib.util
    for name, module in SCRIPTS.items():
        spec = importlib.util.find_spec(module)
        assert spec is not None, (name, module)
        text = Path(spec.origin).read_text()
        assert "if __name__ == '__main__':" in text and 'def main(' in text, module


# ------------------------------------------------------------------------------ runs
def installed(name):
    path = BIN / name
    if not path.exists():
        pytest.skip(f'{name} is not installed in {BIN}: scripts/bootstrap.sh installs the '
                    'console scripts (run the tests through bash test.sh, or bootstrap a venv '
                    'with KF_VENV=...)')
    return str(path)


def help_text(name):
    r = subprocess.run([installed(name), '--help'], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, (name, r.stdout, r.stderr)
    return r.stdout


def free_port():
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def wait_for_port(port, proc, timeout=STARTUP_TIMEOUT):
    """Wait until something accepts TCP connections on port (False if proc died first)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end and proc.poll() is None:
        with socket.socket() as s:
            if s.connect_ex(('127.0.0.1', port)) == 0:
                return True
        time.sleep(0.1)
    return False


def start(argv, **kwargs):
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            start_new_session=True, **kwargs)


def stop(proc, timeout=20):
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate()
    return out.decode(errors='replace')


def wait_for_node(ros_context, proc, name):
    import rclpy
    probe = rclpy.create_node('readme_probe', context=ros_context)
    try:
        end = time.monotonic() + STARTUP_TIMEOUT
        while time.monotonic() < end and proc.poll() is None:
            if name in probe.get_node_names():
                return True
            time.sleep(0.1)
        return False
    finally:
        probe.destroy_node()


def concrete(args, tmp_path):
    """The README's placeholders and paths made real (DIR: a directory as identify writes)."""
    from kf_board_ros.model.params import BoardParams, to_ros_yaml
    out = []
    for arg in args:
        if arg.startswith('DIR/'):
            (tmp_path / 'identified.yaml').write_text(to_ros_yaml(BoardParams.paper_experiment()))
            arg = str(tmp_path / arg[4:])
        arg = arg.replace('src/kf_board_ros/', f'{ROOT}/')
        out.append(arg)
    return out


NODE_COMMANDS = [c for c in COMMANDS if program(c) and program(c)[0] in SCRIPTS
                 and SCRIPTS[program(c)[0]].startswith('kf_board_ros.ros.')]
TOOL_COMMANDS = [c for c in COMMANDS if program(c) and program(c)[0] in SCRIPTS
                 and not SCRIPTS[program(c)[0]].startswith('kf_board_ros.ros.')]


@pytest.mark.ros
@pytest.mark.parametrize('command', NODE_COMMANDS)
def test_node_command_runs(command, ros_context, tmp_path):
    name, args = program(command)
    exe = ([sys.executable, '-m', SCRIPTS[name]] if command.startswith('python -m ')
           else [installed(name)])
    argv = [*exe, *concrete(args, tmp_path)]
    emulator = None
    if name == 'motor_driver_node' and 'backend:=ev3' in args:
        # the README's pair: ev3_emulator in one shell, the driver in another
        port = free_port()
        emulator = start([installed('ev3_emulator'), '--port', str(port)])
        assert wait_for_port(port, emulator), stop(emulator)
        argv += ['-p', f'port:={port}']
    # after set-up the package is installed and runs from anywhere; a venv without it runs
    # `python -m` from the checkout
    proc = start(argv, cwd=tmp_path if (BIN / name).exists() else ROOT)
    try:
        seen = wait_for_node(ros_context, proc, name)
        linked = emulator is None or (seen and link_connected(ros_context, proc))
    finally:
        text = stop(proc)
        if emulator is not None:
            stop(emulator)
    assert seen, text
    assert proc.returncode == 0 and 'Traceback' not in text, text
    assert linked, text


def link_connected(ros_context, proc, timeout=60.0):
    """The driver's /diagnostics say its EV3 link is connected (it retries with backoff)."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    states = []
    node = rclpy.create_node('readme_diagnostics', context=ros_context)
    node.create_subscription(DiagnosticArray, '/diagnostics', lambda m: states.extend(
        kv.value for st in m.status for kv in st.values if kv.key == 'link_state'), 10)
    executor = rclpy.executors.SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    try:
        end = time.monotonic() + timeout
        while time.monotonic() < end and proc.poll() is None and 'connected' not in states:
            executor.spin_once(timeout_sec=0.1)
        return 'connected' in states
    finally:
        executor.remove_node(node)
        node.destroy_node()
        executor.shutdown()


@pytest.mark.parametrize('command', TOOL_COMMANDS)
def test_tool_command_takes_the_readme_options(command, tmp_path):
    name, args = program(command)
    if name == 'ev3_emulator':     # a short real run, as the README starts it
        port = free_port()
        proc = start([installed(name), *[str(port) if a == '5555' else a for a in args]])
        try:
            listening = wait_for_port(port, proc)
        finally:
            text = stop(proc)
        assert listening, text
        return
    text = help_text(name)
    for option in options(command):
        assert option in text, (command, option)


def test_set_up_commands_run_the_programs_whose_options_the_readme_uses():
    """`bash run.sh --twin-only`, `--effect ID --seed N`, `--help`: the virtual lab's options;
    `bash test.sh -k energy`: pytest's."""
    assert 'kf_board_ros.lab.cli' in (ROOT / 'run.sh').read_text()
    assert '-m pytest "$@"' in (ROOT / 'test.sh').read_text()
    text = help_text('virtual_lab')
    for command in COMMANDS:
        prog = program(command)
        if prog and prog[0] == 'bash' and prog[1][0] == 'run.sh':
            for option in options(command):
                assert option in text, command
    for option in ('--twin-only', '--effect', '--seed'):      # named in the README's prose
        assert option in README and option in text, option


def test_python_example_runs():
    block = re.search(r'```python\n(.*?)```', README, re.S).group(1)
    r = subprocess.run([sys.executable, '-c', block], capture_output=True, text=True,
                       timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip(), 'the example prints the gait'


def test_benchmark_commands_take_their_options():
    benches = [c for c in COMMANDS if c.startswith('benchmarks/')]
    assert benches
    for command in benches:
        r = subprocess.run([sys.executable, str(ROOT / command.split()[0]), '--help'],
                           capture_output=True, text=True, timeout=120, cwd=ROOT)
        assert r.returncode == 0, r.stderr
        for option in options(command):
            assert option in r.stdout, command
