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

from kf_board_ros.model import registry
from kf_board_ros.model.errors import ParameterError
# each node's own parameter names (a ROS-free table beside the nodes; see its docstring)
from kf_board_ros.ros.parameter_names import node_parameter_names

class _BoardParamsBase:
    """Validation and helpers of :class:`BoardParams` (its fields come from the registry)."""

    def __post_init__(self) -> None:
        """Validate every field; raise ParameterError naming the offending key.

        Each field's type and range from the registry (kf_board_ros.model.registry), then the
        relations between fields.
        """
        for spec in registry.PARAMETERS:
            object.__setattr__(self, spec.name, _checked(spec, getattr(self, spec.name)))
        if self.mechanism == 'slider_crank' and not self.r < self.l:
            raise ParameterError(f'r: the crank length r = {self.r} m must be smaller than the '
                                 f'rod length l = {self.l} m (r >= l locks the slider-crank)')
        if self.mu_s is not None and self.mu_s < self.mu:
            raise ParameterError(f'mu_s: static coefficient {self.mu_s} is below the kinetic '
                                 f'one mu = {self.mu}')
        if self.mu + self.mu_backward_delta < 0:
            raise ParameterError(f'mu_backward_delta: mu + mu_backward_delta = '
                                 f'{self.mu + self.mu_backward_delta} < 0')
        if self.rod_mass_fraction >= 1.0:
            raise ParameterError('rod_mass_fraction: must be below 1 (the slider keeps some mass)')

    # ----------------------------------------------------------------- derived quantities
    @property
    def mu_static(self) -> float:
        """Static friction coefficient (mu_s, or mu when not given)."""
        return registry.resolved(self, 'mu_s')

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
        """All fields as a plain dict (unset optional ones resolved: mu_s = mu)."""
        out = dataclasses.asdict(self)
        for spec in registry.PARAMETERS:
            if spec.kind == registry.OPTIONAL_FLOAT:
                out[spec.name] = registry.resolved(self, spec.name)
        return out

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], *,
                     ignore: Iterable[str] | None = None) -> BoardParams:
        """Build from a flat mapping; keys in ``ignore`` are skipped, other non-model keys
        rejected. ``ignore`` None: the parameters of the kf_board_ros nodes (a parameters file
        shared by nodes and the offline tools holds them beside the model's).
        """
        names = set(field_names())
        skip = node_parameter_names() if ignore is None else set(ignore)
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


def _checked(spec: registry.Parameter, value: Any) -> Any:
    """``value`` of parameter ``spec`` checked against its kind and range (floats as float)."""
    name = spec.name
    if spec.kind == registry.OPTIONAL_FLOAT and value is None:
        return None
    if spec.kind == registry.STR:
        if not isinstance(value, str):
            raise ParameterError(f'{name}: expected a string, got {value!r}')
        if spec.choices and value not in spec.choices:
            raise ParameterError(f'{name}: {value!r} is not one of {spec.choices}')
        return value
    if spec.kind == registry.BOOL:
        if not isinstance(value, bool):
            raise ParameterError(f'{name}: expected a bool, got {value!r}')
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ParameterError(f'{name}: expected a number, got {value!r}')
    if not math.isfinite(value):
        raise ParameterError(f'{name}: must be finite, got {value!r}')
    if spec.valid is not None:
        low, high = spec.valid
        if value < low or value > high or (spec.low_open and value == low):
            bound = '(' if spec.low_open else '['
            raise ParameterError(f'{name}: {value!r} is outside {bound}{low}, {high}]')
    return float(value)


BoardParams = dataclasses.make_dataclass(
    'BoardParams',
    [(p.name, p.python_type(), dataclasses.field(default=p.default))
     for p in registry.PARAMETERS],
    bases=(_BoardParamsBase,), frozen=True)
BoardParams.__module__ = __name__
BoardParams.__doc__ = (
    """Parameters of the KF board model (paper Table 1 plus the model extensions), SI units.

    Every field, its unit, default and valid range is an entry of
    kf_board_ros.model.registry.PARAMETERS (one line each below). Model options:
    kinematics 'exact' (Eq. 2/3, 18) or 'small_lambda' (Eq. 4/5, 19); mechanism 'slider_crank'
    or 'ellipse' (Sec. 3.3: x2 - x1 = alpha cos(theta), y2 = beta cos(theta + phase));
    crank_drive 'torque' (equation of motion) or 'speed' (theta = crank_speed t prescribed);
    contact_loss at N <= 0: 'free' (unilateral contact, the board slides without friction
    until N > 0 again; the hop itself is not modelled), 'literal' (the paper's equations: mu N
    keeps acting with N < 0), 'stop' (raise ContactLostError). The effects (registry
    EFFECT_SPECS) reduce the model to the paper's at their defaults.

    """ + '\n'.join(f'    {p.name}: {p.description}' for p in registry.PARAMETERS) + '\n')


def field_names() -> tuple[str, ...]:
    """Names of all model parameters."""
    return registry.model_parameter_names()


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
