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
from kf_board_ros.ident.fit import ChannelTrace, end_state, fit, FitResult, predict
from kf_board_ros.model.params import BoardParams


@dataclasses.dataclass(frozen=True)
class Identification:
    """Result of :func:`identify`.

    fit: the FitResult on the training segment; heldout: ChannelTrace per channel of the free
    run over the held-out segment (empty dict when train_fraction = 1); split: time [s]
    (relative) where the held-out segment starts; data: the aligned FitData; checks: data
    check summary (dict: source, ok, issues); calibration: the pulley result used (or None);
    total_mass: the weighed M + m used (or None).
    """

    fit: FitResult
    heldout: dict[str, ChannelTrace]
    split: float
    data: FitData
    checks: dict
    calibration: CalibrationResult | None
    total_mass: float | None

    def heldout_fit_percent(self) -> dict[str, float]:
        """NRMSE fit % per channel on the held-out segment."""
        return {c: tr.nrmse_fit() for c, tr in self.heldout.items()}

    def heldout_rmse(self) -> dict[str, float]:
        """RMSE per channel on the held-out segment (m or rad)."""
        return {c: tr.rmse() for c, tr in self.heldout.items()}


def check(experiment) -> dict:
    """Data checks of the plant topics (by topic name, kind and count).

    :func:`kf_board_ros.bag.check.check_experiment` (missing/empty topics, NaN, unsorted,
    duplicate stamps, gaps, outliers); raises DataError (listing every error) when the
    experiment fails. Returns the check summary as a dict (warnings included).
    """
    report = check_experiment(experiment)
    if not report.ok:
        raise DataError('; '.join(line.strip() for line in report.summary().splitlines()))
    return report.to_dict()


def identify(experiment, params0: BoardParams, *,
             calibration: CalibrationResult | None = None,
             total_mass: float | tuple[float, float] | None = None,
             free: Mapping[str, tuple[float, float] | None] | None = None,
             train_fraction: float = 0.7, offsets: Sequence[str] | None = None,
             align_commands: bool = False, **fit_kwargs) -> Identification:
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
        offsets, fit_kwargs: passed to :func:`kf_board_ros.ident.fit.fit`.
    """
    if not (0.3 <= train_fraction <= 1.0):
        raise FitError(f'train_fraction must be in [0.3, 1], got {train_fraction!r}')
    checks = check(experiment)
    data = prepare(experiment, align_commands=align_commands)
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
    total = None
    if total_mass is not None:
        total = float(total_mass[0] if isinstance(total_mass, (tuple, list)) else total_mass)
        if not math.isfinite(total):
            raise FitError(f'total mass must be finite, got {total_mass!r}')
    return Identification(fit=result, heldout=heldout, split=split, data=data, checks=checks,
                          calibration=calibration, total_mass=total)
