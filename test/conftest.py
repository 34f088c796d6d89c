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
import weakref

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


def _warm_numba_cache():
    """Compile the checkout's numba kernels once, before any test, under a lock the xdist
    workers share (kf_board_ros.warm): a test that compiled them itself ran past its own
    start-up wait or timeout on a cold, busy CI machine. Session start is outside any test's
    timeout. The installed console scripts have their own cache: the bootstrap warms it."""
    try:
        from kf_board_ros.warm import warm
    except ImportError:   # pragma: no cover - the package itself is broken: tests will say
        return
    warm()


def pytest_sessionstart(session):
    _warm_numba_cache()


@pytest.fixture
def ros_context(monkeypatch):
    """Yield an initialised rclpy Context private to one test; its nodes die with the test.

    A node keeps its context's DDS participant (and so its publishers) on the graph until the
    node is destroyed, even after the context is shut down. A failed test's traceback keeps its
    locals alive: its nodes then answered the next test's discovery (a best-effort board/pose
    publisher of a failed test showed up in the next test's recording). So every node created
    in this context during the test is destroyed at its end.
    """
    rclpy = pytest.importorskip('rclpy')
    from rclpy.node import Node
    context = rclpy.context.Context()
    rclpy.init(context=context)
    nodes, destroyed = [], weakref.WeakSet()
    node_init, node_destroy = Node.__init__, Node.destroy_node

    def tracking_init(self, *args, **kwargs):
        node_init(self, *args, **kwargs)
        if self.context is context:
            nodes.append(weakref.ref(self))

    def tracking_destroy(self):
        node_destroy(self)
        destroyed.add(self)
    monkeypatch.setattr(Node, '__init__', tracking_init)
    monkeypatch.setattr(Node, 'destroy_node', tracking_destroy)
    try:
        yield context
    finally:
        for ref in nodes:
            node = ref()
            if node is not None and node not in destroyed:
                node_destroy(node)   # the base: a node whose own __init__ raised is half built
        monkeypatch.setattr(Node, '__init__', node_init)
        monkeypatch.setattr(Node, 'destroy_node', node_destroy)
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
