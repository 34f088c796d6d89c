"""The catalogue of candidate effects (interfaces.md effect ids) the doctor can name.

Every effect is a nested extension of the paper's model: one BoardParams field that reduces the
model to the base one at its null value. The facts of each effect (its field, transform, null
value, plausible magnitudes, prose) are entries of the registry
(:data:`kf_board_ros.model.registry.EFFECT_SPECS`); this module gives them the doctor's
interface. For each effect:

* ``param``: the BoardParams field freed when the effect is fitted, its fit ``bounds`` and the
  FD ``probe`` step of its Jacobian column (a secant over a small plausible magnitude);
* ``plausible``: the magnitude range of a physically plausible instance of the effect (on the
  LEGO EV3 board of the paper's Sec. 3.2) -- used to decide whether the data at hand could reveal
  it at all, and by the tests and the benchmark to hide it in synthetic data;
* ``one_sided``: whether only increases from the null value are physical;
* ``meaning``: the physics; ``absorbed_by``: which base-parameter change imitates it at one
  operating point; ``experiment``: the experiment that separates it.

Magnitudes are those of the effect's registry transform: the parameter's value (SI, see
BoardParams), or a relative excess (static_friction: (mu_s - mu) / mu).
"""
from __future__ import annotations

import dataclasses
from collections.abc import Mapping

from kf_board_ros.doctor.errors import EffectError
from kf_board_ros.model import registry
from kf_board_ros.model.params import BoardParams


def _spec_field(name: str, doc: str) -> property:
    """A read-only view of the registry entry's field ``name``."""
    return property(lambda self: getattr(self.spec, name), doc=doc)


@dataclasses.dataclass(frozen=True)
class Effect:
    """One candidate effect: the doctor's view of its registry entry (``spec``, held, not
    copied; see the module docstring for the fields it shows)."""

    spec: registry.EffectSpec

    id = _spec_field('id', 'The candidate id (an interfaces.md effect id, or a law of one).')
    param = _spec_field('param', 'The BoardParams field freed when the effect is fitted.')
    unit = _spec_field('unit', "Unit of the magnitude ('-' for a relative one).")
    plausible = _spec_field('plausible', 'Magnitudes of a physically plausible instance.')
    one_sided = _spec_field('one_sided', 'Only increases from the null value are physical.')
    meaning = _spec_field('meaning', 'The physics.')
    absorbed_by = _spec_field('absorbed_by', 'The base change that imitates it at one point.')
    experiment = _spec_field('experiment', 'The experiment that separates it.')
    needs = _spec_field('needs', "Inputs its separating experiment needs ('staircase', ...).")
    transform = _spec_field('transform', 'Magnitude <-> parameter value (registry).')
    reported_as = _spec_field('reported_as', 'The interfaces.md id it is reported under '
                                             '(its own id when None).')
    form = _spec_field('form', 'Which law of the reported effect (None: it has one law).')
    refines = _spec_field('refines', 'The candidate it refines (None: screened on its own).')
    bounds = _spec_field('magnitude_bounds', 'Magnitudes the effect may take.')

    @classmethod
    def from_spec(cls, spec: registry.EffectSpec) -> Effect:
        """The doctor's view of a registry entry."""
        return cls(spec)

    @property
    def reported_id(self) -> str:
        """The effect id of interfaces.md the doctor names this candidate by."""
        return self.reported_as or self.id

    @property
    def relative(self) -> bool:
        """True when the magnitude is a relative excess over another parameter."""
        return isinstance(self.transform, registry.RelativeExcess)

    def null_value(self, params: BoardParams) -> float:
        """Value of ``param`` that reduces the model to the base one."""
        return self.transform.null_value(params, self.param)

    def value(self, params: BoardParams) -> float:
        """Current value of ``param`` in params (an unset optional one resolved)."""
        return registry.resolved(params, self.param)

    def magnitude(self, params: BoardParams) -> float:
        """Size of the effect in params (the transform's magnitude)."""
        return self.transform.magnitude(params, self.param)

    def apply(self, params: BoardParams, magnitude: float) -> BoardParams:
        """params with the effect at ``magnitude`` (in the transform's units)."""
        if self.one_sided and magnitude < 0:
            raise EffectError(f'{self.id}: {self.param} below its null value (magnitude '
                              f'{magnitude}) is unphysical')
        lo, hi = self.bounds
        if not self.relative and not lo <= magnitude <= hi:
            raise EffectError(f'{self.id}: {self.param} = {magnitude} outside [{lo}, {hi}]')
        value = self.transform.value_of(params, self.param, magnitude)
        return params.replace(**{self.param: float(value)})

    def probe(self, params: BoardParams) -> float:
        """FD step of ``param`` for the effect's Jacobian column (physical units).

        A small step (1e-3 of the smallest plausible magnitude: the response stays linear, a
        torque-like change must not shift the crank phase by a sizeable angle within a window),
        except for a relative excess (static friction): its derivative at the null value is
        one-sided and often zero (no stick phase yet), so a secant over the smallest plausible
        excess is used.
        """
        if self.relative:
            return self.transform.unit_value(params) * self.plausible[0]
        return 1e-3 * self.plausible[0]

    def fit_bounds(self, params: BoardParams) -> tuple[float, float]:
        """Bounds of ``param`` in a fit starting from params. A relative excess (mu_s): bounds
        of the excess mu_s - mu (kf_board_ros.ident.fit fits static friction as its excess
        over mu)."""
        if self.relative:
            return self.transform.excess_bounds(params)
        return self.bounds

    def describe(self) -> dict:
        """JSON-ready catalogue entry."""
        return {'effect': self.id, 'param': self.param, 'unit': self.unit,
                'bounds': list(self.bounds), 'plausible': list(self.plausible),
                'one_sided': self.one_sided, 'meaning': self.meaning,
                'absorbed_by': self.absorbed_by, 'experiment': self.experiment,
                'needs': list(self.needs), 'form': self.form}


EFFECTS: Mapping[str, Effect] = {i: Effect.from_spec(registry.EFFECT[i])
                               for i in registry.EFFECT_IDS}

EFFECT_IDS: tuple[str, ...] = tuple(EFFECTS)

#: what the doctor tries: the catalogue plus the other laws of catalogued effects (the motor's
#: command-proportional law, reported as motor_torque_speed with its ``form``; static
#: friction's Stribeck law, a refinement of the step law)
CANDIDATES: Mapping[str, Effect] = {i: Effect.from_spec(registry.EFFECT[i])
                                    for i in registry.CANDIDATE_IDS}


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
