"""The lab's hidden truth: a board (model core parameters + one effect) and the lab hardware.

The truth file is a ROS 2 parameters YAML with two sections:

* ``truth_board:`` the board's BoardParams (not the twin's: other M, m, mu, and an effect),
  loaded with ``load_params(path, 'truth_board')``;
* ``virtual_lab:`` the lab hardware the truth is measured with (motor model shared by the EV3
  emulator and motor_driver_node, mocap rate/noise/marker offsets).

:func:`draw_truth` instead draws a random truth around a base board: one effect id of
interfaces.md at a random plausible magnitude, M, m, mu perturbed, seeded.
"""
from __future__ import annotations

import dataclasses
import math
import random
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from kf_board_ros.lab.errors import TruthError
from kf_board_ros.model import registry

# The effect ids of interfaces.md (the registry's catalogued ones) and the BoardParams field each
# one sets.
EFFECT_FIELDS: dict[str, str] = {i: registry.EFFECT[i].param for i in registry.EFFECT_IDS}
EFFECT_IDS: tuple[str, ...] = tuple(EFFECT_FIELDS)

# Magnitude ranges (low, high) the lab hides each effect at (the registry's lab_draw, in the
# units of the effect's transform: static_friction is the relative excess (mu_s - mu) / mu),
# chosen so that the effect moves the board by millimetres to centimetres over a ~10 s
# experiment of the LEGO board (Sec. 3.2): detectable over 0.2 mm mocap noise, inside the fit
# bounds, but not a different machine. lab_signed ones (floor_slope) get a random sign.
EFFECT_RANGES: dict[str, tuple[float, float]] = {i: registry.EFFECT[i].lab_draw
                                                 for i in registry.EFFECT_IDS}

# Relative spread of the identified parameters between the truth and the twin's values.
BASE_SPREAD = {'M': 0.08, 'm': 0.08, 'mu': 0.2}


@dataclasses.dataclass(frozen=True)
class LabHardware:
    """The virtual lab's instruments (SI).

    motor_stall_torque [N m] and motor_no_load_speed [rad/s]: the DC motor at the crank, the
    same model in the EV3 emulator and in motor_driver_node (a calibrated driver);
    mocap_rate [Hz], mocap_noise [m] (std per axis), mocap_latency [s] (capture -> transmit),
    board_marker_offset / slider_marker_offset [m]: where the markers' centroids sit relative
    to the crank axis / slider centre (x, y, z, REP-103); noise_seed: mocap noise seed.
    """

    motor_stall_torque: float = 0.6
    motor_no_load_speed: float = 400.0 * 2 * math.pi / 60
    mocap_rate: float = 120.0
    mocap_noise: float = 2.0e-4
    mocap_latency: float = 0.004
    board_marker_offset: tuple[float, float, float] = (0.04, 0.0, 0.06)
    slider_marker_offset: tuple[float, float, float] = (0.006, 0.0, 0.012)
    noise_seed: int = 0

    def __post_init__(self) -> None:
        checks = [
            ('motor_stall_torque', 0.0, 10.0), ('motor_no_load_speed', 0.0, 1000.0),
            ('mocap_rate', 1.0, 1000.0), ('mocap_noise', -1e-12, 0.01),
            ('mocap_latency', -1e-12, 0.5),
        ]
        for name, low, high in checks:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or \
                    not math.isfinite(value) or not low < value <= high:
                raise TruthError(f'virtual_lab.{name}: {value!r} outside ({low:g}, {high:g}]')
        for name in ('board_marker_offset', 'slider_marker_offset'):
            value = getattr(self, name)
            if len(value) != 3 or not all(isinstance(v, (int, float)) and math.isfinite(v)
                                          and abs(v) < 1.0 for v in value):
                raise TruthError(f'virtual_lab.{name}: expected 3 finite numbers below 1 m, '
                                 f'got {value!r}')

    @property
    def motor_no_load_rpm(self) -> float:
        """No-load speed in rpm (the EV3 tools' unit)."""
        return self.motor_no_load_speed * 60 / (2 * math.pi)

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> LabHardware:
        """From the ``virtual_lab`` section (keys as the fields; unknown keys rejected)."""
        names = {f.name for f in dataclasses.fields(cls)}
        kwargs: dict[str, Any] = {}
        for key, value in values.items():
            if key == 'motor_no_load_rpm':
                key, value = 'motor_no_load_speed', _number(key, value) * 2 * math.pi / 60
            if key not in names:
                raise TruthError(f'virtual_lab.{key}: unknown lab setting (known: '
                                 f'{sorted(names | {"motor_no_load_rpm"})})')
            if key.endswith('_offset'):
                if not isinstance(value, (list, tuple)):
                    raise TruthError(f'virtual_lab.{key}: expected [x, y, z], got {value!r}')
                value = tuple(_number(key, v) for v in value)
            elif key == 'noise_seed':
                if isinstance(value, bool) or not isinstance(value, int):
                    raise TruthError(f'virtual_lab.noise_seed: expected an integer, got {value!r}')
            else:
                value = _number(key, value)
            kwargs[key] = value
        return cls(**kwargs)

    def as_yaml_dict(self) -> dict[str, Any]:
        """Values for the ``virtual_lab`` section."""
        out = dataclasses.asdict(self)
        for key in ('board_marker_offset', 'slider_marker_offset'):
            out[key] = list(out[key])
        return out


def _number(key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise TruthError(f'virtual_lab.{key}: expected a finite number, got {value!r}')
    return float(value)


@dataclasses.dataclass(frozen=True)
class Truth:
    """The hidden board (``params``: BoardParams), its effects and the lab hardware."""

    params: Any
    hardware: LabHardware

    @property
    def effects(self) -> list[str]:
        """The effect ids active in the truth (see :func:`active_effects`)."""
        return active_effects(self.params)


def active_effects(params: Any) -> list[str]:
    """Effect ids whose parameters differ from the paper's model in ``params`` (BoardParams;
    every registry effect, catalogued or not)."""
    return [e.id for e in registry.EFFECT_SPECS
            if abs(e.transform.magnitude(params, e.param)) > 1e-12]


def load_truth(path: str | Path) -> Truth:
    """Read a truth file (sections ``truth_board`` and ``virtual_lab``); TruthError if bad."""
    from kf_board_ros.model.errors import ParameterError
    from kf_board_ros.model.params import load_params
    if not _section(path, 'truth_board'):
        raise TruthError(f'truth file {path}: no truth_board section (the hidden board)')
    try:
        params = load_params(path, 'truth_board')
    except ParameterError as err:
        raise TruthError(f'truth file {path}: {err}') from err
    return Truth(params, LabHardware.from_mapping(_section(path, 'virtual_lab')))


def _section(path: str | Path, name: str) -> dict[str, Any]:
    """The ``ros__parameters`` of section ``name`` only (empty when absent)."""
    import yaml
    try:
        doc = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as err:
        raise TruthError(f'truth file {path}: {err}') from err
    if not isinstance(doc, dict):
        raise TruthError(f'truth file {path}: not a ROS parameters file')
    for key, body in doc.items():
        if str(key).lstrip('/') == name:
            if not isinstance(body, dict) or not isinstance(body.get('ros__parameters'), dict):
                raise TruthError(f'truth file {path}: section {name} has no ros__parameters')
            return dict(body['ros__parameters'])
    return {}


def draw_truth(effect: str, seed: int, base: Any, hardware: LabHardware | None = None) -> Truth:
    """A random truth: ``base`` (BoardParams) with M, m, mu perturbed and ``effect`` at a random
    plausible magnitude (EFFECT_RANGES), all from ``random.Random(seed)``.

    ``effect`` may be 'random' (drawn from EFFECT_IDS with the same generator). Every other
    effect of ``base`` is reset to 0 so exactly one is hidden.
    """
    rng = random.Random(seed)
    if effect == 'random':
        effect = rng.choice(EFFECT_IDS)
    if effect not in EFFECT_FIELDS:
        raise TruthError(f'unknown effect id {effect!r}; one of: {", ".join(EFFECT_IDS)}')
    # every effect at its parameter's default (the base model), the base parameters spread
    changes: dict[str, Any] = {e.param: e.parameter.default for e in registry.EFFECT_SPECS}
    for key, spread in BASE_SPREAD.items():
        changes[key] = getattr(base, key) * (1.0 + rng.uniform(-spread, spread))
    spec = registry.EFFECT[effect]
    low, high = spec.lab_draw
    magnitude = rng.uniform(low, high)
    if spec.lab_signed:
        magnitude *= rng.choice((-1.0, 1.0))
    board = base.replace(**changes)
    changes[spec.param] = spec.transform.value_of(board, spec.param, magnitude)
    hw = hardware or LabHardware()
    hw = dataclasses.replace(hw, noise_seed=seed)
    return Truth(base.replace(**changes), hw)


def truth_yaml(truth: Truth, header: str = '') -> str:
    """The truth as a truth file (sections truth_board and virtual_lab)."""
    import yaml
    values = truth.params.as_dict()
    for spec in registry.PARAMETERS:     # an unset optional parameter stays unset
        if getattr(truth.params, spec.name) is None:
            values.pop(spec.name)
    doc = {'truth_board': {'ros__parameters': values},
           'virtual_lab': {'ros__parameters': truth.hardware.as_yaml_dict()}}
    lines = ''.join(f'# {line}\n' for line in header.splitlines()) if header else ''
    return lines + yaml.safe_dump(doc, sort_keys=False)
