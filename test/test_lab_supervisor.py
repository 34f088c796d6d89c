"""Supervisor: start/watch/stop, signals reach every child, none left behind, deaths reported."""
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from kf_board_ros.lab.errors import (
    ChildDiedError, ChildFailedError, ChildTimeoutError, Interrupted, LabError)
from kf_board_ros.lab.supervisor import DomainLease, Supervisor

HERE = Path(__file__).resolve().parent


def _alive(pid: int) -> bool:
    """Whether pid exists and is not a zombie."""
    try:
        with open(f'/proc/{pid}/stat') as f:
            return f.read().split(')')[-1].split()[0] != 'Z'
    except FileNotFoundError:
        return False


def _wait_gone(pid: int, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not _alive(pid):
            return True
        time.sleep(0.02)
    return False


def _sup(**kw) -> Supervisor:
    return Supervisor(cwd=str(HERE), grace=kw.pop('grace', 2.0), **kw)


def test_children_get_lab_environment_and_output_ring(tmp_path):
    with _sup(log_dir=tmp_path, ring_lines=5) as sup:
        assert 101 <= sup.domain_id <= 232
        child = sup.start('a', 'lab_child', ['--lines', '30'])
        sup.wait_for_line('a', r'^ready$', 10)
        assert child.last_lines(3) == ['line 28', 'line 29', 'ready']
        assert len(child.last_lines(100)) == 5
    assert (tmp_path / 'a.log').read_text().splitlines()[-1].startswith('got SIGINT')
    assert child.poll() == 0


def test_environment_values():
    with _sup(domain_id=177) as sup:
        assert sup.env['ROS_DOMAIN_ID'] == '177'
        assert sup.env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
        assert 'ROS_LOCALHOST_ONLY' not in sup.env
        child = sup.run('printenv', 'lab_child', ['--print-env'], timeout=20)
        text = '\n'.join(child.last_lines(10))
    assert 'ROS_DOMAIN_ID=177' in text and 'ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST' in text


def test_domain_lease_is_unique_per_run():
    with _sup(domain_id=150):
        with pytest.raises(LabError, match='in use'):
            DomainLease(150)
        other = DomainLease()
        assert other.domain_id != 150
        other.release()
    DomainLease(150).release()     # free again after the run
    with pytest.raises(LabError, match='outside'):
        DomainLease(999)


def test_stop_all_reaches_every_child_and_grandchild(tmp_path):
    with _sup() as sup:
        sup.start('a', 'lab_child', ['--grandchild', tmp_path / 'g'])
        sup.start('b', 'lab_child', [])
        sup.start('stubborn', 'lab_child', ['--ignore-sigint'])
        for name in ('a', 'b', 'stubborn'):
            sup.wait_for_line(name, '^ready$', 10)
        grandchild = int((tmp_path / 'g').read_text())
        pids = [c.pid for c in sup.children.values()]
        codes = sup.stop_all(grace=1.0)
    assert codes['a'] == 0 and codes['b'] == 0
    assert codes['stubborn'] == -signal.SIGKILL          # escalated past SIGINT and SIGTERM
    # the grandchild shares the pipe, so its line may be glued to the child's traceback
    assert 'got SIGINT' in '\n'.join(sup.children['a'].last_lines(200))
    for pid in pids + [grandchild]:
        assert _wait_gone(pid), f'pid {pid} left behind'


def test_dying_child_is_reported_by_name_with_last_output():
    with _sup() as sup:
        sup.start('steady', 'lab_child', [])
        sup.start('fragile', 'lab_child', ['--lines', '3', '--die-after', '0.3'])
        with pytest.raises(ChildDiedError) as info:
            sup.watch(10, context='running the experiment')
    err = info.value
    assert err.name == 'fragile' and err.returncode == 3
    assert 'last words: something broke' in err.last_lines
    text = str(err)
    assert "child 'fragile' died unexpectedly while running the experiment (exit code 3)" in text
    assert '| last words: something broke' in text
    assert 'steady' not in text.split('command:')[0]
    assert not sup.alive('steady')          # the context manager stopped the rest


def test_killed_child_reported_with_signal_name():
    with _sup() as sup:
        child = sup.start('victim', 'lab_child', [])
        sup.wait_for_line('victim', '^ready$', 10)
        os.kill(child.pid, signal.SIGKILL)
        with pytest.raises(ChildDiedError,
                           match=r"'victim' died unexpectedly .*killed by SIGKILL"):
            sup.watch(5)


def test_wait_for_line_timeout_and_death():
    with _sup() as sup:
        sup.start('quiet', 'lab_child', [])
        with pytest.raises(ChildTimeoutError, match="'quiet' did not print /never/ within 0.5 s"):
            sup.wait_for_line('quiet', 'never', 0.5)
        sup.start('dies', 'lab_child', ['--die-after', '0.2'])
        with pytest.raises(ChildDiedError, match="'dies'"):
            sup.wait_for_line('dies', 'never', 10)


def test_run_to_completion_failure_and_success():
    with _sup() as sup:
        with pytest.raises(ChildFailedError, match=r"'bad' failed \(exit code 3\)") as info:
            sup.run('bad', 'lab_child', ['--die-after', '0.1'], timeout=10)
        assert 'last words: something broke' in info.value.last_lines
        sup.check()                         # a finished run child is not a death
        with pytest.raises(ChildTimeoutError, match="'slow' did not finish"):
            sup.run('slow', 'lab_child', [], timeout=0.5)
        assert not sup.alive('slow')
        with pytest.raises(LabError, match='already running'):
            sup.start('x', 'lab_child', [])
            sup.start('x', 'lab_child', [])


def test_bad_module_is_a_clear_failure():
    with _sup() as sup:
        with pytest.raises(ChildFailedError, match='No module named no_such_module_here'):
            sup.run('ghost', 'no_such_module_here', [], timeout=20)


_PARENT = textwrap.dedent("""
    import sys, time
    from kf_board_ros.lab.supervisor import Supervisor
    from kf_board_ros.lab.errors import Interrupted
    sup = Supervisor(cwd=sys.argv[1], grace=2.0)
    with sup.signals():
        try:
            for name in ('c1', 'c2', 'c3'):
                sup.start(name, 'lab_child', ['--pidfile', sys.argv[2] + '/' + name])
            for name in ('c1', 'c2', 'c3'):
                sup.wait_for_line(name, '^ready$', 20)
            print('parent ready', flush=True)
            sup.watch(60)
        except Interrupted as err:
            print(f'parent: {err}', flush=True)
            sys.exit(130)
        finally:
            codes = sup.stop_all()
            print('children:', codes, flush=True)
            sup.close()
""")


@pytest.mark.parametrize('signum', [signal.SIGINT, signal.SIGTERM])
def test_signal_to_parent_reaches_all_children(tmp_path, signum):
    root = HERE.parent
    parent = subprocess.Popen([sys.executable, '-c', _PARENT, str(HERE), str(tmp_path)],
                              cwd=root, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True, start_new_session=True)
    try:
        line = ''
        deadline = time.monotonic() + 30
        while 'parent ready' not in line and time.monotonic() < deadline:
            line = parent.stdout.readline()
            assert line or parent.poll() is None, 'parent exited early'
        pids = [int((tmp_path / n).read_text()) for n in ('c1', 'c2', 'c3')]
        parent.send_signal(signum)
        out, _ = parent.communicate(timeout=20)
    finally:
        if parent.poll() is None:
            os.killpg(parent.pid, signal.SIGKILL)
            parent.wait()
    assert parent.returncode == 130, out
    assert f'parent: interrupted by {signal.Signals(signum).name}' in out
    assert "'c1': 0" in out and "'c2': 0" in out and "'c3': 0" in out   # each saw SIGINT, exited 0
    for pid in pids:
        assert _wait_gone(pid), f'child {pid} left behind'


def test_sigkilled_parent_leaves_no_child(tmp_path):
    root = HERE.parent
    parent = subprocess.Popen([sys.executable, '-c', _PARENT, str(HERE), str(tmp_path)],
                              cwd=root, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            if 'parent ready' in parent.stdout.readline():
                break
        pids = [int((tmp_path / n).read_text()) for n in ('c1', 'c2', 'c3')]
        parent.kill()
        parent.wait(timeout=10)
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()
    for pid in pids:
        assert _wait_gone(pid), f'child {pid} outlived its SIGKILLed parent'


def test_interrupted_message():
    assert str(Interrupted(signal.SIGTERM)) == 'interrupted by SIGTERM'
