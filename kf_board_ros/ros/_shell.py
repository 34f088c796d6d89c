"""The shell every kf_board_ros node runs in: parameters as ROS users expect them, one main().

:class:`ShellNode` is a mixin placed before ``Node`` / ``LifecycleNode`` in a node's bases:

* an integer given for a parameter declared as double (``-p rate:=50``, ``rate: 50`` in a
  params file, ``ros2 param set /node rate 50`` i.e. ``set_parameters`` with an INTEGER value)
  is taken as that double; integer arrays likewise for double arrays. rclpy alone refuses them
  (``InvalidParameterTypeException`` at start-up, "Wrong parameter type" at run time).
* :meth:`ShellNode.refuse_unknown_parameters` (called by each node once its parameters are
  declared) refuses a parameter the node does not have, naming it. A name given for this node
  (``-p``, a params-file section of the node, ``parameter_overrides``) must be declared; a name
  from a wildcard section (``/**``) of a params file shared by several nodes is ignored when it
  is a parameter of another kf_board_ros node (or a model parameter) and refused otherwise.

:func:`run` is the Jazzy ``main()`` idiom (spin; KeyboardInterrupt / ExternalShutdownException;
finally destroy_node and try_shutdown) for all nodes: SIGINT and SIGTERM only set a flag that
the spin loop checks between callbacks, so ``destroy_node`` runs while the context is still
valid (a driver can still publish its zero torque; no "context is invalid" tracebacks); a
second signal interrupts at once. Start-up errors (bad arguments, parameters, files) are one
line and exit status 1; so is a lifecycle node with ``autostart`` true whose configure or
activate failed (it does not keep running unconfigured): the node's own line saying why, or,
when a transition callback raised (rclpy logs nothing then), the shell's.
"""
from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Callable, Iterable
from typing import Any

import rclpy
from rclpy.exceptions import (InvalidParameterTypeException, InvalidParameterValueException,
                              NameValidationException, ParameterException)
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions
import yaml

from kf_board_ros.model.params import field_names
from kf_board_ros.ros.parameter_names import node_parameter_names, ROS_PARAMETERS
#: how often the spin loop looks at the stop flag [s] (the latency of a Ctrl-C).
_POLL = 0.1
_DOUBLE_OF = {Parameter.Type.INTEGER: Parameter.Type.DOUBLE,
              Parameter.Type.INTEGER_ARRAY: Parameter.Type.DOUBLE_ARRAY}


class StartupError(Exception):
    """A node cannot start (its message is the one line the user sees)."""


class UnknownParameterError(StartupError):
    """A parameter was given that the node does not have."""


def package_parameter_names() -> frozenset[str]:
    """Every parameter name of a kf_board_ros node or of the model (shared params files)."""
    return node_parameter_names() | frozenset(field_names()) | ROS_PARAMETERS


def _declared_type(spec: tuple) -> Parameter.Type | None:
    """The type a declare_parameters tuple gives: the static type, else its default's type."""
    second = spec[1] if len(spec) > 1 else None
    if isinstance(second, Parameter.Type):
        return second
    try:
        return Parameter.Type.from_parameter_value(second)
    except TypeError:
        return None


def as_double(param: Parameter, declared: Parameter.Type | None) -> Parameter:
    """``param`` as a double (array) when it is an integer (array) for a double (array)."""
    if declared is None or _DOUBLE_OF.get(param.type_) != declared:
        return param
    value = param.value
    value = float(value) if declared == Parameter.Type.DOUBLE else [float(v) for v in value]
    return Parameter(param.name, declared, value)


class ShellNode:
    """Mixin for kf_board_ros nodes (before ``Node``/``LifecycleNode`` in the bases).

    Keyword argument ``strict_parameters``: names given specifically for this node (the
    command line's ``-p`` and node sections of params files; :func:`run` passes them) that
    must be declared parameters; so must the names of ``parameter_overrides`` and those
    ``cli_args`` give.
    ``exit_code`` is the status :func:`run` exits with (a node sets it on a fatal error).
    """

    exit_code = 0
    #: the node's own parameter names (its table in kf_board_ros.ros.parameter_names); what it
    #: declares besides model parameters must be exactly these (checked at start-up; None: a
    #: node outside the package, not checked)
    parameter_names: tuple[str, ...] | None = None
    #: result of the last trigger_configure/trigger_activate (lifecycle nodes)
    last_transition: TransitionCallbackReturn | None = None

    def __init__(self, *args: Any, strict_parameters: Iterable[str] = (), **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._strict_parameter_names = set(strict_parameters) | {
            p.name for p in kwargs.get('parameter_overrides') or ()} | given_parameter_names(
            kwargs.get('cli_args') or [])
        self.add_pre_set_parameters_callback(self.coerce_parameters_callback)

    def trigger_configure(self) -> TransitionCallbackReturn:
        """LifecycleNode's, remembering the result (for run()'s autostart check)."""
        self.last_transition = super().trigger_configure()
        return self.last_transition

    def trigger_activate(self) -> TransitionCallbackReturn:
        """LifecycleNode's, remembering the result (for run()'s autostart check)."""
        self.last_transition = super().trigger_activate()
        return self.last_transition

    def declare_parameters(self, namespace: str, parameters: list, ignore_override: bool = False
                           ) -> list[Parameter]:
        """rclpy's, with integer overrides of double parameters taken as doubles."""
        if not ignore_override:
            for spec in parameters:
                name = f'{namespace}.{spec[0]}' if namespace else spec[0]
                given = self._parameter_overrides.get(name)
                if given is not None:
                    self._parameter_overrides[name] = as_double(given, _declared_type(spec))
        return super().declare_parameters(namespace, parameters, ignore_override)

    def coerce_parameters_callback(self, parameters: list[Parameter]) -> list[Parameter]:
        """Run time: an integer set for a double parameter becomes that double."""
        out = []
        for param in parameters:
            # the declared type; a dynamically typed parameter: the type of its value now
            declared = (self.get_parameter(param.name).type_ if self.has_parameter(param.name)
                        else None)
            out.append(as_double(param, declared))
        return out

    def unknown_parameter(self, declared: Iterable[str] | None = None) -> str | None:
        """Why a given parameter is unknown to this node (None when every one is known).

        ``declared``: the node's parameter names (default: those declared so far).
        """
        names = set(self._parameters if declared is None else declared) | ROS_PARAMETERS
        shared = package_parameter_names()
        for name in sorted(self._parameter_overrides):
            if name in names or name.startswith('qos_overrides.'):
                continue
            if name in self._strict_parameter_names or name not in shared:
                return (f"unknown parameter '{name}': {self.get_name()} has no such parameter "
                        f'(it has: {", ".join(sorted(names - ROS_PARAMETERS))})')
        return None

    def check_parameter_table(self, declared: Iterable[str] | None = None) -> None:
        """Raise RuntimeError (a bug, not a user error) when the node declared other own
        parameters than its table ``parameter_names`` (model parameters aside; no table: no
        check).

        ``declared``: the node's parameter names (default: those declared so far).
        """
        if self.parameter_names is None:
            return
        names = set(self._parameters if declared is None else declared)
        own = names - ROS_PARAMETERS - set(field_names())
        table = set(self.parameter_names)
        if own != table:
            raise RuntimeError(
                f'{self.get_name()}: declared parameters differ from its table in '
                f'kf_board_ros/ros/parameter_names.py: not in the table '
                f'{sorted(own - table)}, not declared {sorted(table - own)}')

    def refuse_unknown_parameters(self) -> None:
        """Raise UnknownParameterError naming a given parameter the node does not declare
        (after checking the declared ones against the node's table)."""
        self.check_parameter_table()
        problem = self.unknown_parameter()
        if problem is not None:
            raise UnknownParameterError(problem)


def _params_file_names(path: str) -> set[str]:
    """Parameter names of the non-wildcard node sections of a params file."""
    try:
        with open(path, encoding='utf-8') as stream:
            data = yaml.safe_load(stream)
    except (OSError, yaml.YAMLError):
        return set()     # rcl reads the file too and reports what is wrong with it
    names: set[str] = set()

    def params(prefix: str, tree: Any) -> None:
        if isinstance(tree, dict):
            for key, value in tree.items():
                params(f'{prefix}{key}.', value)
        else:
            names.add(prefix[:-1])

    def walk(node_path: str, tree: Any) -> None:
        if not isinstance(tree, dict):
            return
        for key, value in tree.items():
            if key == 'ros__parameters':
                if '*' not in node_path:
                    params('', value)
            else:
                walk(f'{node_path}/{key}', value)
    walk('', data)
    return names


def given_parameter_names(args: list[str] | None) -> set[str]:
    """Names given for the node on a command line: ``-p NAME:=V`` and node sections of files."""
    argv = list(sys.argv if args is None else args)
    names: set[str] = set()
    ros = False
    for i, arg in enumerate(argv):
        if arg == '--ros-args':
            ros = True
        elif arg == '--':
            ros = False
        elif ros and arg in ('-p', '--param') and i + 1 < len(argv):
            names.add(argv[i + 1].split(':=', 1)[0].split(':', 1)[-1])
        elif ros and arg == '--params-file' and i + 1 < len(argv):
            names |= _params_file_names(argv[i + 1])
    return names


def autostart_failed(node: Any) -> bool:
    """A lifecycle node with autostart true that did not reach active."""
    if not isinstance(node, LifecycleNode) or not node.has_parameter('autostart'):
        return False
    # rclpy has no public accessor of the current state in Jazzy (GetState is a service)
    return bool(node.get_parameter('autostart').value) and \
        node._state_machine.current_state[1] != 'active'


class _StopSignals:
    """SIGINT/SIGTERM set a flag (a second one interrupts); the old handlers come back."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self._old: dict[int, Any] = {}

    def _handler(self, signum: int, frame: Any) -> None:
        if self.event.is_set():
            raise KeyboardInterrupt
        self.event.set()

    def __enter__(self) -> _StopSignals:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc: Any) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


def run(factory: Callable[..., Any], args: list[str] | None = None, *, name: str,
        errors: tuple[type[BaseException], ...] = (), error_status: int = 1,
        executor: Callable[[], Any] | None = None,
        until: Callable[[Any], bool] | None = None, hint: str = '') -> int:
    """Start a node, spin it until a signal (or ``until(node)``), shut down; exit status.

    Args:
        factory: builds the node; called with ``strict_parameters=`` (see ShellNode).
        args: the command line (None: sys.argv), as for ``rclpy.init``.
        name: the node name used in messages before the node exists.
        errors: exceptions that mean "cannot run" (start-up or while spinning): one line,
            exit status ``error_status``. Parameter errors are always such errors.
        executor: builds the executor (default single-threaded).
        until: the node is done (e.g. a profile or a replay ran to its end).
        hint: appended to a parameter type error (e.g. how to quote strings).
    Returns:
        0, ``error_status`` on an error of ``errors``, 1 on a start-up failure, or the
        node's ``exit_code``.
    """
    with _StopSignals() as stop:
        try:
            rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
        except _rclpy.RCLError as err:     # e.g. a params file that is missing or not YAML
            print(f'{name}: refusing to start: {err}', file=sys.stderr)
            return 1
        logger = rclpy.logging.get_logger(name)
        node = spinner = None
        code = 0
        try:
            node = factory(strict_parameters=given_parameter_names(args))
            if autostart_failed(node):
                # FAILURE: the node said why (one line, then exit 1); ERROR: a callback raised,
                # which rclpy swallows without a word
                if node.last_transition != TransitionCallbackReturn.FAILURE:
                    logger.fatal('autostart: the configure/activate transition failed with '
                                 f'{node.last_transition}; not running unconfigured')
                return 1
            spinner = executor() if executor is not None else SingleThreadedExecutor()
            spinner.add_node(node)
            while not stop.event.is_set() and rclpy.ok() and not (until and until(node)):
                spinner.spin_once(timeout_sec=_POLL)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        except (InvalidParameterTypeException, InvalidParameterValueException) as err:
            logger.fatal(f'refusing to start: {err}{hint}')
            code = 1
        except (StartupError, ParameterException, NameValidationException) as err:
            logger.fatal(f'refusing to start: {err}')
            code = 1
        except errors as err:
            logger.fatal(f'{"stopped" if spinner else "refusing to start"}: {err}')
            code = error_status
        finally:
            if spinner is not None:
                spinner.shutdown()
            if node is not None:
                node.destroy_node()
                code = code or node.exit_code
            rclpy.try_shutdown()
    return code
