"""Start, watch and stop the lab's child processes.

Every child is ``python -m kf_board_ros.<module> ARGS`` (or any module) in its own process group
(``setsid``) with the lab's environment: one ROS_DOMAIN_ID for the whole lab run (leased, so two
lab runs on one machine never share it) and ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST. Each child's
merged stdout/stderr is read by a thread into a ring buffer of its last lines (and a log file
when a log directory is given).

Stopping: SIGINT to the child's process group, then SIGTERM, then SIGKILL, each after a grace
period. The children also get PR_SET_PDEATHSIG(SIGTERM) (Linux), so even a SIGKILLed lab leaves
none behind. ``Supervisor.signals()`` turns SIGINT/SIGTERM of the lab itself into
:class:`Interrupted` in the main thread, whose unwinding stops every child.

A child that exits while it is still needed (not stopped by the supervisor, not a
run-to-completion child) makes :meth:`Supervisor.check` raise :class:`ChildDiedError` naming it,
with its last output.
"""
from __future__ import annotations

import collections
import contextlib
import ctypes
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import IO

from kf_board_ros.lab.errors import (
    ChildDiedError, ChildFailedError, ChildStartError, ChildTimeoutError, Interrupted, LabError)
from kf_board_ros.lab.graph import GraphProbe, tcp_accepts
from kf_board_ros.lab.processes import Process

Clock = Callable[[], float]

_PR_SET_PDEATHSIG = 1
# Domain ids the lab leases; 1..100 are used by the test sessions' conftest (1 + pid % 100).
DOMAIN_RANGE = (101, 232)


class DomainLease:
    """A ROS_DOMAIN_ID held for the life of this object (an abstract unix socket is the lock).

    Args:
        preferred: try this id first (None: start from a pid-derived id in ``DOMAIN_RANGE``).
    Raises LabError when every id of the range is taken.
    """

    def __init__(self, preferred: int | None = None) -> None:
        low, high = DOMAIN_RANGE
        span = high - low + 1
        start = preferred if preferred is not None else low + os.getpid() % span
        candidates = [start] + [low + (start - low + k) % span for k in range(1, span)]
        if preferred is not None and not 0 <= preferred <= 232:
            raise LabError(f'ROS domain id {preferred} outside 0..232')
        self.domain_id = -1
        self._sock: socket.socket | None = None
        for candidate in candidates:
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            try:
                sock.bind(f'\0kf_board_ros.lab.domain.{candidate}')
            except OSError:
                sock.close()
                if preferred is not None and candidate == preferred:
                    raise LabError(f'ROS domain id {preferred} is in use by another lab run') \
                        from None
                continue
            self.domain_id, self._sock = candidate, sock
            return
        raise LabError(f'no free ROS domain id in {low}..{high} (all leased by lab runs)')

    def release(self) -> None:
        """Give the id back."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def lab_environment(domain_id: int, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """The children's environment: ``base`` (default os.environ) with the lab's ROS settings."""
    env = dict(os.environ if base is None else base)
    env['ROS_DOMAIN_ID'] = str(domain_id)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env.pop('ROS_LOCALHOST_ONLY', None)           # deprecated in Jazzy; would conflict
    env['PYTHONUNBUFFERED'] = '1'
    env.setdefault('AMENT_PREFIX_PATH', sys.prefix)
    return env


def _child_preexec(parent_pid: int) -> Callable[[], None]:
    """Runs in the child between fork and exec: new session, die with the parent (Linux)."""
    def preexec() -> None:
        os.setsid()
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
        except (OSError, AttributeError):   # not Linux: process groups still cover stop()
            pass
        if os.getppid() != parent_pid:      # the parent died before prctl took effect
            os._exit(1)
    return preexec


class Child:
    """One supervised process; created by :meth:`Supervisor.start`."""

    def __init__(self, name: str, argv: Sequence[str], env: Mapping[str, str], *,
                 ring_lines: int, log_path: Path | None, echo: Callable[[str, str], None] | None,
                 cwd: str | None, role: str = '') -> None:
        self.name = name
        self.role = role
        self.argv = list(argv)
        self.lines: collections.deque[str] = collections.deque(maxlen=ring_lines)
        self.line_count = 0
        self.expected_exit = False       # stopped by the supervisor or run to completion
        self._cond = threading.Condition()
        self._echo = echo
        self._log: IO[str] | None = None
        if log_path is not None:
            self._log = open(log_path, 'w', encoding='utf-8', errors='replace')  # noqa: SIM115
        try:
            self.proc = subprocess.Popen(
                self.argv, env=dict(env), cwd=cwd, stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                preexec_fn=_child_preexec(os.getpid()))  # noqa: PLW1509 (main thread only)
        except OSError as err:
            if self._log is not None:
                self._log.close()
            raise ChildStartError(f"cannot start '{name}' ({self.command}): {err}") from err
        self._reader = threading.Thread(target=self._read, name=f'lab-reader-{name}',
                                        daemon=True)
        self._reader.start()

    @property
    def command(self) -> str:
        """The command line, shell-quoted (for messages)."""
        return shlex.join(self.argv)

    @property
    def pid(self) -> int:
        """Process id (= its process group id)."""
        return self.proc.pid

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for raw in iter(self.proc.stdout.readline, b''):
            line = raw.decode('utf-8', errors='replace').rstrip('\r\n')
            with self._cond:
                self.lines.append(line)
                self.line_count += 1
                self._cond.notify_all()
            if self._log is not None:
                self._log.write(line + '\n')
                self._log.flush()
            if self._echo is not None:
                self._echo(self.name, line)
        self.proc.stdout.close()
        with self._cond:
            self._cond.notify_all()

    def poll(self) -> int | None:
        """Return code, or None while running."""
        return self.proc.poll()

    def last_lines(self, count: int = 20) -> list[str]:
        """The child's last ``count`` output lines."""
        with self._cond:
            return list(self.lines)[-count:]

    def find(self, pattern: re.Pattern[str]) -> re.Match[str] | None:
        """First line still in the ring buffer that matches ``pattern``."""
        with self._cond:
            for line in self.lines:
                match = pattern.search(line)
                if match:
                    return match
        return None

    def wait_output(self, timeout: float) -> None:
        """Block until a new line arrives, the output ends, or ``timeout`` [s] passes."""
        with self._cond:
            count = self.line_count
            self._cond.wait_for(lambda: self.line_count != count or not self._reader.is_alive(),
                                timeout=timeout)

    def signal_group(self, signum: int) -> None:
        """Send ``signum`` to the child's process group (ignored when it is gone)."""
        try:
            os.killpg(self.proc.pid, signum)
        except (ProcessLookupError, PermissionError):
            pass

    def close(self) -> None:
        """Join the reader and close the log (after the process has exited).

        The reader ends at EOF, once every process holding the pipe is gone; on a loaded
        machine that takes a while after a group SIGKILL, so the wait is generous (it is only
        reached at shutdown, and only long if something kept the pipe open).
        """
        self._reader.join(timeout=10.0)
        if self._log is not None:
            self._log.close()
            self._log = None


class Supervisor:
    """Starts, watches and stops the children of one lab run.

    Args:
        domain_id: ROS_DOMAIN_ID of every child (None: lease a free one, see DomainLease).
        log_dir: where each child's output goes as ``NAME.log`` (None: ring buffer only).
        ring_lines: lines kept per child for error reports.
        echo: called with (child name, line) for every output line (None: quiet).
        python: interpreter of the children.
        clock: monotonic time [s] (injected for the timeouts).
        grace: seconds between SIGINT, SIGTERM and SIGKILL when stopping.
        base_env: environment the children's is derived from (default os.environ).
    Use as a context manager: leaving it stops every child.
    """

    def __init__(self, *, domain_id: int | None = None, log_dir: str | Path | None = None,
                 ring_lines: int = 200, echo: Callable[[str, str], None] | None = None,
                 python: str = sys.executable, clock: Clock = time.monotonic,
                 grace: float = 8.0, base_env: Mapping[str, str] | None = None,
                 cwd: str | None = None,
                 probe_factory: Callable[[int], GraphProbe] | None = None) -> None:
        self._lease = DomainLease(domain_id)
        self.domain_id = self._lease.domain_id
        self.env = lab_environment(self.domain_id, base_env)
        self.log_dir = Path(log_dir) if log_dir is not None else None
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
        self.ring_lines = ring_lines
        self.echo = echo
        self.python = python
        self.clock = clock
        self.grace = grace
        self.cwd = cwd
        self.children: dict[str, Child] = {}
        self._interrupt: int | None = None
        self._probe: GraphProbe | None = None
        self._probe_factory = probe_factory or (lambda domain: GraphProbe(
            domain, self.env['ROS_AUTOMATIC_DISCOVERY_RANGE']))

    # -- starting -------------------------------------------------------------------------------
    def start(self, name: str, module: str, args: Sequence[str] = (), *,
              env: Mapping[str, str] | None = None, role: str = '') -> Child:
        """Start ``python -m module args`` as child ``name`` (unique among running children).

        ``role``: what the child is, for messages (e.g. 'the EV3 + NatNet emulators').
        """
        self._raise_if_interrupted()
        old = self.children.get(name)
        if old is not None and old.poll() is None:
            raise ChildStartError(f"a child named '{name}' is already running (pid {old.pid})")
        if old is not None:
            old.close()
        full_env = dict(self.env)
        full_env.update(env or {})
        log_path = self.log_dir / f'{name}.log' if self.log_dir is not None else None
        argv = [self.python, '-u', '-m', module, *map(str, args)]
        child = Child(name, argv, full_env, ring_lines=self.ring_lines, log_path=log_path,
                      echo=self.echo, cwd=self.cwd, role=role)
        self.children[name] = child
        return child

    def start_process(self, process: Process, *, env: Mapping[str, str] | None = None
                      ) -> Child:
        """Start a described process (:mod:`kf_board_ros.lab.processes`) as its own child."""
        return self.start(process.name, process.module, process.argv(), env=env,
                          role=process.role)

    @property
    def probe(self) -> GraphProbe:
        """The lab's ROS node for readiness checks (created on first use, on the lab's
        domain; closed with the supervisor)."""
        if self._probe is None:
            self._probe = self._probe_factory(self.domain_id)
        return self._probe

    def wait_ready(self, process: Process, timeout: float, context: str = '') -> None:
        """Wait until every readiness condition of ``process`` holds, in order.

        Raises ChildDiedError if it (or any other needed child) dies first, ChildTimeoutError
        naming the condition not met after ``timeout`` [s] (in total).
        """
        deadline = self.clock() + timeout
        child = self._get(process.name)
        for ready in process.readiness:
            what = context or f'waiting for {process.name}: {ready.describe()}'
            while True:
                self.check(what)
                if ready.kind == 'tcp':        # a plain server: no ROS node needed
                    if tcp_accepts(ready.host, int(ready.port)):
                        break
                else:
                    self.probe.poll(0.05)
                    if self.probe.check(ready):
                        break
                if self.clock() > deadline:
                    tail = '\n'.join(f'    | {line}' for line in child.last_lines()) or \
                        '    | (no output)'
                    raise ChildTimeoutError(
                        f"'{process.name}' ({process.role or process.executable}) not ready "
                        f'within {timeout:g} s: no {ready.describe()}; last output:\n{tail}')
                if ready.kind == 'tcp':
                    time.sleep(0.05)

    def run_process(self, process: Process, *, timeout: float, context: str = '',
                    on_wait: Callable[[Child], None] | None = None) -> Child:
        """Run a described process to completion (see :meth:`run`)."""
        return self.run(process.name, process.module, process.argv(), timeout=timeout,
                        context=context, role=process.role, on_wait=on_wait)

    def _get(self, name: str) -> Child:
        try:
            return self.children[name]
        except KeyError:
            raise LabError(f"no child named '{name}'") from None

    # -- watching -------------------------------------------------------------------------------
    def check(self, context: str = '') -> None:
        """Raise ChildDiedError for the first child that exited while it was still needed."""
        self._raise_if_interrupted()
        for child in self.children.values():
            if not child.expected_exit and child.poll() is not None:
                child.expected_exit = True          # report it once
                child.close()
                raise ChildDiedError(child.name, child.command, child.poll(),
                                     child.last_lines(), context, child.role)

    def alive(self, name: str) -> bool:
        """Whether child ``name`` is running."""
        return self._get(name).poll() is None

    def wait_for_line(self, name: str, pattern: str, timeout: float,
                      context: str = '') -> re.Match[str]:
        """Wait until child ``name`` prints a line matching regex ``pattern``; return the match.

        Raises ChildDiedError if it (or any other needed child) dies first, ChildTimeoutError
        after ``timeout`` [s].
        """
        regex = re.compile(pattern)
        child = self._get(name)
        deadline = self.clock() + timeout
        while True:
            match = child.find(regex)
            if match:
                return match
            self.check(context or f'waiting for {name} to print /{pattern}/')
            remaining = deadline - self.clock()
            if remaining <= 0:
                tail = '\n'.join(f'    | {line}' for line in child.last_lines()) or \
                    '    | (no output)'
                raise ChildTimeoutError(f"'{name}' did not print /{pattern}/ within {timeout:g} s"
                                        f'; last output:\n{tail}')
            child.wait_output(min(0.1, remaining))

    def watch(self, seconds: float, context: str = '',
              until: Callable[[], bool] | None = None, poll: float = 0.05) -> bool:
        """Wait ``seconds`` while checking the children; returns True early when ``until()``."""
        deadline = self.clock() + seconds
        while True:
            self.check(context)
            if until is not None and until():
                return True
            remaining = deadline - self.clock()
            if remaining <= 0:
                return False
            time.sleep(min(poll, remaining))

    def run(self, name: str, module: str, args: Sequence[str] = (), *, timeout: float,
            env: Mapping[str, str] | None = None, context: str = '', role: str = '',
            on_wait: Callable[[Child], None] | None = None) -> Child:
        """Run a child to completion, watching the others meanwhile.

        ``on_wait(child)`` is called about every 0.1 s while it runs (progress display).

        Raises ChildFailedError on a non-zero exit, ChildTimeoutError after ``timeout`` [s]
        (the child is stopped), ChildDiedError if another needed child dies meanwhile.
        """
        child = self.start(name, module, args, env=env, role=role)
        child.expected_exit = True
        deadline = self.clock() + timeout
        try:
            while child.poll() is None:
                self.check(context or f'running {name}')
                if on_wait is not None:
                    on_wait(child)
                if self.clock() > deadline:
                    self.stop(name)
                    raise ChildTimeoutError(f"'{name}' did not finish within {timeout:g} s; "
                                            f'last output:\n' + '\n'.join(
                                                f'    | {line}' for line in child.last_lines()))
                child.wait_output(0.1)
        except BaseException:
            self.stop(name)
            raise
        child.close()
        if child.poll() != 0:
            raise ChildFailedError(name, child.command, child.poll(), child.last_lines())
        return child

    # -- stopping -------------------------------------------------------------------------------
    def stop(self, name: str, grace: float | None = None) -> int | None:
        """Stop child ``name``: SIGINT, SIGTERM, SIGKILL to its group; return its exit code."""
        return self._stop_children([self._get(name)], grace)[0]

    def stop_all(self, grace: float | None = None) -> dict[str, int | None]:
        """Stop every child (all signalled together, last started first); return exit codes."""
        children = list(reversed(list(self.children.values())))
        codes = self._stop_children(children, grace)
        return {child.name: code for child, code in zip(children, codes)}

    def _stop_children(self, children: list[Child], grace: float | None) -> list[int | None]:
        grace = self.grace if grace is None else grace
        for child in children:
            child.expected_exit = True
        for signum, wait in ((signal.SIGINT, grace), (signal.SIGTERM, 3.0),
                             (signal.SIGKILL, 5.0)):
            running = [c for c in children if c.poll() is None]
            if not running:
                break
            for child in running:
                child.signal_group(signum)
            deadline = self.clock() + wait
            while any(c.poll() is None for c in running) and self.clock() < deadline:
                time.sleep(0.02)
        for child in children:
            # the leader is gone; anything left in its group (grandchildren) goes too
            child.signal_group(signal.SIGKILL)
            child.close()
        return [child.poll() for child in children]

    def close(self) -> None:
        """Stop everything and release the domain id."""
        try:
            self.stop_all()
        finally:
            if self._probe is not None:
                self._probe.close()
                self._probe = None
            self._lease.release()

    def __enter__(self) -> Supervisor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- signals of the lab itself ---------------------------------------------------------------
    def _raise_if_interrupted(self) -> None:
        if self._interrupt is not None:
            raise Interrupted(self._interrupt)

    @contextlib.contextmanager
    def signals(self) -> Iterator[None]:
        """Within: SIGINT/SIGTERM of this process raise Interrupted (main thread only).

        The first signal raises; later ones (while the children are being stopped) are noted
        only, so the orderly stop is not cut short.
        """
        def handler(signum: int, frame: object) -> None:
            first = self._interrupt is None
            self._interrupt = signum
            if first:
                raise Interrupted(signum)

        previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield
        finally:
            for signum, old in previous.items():
                signal.signal(signum, old)
