"""The board's parameters: one frozen, validated object, loaded from a ROS 2 parameters YAML.

Every value is SI (kg, m, s, rad, N, N m). The base model is the paper's (Kamamichi & Furuta,
Sec. 2.2); the extra terms (effects) all default to values that reduce the model to it.

The parameter file format is ROS 2's own (``/**: ros__parameters: {...}`` or a section per node
name), so one file serves ``--ros-args --params-file FILE`` and the offline tools alike.
"""
from __future__ import annotations

import dataclasses
import math
import re
import sys
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import yaml

from kf_board_ros.model.errors import ParameterError

_MECHANISMS = ('slider_crank', 'ellipse')
_KINEMATICS = ('exact', 'small_lambda')
_CONTACT = ('free', 'literal', 'stop')
_DRIVES = ('torque', 'speed')

# Parameters that belong to nodes and tools, not to the model: a parameters file may carry them
# beside the model's and the model loader leaves them alone. A key in neither set is an error.
NODE_PARAMETER_NAMES = frozenset({
    'use_sim_time', 'rate', 'sim_time', 'rate_factor', 'frame_id', 'publish_odom',
    'publish_contact', 'duration', 'applied_torque_timeout', 'max_applied_torque',
    # motor_driver_node
    'backend', 'transport', 'host', 'port', 'serial_device', 'baudrate', 'motor_port',
    'gear_ratio', 'command_timeout', 'max_torque', 'autostart', 'stall_torque',
    'no_load_speed', 'torque_speed_curve', 'velocity_filter', 'connect_timeout',
    'reply_timeout', 'serial_number', 'wifi_handshake', 'wifi_discovery', 'beacon_bind',
    'beacon_port', 'reconnect_max_delay', 'compensate_back_emf', 'diagnostics_period',
    'power_dither',
    # mocap_node
    'server_address', 'local_address', 'multicast', 'multicast_group', 'command_port',
    'data_port', 'rigid_bodies', 'up_axis', 'keepalive_period',
    # recorder / replayer / identification
    'output', 'storage', 'topics', 'bag', 'start_offset', 'loop', 'clock', 'clock_rate',
    'restamp', 'window', 'fit_period', 'params_out', 'total_mass',
    'calibration_mass', 'calibration_mass_se', 'command_at_effort', 'plant_namespace',
    'flush_period', 'min_free_bytes', 'fsync', 'depth', 'delay', 'wait_for_subscribers',
    'recover', 'start_delay', 'ready_topics',
    # torque profile of an experiment (staircase): times [s] and commanded torques [N m]
    'torque_profile_times', 'torque_profile_values',
    # board_viz_node
    'sources', 'colors', 'path_length', 'path_min_step', 'spacing', 'publish_tf',
    'crank_offset', 'board_size', 'slider_size',
})


@dataclasses.dataclass(frozen=True)
class BoardParams:
    """Parameters of the KF board model (paper Table 1 plus the model extensions).

    Base model (paper Sec. 2.2, Table 1):
        M: board mass [kg]; m: internal (slider) mass [kg]; r: crank length [m];
        l: connecting rod length [m], l > r; I: crank disk + motor inertia [kg m^2];
        d_c: crank viscous coefficient [N m s]; g: gravity [m/s^2];
        mu: kinetic friction coefficient board-floor; mu_s: static coefficient (None: = mu);
        slider_angle: inclination varphi of the guide [rad]; torque: commanded crank torque [N m].
    Model options:
        torque_gain: applied torque = torque_gain * commanded torque (identified factor k).
        kinematics: 'exact' (Eq. 2/3, Eq. 18) or 'small_lambda' (Eq. 4/5, Eq. 19).
        mass_position_k: where the internal mass sits on the rod, as a fraction k of l from the
            crank pin (Eq. 22; 1 = at the slider, the paper's Sec. 2 model).
        mechanism: 'slider_crank' or 'ellipse' (Sec. 3.3: the mass follows
            x2 - x1 = alpha cos(theta), y2 = beta cos(theta + phase) with theta the drive angle).
        crank_drive: 'torque' (the crank obeys its equation of motion) or 'speed'
            (theta = crank_speed * t prescribed, as the Sec. 3.3 simplified model).
        contact_loss: what happens when the normal force N reaches 0: 'free' (unilateral
            contact: the board slides without friction until N > 0 again; the hop itself is
            not modelled), 'literal' (the paper's equations: friction mu N keeps acting with
            N < 0), 'stop' (raise ContactLostError).
        gravity_sign_erratum: reproduce the printed sign of the gravity term of the paper's
            Eq. 18/19 (wrong: it does not conserve energy). For demonstration only.
    Effects (each 0 reduces to the base model):
        viscous_friction: board-floor viscous coefficient c [N s/m] (force -c x1dot).
        mu_backward_delta: friction coefficients (kinetic and static) are larger by this
            amount when the board moves (or would move) backward [-].
        floor_slope: floor inclination along x [rad], positive: the floor rises along +x.
        sensor_latency: the mocap stamps lag the encoder/command stamps by this [s]
            (a measurement effect; the dynamics are unchanged).
        wheel_inertia: extra horizontal inertia of the board [kg] (rolling wheels) that does
            not add weight.
        rod_mass_fraction: fraction of m that rides on the connecting rod at rod_mass_k.
        rod_mass_k: position of that rod mass on the rod (fraction of l from the crank pin).
        guide_friction: Coulomb coefficient between slider and guide (normal load m g cos
            varphi of the slider part).
        motor_torque_speed: slope of the motor torque-speed curve [N m s/rad]: applied torque
            = torque_gain * command - motor_torque_speed * thetadot (DC motor back-EMF).
    Ellipse mechanism (Sec. 3.3): ellipse_alpha [m], ellipse_beta [m], ellipse_phase [rad].
    Speed drive: crank_speed [rad/s].
    Initial state: x1_0 [m], theta_0 [rad], v_0 [m/s], omega_0 [rad/s] (speed drive: omega is
        crank_speed).
    """

    M: float = 0.2
    m: float = 0.2
    r: float = 0.025
    l: float = 0.085  # noqa: E741 (the paper's symbol)
    I: float = 2.0e-5  # noqa: E741
    d_c: float = 0.01
    g: float = 9.81
    mu: float = 0.3
    mu_s: float | None = None
    slider_angle: float = math.pi / 6
    torque: float = 0.3
    torque_gain: float = 1.0
    kinematics: str = 'exact'
    mass_position_k: float = 1.0
    mechanism: str = 'slider_crank'
    crank_drive: str = 'torque'
    contact_loss: str = 'free'
    gravity_sign_erratum: bool = False
    viscous_friction: float = 0.0
    mu_backward_delta: float = 0.0
    floor_slope: float = 0.0
    sensor_latency: float = 0.0
    wheel_inertia: float = 0.0
    rod_mass_fraction: float = 0.0
    rod_mass_k: float = 0.5
    guide_friction: float = 0.0
    motor_torque_speed: float = 0.0
    ellipse_alpha: float = 0.025 * math.cos(math.pi / 6)
    ellipse_beta: float = 0.025 * math.sin(math.pi / 6)
    ellipse_phase: float = 0.0
    crank_speed: float = 30.0
    x1_0: float = 0.0
    theta_0: float = 0.0
    v_0: float = 0.0
    omega_0: float = 0.0

    def __post_init__(self) -> None:
        """Validate every field; raise ParameterError naming the offending key."""
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name == 'mu_s' and value is None:
                continue
            if f.name in ('kinematics', 'mechanism', 'crank_drive', 'contact_loss'):
                if not isinstance(value, str):
                    raise ParameterError(f'{f.name}: expected a string, got {value!r}')
                continue
            if f.name == 'gravity_sign_erratum':
                if not isinstance(value, bool):
                    raise ParameterError(f'{f.name}: expected a bool, got {value!r}')
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ParameterError(f'{f.name}: expected a number, got {value!r}')
            if not math.isfinite(value):
                raise ParameterError(f'{f.name}: must be finite, got {value!r}')
            object.__setattr__(self, f.name, float(value))
        self._check_choice('kinematics', _KINEMATICS)
        self._check_choice('mechanism', _MECHANISMS)
        self._check_choice('crank_drive', _DRIVES)
        self._check_choice('contact_loss', _CONTACT)
        self._check_range('M', 0.0, 1e3, low_open=True)
        self._check_range('m', 0.0, 1e3, low_open=True)
        self._check_range('r', 0.0, 10.0, low_open=True)
        self._check_range('l', 0.0, 100.0, low_open=True)
        if self.mechanism == 'slider_crank' and not self.r < self.l:
            raise ParameterError(f'r: the crank length r = {self.r} m must be smaller than the '
                                 f'rod length l = {self.l} m (r >= l locks the slider-crank)')
        self._check_range('I', 0.0, 10.0, low_open=True)
        self._check_range('d_c', 0.0, 100.0)
        self._check_range('g', 0.0, 100.0, low_open=True)
        self._check_range('mu', 0.0, 10.0)
        if self.mu_s is not None:
            self._check_range('mu_s', 0.0, 10.0)
            if self.mu_s < self.mu:
                raise ParameterError(f'mu_s: static coefficient {self.mu_s} is below the kinetic '
                                     f'one mu = {self.mu}')
        self._check_range('slider_angle', -math.pi / 2, math.pi / 2)
        self._check_range('torque', -100.0, 100.0)
        self._check_range('torque_gain', 0.0, 100.0, low_open=True)
        self._check_range('mass_position_k', -1.0, 2.0)
        self._check_range('viscous_friction', 0.0, 1e3)
        self._check_range('mu_backward_delta', -10.0, 10.0)
        if self.mu + self.mu_backward_delta < 0:
            raise ParameterError(f'mu_backward_delta: mu + mu_backward_delta = '
                                 f'{self.mu + self.mu_backward_delta} < 0')
        self._check_range('floor_slope', -0.5, 0.5)
        self._check_range('sensor_latency', -1.0, 1.0)
        self._check_range('wheel_inertia', 0.0, 1e3)
        self._check_range('rod_mass_fraction', 0.0, 1.0)
        if self.rod_mass_fraction >= 1.0:
            raise ParameterError('rod_mass_fraction: must be below 1 (the slider keeps some mass)')
        self._check_range('rod_mass_k', 0.0, 1.0)
        self._check_range('guide_friction', 0.0, 10.0)
        self._check_range('motor_torque_speed', 0.0, 10.0)
        self._check_range('ellipse_alpha', 0.0, 10.0)
        self._check_range('ellipse_beta', 0.0, 10.0)
        self._check_range('ellipse_phase', -2 * math.pi, 2 * math.pi)
        self._check_range('crank_speed', -1e4, 1e4)
        self._check_range('omega_0', -1e4, 1e4)
        self._check_range('v_0', -100.0, 100.0)

    def _check_choice(self, key: str, choices: tuple[str, ...]) -> None:
        if getattr(self, key) not in choices:
            raise ParameterError(f'{key}: {getattr(self, key)!r} is not one of {choices}')

    def _check_range(self, key: str, low: float, high: float, *, low_open: bool = False) -> None:
        value = getattr(self, key)
        if value < low or value > high or (low_open and value == low):
            bound = '(' if low_open else '['
            raise ParameterError(f'{key}: {value!r} is outside {bound}{low}, {high}]')

    # ----------------------------------------------------------------- derived quantities
    @property
    def mu_static(self) -> float:
        """Static friction coefficient (mu_s, or mu when not given)."""
        return self.mu if self.mu_s is None else self.mu_s

    @property
    def total_mass(self) -> float:
        """Gravitational mass M + m [kg]."""
        return self.M + self.m

    @property
    def lam(self) -> float:
        """Crank ratio lambda = r / l (paper Sec. 2.2)."""
        return self.r / self.l

    # ----------------------------------------------------------------- construction
    def replace(self, **changes: Any) -> BoardParams:
        """Return a validated copy with some fields changed."""
        unknown = set(changes) - set(field_names())
        if unknown:
            raise ParameterError(f'{sorted(unknown)[0]}: not a model parameter')
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict[str, Any]:
        """All fields as a plain dict (mu_s resolved)."""
        out = dataclasses.asdict(self)
        out['mu_s'] = self.mu_static
        return out

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], *,
                     ignore: Iterable[str] = NODE_PARAMETER_NAMES) -> BoardParams:
        """Build from a flat mapping; node keys in ``ignore`` are skipped, others rejected."""
        names = set(field_names())
        skip = set(ignore)
        kwargs = {}
        for key, value in values.items():
            if key in names:
                kwargs[key] = value
            elif key not in skip:
                raise ParameterError(f'{key}: unknown parameter (not a model parameter nor a '
                                     'parameter of a kf_board_ros node)')
        return cls(**kwargs)

    @classmethod
    def paper_simulation(cls) -> BoardParams:
        """The paper's Sec. 3.1 simulation values (the embedded default)."""
        return cls()

    @classmethod
    def paper_experiment(cls) -> BoardParams:
        """The paper's Sec. 3.2 identified LEGO EV3 board."""
        return cls(M=0.111, m=0.059, torque=0.182, mu=0.08, slider_angle=math.pi / 9)

    @classmethod
    def paper_simplified(cls, phase: float = 0.0) -> BoardParams:
        """The Sec. 3.3 simplified 2-DOF-input model (ellipse path, prescribed speed)."""
        return cls(M=0.2, m=0.2, mu=0.3, mechanism='ellipse', crank_drive='speed',
                   crank_speed=30.0, ellipse_phase=phase)


def field_names() -> tuple[str, ...]:
    """Names of all model parameters."""
    return tuple(f.name for f in dataclasses.fields(BoardParams))


# ------------------------------------------------------------------ ROS parameter YAML
# The scalars of a parameters file typed as rcl's parser (rcl_yaml_param_parser, what
# ``--ros-args --params-file`` and so every node uses) types them, not as YAML 1.1 does: a plain
# scalar is a bool if it is one of these words, else an integer if C strtol (base 0) reads all of
# it, else a double if strtod does (in range), else a string; quoted or !!str: a string. So
# ``1e-1`` is the double 0.1 (YAML 1.1: a string), ``010`` the integer 8, ``~``/``null`` strings.
_RCL_TRUE = frozenset({'Y', 'y', 'yes', 'Yes', 'YES', 'true', 'True', 'TRUE', 'on', 'On', 'ON'})
_RCL_FALSE = frozenset({'N', 'n', 'no', 'No', 'NO', 'false', 'False', 'FALSE', 'off', 'Off',
                        'OFF'})
_STRTOL = re.compile(r'[+-]?(0[xX][0-9a-fA-F]+|0[0-7]*|[1-9][0-9]*)')
_STRTOD_DEC = re.compile(r'[+-]?([0-9]+\.?[0-9]*|\.[0-9]+)([eE][+-]?[0-9]+)?')
_STRTOD_HEX = re.compile(r'[+-]?0[xX]([0-9a-fA-F]+\.?[0-9a-fA-F]*|\.[0-9a-fA-F]+)'
                         r'([pP][+-]?[0-9]+)?')
_STRTOD_SPECIAL = re.compile(r'([+-]?)(inf|infinity|nan(\([0-9A-Za-z_]*\))?)', re.IGNORECASE)
_YAML_SPECIAL = {'.inf': math.inf, '.Inf': math.inf, '.INF': math.inf, '+.inf': math.inf,
                 '+.Inf': math.inf, '+.INF': math.inf, '-.inf': -math.inf, '-.Inf': -math.inf,
                 '-.INF': -math.inf, '.nan': math.nan, '.NaN': math.nan, '.NAN': math.nan}
_PLAIN_TAG = '!kf_board_ros/plain'
_STR_TAG = 'tag:yaml.org,2002:str'
_MAX_NODES = 100_000            # an alias "bomb" (nested aliases expanding exponentially)


class _RosParamLoader(yaml.SafeLoader):
    """PyYAML's safe composer, with plain (untagged, unquoted) scalars left for rcl typing."""

    def resolve(self, kind, value, implicit):  # noqa: D102 (PyYAML hook)
        if kind is yaml.ScalarNode and implicit[0]:
            return _PLAIN_TAG
        return super().resolve(kind, value, implicit)


def rcl_scalar(text: str) -> bool | int | float | str:
    """The value rcl gives a plain YAML scalar of a parameters file (see the rules above)."""
    if text in _RCL_TRUE:
        return True
    if text in _RCL_FALSE:
        return False
    if _STRTOL.fullmatch(text):
        body = text.lstrip('+-')
        sign = -1 if text.startswith('-') else 1
        if body[:2] in ('0x', '0X'):
            value = int(body, 16)
        elif len(body) > 1 and body[0] == '0':
            value = int(body, 8)
        else:
            value = int(body)
        value *= sign
        if -2 ** 63 <= value < 2 ** 63:
            return value
        # out of int64 range: strtol fails, strtod reads it (below)
    if text in _YAML_SPECIAL:
        return _YAML_SPECIAL[text]
    special = _STRTOD_SPECIAL.fullmatch(text)
    if special:
        value = math.nan if special.group(2).lower().startswith('nan') else math.inf
        return -value if special.group(1) == '-' else value
    if _STRTOD_DEC.fullmatch(text) or _STRTOD_HEX.fullmatch(text):
        try:
            value = float.fromhex(text) if 'x' in text.lower() else float(text)
        except (ValueError, OverflowError):
            return text
        tiny = value != 0.0 and abs(value) < sys.float_info.min
        zero = value == 0.0 and any(c in '123456789abcdefABCDEF' for c in
                                    re.split('[eEpP]', text.lower().replace('0x', ''))[0])
        if math.isinf(value) or tiny or zero:   # strtod ERANGE: rcl keeps the string
            return text
        return value
    return text


def _construct(node: yaml.Node, where: str, stack: set[int], count: list[int]) -> Any:
    count[0] += 1
    if count[0] > _MAX_NODES:
        raise ParameterError(f'more than {_MAX_NODES} values (an alias expanding without '
                             'bound?)')
    if isinstance(node, yaml.ScalarNode):
        if node.tag == _PLAIN_TAG:
            if node.value == '':
                raise ParameterError(f'{where or "document"}: no value')
            return rcl_scalar(node.value)
        if node.tag == _STR_TAG:
            return node.value
        return rcl_scalar(node.value)   # rcl honours only !!str among the tags
    if id(node) in stack:
        line = node.start_mark.line + 1
        raise ParameterError(f'{where or "document"}: recursive YAML alias (line {line} '
                             'contains itself)')
    stack.add(id(node))
    try:
        if isinstance(node, yaml.SequenceNode):
            return [_construct(item, f'{where}[{i}]', stack, count)
                    for i, item in enumerate(node.value)]
        out: dict[str, Any] = {}
        for key_node, value_node in node.value:
            if not isinstance(key_node, yaml.ScalarNode):
                raise ParameterError(f'{where or "document"}: a key is not a plain name '
                                     f'(line {key_node.start_mark.line + 1})')
            key = key_node.value
            out[key] = _construct(value_node, f'{where}.{key}' if where else key, stack, count)
        return out
    finally:
        stack.discard(id(node))


def load_ros_yaml(text: str) -> Any:
    """Parse a ROS 2 parameters YAML document with rcl's scalar typing (see rcl_scalar).

    Raises ParameterError (one line) for invalid YAML, several documents, a recursive alias,
    an alias bomb, nesting too deep or an empty value.
    """
    try:
        node = yaml.compose(text, Loader=_RosParamLoader)
    except yaml.YAMLError as err:
        raise ParameterError('not valid YAML: ' + ' '.join(str(err).split())) from err
    except RecursionError as err:
        raise ParameterError('not valid YAML: nested too deeply') from err
    if node is None:
        return None
    try:
        return _construct(node, '', set(), [0])
    except RecursionError as err:
        raise ParameterError('nested too deeply') from err


def read_ros_parameters(path: str | Path, node_name: str | None = None) -> dict[str, Any]:
    """Read the ``ros__parameters`` of a ROS 2 parameters YAML as one flat dict.

    Sections ``/**`` (and ``**``) apply first, then the section of ``node_name`` (with or
    without a leading slash or namespace), as ROS does. Nested dicts are flattened with dots.
    Scalars are typed as rcl types them (:func:`rcl_scalar`: ``1e-1`` is a double, as for
    ``--params-file``), so a file means the same here as in every node.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding='utf-8')
    except OSError as err:
        raise ParameterError(f'cannot read parameters file {path}: {err}') from err
    except UnicodeDecodeError as err:
        raise ParameterError(f'{path}: not a text file (not UTF-8: {err.reason} at byte '
                             f'{err.start})') from err
    try:
        doc = load_ros_yaml(text)
    except ParameterError as err:
        raise ParameterError(f'{path}: {err}') from err
    if not isinstance(doc, dict):
        raise ParameterError(f'{path}: expected a mapping of node names to ros__parameters')
    merged: dict[str, Any] = {}
    sections = []
    for name, body in doc.items():
        if not isinstance(body, dict) or 'ros__parameters' not in body:
            raise ParameterError(f'{path}: section {name!r} has no ros__parameters')
        key = str(name).lstrip('/')
        wildcard = key in ('**', '*')
        matches = node_name is not None and key.split('/')[-1] == node_name.lstrip('/')
        if wildcard:
            sections.insert(0, body['ros__parameters'])
        elif matches:
            sections.append(body['ros__parameters'])
        elif node_name is None:
            sections.append(body['ros__parameters'])
    for section in sections:
        if not isinstance(section, dict):
            raise ParameterError(f'{path}: ros__parameters must be a mapping')
        merged.update(_flatten(section))
    return merged


def _flatten(d: Mapping[str, Any], prefix: str = '') -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in d.items():
        name = f'{prefix}{key}'
        if isinstance(value, dict):
            out.update(_flatten(value, name + '.'))
        else:
            out[name] = value
    return out


def load_params(path: str | Path, node_name: str | None = None) -> BoardParams:
    """Load BoardParams from a ROS 2 parameters YAML (see :func:`read_ros_parameters`)."""
    values = read_ros_parameters(path, node_name)
    try:
        return BoardParams.from_mapping(values)
    except ParameterError as err:
        raise ParameterError(f'{path}: {err}') from err


def to_ros_yaml(params: BoardParams, *, extra: Mapping[str, Any] | None = None,
                header: str = '') -> str:
    """Render params (every field) as a ROS 2 parameters YAML that :func:`load_params` reads."""
    values: dict[str, Any] = {}
    for key, value in params.as_dict().items():
        values[key] = value
    if extra:
        values.update(extra)
    body = yaml.safe_dump({'/**': {'ros__parameters': values}}, sort_keys=False)
    lines = ''.join(f'# {line}\n' for line in header.splitlines()) if header else ''
    return lines + body
