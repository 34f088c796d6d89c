"""Test-session isolation for anything that touches ROS 2.

Every test session gets its own ROS domain (one no other session on the machine holds) and
localhost-only discovery, set before rclpy is imported anywhere, so parallel sessions and other
machines never see our nodes. ``ros_context`` gives each test a fresh rclpy Context, shut down
afterwards; ``spawn`` starts child processes that are always killed at the end of the test.
"""
import os
import signal
import subprocess
import sys

import pytest



def _claim_domain():
    """(domain id, open lock file): a ROS domain no other test session here holds.

    A domain from the PID alone collided with ~8 sessions at once (another session's nodes
    answered); each session now holds an flock on one domain's lock file until it exits.
    """
    import fcntl
    import tempfile
    start = os.getpid() % 100
    for i in range(100):
        domain = 1 + (start + i) % 100
        lock = open(os.path.join(tempfile.gettempdir(), f'kf_board_ros-domain-{domain}.lock'),
                    'a')
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            lock.close()
            continue
        return domain, lock
    return 1 + start, None


_DOMAIN, _DOMAIN_LOCK = _claim_domain()
os.environ['ROS_DOMAIN_ID'] = str(_DOMAIN)
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.pop('ROS_LOCALHOST_ONLY', None)
os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)


@pytest.fixture
def ros_context():
    """Yield an initialised rclpy Context private to one test."""
    rclpy = pytest.importorskip('rclpy')
    context = rclpy.context.Context()
    rclpy.init(context=context)
    try:
        yield context
    finally:
        rclpy.try_shutdown(context=context)


@pytest.fixture
def spawn():
    """Start ``python -m module args`` children; all are terminated (then killed) afterwards."""
    children = []

    def _spawn(module, *args, env=None, **kwargs):
        full_env = dict(os.environ)
        full_env.update(env or {})
        proc = subprocess.Popen(
            [sys.executable, '-u', '-m', module, *map(str, args)],
            env=full_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            start_new_session=True, **kwargs)
        children.append(proc)
        return proc

    yield _spawn
    for proc in children:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
    for proc in children:
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=5)
