"""The parameter and effect registry: every fact about a model parameter or an effect, once.

Pure data (no ROS, no numerics). Everything that needs a parameter's facts reads them here:

* :class:`~kf_board_ros.model.params.BoardParams` (its fields, defaults, types and range checks),
* sim_node's ROS ``ParameterDescriptor`` (description, ``floating_point_range``, choices),
* the identification's default fit bounds, linear scales and the mass-scale group
  (``kf_board_ros.ident.fit``),
* the doctor's effect catalogue (``kf_board_ros.doctor.effects``),
* the virtual lab's hidden-truth draws (``kf_board_ros.lab.truth``) and the report's parameter
  table (``kf_board_ros.lab.report``).

A :class:`Parameter` has a unit (SI), a short ``label`` and an optional ``note`` (together the
description), a ``kind`` (float, optional_float, str, bool) with its default, a valid range
(``valid``, ``low_open``) or ``choices``, and, when the identification may free it, default
``fit_bounds`` with the ``fit_scale`` the fit uses (``log`` when the lower bound is > 0, else
``linear`` in units of ``linear_scale``). ``scale_group``: the parameter scales with the masses
(the equations are homogeneous in M, m, torque, I, d_c, ...: motion alone fixes only ratios).
``excess_over``: the parameter is fitted as its excess over another one (mu_s over mu).

An :class:`EffectSpec` is one effect id of interfaces.md: the BoardParams field it sets, its
``transform`` (how a magnitude maps onto that field, and what the null value is), the
``plausible`` magnitudes of a physical instance (the doctor's screening and trials), the
magnitudes the virtual lab hides (``lab_draw``, with ``lab_signed``: a random sign), and the
doctor's prose. ``catalogued``: the effect is in interfaces.md's vocabulary (the doctor names it,
the lab hides it); a model-form effect outside it (e.g. one that refines another) reaches
BoardParams, the nodes, the fit, the report and the truth files, but no diagnosis yet -- unless
it is another law of a catalogued effect (``reported_as``, ``form``): then the doctor tries it
and names it under the catalogued id (the motor's command-proportional law; static friction's
Stribeck law, which ``refines`` the step law: refitted after it, not screened on its own).
Static friction's magnitude is the relative excess (mu_s - mu) / mu:
``transform=RelativeExcess('mu')``, declared here and nowhere special-cased.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

FLOAT = 'float'
OPTIONAL_FLOAT = 'optional_float'
STR = 'str'
BOOL = 'bool'
LOG = 'log'
LINEAR = 'linear'


@dataclasses.dataclass(frozen=True)
class Parameter:
    """One model (or measurement) parameter; see the module docstring for the fields."""

    name: str
    default: Any
    unit: str
    label: str
    note: str = ''
    kind: str = FLOAT
    valid: tuple[float, float] | None = None
    low_open: bool = False
    choices: tuple[str, ...] = ()
    fit_bounds: tuple[float, float] | None = None
    linear_scale: float | None = None
    scale_group: bool = False
    excess_over: str | None = None

    @property
    def description(self) -> str:
        """One line: label [unit] note (the ROS parameter description)."""
        unit = f' [{self.unit}]' if self.unit else ''
        note = f' {self.note}' if self.note else ''
        return f'{self.label}{unit}{note}'

    @property
    def fit_scale(self) -> str | None:
        """'log' or 'linear' (how the fit scales it within its default bounds), None when it
        has no default fit bounds."""
        if self.fit_bounds is None:
            return None
        return LOG if self.fit_bounds[0] > 0 and self.excess_over is None else LINEAR

    def python_type(self) -> Any:
        """The annotation of the BoardParams field."""
        return {FLOAT: float, OPTIONAL_FLOAT: 'float | None', STR: str, BOOL: bool}[self.kind]


def _p(name: str, default: Any, unit: str, label: str, note: str = '', **kw: Any) -> Parameter:
    return Parameter(name, default, unit, label, note, **kw)


_PI = math.pi
#: BoardParams, field by field in this order (paper Table 1, model options, effects, the Sec.
#: 3.3 ellipse mechanism, the speed drive, the initial state). Ranges are validity (what the
#: model accepts), fit bounds what a fit of the LEGO board searches by default.
PARAMETERS: tuple[Parameter, ...] = (
    _p('M', 0.2, 'kg', 'board mass', valid=(0.0, 1e3), low_open=True, fit_bounds=(1e-3, 10.0),
       scale_group=True),
    _p('m', 0.2, 'kg', 'internal (slider) mass', valid=(0.0, 1e3), low_open=True,
       fit_bounds=(1e-3, 10.0), scale_group=True),
    _p('r', 0.025, 'm', 'crank length', '(< l)', valid=(0.0, 10.0), low_open=True,
       fit_bounds=(1e-3, 0.2)),
    _p('l', 0.085, 'm', 'connecting rod length', '(> r)', valid=(0.0, 100.0), low_open=True,
       fit_bounds=(5e-3, 0.5)),
    _p('I', 2.0e-5, 'kg m^2', 'crank disk + motor inertia', valid=(0.0, 10.0), low_open=True,
       fit_bounds=(1e-8, 1e-2), scale_group=True),
    _p('d_c', 0.01, 'N m s', 'crank viscous coefficient', valid=(0.0, 100.0),
       fit_bounds=(1e-6, 1.0), scale_group=True),
    _p('g', 9.81, 'm/s^2', 'gravity', valid=(0.0, 100.0), low_open=True),
    _p('mu', 0.3, '-', 'kinetic friction coefficient board-floor', valid=(0.0, 10.0),
       fit_bounds=(1e-4, 2.0)),
    _p('mu_s', None, '-', 'static friction coefficient', '(unset: = mu; must be >= mu)',
       kind=OPTIONAL_FLOAT, valid=(0.0, 10.0), fit_bounds=(0.0, 1.0), linear_scale=0.01,
       excess_over='mu'),
    _p('slider_angle', _PI / 6, 'rad', 'inclination varphi of the slider guide',
       valid=(-_PI / 2, _PI / 2), fit_bounds=(-1.5, 1.5), linear_scale=0.05),
    _p('torque', 0.3, 'N m', 'commanded crank torque',
       'used until motor/applied_torque arrives', valid=(-100.0, 100.0),
       fit_bounds=(1e-4, 10.0), scale_group=True),
    _p('torque_gain', 1.0, '-', 'applied torque / commanded torque',
       '(applied = torque_gain * command)', valid=(0.0, 100.0), low_open=True,
       fit_bounds=(0.02, 50.0), scale_group=True),
    _p('kinematics', 'exact', '', "'exact' (paper Eq. 2/3, 18) or 'small_lambda' (Eq. 4/5, 19)",
       kind=STR, choices=('exact', 'small_lambda')),
    _p('mass_position_k', 1.0, '-', 'internal mass position on the rod',
       '(fraction of l from the crank pin; 1 = at the slider)', valid=(-1.0, 2.0)),
    _p('mechanism', 'slider_crank', '', "'slider_crank' or 'ellipse' (paper Sec. 3.3 orbit)",
       kind=STR, choices=('slider_crank', 'ellipse')),
    _p('crank_drive', 'torque', '',
       "'torque' (crank equation of motion) or 'speed' (theta = crank_speed t)", kind=STR,
       choices=('torque', 'speed')),
    _p('contact_loss', 'free', '',
       "at N <= 0: 'free' (slide without friction until touchdown), 'literal' (paper "
       "equations with N < 0), 'stop' (halt the twin, reported)", kind=STR,
       choices=('free', 'literal', 'stop')),
    _p('gravity_sign_erratum', False, '',
       "reproduce the paper's wrong Eq. 18/19 gravity sign (demo only)", kind=BOOL),
    _p('viscous_friction', 0.0, 'N s/m', 'board-floor viscous coefficient', '(force -c x1dot)',
       valid=(0.0, 1e3), fit_bounds=(0.0, 20.0), linear_scale=0.1, scale_group=True),
    _p('quadratic_drag', 0.0, 'N s^2/m^2', 'board-floor quadratic drag coefficient',
       '(force -c2 x1dot abs(x1dot))', valid=(0.0, 1e4), fit_bounds=(0.0, 100.0),
       linear_scale=1.0, scale_group=True),
    _p('mu_backward_delta', 0.0, '-', 'extra friction coefficient moving backward',
       valid=(-10.0, 10.0), fit_bounds=(-0.5, 0.5), linear_scale=0.01),
    _p('floor_slope', 0.0, 'rad', 'floor inclination along x', '(positive: rises along +x)',
       valid=(-0.5, 0.5), fit_bounds=(-0.2, 0.2), linear_scale=0.01),
    _p('sensor_latency', 0.0, 's', 'mocap stamp lag',
       '(board/pose, slider/pose stamps lag the true time)', valid=(-1.0, 1.0),
       fit_bounds=(-0.03, 0.03), linear_scale=0.005),
    _p('wheel_inertia', 0.0, 'kg', 'horizontal inertia without weight', '(rolling wheels)',
       valid=(0.0, 1e3), fit_bounds=(0.0, 5.0), linear_scale=0.01, scale_group=True),
    _p('rod_mass_fraction', 0.0, '-', 'fraction of m riding on the rod', '(< 1)',
       valid=(0.0, 1.0), fit_bounds=(0.0, 0.9), linear_scale=0.1),
    _p('rod_mass_k', 0.5, '-', 'position of that rod mass',
       '(fraction of l from the crank pin)', valid=(0.0, 1.0)),
    _p('guide_friction', 0.0, '-', 'Coulomb coefficient slider-guide', valid=(0.0, 10.0),
       fit_bounds=(0.0, 2.0), linear_scale=0.05),
    _p('motor_torque_speed', 0.0, 'N m s/rad', 'torque-speed slope of the motor',
       '(applied = gain*u - slope*omega)', valid=(0.0, 10.0), fit_bounds=(0.0, 0.5),
       linear_scale=0.001, scale_group=True),
    _p('motor_speed_drop', 0.0, 's/rad', 'command-proportional motor torque drop per crank '
       'speed', '(fast-decay PWM: applied = gain*u*(1 - drop*omega); drop = 1/omega0)',
       valid=(0.0, 1.0), fit_bounds=(0.0, 0.1), linear_scale=0.002),
    _p('stribeck_velocity', 0.0, 'm/s', 'Stribeck velocity of the static-to-kinetic '
       'transition', '(slip friction mu + (mu_s - mu) exp(-(v/v_s)^2); 0: Coulomb)',
       valid=(0.0, 1.0), fit_bounds=(0.0, 0.05), linear_scale=0.002),
    _p('ellipse_alpha', 0.025 * math.cos(_PI / 6), 'm', 'ellipse mechanism: horizontal '
       'semi-axis alpha', valid=(0.0, 10.0)),
    _p('ellipse_beta', 0.025 * math.sin(_PI / 6), 'm', 'ellipse mechanism: vertical semi-axis '
       'beta', valid=(0.0, 10.0)),
    _p('ellipse_phase', 0.0, 'rad', 'ellipse mechanism: phase difference',
       valid=(-2 * _PI, 2 * _PI)),
    _p('crank_speed', 30.0, 'rad/s', 'speed drive: prescribed crank speed', valid=(-1e4, 1e4)),
    _p('x1_0', 0.0, 'm', 'initial board position', '(used at start and reset)'),
    _p('theta_0', 0.0, 'rad', 'initial crank angle', '(used at start and reset)'),
    _p('v_0', 0.0, 'm/s', 'initial board velocity', '(used at start and reset)',
       valid=(-100.0, 100.0)),
    _p('omega_0', 0.0, 'rad/s', 'initial crank rate', '(used at start and reset)',
       valid=(-1e4, 1e4)),
)

#: parameters of the measurement (not of the board) that the identification fits.
MEASUREMENT_PARAMETERS: tuple[Parameter, ...] = (
    _p('slider_offset_x', 0.0, 'm', 'slider marker x minus board marker x (identify)',
       fit_bounds=(-0.2, 0.2), linear_scale=0.01),
    _p('slider_offset_z', 0.0, 'm', 'slider marker height above the crank axis (identify)',
       fit_bounds=(-0.2, 0.2), linear_scale=0.01),
    _p('encoder_offset', 0.0, 'rad', 'encoder reading minus the true crank angle (identify)',
       fit_bounds=(-_PI, _PI), linear_scale=0.1),
)

PARAMETER: Mapping[str, Parameter] = {p.name: p for p in PARAMETERS + MEASUREMENT_PARAMETERS}


def parameter(name: str) -> Parameter:
    """The registry entry of a model or measurement parameter (KeyError naming it)."""
    try:
        return PARAMETER[name]
    except KeyError:
        raise KeyError(f'{name}: not a registered parameter') from None


def model_parameter_names() -> tuple[str, ...]:
    """BoardParams' field names, in order."""
    return tuple(p.name for p in PARAMETERS)


def resolved(params: Any, name: str) -> float:
    """The value of parameter ``name`` in ``params`` (an optional parameter left unset takes
    the value of the one it is an excess over: mu_s unset is mu)."""
    value = getattr(params, name)
    if value is None and PARAMETER[name].excess_over is not None:
        return float(getattr(params, PARAMETER[name].excess_over))
    return float(value)


# ------------------------------------------------------------------------- transforms
@dataclasses.dataclass(frozen=True)
class Identity:
    """The magnitude is the parameter's value; null value ``null`` (0: the base model)."""

    null: float = 0.0

    def null_value(self, params: Any, name: str) -> float:
        """Value of the parameter that reduces the model to the base one."""
        return self.null

    def magnitude(self, params: Any, name: str) -> float:
        """Size of the effect in params."""
        return resolved(params, name)

    def value_of(self, params: Any, name: str, magnitude: float) -> float:
        """Parameter value of a magnitude."""
        return float(magnitude)

    def unit_value(self, params: Any) -> float:
        """Parameter change per unit magnitude (d value / d magnitude)."""
        return 1.0


@dataclasses.dataclass(frozen=True)
class RelativeExcess:
    """The magnitude is the relative excess (value - base) / base of the parameter over the
    parameter ``base`` (static friction: (mu_s - mu) / mu); null value: value = base.

    The fit frees the excess value - base in absolute units: its upper bound is
    max(``fit_relative`` x base, ``fit_floor``).
    """

    base: str
    fit_relative: float = 2.0
    fit_floor: float = 0.3

    def null_value(self, params: Any, name: str) -> float:
        """Value of the parameter that reduces the model to the base one."""
        return float(getattr(params, self.base))

    def magnitude(self, params: Any, name: str) -> float:
        """Size of the effect in params (0 when the base is 0)."""
        base = float(getattr(params, self.base))
        return (resolved(params, name) - base) / base if base > 0 else 0.0

    def value_of(self, params: Any, name: str, magnitude: float) -> float:
        """Parameter value of a magnitude."""
        return float(getattr(params, self.base)) * (1.0 + magnitude)

    def unit_value(self, params: Any) -> float:
        """Parameter change per unit magnitude (the base value)."""
        return float(getattr(params, self.base))

    def excess_bounds(self, params: Any) -> tuple[float, float]:
        """Bounds of the fitted excess value - base [parameter units]."""
        return (0.0, max(self.fit_relative * float(getattr(params, self.base)), self.fit_floor))


# ------------------------------------------------------------------------- effects
_STAIRCASE = ('a torque staircase (several command levels, e.g. 4 steps of 2-3 s): a torque '
              'that depends on the crank speed, or a constant torque loss, then differs from a '
              'torque proportional to the command')
_PULLEY = ('pulley calibration takes (paper Eq. 20-21, two or more hanging masses: the '
           'inertial mass M + m + wheels) plus weighing the board (the gravitational mass '
           'M + m)')


@dataclasses.dataclass(frozen=True)
class EffectSpec:
    """One effect id of interfaces.md (see the module docstring)."""

    id: str
    param: str
    plausible: tuple[float, float]
    lab_draw: tuple[float, float]
    one_sided: bool
    meaning: str
    absorbed_by: str
    experiment: str
    transform: Identity | RelativeExcess = Identity()
    lab_signed: bool = False
    needs: tuple[str, ...] = ()
    bounds: tuple[float, float] | None = None
    catalogued: bool = True
    #: a law of a catalogued effect (not catalogued itself): the doctor tries it as a candidate
    #: and reports it under ``reported_as`` with ``form`` (interfaces.md: one id, several laws)
    reported_as: str | None = None
    form: str | None = None
    #: a refinement of another candidate (its id): no effect without that one's (stribeck: no
    #: transition without mu_s > mu), so it is not screened at the base fit but refitted, with
    #: that candidate's parameter freed too, after that candidate's refit fitted significantly
    refines: str | None = None

    @property
    def parameter(self) -> Parameter:
        """The registry entry of the field the effect sets."""
        return PARAMETER[self.param]

    @property
    def unit(self) -> str:
        """Unit of the magnitude ('-' for a relative one)."""
        return '-' if isinstance(self.transform, RelativeExcess) else self.parameter.unit

    @property
    def magnitude_bounds(self) -> tuple[float, float]:
        """Magnitudes the effect may take (declared, else the parameter's fit bounds)."""
        if self.bounds is not None:
            return self.bounds
        assert self.parameter.fit_bounds is not None
        return self.parameter.fit_bounds


EFFECT_SPECS: tuple[EffectSpec, ...] = (
    EffectSpec(
        'static_friction', 'mu_s', (0.35, 0.7), (0.75, 1.5), True,
        'static friction coefficient above the kinetic one: the board sticks when its '
        'velocity reverses and breaks away later',
        'mu (a larger kinetic coefficient imitates the longer stick phases only on average)',
        'the constant-torque take already separates it (stick phases, breakaway instants)',
        transform=RelativeExcess('mu'), bounds=(0.0, 3.0), form='step'),
    EffectSpec(
        'viscous_friction', 'viscous_friction', (0.2, 0.6), (0.3, 0.6), True,
        'board-floor friction proportional to the board velocity, -c x1dot (rolling '
        'resistance, lubricated contact)',
        'mu (a larger Coulomb coefficient takes the mean dissipation)',
        'the constant-torque take separates it through the velocity dependence within a '
        'cycle; a staircase (several speeds) makes it certain', form='linear'),
    EffectSpec(
        'direction_dependent_friction', 'mu_backward_delta', (0.015, 0.04), (0.01, 0.03), False,
        'friction larger (or smaller) when the board moves backward (wheel ratchet, pile '
        'direction of a carpet): mu_backward = mu + delta',
        'mu and floor_slope (a slope also favours one direction)',
        'the constant-torque take separates it when the board slips both ways (backward '
        'slip each cycle)'),
    EffectSpec(
        'floor_slope', 'floor_slope', (0.01, 0.03), (0.004, 0.01), False,
        'the floor is tilted along x: a constant force -(M + m) g sin(beta) on the board',
        'mu_backward_delta and mu (friction asymmetry looks like a slope)',
        'the constant-torque take separates it (the force acts in stick phases too); '
        'driving in both directions makes it certain', lab_signed=True),
    EffectSpec(
        'sensor_latency', 'sensor_latency', (0.004, 0.012), (0.008, 0.02), False,
        'the motion-capture stamps lag the encoder/command stamps (a measurement effect: '
        'the dynamics are unchanged)',
        'nothing at this rate: a phase between slider and crank angle no mass or friction '
        'change gives',
        'the constant-torque take separates it (slider position against crank angle)'),
    EffectSpec(
        'wheel_inertia', 'wheel_inertia', (0.03, 0.08), (0.04, 0.08), True,
        'horizontal inertia of the board above its gravitational mass (rotating wheels)',
        'M and m (free masses: the inertia is a mass the weight does not see)',
        _PULLEY, needs=('calibration', 'total_mass')),
    EffectSpec(
        'rod_mass', 'rod_mass_fraction', (0.2, 0.5), (0.3, 0.5), True,
        'part of the internal mass rides on the connecting rod (paper Sec. 3.3: a near-'
        'elliptic orbit instead of the straight guide)',
        'm and slider_angle (a different slider mass and guide angle imitate the orbit '
        'partly)',
        'the constant-torque take separates it (board motion against crank angle)'),
    EffectSpec(
        'slider_guide_friction', 'guide_friction', (0.15, 0.5), (0.2, 0.4), True,
        'Coulomb friction between slider and guide: a crank torque loss mu_g m g cos(varphi) '
        '|dp/dtheta|',
        'torque (a free constant torque takes the mean loss)',
        _STAIRCASE, needs=('staircase',)),
    # the lab's staircase reveals it from ~0.003 on (0.003: chi2 excess 7 sd, named); at
    # 0.0023 the torque gain absorbs it (speed ~ torque): no discrepancy
    EffectSpec(
        'motor_torque_speed', 'motor_torque_speed', (0.002, 0.005), (0.003, 0.005), True,
        'motor torque falling with the crank speed (DC-motor back-EMF): applied = k u - '
        'k_w omega; the same form as extra crank damping d_c',
        'torque (a free constant torque at one speed); always d_c (identical form)',
        _STAIRCASE + ', together with ' + _PULLEY + ': with the masses fixed, the crank '
        'speed ripple fixes the total crank damping d_c + k_w, and with d_c known k_w; only '
        'a motor current measurement separates it from a change of d_c',
        needs=('staircase', 'calibration', 'total_mass'), form='command_independent'),
    # the other law of a DC motor under PWM (interfaces.md: motor_torque_speed covers both):
    # a doctor candidate reported as motor_torque_speed, form 'command_proportional'
    EffectSpec(
        'motor_torque_speed_proportional', 'motor_speed_drop', (0.012, 0.03), (0.015, 0.025),
        True,
        'motor torque falling with the crank speed in proportion to the command (fast-decay '
        'PWM): applied = k u (1 - omega / omega0), a crank damping k u / omega0 that grows '
        'with the command level',
        'torque (a free constant torque at one level); motor_torque_speed and d_c (the same '
        'damping at one command level)',
        _STAIRCASE + ': the torque drop grows with the level (here) or stays the same '
        '(motor_torque_speed), together with ' + _PULLEY,
        needs=('staircase', 'calibration', 'total_mass'), catalogued=False,
        reported_as='motor_torque_speed', form='command_proportional'),
    # the other law of static friction (interfaces.md: static_friction covers both): a
    # refinement (no effect without mu_s > mu), refitted with mu_s after a significant
    # static_friction refit, reported as static_friction with form 'stribeck'
    EffectSpec(
        'stribeck_friction', 'stribeck_velocity', (0.002, 0.01), (0.003, 0.01), True,
        'the friction coefficient falls from the static mu_s at rest to the kinetic mu over '
        'a slip speed v_s (Stribeck), instead of jumping at breakaway',
        'static_friction (a smaller excess mu_s - mu imitates the slower fall on average)',
        'the constant-torque take (the board accelerates slowly out of each stick phase)',
        bounds=(5e-4, 0.05), catalogued=False, reported_as='static_friction', form='stribeck',
        refines='static_friction'),
    # the other law of floor drag (interfaces.md: viscous_friction covers both): the drag
    # c v + c2 v |v| (air, a fluid film at higher speed), refitted with c after a significant
    # viscous_friction refit that still misfits, reported as viscous_friction, form 'quadratic'
    EffectSpec(
        'quadratic_drag', 'quadratic_drag', (2.0, 8.0), (3.0, 6.0), True,
        'board-floor drag growing with the square of the board velocity, -c2 x1dot |x1dot| '
        'beside the viscous -c x1dot',
        'viscous_friction and mu (a linear drag takes the mean dissipation at one speed)',
        'a staircase (several speeds: the drag grows faster than the speed)',
        catalogued=False, reported_as='viscous_friction', form='quadratic',
        refines='viscous_friction'),
)

EFFECT: Mapping[str, EffectSpec] = {e.id: e for e in EFFECT_SPECS}
#: the effect ids of interfaces.md: what the doctor names and the lab hides
EFFECT_IDS: tuple[str, ...] = tuple(e.id for e in EFFECT_SPECS if e.catalogued)
#: what the doctor tries: the catalogued effects and the other laws of catalogued ones
CANDIDATE_IDS: tuple[str, ...] = tuple(
    e.id for e in EFFECT_SPECS if e.catalogued or e.reported_as in EFFECT_IDS)


def effect_of_parameter(name: str) -> EffectSpec | None:
    """The effect that sets parameter ``name`` (None for a base-model parameter)."""
    for e in EFFECT_SPECS:
        if e.param == name:
            return e
    return None


def unit_of(name: str) -> str | None:
    """SI unit of a registered parameter (None when unknown)."""
    p = PARAMETER.get(name)
    return None if p is None else p.unit


# ----------------------------------------------------------------------------- docs
def _number(x: float) -> str:
    return f'{x:g}'


def _default_text(p: Parameter) -> str:
    if p.default is None:
        return f'unset (= {p.excess_over})' if p.excess_over else 'unset'
    if p.kind == BOOL:
        return 'true' if p.default else 'false'
    if p.kind == STR:
        return p.default
    return _number(p.default)


def _range_text(p: Parameter) -> str:
    if p.choices:
        return ', '.join(p.choices)
    if p.valid is None:
        return ''
    low, high = p.valid
    return f"{'(' if p.low_open else '['}{_number(low)}, {_number(high)}]"


def markdown_table(params: tuple[Parameter, ...] = PARAMETERS) -> str:
    """The parameter table of docs/sim_node.md (name, default, range or choices, description),
    as Markdown: the docs quote it verbatim, a test checks they still do."""
    rows = ['| name | default | range / choices | meaning |', '| --- | --- | --- | --- |']
    rows += [f'| `{p.name}` | {_default_text(p)} | {_range_text(p)} | {p.description} |'
             for p in params]
    return '\n'.join(rows) + '\n'


if __name__ == '__main__':  # python -m kf_board_ros.model.registry: the docs' table
    print(markdown_table(), end='')
