"""The digital twin behind sim_node, free of rclpy so that it is unit-tested on its own.

:class:`Twin` wraps a :class:`~kf_board_ros.model.simulator.BoardStepper` with what a node needs
around it: one monotonic twin time across parameter changes and resets, the torque input
(topic value or parameter fallback, non-finite values dropped and counted), contact-loss
bookkeeping, and a halt (instead of a crash) when the model cannot continue.
:class:`WallClockSync` maps a node clock (real-time mode) onto twin time;
:class:`SimTimePacer` decides how many fixed sim-time steps are due (simulated-time mode).
:func:`node_parameter_error` / :func:`model_params_from_values` validate parameter values.

Time: twin time ``t`` [s] starts at 0 when the twin is built and never goes backward.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from typing import Any

from kf_board_ros.model.errors import ContactLostError, ParameterError, SimulationError
from kf_board_ros.model import registry
from kf_board_ros.model.dynamics import applied_torque
from kf_board_ros.model.params import BoardParams
from kf_board_ros.model.simulator import BoardStepper

NS_PER_S = 1_000_000_000

# Node (not model) parameters of sim_node: name -> (default, description).
NODE_PARAMETERS: dict[str, tuple[Any, str]] = {
    'rate': (200.0, 'publish rate [Hz] (real-time mode: ticks per second of node clock; '
                    'simulated-time mode: 1/rate is the sim-time step per tick)'),
    'sim_time': (False, 'true: run on simulated time and publish /clock; false: follow the '
                        'node clock (real time)'),
    'rate_factor': (1.0, 'simulated-time mode speed: 1 = real time, 2 = twice as fast, '
                         '0 = as fast as possible'),
    'frame_id': ('world', 'frame_id of every published message'),
    'applied_torque_timeout': (0.5, 'motor/applied_torque older than this (steady clock) is '
                               'stale: the torque drops to zero [s] (0 = never stale)'),
    'max_applied_torque': (10.0, 'motor/applied_torque beyond +-this is refused, counted and '
                           'logged [N m]'),
}
#: Upper bounds of the torque-input parameters (a timeout of a minute, 100 N m: 250 EV3 motors).
INPUT_TIMEOUT_MAX = 60.0
INPUT_TORQUE_MAX = 100.0
RATE_MAX = 10_000.0
RATE_FACTOR_MAX = 1_000.0

# Ranges and choices of the model parameters, for the ROS ParameterDescriptor: the registry's
# (BoardParams validates the same entries; test_registry checks a node refuses what it refuses).
MODEL_RANGES: dict[str, tuple[float, float]] = {
    p.name: p.valid for p in registry.PARAMETERS if p.valid is not None}
# String parameters and their choices.
MODEL_CHOICES: dict[str, tuple[str, ...]] = {
    p.name: p.choices for p in registry.PARAMETERS if p.kind == registry.STR}


def model_field_kinds() -> dict[str, str]:
    """Kind of each BoardParams field: 'float', 'optional_float', 'str' or 'bool'."""
    return {p.name: p.kind for p in registry.PARAMETERS}


def model_params_from_values(values: Mapping[str, Any]) -> BoardParams:
    """BoardParams from parameter values (ints accepted for floats, None = field default).

    Raises ParameterError naming the key for a wrong type, a bad choice or a bad value.
    """
    kinds = model_field_kinds()
    kwargs: dict[str, Any] = {}
    for name, value in values.items():
        kind = kinds.get(name)
        if kind is None:
            raise ParameterError(f'{name}: not a model parameter')
        if value is None:
            if kind == 'optional_float':
                kwargs[name] = None
            continue
        if kind in ('float', 'optional_float'):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ParameterError(f'{name}: expected a number, got {value!r}')
            kwargs[name] = float(value)
        elif kind == 'str':
            if not isinstance(value, str):
                raise ParameterError(f'{name}: expected a string, got {value!r}')
            choices = MODEL_CHOICES.get(name)
            if choices is not None and value not in choices:
                raise ParameterError(f'{name}: {value!r} is not one of {choices}')
            kwargs[name] = value
        else:
            if not isinstance(value, bool):
                raise ParameterError(f'{name}: expected a bool, got {value!r}')
            kwargs[name] = value
    return BoardParams(**kwargs)


def node_parameter_error(name: str, value: Any) -> str | None:
    """Why ``value`` is not acceptable for node parameter ``name`` (None when it is)."""
    if name in ('rate', 'rate_factor'):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return f'{name}: expected a number, got {value!r}'
        if not math.isfinite(value):
            return f'{name}: must be finite, got {value!r}'
        if name == 'rate' and not 0 < value <= RATE_MAX:
            return f'rate: {value!r} Hz is outside (0, {RATE_MAX:g}]'
        if name == 'rate_factor' and not 0 <= value <= RATE_FACTOR_MAX:
            return (f'rate_factor: {value!r} is outside [0, {RATE_FACTOR_MAX:g}] '
                    '(0 = as fast as possible)')
        return None
    if name in ('applied_torque_timeout', 'max_applied_torque'):
        if isinstance(value, bool) or not isinstance(value, (int, float)) \
                or not math.isfinite(value):
            return f'{name}: expected a finite number, got {value!r}'
        if name == 'applied_torque_timeout' and not 0 <= value <= INPUT_TIMEOUT_MAX:
            return f'{name}: {value!r} s is outside [0, {INPUT_TIMEOUT_MAX:g}] (0 = never stale)'
        if name == 'max_applied_torque' and not 0 < value <= INPUT_TORQUE_MAX:
            return f'{name}: {value!r} N m is outside (0, {INPUT_TORQUE_MAX:g}]'
        return None
    if name == 'sim_time':
        return None if isinstance(value, bool) else f'sim_time: expected a bool, got {value!r}'
    if name == 'frame_id':
        if not isinstance(value, str) or not value.strip():
            return f'frame_id: expected a non-empty string, got {value!r}'
        return None
    return f'{name}: not a sim_node parameter'


@dataclasses.dataclass(frozen=True)
class TwinSample:
    """The twin's state at one instant (SI units, REP-103 world frame).

    t: twin time of the state [s]; pose_t: time the pose measurements refer to
    [s] (t + sensor_latency: the mocap lag the model can emulate); x1 [m], v [m/s]: board;
    x2, z2 [m]: slider centre; theta [rad] unwrapped, omega [rad/s]: crank;
    applied_torque [N m] (gain and torque-speed curve applied); normal, friction [N];
    mode: contact mode name.
    """

    t: float
    pose_t: float
    x1: float
    v: float
    x2: float
    z2: float
    theta: float
    omega: float
    applied_torque: float
    normal: float
    friction: float
    mode: str


@dataclasses.dataclass(frozen=True)
class ContactLoss:
    """Contact losses (N <= 0) found while advancing from t_from to t_to [s]."""

    t_from: float
    t_to: float
    count: int
    total: int


class Twin:
    """A BoardStepper with a monotonic time base, a torque input and fault bookkeeping.

    Args:
        params: model parameters.
        stepper_factory: builds the stepper from (params, y0 or None); injectable for tests.
        input_timeout: a topic input older than this [s] (on the clock the caller passes to
            set_torque_input / expire_input) is stale: the torque command drops to zero until
            the next valid input. 0 = never stale.
        max_input: |input| above this [N m] is refused (counted in ``out_of_range_inputs``
            and ``dropped_inputs``), as non-finite input is: never integrated.
    """

    def __init__(self, params: BoardParams, *,
                 stepper_factory: Callable[[BoardParams, Any], BoardStepper] | None = None,
                 input_timeout: float = 0.5, max_input: float = 10.0) -> None:
        self._factory = stepper_factory or (lambda p, y0: BoardStepper(p, y0=y0))
        self._params = params
        self._stepper = self._factory(params, None)
        self._offset = 0.0
        self._input: float | None = None
        self._input_time = 0.0
        self.input_timeout = input_timeout
        self.max_input = max_input
        self.stale = False
        self.dropped_inputs = 0
        self.out_of_range_inputs = 0
        self.stale_inputs = 0
        self.last_refusal = ''
        self.contact_losses = 0
        self.resets = 0
        self.rebuilds = 0
        self.fault: str | None = None
        self._seen_losses = 0

    # ----------------------------------------------------------------- state
    @property
    def params(self) -> BoardParams:
        """The model parameters in use."""
        return self._params

    @property
    def t(self) -> float:
        """Twin time [s]."""
        return self._offset + self._stepper.t

    @property
    def torque_command(self) -> float:
        """The commanded torque [N m]: the last topic input (0 when stale), else params.torque."""
        if self._input is None:
            return self._params.torque
        return 0.0 if self.stale else self._input

    @property
    def torque_source(self) -> str:
        """'topic' once a valid input has arrived ('topic (stale)' when it is), else
        'parameter'."""
        if self._input is None:
            return 'parameter'
        return 'topic (stale)' if self.stale else 'topic'

    @property
    def halted(self) -> bool:
        """True after the model could not continue (see ``fault``); reset() clears it."""
        return self.fault is not None

    def sample(self) -> TwinSample:
        """The current state."""
        s = self._stepper
        x2, z2 = s.slider_position()
        t = self.t
        return TwinSample(t=t, pose_t=t + self._params.sensor_latency, x1=s.x1, v=s.v, x2=x2,
                          z2=z2, theta=s.theta, omega=s.omega,
                          applied_torque=self._applied_torque(), normal=s.normal_force,
                          friction=s.friction_force, mode=s.mode)

    def _applied_torque(self) -> float:
        return applied_torque(self._params, self.torque_command, self._stepper.omega)

    # ----------------------------------------------------------------- inputs
    def set_torque_input(self, value: float, now: float = 0.0) -> bool:
        """Take a torque input [N m] from the topic, received at ``now`` [s].

        A non-finite one or one beyond +-max_input is refused (False, counted in
        ``dropped_inputs``, why in ``last_refusal``): the torque stays what it was.
        """
        if isinstance(value, bool) or not isinstance(value, (int, float)) \
                or not math.isfinite(value):
            self.dropped_inputs += 1
            self.last_refusal = f'non-finite torque {value!r}'
            return False
        if abs(value) > self.max_input:
            self.dropped_inputs += 1
            self.out_of_range_inputs += 1
            self.last_refusal = (f'torque {value!r} N m beyond max_applied_torque '
                                 f'{self.max_input:g} N m')
            return False
        self._input = float(value)
        self._input_time = now
        self.stale = False
        return True

    def expire_input(self, now: float) -> bool:
        """Drop the torque to zero when the topic input is older than input_timeout at ``now``
        [s] (the clock of set_torque_input). True when it has just gone stale."""
        if (self._input is None or self.stale or self.input_timeout <= 0
                or now - self._input_time <= self.input_timeout):
            return False
        self.stale = True
        self.stale_inputs += 1
        return True

    # ----------------------------------------------------------------- time stepping
    def advance_to(self, t_target: float) -> ContactLoss | None:
        """Integrate up to twin time t_target [s] at the held torque (no-op if not ahead).

        Returns the contact losses found on the way (None if none). When the model cannot
        continue (contact_loss 'stop', integration failure) the twin halts: time still
        advances, the state freezes, ``fault`` says why.
        """
        t_from = self.t
        dt = t_target - t_from
        if not math.isfinite(dt) or dt <= 0:
            return None
        if self.halted:
            self._offset += dt
            return None
        try:
            self._stepper.advance(dt, self.torque_command)
        except ContactLostError as err:
            self._offset = t_target - self._stepper.t
            self.fault = str(err)
            self.contact_losses += 1
            return ContactLoss(t_from, t_target, 1, self.contact_losses)
        except SimulationError as err:
            self._offset = t_target - self._stepper.t
            self.fault = f'simulation stopped: {err}'
            return None
        lost = self._stepper.event_counts['contact_lost'] - self._seen_losses
        if lost <= 0:
            return None
        self._seen_losses += lost
        self.contact_losses += lost
        return ContactLoss(t_from, self.t, lost, self.contact_losses)

    # ----------------------------------------------------------------- changes
    def set_params(self, params: BoardParams) -> None:
        """Use new parameters, keeping the state (x1, theta, v, omega, work) and the time.

        The initial-state fields (x1_0, theta_0, v_0, omega_0) act at the next reset(). A
        halted twin restarts from its frozen state.
        """
        t = self.t
        y = self._stepper.state()
        self._stepper = self._factory(params, y)
        self._params = params
        self._offset = t - self._stepper.t
        self._seen_losses = 0
        self.fault = None
        self.rebuilds += 1

    def reset(self) -> None:
        """Back to the initial state of the parameters; time goes on; input and counts kept."""
        t = self.t
        self._stepper = self._factory(self._params, None)
        self._offset = t - self._stepper.t
        self._seen_losses = 0
        self.fault = None
        self.resets += 1


class WallClockSync:
    """Real-time mode: maps a node clock [ns] onto twin time.

    The first reading fixes the origin (twin time t <-> clock origin_ns + t). A jump of the
    clock by more than ``max_jump`` [s] either way (suspend, a sim clock that starts, a bag
    that loops) re-bases the origin instead of integrating through it; ``jumps`` counts them.
    """

    def __init__(self, max_jump: float = 1.0) -> None:
        if not (math.isfinite(max_jump) and max_jump > 0):
            raise ValueError(f'max_jump must be > 0 s, got {max_jump!r}')
        self.max_jump = max_jump
        self.origin_ns: int | None = None
        self.jumps = 0

    def target(self, now_ns: int, t: float) -> float:
        """Twin time to advance to [s] at clock reading now_ns, the twin being at t [s]."""
        if self.origin_ns is None:
            self.origin_ns = now_ns - round(t * NS_PER_S)
        lag = (now_ns - self.origin_ns) / NS_PER_S - t
        if abs(lag) > self.max_jump:
            self.origin_ns = now_ns - round(t * NS_PER_S)
            self.jumps += 1
            return t
        return t + lag if lag > 0 else t

    def stamp_ns(self, t: float) -> int:
        """Clock time [ns] of twin time t [s]."""
        return (self.origin_ns or 0) + round(t * NS_PER_S)


class SimTimePacer:
    """Simulated-time mode: how many fixed steps are due at a wall-clock reading.

    Args:
        rate_factor: sim seconds per wall second (0 = as fast as possible).
        step: sim-time step [s] (1/rate).
        wall_now: the wall clock now [s] (any monotonic origin).
        max_behind: steps the pacer may fall behind before it gives up catching up
            (counted in ``overruns``) so that a stall is not followed by a burst.
    """

    def __init__(self, rate_factor: float, step: float, wall_now: float,
                 max_behind: int = 100) -> None:
        if not (math.isfinite(rate_factor) and rate_factor >= 0):
            raise ValueError(f'rate_factor must be >= 0, got {rate_factor!r}')
        if not (math.isfinite(step) and step > 0):
            raise ValueError(f'step must be > 0 s, got {step!r}')
        self.rate_factor = rate_factor
        self.step = step
        self.max_behind = max_behind
        self._wall0 = wall_now
        self._done = 0
        self.overruns = 0

    def due(self, wall_now: float, limit: int) -> int:
        """Steps to do now (at most ``limit``)."""
        if self.rate_factor == 0:
            return limit
        owed = math.floor((wall_now - self._wall0) * self.rate_factor / self.step
                          + 1e-9) - self._done
        if owed > self.max_behind:
            self.overruns += 1
            self._wall0 = wall_now - (self._done + 1) * self.step / self.rate_factor
            owed = 1
        return max(0, min(owed, limit))

    def done(self, steps: int) -> None:
        """Record that ``steps`` steps were done."""
        self._done += steps
