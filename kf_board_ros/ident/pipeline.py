"""The whole identification of one experiment: check, align, split, fit, score held-out.

``identify(experiment, params0, ...)`` is what the ``identify`` executable and the
identification node run; the model doctor reuses :func:`kf_board_ros.ident.fit.fit` directly.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence

from kf_board_ros.bag.check import check_experiment
from kf_board_ros.ident.calibration import CalibrationResult
from kf_board_ros.ident.data import FitData, prepare
from kf_board_ros.ident.errors import DataError, FitError
from kf_board_ros.ident.fit import (ChannelTrace, DEFAULT_BOUNDS, default_free, end_state,
                                    fit, FitResult, predict)
from kf_board_ros.ident.screen import drop, screen
from kf_board_ros.model.params import BoardParams

#: bag.check's neighbour (Hampel) outlier test is replaced by :mod:`kf_board_ros.ident.screen`
#: (physical speed/acceleration limits at the real stamps): at the median interval it flagged
#: clean data with a dropped frame
_NO_HAMPEL = {'outlier_threshold': 1e30, 'max_accel': 1e30, 'max_angular_accel': 1e30}


@dataclasses.dataclass(frozen=True)
class Identification:
    """Result of :func:`identify`.

    fit: the FitResult on the training segment; heldout: ChannelTrace per channel of the free
    run over the held-out segment (empty dict when train_fraction = 1); split: time [s]
    (relative) where the held-out segment starts; data: the aligned FitData; checks: data
    check summary (dict: source, ok, issues); calibration: the pulley result used (or None);
    total_mass: the weighed M + m used (or None); notes: cautions found before the fit (mass
    information that disagrees), reported with the report's warnings.
    """

    fit: FitResult
    heldout: dict[str, ChannelTrace]
    split: float
    data: FitData
    checks: dict
    calibration: CalibrationResult | None
    total_mass: float | None
    notes: tuple[str, ...] = ()

    def heldout_fit_percent(self) -> dict[str, float]:
        """NRMSE fit % per channel on the held-out segment."""
        return {c: tr.nrmse_fit() for c, tr in self.heldout.items()}

    def heldout_rmse(self) -> dict[str, float]:
        """RMSE per channel on the held-out segment (m or rad)."""
        return {c: tr.rmse() for c, tr in self.heldout.items()}


def check(experiment, *, drop_outliers: bool = False, required=None) -> tuple[object, dict]:
    """Data checks of the plant topics (by topic name, kind and count) and the screening of
    the fitted channels (spikes and jumps beyond what the board can do).

    :func:`kf_board_ros.bag.check.check_experiment` (missing/empty topics, NaN, unsorted,
    duplicate stamps, gaps) then :func:`kf_board_ros.ident.screen.screen`. Raises DataError
    (one line: every error, or the channel, time and sample of each anomaly) when the
    experiment fails; with ``drop_outliers`` the anomalies are dropped instead
    (:func:`kf_board_ros.ident.screen.drop`). Returns (experiment to fit, check summary as a
    dict: warnings included, ``screening`` with the anomalies and the dropped samples, ``ok``
    false whenever the recording had an error or an anomaly).
    """
    kwargs = dict(_NO_HAMPEL)
    if required is not None:
        kwargs['required'] = required
    report = check_experiment(experiment, **kwargs)
    if not report.ok:
        raise DataError('; '.join(line.strip() for line in report.summary().splitlines()))
    summary = report.to_dict()
    screening = screen(experiment)
    dropped = None
    if not screening.ok:
        if not drop_outliers:
            raise DataError(screening.error_line())
        experiment, dropped = drop(experiment, screening)
    summary['ok'] = bool(summary['ok'] and screening.ok)
    for a in screening.anomalies:
        summary['issues'].append({'topic': a.topic, 'kind': a.kind,
                                  'count': max(len(a.samples), 1),
                                  'severity': 'dropped' if dropped is not None else 'error',
                                  'detail': a.text()})
    summary['screening'] = screening.to_dict(dropped)
    return experiment, summary


def mass_checks(params0: BoardParams, free, calibration: CalibrationResult | None,
                total: float | None) -> list[str]:
    """Check that the mass information agrees; returns loud cautions, raises FitError when it
    cannot be true.

    Errors: the weighed M + m outside what M + m can be in the fit (the bounds of free M and
    m, the values of fixed ones); a weighed mass above 1.5 x the pulley's inertial mass M_c =
    M + m + wheel_inertia (>= M + m), or below half of it. Cautions: above M_c beyond 2 % + 5
    se; below it without wheel_inertia free; the params file's M + m (the starting values) a
    factor 5 away.
    """
    if total is None:
        return []
    notes = []
    lo = hi = 0.0
    for name in ('M', 'm'):
        if name in free:
            b = free[name] or DEFAULT_BOUNDS[name]
            lo, hi = lo + float(b[0]), hi + float(b[1])
        else:
            lo, hi = lo + getattr(params0, name), hi + getattr(params0, name)
    if not (0.99 * lo <= total <= 1.01 * hi):     # 1 %: fixed M and m weighed as their sum
        raise FitError(f'--total-mass {total:g} kg is outside what M + m can be in this fit '
                       f'([{lo:g}, {hi:g}] kg from the bounds of M and m): the weighed mass '
                       'cannot anchor it (check the value and its unit, kg)')
    if calibration is not None and math.isfinite(calibration.inertial_mass):
        mc, se = calibration.inertial_mass, calibration.inertial_mass_se
        if total > 1.5 * mc + 5 * se or total < 0.5 * mc:
            raise FitError(f'--total-mass {total:g} kg conflicts with the pulley calibration '
                           f'(inertial mass M + m + wheel_inertia = {mc:.4g} +- {se:.2g} kg, '
                           'which is at least M + m): check the mass and the hanging masses')
        if total > 1.02 * mc + 5 * se:
            notes.append(f'the weighed mass {total:.4g} kg is above the pulley inertial mass '
                         f'{mc:.4g} +- {se:.2g} kg, which includes M + m: check the hanging '
                         'masses and the takes (friction the pulley model does not hold?)')
        elif total < 0.98 * mc - 5 * se and 'wheel_inertia' not in free:
            notes.append(f'the weighed mass {total:.4g} kg is below the pulley inertial mass '
                         f'{mc:.4g} kg: the two priors pull the fit apart; free wheel_inertia '
                         '(--free wheel_inertia) if the board rolls on wheels')
    start = params0.M + params0.m
    if not (0.2 <= total / start <= 5.0):
        notes.append(f"the weighed mass {total:.4g} kg is far from the params file's M + m = "
                     f'{start:.4g} kg (the starting values): check --params and --total-mass')
    return notes


def identify(experiment, params0: BoardParams, *,
             calibration: CalibrationResult | None = None,
             total_mass: float | tuple[float, float] | None = None,
             free: Mapping[str, tuple[float, float] | None] | None = None,
             train_fraction: float = 0.7, offsets: Sequence[str] | None = None,
             align_commands: bool = False, drop_outliers: bool = False,
             **fit_kwargs) -> Identification:
    """Check an experiment, fit on its first ``train_fraction`` and score the rest.

    Args:
        experiment: an Experiment (from a bag or :mod:`kf_board_ros.ident.synthetic`).
        params0: known constants and starting values.
        calibration: pulley calibration (fixes the scale), or None.
        total_mass: weighed M + m [kg] (or (value, se)), or None.
        free: free parameters (see :func:`kf_board_ros.ident.fit.fit`).
        train_fraction: fraction of the time span fitted (0.3..1); the rest is held out.
        align_commands: move command steps to the joint samples whose effort shows them
            (kf_board_ros.ident.data.prepare; right for motor_driver_node's ev3 back end).
        drop_outliers: fit without the spikes and jumps the screening finds (else they are a
            DataError naming channel, time and sample); the report lists what was dropped.
        offsets, fit_kwargs: passed to :func:`kf_board_ros.ident.fit.fit`.
    """
    if not (0.3 <= train_fraction <= 1.0):
        raise FitError(f'train_fraction must be in [0.3, 1], got {train_fraction!r}')
    experiment, checks = check(experiment, drop_outliers=drop_outliers)
    total = None
    if total_mass is not None:
        total = float(total_mass[0] if isinstance(total_mass, (tuple, list)) else total_mass)
        if not math.isfinite(total):
            raise FitError(f'total mass must be finite, got {total_mass!r}')
    data = prepare(experiment, align_commands=align_commands)
    free_used = dict(default_free(data, params0) if free is None else free)
    notes = mass_checks(params0, free_used, calibration, total)
    span = data.t_end - data.t_start
    if span < 1.0:
        raise DataError(f'{data.source}: the experiment lasts {span:.3f} s (need >= 1 s)')
    split = data.t_start + train_fraction * span
    train = data.segment(data.t_start, split + 1e-9) if train_fraction < 1 else data
    kwargs = dict(fit_kwargs)
    if offsets is not None:
        kwargs['offsets'] = offsets
    result = fit(train, params0, free, fixed_total_mass=total_mass, calibration=calibration,
                 **kwargs)
    heldout: dict[str, ChannelTrace] = {}
    if train_fraction < 1 and data.t_end - split > 0.2:
        t0, y0 = end_state(result, data)
        heldout = predict(result, data, t0, y0)
    return Identification(fit=result, heldout=heldout, split=split, data=data, checks=checks,
                          calibration=calibration, total_mass=total, notes=tuple(notes))
