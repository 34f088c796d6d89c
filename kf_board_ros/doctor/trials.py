"""Synthetic trials for the doctor's tests and benchmark: hidden effects in realistic data.

A trial draws a truth away from the fit's starting values (M, m, torque, mu each off by 4-10 %,
random sign), hides effects at random plausible magnitudes (effects.Effect.plausible, random
sign where both are physical), and samples it with kf_board_ros.ident.synthetic (truth at
rtol 1e-11, mocap 120 Hz 0.2 mm noise, 1-degree encoder, jitter, drops, marker offsets).

The operating point (``START``): the paper's Sec. 3.2 board on a floor with mu = 0.15 at
u = 0.18 N m, where each cycle has a stick phase and a backward slip, so that static and
direction-dependent friction can show at all (on the paper's own floor, mu = 0.08, the board
never sticks below mu_s = 2.2 mu).
"""
from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import numpy as np

from kf_board_ros.doctor.effects import EFFECTS
from kf_board_ros.engine import map_tasks
from kf_board_ros.doctor.errors import DoctorError
from kf_board_ros.ident.calibration import pulley_take
from kf_board_ros.ident.synthetic import staircase, synthesize
from kf_board_ros.model.dynamics import SLIP_NEG, SLIP_POS
from kf_board_ros.model.params import BoardParams

START = BoardParams.paper_experiment().replace(mu=0.15, torque=0.18)
NOMINAL_CRANK_SPEED = 18.0  # [rad/s] at START
STAIRCASE_LEVELS = (0.15, 0.19, 0.23, 0.17)
HANGING_MASSES = (0.06, 0.10)


class TrialError(DoctorError):
    """The synthetic truth is not a valid experiment (a simulator failure)."""


@dataclasses.dataclass(frozen=True)
class Trial:
    """A synthetic experiment with its truth: experiment, truth params, hidden effects
    (id -> magnitude), calibration takes [(Experiment, hanging mass kg)], weighed mass [kg]."""

    experiment: object
    truth: BoardParams
    effects: dict[str, float]
    takes: list
    total_mass: float | None
    staircase: bool


def draw_magnitude(effect_id: str, rng: np.random.Generator, scale: float = 1.0) -> float:
    """A random plausible magnitude of an effect (random sign for two-sided effects)."""
    e = EFFECTS[effect_id]
    lo, hi = e.plausible
    mag = scale * rng.uniform(lo, hi)
    if not e.one_sided and rng.random() < 0.5:
        mag = -mag
    return float(mag)


def truth_params(rng: np.random.Generator, effects: Mapping[str, float],
                 start: BoardParams = START) -> BoardParams:
    """The truth: start with M, m, torque, mu moved 4-10 % and the effects applied."""
    changes = {}
    for name in ('M', 'm', 'torque', 'mu'):
        f = rng.uniform(0.04, 0.10) * (1 if rng.random() < 0.5 else -1)
        changes[name] = getattr(start, name) * (1.0 + f)
    p = start.replace(**changes)
    for eid, mag in effects.items():
        p = EFFECTS[eid].apply(p, mag)
    if 'motor_torque_speed' in effects:
        # a motor with a torque-speed slope is a stronger motor at stall: keep the speed
        k = effects['motor_torque_speed']
        p = p.replace(torque_gain=1.0 + k * NOMINAL_CRANK_SPEED / p.torque)
    return p


def make_trial(rng: np.random.Generator, effects: Mapping[str, float] | Sequence[str], *,
               duration: float = 10.0, staircase_take: bool = False, pulley: bool = False,
               start: BoardParams = START) -> Trial:
    """Generate one trial (effects: id -> magnitude, or ids drawn at random magnitudes)."""
    if not isinstance(effects, Mapping):
        effects = {eid: draw_magnitude(eid, rng) for eid in effects}
    truth = truth_params(rng, effects, start)
    torque = None
    if staircase_take:
        levels = np.array(STAIRCASE_LEVELS) * truth.torque / START.torque
        torque = staircase(list(levels), duration / len(levels))
    run = synthesize(truth, duration, rng, torque=torque, t0=100.0 + 10 * rng.random())
    tr = run.truth
    wrong = ((tr.mode == SLIP_POS) & (tr.v < -1e-6)) | ((tr.mode == SLIP_NEG) & (tr.v > 1e-6))
    if np.any(wrong):
        raise TrialError(f'the simulated truth slips against its mode from t = '
                         f'{tr.t[np.argmax(wrong)]:.4f} s (a missed velocity-zero event of the '
                         f'simulator; truth {truth}, effects {dict(effects)})')
    takes = []
    total = None
    if pulley:
        at_rest = truth.replace(x1_0=0.0)
        takes = [(pulley_take(at_rest, w, rng), w) for w in HANGING_MASSES]
        total = float(round(truth.M + truth.m, 3))  # a kitchen scale: 1 g resolution
    return Trial(run.experiment, truth, dict(effects), takes, total, staircase_take)


def magnitude_text(effects: Mapping[str, float]) -> str:
    """'a=1.2e-3, b=...' for messages."""
    return ', '.join(f'{k}={v:.3g}' for k, v in effects.items()) or 'none'


def run_trials(fn, keys, *, scheduler: str | None = 'local', workers: int | None = None) -> list:
    """``[fn(key) for key in keys]`` through kf_board_ros.engine: by default a local cluster of
    one process per core (a diagnosis is mostly Python: threads would share one GIL), or a
    Dask cluster at an address; seed each trial from its key."""
    return map_tasks(fn, keys, scheduler=scheduler, workers=workers)
