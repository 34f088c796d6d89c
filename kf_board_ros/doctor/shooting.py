"""The base fit linearised for the doctor: the fit's residual and Jacobian plus effect columns.

The measurement model (windows, window states, offsets, latency, priors, the residual layout)
is :mod:`kf_board_ros.ident.measurement`, the one the identification fit uses. The fit's
:class:`~kf_board_ros.ident.fit.FitResult` exposes its residual, its layout and its Jacobian
at the solution; the doctor adds what the fit cannot know: the Jacobian column of every
candidate effect (a BoardParams field the base fit held), by forward differences of the same
measurement model at the fit's window states. The score test of a candidate regresses the
residual on its column next to the base parameters' columns. (The fit's weak priors on the
window states are left out of the rows: the projection lets the states move freely, which is
the conservative choice for the score test.)

:class:`WindowSet` is the fit's windows, window states, offsets and noise levels as the doctor
varies them (a line search over an effect's value, stuck window states); :func:`predict_windows`
predicts them with the ident measurement model, a window the simulator cannot integrate
reported as a DiagnosisError.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import numpy as np

from kf_board_ros.doctor.errors import DiagnosisError
from kf_board_ros.ident import measurement as mm
from kf_board_ros.ident.errors import FitError
from kf_board_ros.ident.measurement import CHANNELS, Prediction, PRIOR, Prior, STATE_PRIOR
from kf_board_ros.model.errors import ModelError
from kf_board_ros.model.params import BoardParams

__all__ = ['CHANNELS', 'Linearization', 'linearize', 'predict_windows', 'Prediction', 'PRIOR',
           'residual_vector', 'WindowSet']


@dataclasses.dataclass(frozen=True)
class WindowSet:
    """The shooting windows of a fit: (ws, a, b, we) [s] each, states (nw, 4) physical
    (x1 marker [m], theta encoder [rad], v [m/s], omega [rad/s]) at ws, measurement offsets,
    noise levels."""

    windows: tuple[tuple[float, float, float, float], ...]
    states: np.ndarray
    measurement: Mapping[str, float]
    sigma: Mapping[str, float]

    @classmethod
    def from_fit(cls, result) -> WindowSet:
        """From an ident FitResult."""
        return cls(tuple(tuple(float(v) for v in w) for w in result.shooting),
                   np.asarray(result.window_states, float).copy(), dict(result.measurement),
                   dict(result.sigma))


def predict_windows(data, params: BoardParams, wset: WindowSet, *,
                    states: np.ndarray | None = None, meas: Mapping[str, float] | None = None,
                    rtol: float = 1e-9, with_states: bool = False) -> Prediction:
    """Every window of ``wset`` predicted (:func:`kf_board_ros.ident.measurement.
    predict_windows`), with its states unless ``states`` and offsets unless ``meas``."""
    windows = mm.windows_from_spans(data, wset.windows)
    try:
        return mm.predict_windows(data, params, windows,
                                  wset.states if states is None else states,
                                  wset.measurement if meas is None else meas, rtol=rtol,
                                  with_states=with_states)
    except FitError as err:
        raise DiagnosisError(str(err)) from err


def residual_vector(pred: Prediction, sigma: Mapping[str, float], params: BoardParams,
                    priors: Sequence[Prior]) -> np.ndarray:
    """Whitened residual vector in the fit's layout: the windows' samples, then the priors."""
    return mm.residual(pred, sigma, params, priors)


@dataclasses.dataclass
class Linearization:
    """The base fit linearised: whitened residual r (n,), base Jacobian J (n, nb) with column
    names (per relative change where ``relative``, else per physical unit), effect columns
    (n,) per effect id with their probe steps, channel code per row (index into CHANNELS,
    PRIOR for prior rows), time per row, base prediction."""

    r: np.ndarray
    J: np.ndarray
    names: tuple[str, ...]
    effect_columns: dict[str, np.ndarray]
    effect_steps: dict[str, float]
    channel: np.ndarray
    t: np.ndarray
    prediction: Prediction
    n_params: int
    relative: tuple[bool, ...] = ()

    @property
    def n(self) -> int:
        """Number of residuals."""
        return int(self.r.size)


def _effect_column(data, params: BoardParams, wset: WindowSet, priors: Sequence[Prior],
                   field: str, h: float, r0: np.ndarray, rtol: float) -> np.ndarray:
    """Forward difference of the residual in one BoardParams field (sensor_latency: the
    measurement's time shift), window states held."""
    if field == 'sensor_latency':
        m = dict(wset.measurement)
        m['sensor_latency'] = params.sensor_latency + h
        pred = predict_windows(data, params, wset, meas=m, rtol=rtol)
        return (residual_vector(pred, wset.sigma, params, priors) - r0) / h
    base = params.mu_static if field == 'mu_s' else float(getattr(params, field))
    # a probe the simulator cannot integrate (e.g. a step size underflow in a chattering
    # stick-slip) is tried the other way; failing both, the effect gets no column
    # (screened as not identifiable here) instead of stopping the whole diagnosis
    for step in (h, -h):
        try:
            p2 = params.replace(**{field: base + step})
            pred = predict_windows(data, p2, wset, rtol=rtol)
            return (residual_vector(pred, wset.sigma, p2, priors) - r0) / step
        except (ModelError, DiagnosisError):
            continue
    return np.zeros_like(r0)


def linearize(data, result, priors: Sequence[Prior], base_free: Sequence[str],
              effects: Mapping[str, tuple[str, float]], *, rtol: float = 1e-9
              ) -> Linearization:
    """The base fit's residual and Jacobian (``FitResult.residual`` / ``.jacobian``, the
    window state prior rows left out) and a forward-difference column per effect.

    Args:
        data: ident FitData (the fitted span).
        result: the base fit's FitResult.
        priors: the prior terms the fit used (:func:`kf_board_ros.ident.measurement.priors`).
        base_free: BoardParams fields free in the base fit (the offsets are free too).
        effects: effect id -> (BoardParams field, FD step [physical units]).
        rtol: integrator tolerance of the effect columns' simulations.
    """
    wset = WindowSet.from_fit(result)
    params = result.params
    pred0 = predict_windows(data, params, wset, rtol=rtol, with_states=True)
    r0 = residual_vector(pred0, wset.sigma, params, priors)
    keep = result.layout.channel != STATE_PRIOR
    layout = result.layout.without_state_priors()
    if layout.n != r0.size:
        raise DiagnosisError(f'the fit has {layout.n} residual rows, its windows predict '
                             f'{r0.size}: not the data it was fitted on')
    eff_cols = {eid: _effect_column(data, params, wset, priors, field, h, r0, rtol)
                for eid, (field, h) in effects.items()}
    return Linearization(r=result.residual[keep], J=result.jacobian[keep],
                         names=tuple(result.columns), effect_columns=eff_cols,
                         effect_steps={eid: h for eid, (_, h) in effects.items()},
                         channel=layout.channel, t=layout.t, prediction=pred0,
                         n_params=len(base_free) + 3 + 4 * len(wset.windows),
                         relative=tuple(result.relative))
