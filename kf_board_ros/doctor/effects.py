"""The catalogue of candidate effects (interfaces.md effect ids) the doctor can name.

Every effect is a nested extension of the paper's model: one BoardParams field that reduces the
model to the base one at its null value (0, or mu_s = mu). For each effect the catalogue says

* ``param``: the BoardParams field freed when the effect is fitted, its fit ``bounds`` and the
  FD ``probe`` step of its Jacobian column (a secant over a small plausible magnitude);
* ``plausible``: the magnitude range of a physically plausible instance of the effect (on the
  LEGO EV3 board of the paper's Sec. 3.2) -- used to decide whether the data at hand could reveal
  it at all, and by the tests and the benchmark to hide it in synthetic data;
* ``one_sided``: whether only increases from the null value are physical;
* ``meaning``: the physics; ``absorbed_by``: which base-parameter change imitates it at one
  operating point; ``experiment``: the experiment that separates it.

All magnitudes are SI (see BoardParams): static_friction's magnitude is the *relative* excess
(mu_s - mu) / mu.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Mapping

from kf_board_ros.doctor.errors import EffectError
from kf_board_ros.model.params import BoardParams


@dataclasses.dataclass(frozen=True)
class Effect:
    """One candidate effect (see the module docstring for the fields)."""

    id: str
    param: str
    unit: str
    bounds: tuple[float, float]
    plausible: tuple[float, float]
    one_sided: bool
    meaning: str
    absorbed_by: str
    experiment: str
    needs: tuple[str, ...] = ()

    def null_value(self, params: BoardParams) -> float:
        """Value of ``param`` that reduces the model to the base one."""
        return params.mu if self.param == 'mu_s' else 0.0

    def value(self, params: BoardParams) -> float:
        """Current value of ``param`` in params."""
        return params.mu_static if self.param == 'mu_s' else float(getattr(params, self.param))

    def magnitude(self, params: BoardParams) -> float:
        """Size of the effect in params (static friction: (mu_s - mu) / mu)."""
        if self.param == 'mu_s':
            return (params.mu_static - params.mu) / params.mu if params.mu > 0 else 0.0
        return float(getattr(params, self.param))

    def apply(self, params: BoardParams, magnitude: float) -> BoardParams:
        """params with the effect at ``magnitude`` (static friction: relative excess)."""
        if self.param == 'mu_s':
            if magnitude < 0:
                raise EffectError(f'{self.id}: mu_s below mu (magnitude {magnitude}) is '
                                  'unphysical')
            return params.replace(mu_s=params.mu * (1.0 + magnitude))
        if self.one_sided and magnitude < 0:
            raise EffectError(f'{self.id}: {self.param} must be >= 0, got {magnitude}')
        lo, hi = self.bounds
        if not lo <= magnitude <= hi:
            raise EffectError(f'{self.id}: {self.param} = {magnitude} outside [{lo}, {hi}]')
        return params.replace(**{self.param: float(magnitude)})

    def probe(self, params: BoardParams) -> float:
        """FD step of ``param`` for the effect's Jacobian column (physical units).

        A small step (1e-3 of the smallest plausible magnitude: the response stays linear, a
        torque-like change must not shift the crank phase by a sizeable angle within a window),
        except for static friction: its derivative at mu_s = mu is one-sided and often zero
        (no stick phase yet), so a secant over the smallest plausible excess is used.
        """
        if self.param == 'mu_s':
            return params.mu * self.plausible[0]
        return 1e-3 * self.plausible[0]

    def fit_bounds(self, params: BoardParams) -> tuple[float, float]:
        """Bounds of ``param`` in a fit starting from params. mu_s: bounds of the excess
        mu_s - mu (kf_board_ros.ident.fit fits static friction as its excess over mu)."""
        if self.param == 'mu_s':
            return (0.0, max(2.0 * params.mu, 0.3))
        return self.bounds

    def describe(self) -> dict:
        """JSON-ready catalogue entry."""
        return {'effect': self.id, 'param': self.param, 'unit': self.unit,
                'bounds': list(self.bounds), 'plausible': list(self.plausible),
                'one_sided': self.one_sided, 'meaning': self.meaning,
                'absorbed_by': self.absorbed_by, 'experiment': self.experiment,
                'needs': list(self.needs)}


_STAIRCASE = ('a torque staircase (several command levels, e.g. 4 steps of 2-3 s): a torque '
              'that depends on the crank speed, or a constant torque loss, then differs from a '
              'torque proportional to the command')
_PULLEY = ('pulley calibration takes (paper Eq. 20-21, two or more hanging masses: the '
           'inertial mass M + m + wheels) plus weighing the board (the gravitational mass '
           'M + m)')

EFFECTS: Mapping[str, Effect] = {e.id: e for e in (
    Effect('static_friction', 'mu_s', '-', (1e-4, 3.0), (0.35, 0.7), True,
           'static friction coefficient above the kinetic one: the board sticks when its '
           'velocity reverses and breaks away later',
           'mu (a larger kinetic coefficient imitates the longer stick phases only on average)',
           'the constant-torque take already separates it (stick phases, breakaway instants)'),
    Effect('viscous_friction', 'viscous_friction', 'N s/m', (0.0, 20.0), (0.2, 0.6), True,
           'board-floor friction proportional to the board velocity, -c x1dot (rolling '
           'resistance, lubricated contact)',
           'mu (a larger Coulomb coefficient takes the mean dissipation)',
           'the constant-torque take separates it through the velocity dependence within a '
           'cycle; a staircase (several speeds) makes it certain'),
    Effect('direction_dependent_friction', 'mu_backward_delta', '-', (-0.5, 0.5), (0.015, 0.04),
           False,
           'friction larger (or smaller) when the board moves backward (wheel ratchet, pile '
           'direction of a carpet): mu_backward = mu + delta',
           'mu and floor_slope (a slope also favours one direction)',
           'the constant-torque take separates it when the board slips both ways (backward '
           'slip each cycle)'),
    Effect('floor_slope', 'floor_slope', 'rad', (-0.2, 0.2), (0.01, 0.03), False,
           'the floor is tilted along x: a constant force -(M + m) g sin(beta) on the board',
           'mu_backward_delta and mu (friction asymmetry looks like a slope)',
           'the constant-torque take separates it (the force acts in stick phases too); '
           'driving in both directions makes it certain'),
    Effect('sensor_latency', 'sensor_latency', 's', (-0.03, 0.03), (0.004, 0.012), False,
           'the motion-capture stamps lag the encoder/command stamps (a measurement effect: '
           'the dynamics are unchanged)',
           'nothing at this rate: a phase between slider and crank angle no mass or friction '
           'change gives',
           'the constant-torque take separates it (slider position against crank angle)'),
    Effect('wheel_inertia', 'wheel_inertia', 'kg', (0.0, 5.0), (0.03, 0.08), True,
           'horizontal inertia of the board above its gravitational mass (rotating wheels)',
           'M and m (free masses: the inertia is a mass the weight does not see)',
           _PULLEY, needs=('calibration', 'total_mass')),
    Effect('rod_mass', 'rod_mass_fraction', '-', (0.0, 0.9), (0.2, 0.5), True,
           'part of the internal mass rides on the connecting rod (paper Sec. 3.3: a near-'
           'elliptic orbit instead of the straight guide)',
           'm and slider_angle (a different slider mass and guide angle imitate the orbit '
           'partly)',
           'the constant-torque take separates it (board motion against crank angle)'),
    Effect('slider_guide_friction', 'guide_friction', '-', (0.0, 2.0), (0.15, 0.5), True,
           'Coulomb friction between slider and guide: a crank torque loss mu_g m g cos(varphi) '
           '|dp/dtheta|',
           'torque (a free constant torque takes the mean loss)',
           _STAIRCASE, needs=('staircase',)),
    Effect('motor_torque_speed', 'motor_torque_speed', 'N m s/rad', (0.0, 0.5), (0.002, 0.005),
           True,
           'motor torque falling with the crank speed (DC-motor back-EMF): applied = k u - '
           'k_w omega; the same form as extra crank damping d_c',
           'torque (a free constant torque at one speed); always d_c (identical form)',
           _STAIRCASE + ', together with ' + _PULLEY + ': with the masses fixed, the crank '
           'speed ripple fixes the total crank damping d_c + k_w, and with d_c known k_w; only '
           'a motor current measurement separates it from a change of d_c',
           needs=('staircase', 'calibration', 'total_mass')),
)}

EFFECT_IDS: tuple[str, ...] = tuple(EFFECTS)


def get_effect(effect_id: str) -> Effect:
    """The catalogue entry of an effect id (EffectError for unknown ids)."""
    try:
        return EFFECTS[effect_id]
    except KeyError as err:
        raise EffectError(f'unknown effect id {effect_id!r}; known: {", ".join(EFFECT_IDS)}'
                          ) from err


def catalogue() -> list[dict]:
    """The whole catalogue as JSON-ready entries."""
    return [e.describe() for e in EFFECTS.values()]
