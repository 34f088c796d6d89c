"""The model doctor: what the base model gets wrong, which physical effect causes it, the gain.

Steps (research notes Sec. 3-4):

1. **Base fit** on the training span (the first 1 - ``holdout`` of the recording), as
   ``identify`` does: kf_board_ros.ident.fit with M, m, the torque (``torque`` for a constant
   command, ``torque_gain`` for a staircase) and mu free, the calibration / weighed-mass priors
   when given, the noise levels estimated from the data (third differences) and kept fixed, so
   that the residual can be compared with the noise.
2. **Misfit beyond noise?** chi-square excess of the whitened residual, Ljung-Box whiteness per
   channel, prior residuals (diagnostics.py). If not: ``discrepancy_detected`` false, no cause.
3. **Screen** every candidate effect (effects.py) by a score (Lagrange-multiplier) test from the
   base fit alone: the residual regressed on the effect's Jacobian column after projecting out
   the base columns (all base parameters, offsets and every window's initial state):
   LM = (j_perp . r)^2 / (j_perp . j_perp) / s^2, one-sided effects only in their physical
   direction. The same projection measures **identifiability at this operating point**: if the
   effect at its smallest plausible magnitude changes the residual by less than
   ``detect_min`` (in chi-square units) once the base parameters have absorbed what they can,
   the data cannot reveal it -- it is reported as confounded with that base change (the
   regression coefficients name it) together with the experiment that separates it, and it is
   never named as the cause unless its score is strong (``lm_strong``: the data then show the
   small part of it the base parameters cannot absorb).
4. **Refit** the strongest ``top_k`` candidates with their parameter free, compare by BIC
   (likelihood ratio with the known noise) and by the RMSE of the board position on the held-out
   tail the fits never saw (free-run prediction from the end of the training span). The cause is
   the candidate with the best BIC among those with a significant BIC gain and a held-out gain;
   otherwise ``unexplained``, with a description of the residual.
5. **Extend**: the fitted extension as BoardParams (a parameters file the simulator runs) and
   the gain 1 - RMSE_extended / RMSE_base of the held-out board position.
"""
from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping, Sequence

import numpy as np

from kf_board_ros.doctor.diagnostics import Diagnostics, describe_unexplained, diagnose_residuals
from kf_board_ros.doctor.effects import CANDIDATES, Effect
from kf_board_ros.doctor.errors import DiagnosisError
from kf_board_ros.doctor.shooting import (CHANNELS, Linearization, linearize, predict_windows,
                                          residual_vector, WindowSet)
from kf_board_ros.ident.data import FitData, noise_estimate, prepare
from kf_board_ros.ident.errors import IdentError
from kf_board_ros.ident.fit import FitResult, default_free, fit, score
from kf_board_ros.ident import measurement as mm
from kf_board_ros.ident.measurement import Prediction, Prior, priors as prior_terms
from kf_board_ros.ident.report import encoder_resolution
from kf_board_ros.model.errors import ModelError
from kf_board_ros.model.params import BoardParams

_STAIRCASE_TEXT = ('takes at other operating points (a torque staircase up to higher crank '
                   'speeds: the effects then act with different weights, and the normal force '
                   'varies more within a cycle)')
_WIDER_TEXT = ('takes at other operating points than this staircase (levels beyond its range, '
               'up to higher crank speeds: the effects then act with different weights, and '
               'the normal force varies more within a cycle)')
_REVERSED_TEXT = ('a take with the board turned around (heading reversed): a floor slope turns '
                  'with the floor and changes sign in the board frame, a direction-dependent '
                  'friction turns with the board and does not')
_HEADING_PAIR = frozenset({'floor_slope', 'direction_dependent_friction'})
_NEEDS_TEXT = {'staircase': 'a torque staircase (several command levels, e.g. 4 steps of 2-3 s)',
               'calibration': 'pulley calibration takes (paper Eq. 20-21, two or more hanging '
                              'masses: the inertial mass M + m + wheels)',
               'total_mass': 'the board weighed (the gravitational mass M + m)'}


def separating_experiment(effects: Sequence[str], have: Mapping[str, bool]) -> str:
    """The experiment that separates ``effects`` (one confounded effect, or the effects of a
    tie) given what this recording already has (``have``: 'staircase', 'calibration',
    'total_mass', 'turned_around' -> bool): never a staircase for a take that already is one,
    never the board turned around for takes that already have both headings."""
    if _HEADING_PAIR <= set(effects) and not have.get('turned_around'):
        return _REVERSED_TEXT
    if len(effects) > 1:
        return _WIDER_TEXT if have.get('staircase') else _STAIRCASE_TEXT
    e = CANDIDATES[effects[0]]
    missing = [n for n in e.needs if not have.get(n)]
    if missing:
        return ' plus '.join(_NEEDS_TEXT.get(n, n) for n in missing)
    if e.needs or have.get('staircase'):
        # everything its separating experiment asks for is here already
        return _WIDER_TEXT
    return e.experiment


@dataclasses.dataclass(frozen=True)
class DoctorConfig:
    """Settings of a diagnosis (defaults tuned on synthetic data, see docs/doctor.md).

    holdout: fraction of the recording kept for the held-out test (the tail).
    window: shooting window [s]; rtol: integrator tolerance of the fits; max_nfev /
    refit_nfev: iteration limits of the base fit / the refits; workers: threads.
    top_k: candidates refitted; lm_min: score statistic needed to refit a candidate;
    always_refit: refitted whatever their screening says (threshold effects);
    detect_min: chi-square change a plausible instance must cause to be identifiable here;
    explained_min: fraction of an effect's Jacobian column outside the span of the base
    columns below which it is confounded, unless its score exceeds lm_strong (the data then
    do show the part the base parameters cannot absorb); tie_bic, tie_fraction: two refitted
    effects whose BIC differ by less than max(tie_bic, tie_fraction x the cause's BIC gain)
    explain the data equally (reported as such);
    bic_min: BIC improvement needed to name a cause; gain_min: held-out gain needed;
    heldout_tolerance: a free run whose held-out RMSE of a channel is this much (relative) and
    one noise sd worse than the base's counts as worse beyond noise (compare_heldout);
    contender_fraction: refits whose BIC is within this fraction of the best BIC's gain compete
    on the held-out error (1.0: every refit that passes bic_min and gain_min), and one that
    predicts the held-out span better by ``heldout_decides`` (relative RMSE) wins;
    z_max, lb_alpha, prior_max: thresholds of the misfit test (diagnostics.Diagnostics);
    noise_z: a held-out chi-square change of a channel counts as beyond noise above noise_z
    sd of its chi-square (sqrt(2 n)); see :func:`compare_heldout`;
    second_k: other refitted effects tried jointly with the cause when the extended model
    still misfits beyond noise (the second stage);
    refine_warmup: the first pass of the refit of a threshold effect's refinement (static
    friction's Stribeck law; not the quadratic drag) with windows this
    short [s] over the whole training span: the likelihood of a slow static-to-kinetic
    transition is rugged over 1.5 s windows (the start that reaches the truth's cost with the
    pass ended at 33 times it without).
    floor_ratio, probe_nfev: static friction's spread starts (stick phases dominating) are
    probed with probe_nfev evaluations each, the best fitted again in full, and they end at
    the first fit at the noise: RSS within floor_ratio times its number of residuals and the
    misfit test passed (on a strong static truth the truth's own parameters gave RSS 1.10 n;
    the starts that missed the basin stayed at the base fit's 62 n; at 10 evaluations the
    starts that reached it ranked 6th and 7th of 7, at 20 first and second, but in the
    reverse order of their full fits: probe_keep, the probes within this factor of the best
    one are fitted in full; the others were 14 times the best or more).
    restart_ratio: a base fit whose RSS exceeds this many times the number of residuals is
    redone with the identification fit's warm-up pass (robust start).
    hopeless_ratio: a base fit whose RSS still exceeds this many times the number of residuals
    (residuals ~30 sd on average) cannot follow the recording at all: the effects are still
    screened and refitted, but a cause is named only when it passes the held-out rule AND its
    extended model leaves no misfit beyond noise (:func:`hopeless_gate`); else 'unexplained'.
    (The command-proportional motor law misfits a staircase take at RSS/n ~1600 in the base
    model.) A strong hidden effect usually gives RSS/n of tens, far below this.
    """

    holdout: float = 0.3
    window: float = 1.5
    rtol: float = 1e-7
    max_nfev: int = 40
    refit_nfev: int = 40
    workers: int = 2
    top_k: int = 3
    lm_min: float = 15.0
    detect_min: float = 25.0
    explained_min: float = 0.03
    lm_strong: float = 150.0
    tie_bic: float = 10.0
    tie_fraction: float = 0.01
    always_refit: tuple[str, ...] = ('static_friction',)
    contender_fraction: float = 1.0
    heldout_decides: float = 0.1
    heldout_tolerance: float = 0.25
    restart_ratio: float = 25.0
    floor_ratio: float = 1.2
    probe_nfev: int = 20
    probe_keep: float = 2.0
    refine_warmup: float = 0.4
    hopeless_ratio: float = 1000.0
    bic_min: float = 10.0
    gain_min: float = 0.02
    noise_z: float = 3.0
    second_k: int = 1
    z_max: float = 5.0
    lb_alpha: float = 1e-4
    prior_max: float = 4.0


@dataclasses.dataclass
class Screen:
    """Score-test screening of one effect at the base fit.

    lm: score statistic; delta: the one-step estimate of the effect parameter change;
    explained_fraction: |j_perp| / |j| (0: fully absorbed by the base parameters);
    detectability: chi-square change of a smallest plausible instance after absorption;
    confounded: (nearly) in the span of the base columns at this operating point (explained
    fraction or detectability below the thresholds); eligible: may be refitted and named (not
    confounded, or a score so strong that the data do show the part the base cannot absorb);
    absorbed_by: base-parameter changes that imitate a smallest plausible instance (physical
    units).
    """

    effect: str
    lm: float
    delta: float
    explained_fraction: float
    detectability: float
    confounded: bool
    absorbed_by: dict[str, float]
    eligible: bool = True

    def as_dict(self) -> dict:
        """Plain dict."""
        return dataclasses.asdict(self)


@dataclasses.dataclass
class Refit:
    """One candidate refitted: its FitResult, parameters, BIC change, held-out RMSE of the
    board's free run, and the held-out chi-square with the windows' states re-estimated."""

    effect: str
    result: FitResult
    params: BoardParams
    value: float
    delta_bic: float
    lr: float
    heldout_rmse_m: float
    heldout_windowed: float = math.nan
    heldout: Heldout | None = None
    channels: dict | None = None
    effects: tuple[str, ...] = ()

    @property
    def credible_heldout(self) -> bool:
        """Improves the held-out prediction beyond noise on one channel, worsens none."""
        ch = self.channels or {}
        return any(v['improved'] for v in ch.values()) and \
            not any(v['worsened'] for v in ch.values())


@dataclasses.dataclass
class Heldout:
    """Held-out tests of one model: the free run's RMSE per channel (from the end of the
    training span), and with only the windows' states refitted, the chi-square per channel
    (whitened), its samples, and the whole tail's chi-square excess over the noise in sd
    (``excess``: (RSS - dof) / sqrt(2 dof), dof = samples - fitted states and offsets)."""

    free_rmse: dict[str, float]
    windowed_chi2: dict[str, float]
    windowed_n: dict[str, int]
    excess: float
    #: whitened windowed predictions per channel (yhat / sigma, the tail's samples in order):
    #: two models' predictions on the same samples give the paired noise of a chi-square change
    windowed_yhat: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    #: a joint recording: the free run's RMSE per channel of each take (take order)
    free_takes: list[dict[str, float]] = dataclasses.field(default_factory=list)

    @property
    def windowed_total(self) -> float:
        """Chi-square of the tail, windows refitted (inf when it could not be computed)."""
        v = sum(self.windowed_chi2.values())
        return v if self.windowed_chi2 else math.inf


@dataclasses.dataclass
class Diagnosis:
    """Everything the doctor found (see :meth:`report` for the JSON contract)."""

    discrepancy_detected: bool
    cause: str | None
    reasons: list[str]
    base: FitResult
    base_params: BoardParams
    base_heldout_rmse_m: float
    extended: Refit | None
    refits: list[Refit]
    screens: list[Screen]
    diagnostics: Diagnostics
    description: str | None
    recommendations: list[dict]
    data: FitData
    train: FitData
    t_split: float
    timings: dict[str, float]
    inputs: dict
    ties: list[str] = dataclasses.field(default_factory=list)
    prediction: Prediction | None = None
    base_heldout: Heldout | None = None
    remaining: bool | None = None
    remaining_description: str | None = None
    remaining_tests: dict | None = None
    second_stage: dict | None = None

    @property
    def channel_gains(self) -> dict[str, float] | None:
        """1 - extended / base held-out free-run RMSE per channel (None without a cause)."""
        if self.extended is None or self.extended.heldout is None or self.base_heldout is None:
            return None
        b, e = self.base_heldout.free_rmse, self.extended.heldout.free_rmse
        return {c: (1.0 - e[c] / b[c] if b.get(c, 0) > 0 else None) for c in CHANNELS}

    @property
    def gain(self) -> float | None:
        """1 - extended / baseline held-out RMSE of the board position (None without cause)."""
        if self.extended is None or not (self.base_heldout_rmse_m > 0):
            return None
        return 1.0 - self.extended.heldout_rmse_m / self.base_heldout_rmse_m

    @property
    def confounded(self) -> list[Screen]:
        """Effects this recording cannot reveal (absorbed by base parameters)."""
        return [s for s in self.screens if s.confounded and _reported(s.effect) != self.cause]

    def takes_report(self) -> list[dict]:
        """Per take of a joint recording: its source, heading (and where from), yaw, span,
        split, the in-sample RMSE per channel of the base and extended fits on its training
        span, and the held-out free-run RMSE per channel of both on its tail."""
        splits = self.inputs.get('take_splits') or []
        ext = self.extended
        out = []
        for k, take in enumerate(self.data.takes):
            d = take.as_dict()
            d['t_split_s'] = splits[k][1] if k < len(splits) else None
            d['fit_rmse'] = {'baseline': _take_fit_rmse(self.base, self.data, k),
                             'extended': (_take_fit_rmse(ext.result, self.data, k)
                                          if ext is not None else None)}

            def ho(h):
                return h.free_takes[k] if h is not None and k < len(h.free_takes) else None
            base_ho = ho(self.base_heldout) or (self.inputs.get('base_heldout_takes')
                                                or [None] * (k + 1))[k]
            d['heldout_rmse'] = {'baseline': base_ho,
                                 'extended': ho(ext.heldout) if ext is not None else None}
            out.append(d)
        return out

    def report(self) -> dict:
        """The report.json content (interfaces.md) plus confounded, recommendations, details."""
        ext = None
        if self.extended is not None:
            ext = {'effect': _reported(self.extended.effect),
                   'form': CANDIDATES[self.extended.effect].form,
                   'candidate': self.extended.effect,
                   'params': _report_params(self.extended.params, self.extended.result,
                                            *(self.extended.effects
                                              or (self.extended.effect,))),
                   'heldout_rmse_m': self.extended.heldout_rmse_m}
        ranking = [{'effect': _reported(rf.effect), 'form': CANDIDATES[rf.effect].form,
                    'candidate': rf.effect,
                    'params': _report_params(rf.params, rf.result, rf.effect),
                    'delta_bic': rf.delta_bic, 'heldout_rmse_m': rf.heldout_rmse_m,
                    'likelihood_ratio': rf.lr,
                    'heldout_windowed_chi2': rf.heldout_windowed,
                    'heldout_credible': rf.credible_heldout,
                    'heldout_gain': (1.0 - rf.heldout_rmse_m / self.base_heldout_rmse_m
                                     if self.base_heldout_rmse_m > 0 else None)}
                   for rf in sorted(self.refits, key=lambda x: x.delta_bic)]
        # the separating experiments as recommended for this recording (what it already has
        # is not advised again)
        separating = {r['effect']: r['experiment'] for r in self.recommendations
                      if not r['why'].endswith('equivalent here')}
        return _jsonable({
            'discrepancy_detected': self.discrepancy_detected,
            'cause': self.cause,
            'baseline': {'params': _report_params(self.base_params, self.base),
                         'heldout_rmse_m': self.base_heldout_rmse_m},
            'extended': ext,
            'gain': self.gain,
            'channel_gains': self.channel_gains,
            'remaining_discrepancy': self.remaining,
            'remaining_description': self.remaining_description,
            'remaining_tests': self.remaining_tests,
            'second_stage': self.second_stage,
            'second_cause': (_reported(self.second_stage['effects'][1]) if self.second_stage
                             and self.second_stage.get('accepted') else None),
            'heldout_tests': ({rf.effect: rf.channels for rf in self.refits}
                              if self.refits else {}),
            'ranking': ranking,
            'confounded': [{'effect': s.effect, 'absorbed_by': s.absorbed_by,
                            'detectability': s.detectability,
                            'explained_fraction': s.explained_fraction,
                            'description': CANDIDATES[s.effect].absorbed_by,
                            'experiment': separating.get(s.effect,
                                                         CANDIDATES[s.effect].experiment)}
                           for s in self.confounded],
            'equally_explained_by': self.ties,
            'recommendations': self.recommendations,
            'reasons': self.reasons,
            'unexplained_description': self.description,
            'screening': [s.as_dict() for s in sorted(self.screens, key=lambda s: -s.lm)],
            'diagnostics': self.diagnostics.as_dict(),
            'heldout': {'t_split_s': self.t_split, 'fraction': self.inputs.get('holdout')},
            **({'takes': self.takes_report()} if len(self.data.takes) > 1 else {}),
            'inputs': self.inputs,
            'timings_s': self.timings,
        })


def _reported(candidate: str) -> str:
    """The interfaces.md effect id a candidate is named by (a law's family: the motor's
    command-proportional law is motor_torque_speed)."""
    e = CANDIDATES.get(candidate)
    return candidate if e is None else e.reported_id


def hopeless_gate(best: Refit | None, remaining: bool, rss: float, n_residuals: int,
                  cfg: DoctorConfig) -> tuple[Refit | None, str | None]:
    """The cause after the hopeless-base-fit gate, and the reason when it withdraws one.

    A base fit with RSS > hopeless_ratio x n_residuals cannot follow the recording at all;
    an extension of it is trusted only when it passes the held-out rule (``best`` is one that
    did) AND leaves no misfit beyond noise (``remaining`` False): the effect then explains
    the whole recording. Otherwise no cause ('unexplained', remaining discrepancy said)."""
    if not rss > cfg.hopeless_ratio * n_residuals or (best is not None and not remaining):
        return best, None
    if best is None:
        return None, (f'the base model cannot follow this recording at all (RSS {rss:.3g} '
                      f'for {n_residuals} residuals, also after a robust restart) and no '
                      'extension passes the held-out rule: check the recording and the '
                      'parameters file')
    return None, (f'the base model cannot follow this recording at all (RSS {rss:.3g} for '
                  f'{n_residuals} residuals, also after a robust restart) and the best '
                  f'extension ({_reported(best.effect)}) still misfits beyond noise: not '
                  'named; check the recording and the parameters file')


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    return obj


def _take_fit_rmse(result, data: FitData, k: int) -> dict[str, float | None]:
    """In-sample RMSE per channel of a fit over take k's samples (None: none there)."""
    out = {}
    for c in CHANNELS:
        tr = result.train[c]
        sel = mm.take_indices(data, tr.t) == k
        out[c] = float(np.sqrt(np.mean((tr.yhat[sel] - tr.y[sel]) ** 2))) if sel.any() \
            else None
    return out


def _report_params(p: BoardParams, result, *effects: str) -> dict[str, float]:
    out = {'M': p.M, 'm': p.m, 'u': float(getattr(result, 'u', p.torque_gain * p.torque)),
           'mu': p.mu, 'torque': p.torque, 'torque_gain': p.torque_gain}
    for effect in effects:
        e = CANDIDATES[effect]
        if e.refines is not None:
            parent = CANDIDATES[e.refines]
            out[parent.param] = parent.value(p)
        out[e.param] = e.value(p)
    return out


def _sigma(data: FitData) -> dict[str, float]:
    """Measurement noise per channel, estimated from the data.

    A quantised encoder is smooth between its steps, so its high-frequency estimate can be far
    below what it can resolve; its noise is at least the quantisation's, step / sqrt(12).
    """
    quantum = encoder_resolution(data.theta) / math.sqrt(12.0)
    return {'x1': noise_estimate(data.tb, data.x1, 2e-5),
            'slider_x': noise_estimate(data.ts, data.sx, 2e-5),
            'slider_z': noise_estimate(data.ts, data.sz, 2e-5),
            'theta': max(noise_estimate(data.te, data.theta, 1e-4), quantum)}


def _with_latency(result) -> BoardParams:
    """The fit's params with its sensor latency (the fit keeps it as a measurement shift)."""
    tau = float(result.measurement.get('sensor_latency', result.params.sensor_latency))
    return result.params.replace(sensor_latency=tau)


def _heldout(result, data: FitData) -> float:
    try:
        return float(score(result, data)['rmse']['x1'])
    except (IdentError, ModelError) as err:
        raise DiagnosisError(f'held-out prediction failed: {err}') from err


def _heldout_windowed(params: BoardParams, tail: FitData,
                      sigma: Mapping[str, float], cfg: DoctorConfig
                      ) -> tuple[dict[str, float], dict[str, int], float,
                                 dict[str, np.ndarray]]:
    """Chi-square of the held-out tail with the model fixed at ``params`` and only each
    shooting window's initial state (and the marker/encoder offsets) fitted: how well the
    model's dynamics follow data no fit saw, without the free run's drift (a crank phase or
    board speed error that grows over seconds). Returns (chi-square per channel, samples per
    channel, excess of the whole tail over the noise in sd, whitened predictions per
    channel); empty dicts and inf when it cannot be computed (no ``tail``)."""
    if tail is None:
        return {}, {}, math.inf, {}
    try:
        res = fit(tail, params, free={}, sigma=dict(sigma), window=cfg.window,
                  warmup_window=None, rtol=cfg.rtol, max_nfev=cfg.refit_nfev, workers=cfg.workers)
    except (IdentError, ModelError, np.linalg.LinAlgError, ValueError):
        return {}, {}, math.inf, {}
    chi2, n, yhat = {}, {}, {}
    for c in CHANNELS:
        tr = res.train[c]
        chi2[c] = float(np.sum(((tr.yhat - tr.y) / sigma[c]) ** 2))
        n[c] = int(tr.y.size)
        yhat[c] = np.asarray(tr.yhat, dtype=float) / sigma[c]
    dof = max(res.n_data - res.n_params, 1)
    return chi2, n, (float(res.rss) - dof) / math.sqrt(2.0 * dof), yhat


def _free_runs(result, data: FitData) -> tuple[dict[str, float], list[dict[str, float]]]:
    """Held-out free-run RMSE per channel (all takes pooled) and per take (joint recording;
    else empty)."""
    try:
        sc = score(result, data)
    except (IdentError, ModelError) as err:
        raise DiagnosisError(f'held-out prediction failed: {err}') from err
    free = {c: float(v) for c, v in sc['rmse'].items()}
    return free, [{c: float(v) for c, v in t['rmse'].items()} for t in sc.get('takes', [])]


def heldout_tests(result, params: BoardParams, data: FitData, tail: FitData,
                  sigma: Mapping[str, float], cfg: DoctorConfig) -> Heldout:
    """The free run (over ``data`` from the end of the fitted span, of each take in a joint
    recording) and the windowed test (on ``tail``) of a fitted model on the held-out data."""
    free, takes = _free_runs(result, data)
    chi2, n, excess, yhat = _heldout_windowed(params, tail, sigma, cfg)
    return Heldout(free, chi2, n, excess, yhat, takes)


def chi2_change_sd(base: Heldout, ext: Heldout, channel: str) -> float:
    """The noise sd of the windowed chi-square change of ``channel`` from ``base`` to ``ext``.

    Both models predict the same held-out samples, so their chi-squares share one noise
    realisation: with d = (yhat_ext - yhat_base) / sigma per sample, chi2_base - chi2_ext =
    sum(2 r d - d^2) for the base's whitened residual r, whose noise part has sd 2 |d| (paired
    test). The unpaired sd of one chi-square, sqrt(2 n), is far larger (it counts the noise
    both share: a 4 ms latency, 57 of 407 on slider_x, was 'same' against it) and is the
    bound used where the predictions are not comparable (missing, or other samples).
    """
    unpaired = math.sqrt(2.0 * max(base.windowed_n.get(channel, 1), 1))
    yb, ye = base.windowed_yhat.get(channel), ext.windowed_yhat.get(channel)
    if yb is None or ye is None or yb.shape != ye.shape or yb.size == 0:
        return unpaired
    paired = 2.0 * float(np.sqrt(np.sum((ye - yb) ** 2)))
    return min(paired, unpaired)


def compare_heldout(base: Heldout, ext: Heldout, sigma: Mapping[str, float],
                    cfg: DoctorConfig) -> dict[str, dict]:
    """Per channel: does ``ext`` predict the held-out data better / worse than ``base``
    beyond the noise?

    Windowed test (windows' states refitted on the tail): the chi-square changes by more than
    noise_z sd of that change (:func:`chi2_change_sd`: paired, both models on the same samples)
    and by more than gain_min relative.
    Free run: the RMSE changes by more than the channel's noise sd, and by gain_min (better) or
    heldout_tolerance (worse) relative (a free run drifts: small relative changes are luck).
    A channel is better if the windowed test says so, or the free run does and the windowed
    test does not say worse; worse if the windowed test says so, or the free run does and the
    windowed test does not say better.
    A windowed test that could not be computed for ``ext`` (but could for ``base``) counts as
    worse: an extension is not credited with what could not be checked.
    """
    out = {}
    for c in CHANNELS:
        fb, fe = base.free_rmse.get(c, math.nan), ext.free_rmse.get(c, math.nan)
        sig = float(sigma[c])
        f_imp = bool(fe < (1.0 - cfg.gain_min) * fb and fb - fe > sig)
        f_wor = bool(not fe <= max((1.0 + cfg.heldout_tolerance) * fb, fb + sig))
        wb, we = base.windowed_chi2.get(c), ext.windowed_chi2.get(c)
        w_imp = w_wor = False
        w_gain = None
        if wb is not None:
            if we is None:
                w_wor = True
            else:
                noise = cfg.noise_z * chi2_change_sd(base, ext, c)
                w_imp = bool(wb - we > noise and we < (1.0 - cfg.gain_min) * wb)
                w_wor = bool(we - wb > noise and we > (1.0 + cfg.gain_min) * wb)
                w_gain = 1.0 - we / wb if wb > 0 else None
        # the windowed test decides where it is clear: a free run over seconds of stick-slip
        # drifts with any small error of the stick timing (a Stribeck static friction refit:
        # windowed chi-square 2798 vs 12593, free run 7.6 vs 1.6 mm), so it vetoes only a
        # channel the windowed test does not find better (issue 11.2's refit: free run 38 %
        # worse, named on a small windowed gain)
        out[c] = {'free_run_gain': 1.0 - fe / fb if fb > 0 else None, 'windowed_gain': w_gain,
                  'improved': w_imp or (f_imp and not w_wor),
                  'worsened': w_wor or (f_wor and not w_imp),
                  'free_run': {'improved': f_imp, 'worsened': f_wor},
                  'windowed': {'improved': w_imp, 'worsened': w_wor}}
    return out


def residual_tests(result, params: BoardParams, train: FitData, priors: Sequence[Prior],
                   cfg: DoctorConfig) -> tuple[Diagnostics, bool, list[str]]:
    """The misfit test of the base fit (diagnostics.Diagnostics.detected) applied to another
    fit: its in-sample residual against the noise. Returns (statistics, beyond noise?,
    reasons)."""
    wset = WindowSet.from_fit(result)
    meas = dict(wset.measurement)
    try:
        pred = predict_windows(train, params, wset, meas=meas, rtol=cfg.rtol,
                               with_states=True)
    except (ModelError, DiagnosisError) as err:
        return None, True, [f'the extended model could not be simulated: {err}']
    r = residual_vector(pred, wset.sigma, params, priors)
    layout = pred.layout(len(priors))
    lin = Linearization(r=r, J=np.zeros((r.size, 0)), names=(), effect_columns={},
                        effect_steps={}, channel=layout.channel, t=layout.t, prediction=pred,
                        n_params=int(result.n_params))
    d = diagnose_residuals(lin, train)
    detected, reasons = d.detected(z_max=cfg.z_max, lb_alpha=cfg.lb_alpha,
                                   prior_max=cfg.prior_max)
    return d, detected, reasons


def _absorbed(lin: Linearization, j: np.ndarray, base_names: Sequence[str], step: float,
              delta_plausible: float, params: BoardParams) -> dict[str, float]:
    """Base-parameter changes that best imitate delta_plausible of the effect."""
    beta, *_ = np.linalg.lstsq(lin.J, j, rcond=None)
    out = {}
    for i, name in enumerate(lin.names):
        if name.startswith('window'):
            continue
        c = float(beta[i]) * delta_plausible
        if lin.relative[i]:  # columns per relative change (log-fitted parameters)
            value = params.mu_static if name == 'mu_s' else float(getattr(params, name))
            c *= max(abs(value), 1e-3)
        out[name] = c
    return out


def screen(lin: Linearization, params: BoardParams, base_names: Sequence[str],
           effects: Mapping[str, Effect], detect_min: float, explained_min: float,
           lm_strong: float = math.inf) -> list[Screen]:
    """Score test and identifiability of every effect at the base fit."""
    q, _ = np.linalg.qr(lin.J)
    r = lin.r
    rperp = r - q @ (q.T @ r)
    dof = max(lin.n - lin.J.shape[1], 1)
    s2 = max(float(rperp @ rperp) / dof, 1e-12)
    out = []
    for eid, e in effects.items():
        j = lin.effect_columns[eid]
        jp = j - q @ (q.T @ j)
        jj = float(jp @ jp)
        nj = float(np.linalg.norm(j))
        lo = e.plausible[0] * (params.mu if e.param == 'mu_s' else 1.0)
        if jj <= 0.0 or nj == 0.0:
            out.append(Screen(eid, 0.0, 0.0, 0.0, 0.0, True, {}, eligible=False))
            continue
        delta = -float(jp @ rperp) / jj
        lm = float(jp @ rperp) ** 2 / jj / s2
        if e.one_sided and delta < 0:
            lm = 0.0
        det = lo * lo * jj
        frac = math.sqrt(jj) / nj
        absorbed = _absorbed(lin, j, base_names, lin.effect_steps[eid], lo, params)
        confounded = det < detect_min or frac < explained_min
        out.append(Screen(eid, lm, delta, frac, det, confounded, absorbed,
                          eligible=not confounded or lm >= lm_strong))
    return out


def _effect_free(e: Effect, params: BoardParams) -> dict[str, tuple[float, float]]:
    """The parameters a refit of ``e`` frees beside the base ones, with their bounds (a
    refinement frees the parameter of the candidate it refines too: the Stribeck law needs
    mu_s > mu)."""
    out = {}
    if e.refines is not None:
        parent = CANDIDATES[e.refines]
        out[parent.param] = parent.fit_bounds(params)
    out[e.param] = e.fit_bounds(params)
    return out


def _line_search(e: Effect, base, s: Screen, train: FitData, wset: WindowSet,
                 priors: Sequence[Prior], rtol: float) -> tuple[float, float]:
    """Start value of the effect parameter for its refit: the best residual over a grid of
    plausible magnitudes (both signs where physical) and the score-test step, with the base
    parameters and window states held (static friction: with mu lowered too). Returns
    (value, rss there, mu there)."""
    p = base.params
    lo_b, hi_b = e.fit_bounds(p)
    tau0 = float(base.measurement.get('sensor_latency', 0.0))
    null = tau0 if e.param == 'sensor_latency' else e.null_value(p)
    lo, hi = e.plausible
    mags = [0.5 * lo, lo, 0.5 * (lo + hi), hi, 2.0 * hi]
    wsets = [wset]
    if e.param == 'mu_s':
        # the base fit has raised mu to imitate the stick phases: try a lower kinetic part too,
        # and where stick phases dominate (mu_s up to ~3 mu_k: the base mu then sits near
        # mu_s) a kinetic part far below the base mu with mu_s near it
        values = [(mk, mk * (1.0 + m)) for mk in (p.mu, p.mu * (1 - 0.5 * lo), p.mu * (1 - lo))
                  for m in mags]
        values += [(p.mu / k, p.mu * f) for k in (1.5, 2.2, 3.0) for f in (0.9, 1.0, 1.2)]
        stuck = _stuck_states(train, wset)
        if stuck is not None:
            wsets.append(stuck)
    else:
        signs = (1.0,) if e.one_sided else (1.0, -1.0)
        values = [null + sg * m for m in mags for sg in signs] + [null + s.delta]
    best = (null, math.inf, p.mu)
    for v in values:
        mk = p.mu
        if e.param == 'mu_s':
            mk, v = v
        else:
            v = min(max(v, lo_b + 1e-3 * (hi_b - lo_b)), hi_b - 1e-3 * (hi_b - lo_b))
        meas = dict(wset.measurement)
        try:
            if e.param == 'sensor_latency':
                meas['sensor_latency'] = v
                q = p
            elif e.param == 'mu_s':
                q = p.replace(mu=mk, mu_s=max(v, mk))
            else:
                q = p.replace(**{e.param: v})
        except ModelError:
            continue
        for ws in wsets:
            try:
                pred = predict_windows(train, q, ws, meas=meas, rtol=rtol)
            except (ModelError, DiagnosisError):
                continue
            r = residual_vector(pred, ws.sigma, q, priors)
            rss = float(r @ r)
            if rss < best[1]:
                best = (v, rss, mk)
    return best


def _stuck_states(train: FitData, wset: WindowSet, half: float = 0.04,
                  v_stuck: float = 3e-3) -> WindowSet | None:
    """The base fit's window states with the board velocity taken from the data (a line
    through the board samples within +-half [s] of the window start) and set to exactly 0
    where the board is stuck there (|v| < v_stuck [m/s]): windows that start in a stick phase
    start stuck. The base fit's states suit the base model, which has no stick phases; a
    static friction judged with them looks worse than it is. None if nothing changes."""
    states = wset.states.copy()
    changed = False
    for k, w in enumerate(wset.windows):
        sel = np.abs(train.tb - w[0]) <= half
        if np.count_nonzero(sel) < 4:
            continue
        v = float(np.polyfit(train.tb[sel] - w[0], train.x1[sel], 1)[0])
        states[k, 2] = 0.0 if abs(v) < v_stuck else v
        changed = True
    if not changed:
        return None
    return dataclasses.replace(wset, states=states)


def _starts(e: Effect, p: BoardParams, value: float, mu: float) -> list[tuple[float, float]]:
    """Starting points (effect value, mu) of a refit: the line search's, and the middle of the
    plausible range on the same side of the null value unless the line search is already
    near it. The line search holds the base fit's window states, which suit the base model:
    where the effect changes the motion qualitatively (static friction: stick phases the base
    model has not) its best value there can lie far from the refit's basin."""
    lo, hi = e.plausible
    mid = p.mu * (1.0 + 0.5 * (lo + hi)) if e.param == 'mu_s' else _mid_plausible(e, p, value)
    starts = [(value, mu)]
    if abs(mid - value) > 0.25 * (hi - lo) * (p.mu if e.param == 'mu_s' else 1.0):
        starts.append((mid, p.mu))
    return starts


#: (mu_k, mu_s) / the base fit's mu of the refit starts where stick phases dominate. The base
#: fit imitates long stick phases in two ways: with mu raised to near mu_s (mu_s ~ 2-3 mu_k:
#: the first four) or with mu near mu_k and the stick windows bent into the window states
#: (mu_s ~ 1.5-1.8 mu_k, the lab's static friction: the last three). The likelihood is rugged
#: there (every window's state can sit in a stick or a slip basin): on a lab recording with
#: mu_s = 1.7 mu_k the refits from the first four ended at costs 2.4e4-6.2e4, from (0.85, 1.5)
#: at 9.2e3 (the truth's own parameters: 3.6e4, windows refitted)
STUCK_STARTS = ((1 / 2.5, 0.9), (1 / 1.8, 1.1), (1 / 3.0, 1.0), (1 / 2.0, 1.2),
                (0.85, 1.5), (1.0, 1.4), (0.95, 1.7))


#: a base fit whose mu is below this fraction of the parameters file's has dropped the friction
#: (it imitates the stick phases with the masses and the window states instead)
MU_COLLAPSED = 0.25


def _stuck_starts(base, params0: BoardParams, base_free: Mapping) -> list[dict[str, float]]:
    """Static-friction refit starts spread over the plausible range where stick phases
    dominate: (mu_k, mu_s) = (a, b) x the base mu for (a, b) in STUCK_STARTS (the base fit
    raises mu to near mu_s to imitate long stick phases), masses and torque from the
    parameters file (the base fit bends them too), offsets from the base fit. On a strong
    static truth (mu_s = 2.8 mu_k) the refit's basin is narrow: from the base fit's values it
    ended at 160 times the truth's cost, from two of four such starts at the truth's.

    A base fit can also drop the friction (mu at its bound, the stick phases imitated by the
    masses and the window states: mu < MU_COLLAPSED x the parameters file's): the spread is
    then around the parameters file's mu. On a strong static truth (alt_truth strong_static,
    mu_k 0.074, mu_s 2.8 mu_k, base mu 1e-4) all seven starts around the base mu stayed at the
    base fit's cost, four of seven around the file's mu (0.15) reached the truth's."""
    out = []
    mu_b = base.params.mu
    if mu_b < MU_COLLAPSED * params0.mu:
        mu_b = params0.mu
    for a, b in STUCK_STARTS:
        st = dict(base.values)
        for name in base_free:
            if name not in ('mu', 'mu_s'):
                st[name] = float(getattr(params0, name))
        st['mu'] = a * mu_b
        st['mu_s'] = b * mu_b
        out.append(st)
    return out


def _params_file_start(e: Effect, base, params0: BoardParams, base_free: Mapping,
                       value: float) -> dict[str, float]:
    """A refit start with the base parameters from the parameters file (offsets from the
    base fit) and the effect at the middle of its plausible range, on the side of ``value``
    (the line search's)."""
    st = dict(base.values)
    for name in base_free:
        st[name] = float(getattr(params0, name))
    st[e.param] = _mid_plausible(e, base.params, value)
    return st


def _mid_plausible(e: Effect, params: BoardParams, value: float) -> float:
    """The middle of ``e``'s plausible range from its null value at ``params``, on the side
    of ``value`` (always above the null value for a one-sided effect)."""
    lo, hi = e.plausible
    null = e.null_value(params)
    sign = -1.0 if (not e.one_sided and value < null) else 1.0
    return null + sign * 0.5 * (lo + hi)


#: where in its plausible range a refinement's refit starts (fractions from its low end)
REFINE_STARTS = (0.125, 0.5)


def _refinement_starts(e: Effect, parent: Refit, params0: BoardParams, base_free: Mapping
                       ) -> list[dict[str, float]]:
    """Refit starts of a refinement ``e`` (the Stribeck law, the quadratic drag): the parameter
    of the effect it refines (mu_s, c) and mu from that effect's refit, the masses and torque
    from the parameters file, the offsets at their defaults (the step law's refit bends the
    masses and offsets to imitate the slower transition), ``e`` at REFINE_STARTS of its
    plausible range. On a
    Stribeck truth (alt_truth 'stribeck', v_s 5.6 mm/s) the start at 6 mm/s reached the truth's
    cost (1736; the truth's own parameters 1737, delta BIC -92935); started with the step
    law's masses and offsets it ended at delta BIC -56159."""
    lo, hi = e.plausible
    b_lo, b_hi = e.fit_bounds(parent.params)
    parent_param = CANDIDATES[e.refines].param
    out = []
    for f in REFINE_STARTS:
        st = {name: float(getattr(params0, name)) for name in base_free}
        st['mu'] = float(parent.result.values.get('mu', parent.params.mu))
        st[parent_param] = float(parent.result.values[parent_param])
        st[e.param] = min(max(lo + f * (hi - lo), b_lo), b_hi)
        out.append(st)
    return out


def _start_for(e: Effect, base, value: float, mu: float) -> dict[str, float]:
    start = dict(base.values)
    lo, hi = e.fit_bounds(base.params)
    if e.param == 'mu_s':   # bounds on the excess over mu
        start['mu'] = mu
        excess = min(max(value - mu, lo + 1e-3 * (hi - lo)), hi - 1e-3 * (hi - lo))
        start['mu_s'] = mu + excess
        return start
    start[e.param] = min(max(value, lo + 1e-3 * (hi - lo)), hi - 1e-3 * (hi - lo))
    return start


def _channel_text(channels: Mapping[str, dict] | None) -> str:
    """'x1 +0.12 (free run) / +0.30 (windowed), ...' with the verdicts."""
    out = []
    for c, v in (channels or {}).items():
        fg, wg = v.get('free_run_gain'), v.get('windowed_gain')
        tag = 'better' if v['improved'] else ('WORSE' if v['worsened'] else 'same')
        out.append(f'{c} {tag} (free run {"-" if fg is None else f"{fg:+.2f}"}, windowed '
                   f'{"-" if wg is None else f"{wg:+.2f}"})')
    return ', '.join(out)


def _remaining(rf: Refit, train: FitData, priors: Sequence[Prior], cfg: DoctorConfig
               ) -> tuple[bool, str | None, dict]:
    """Is the extended model's misfit still beyond noise? The base fit's misfit test on its
    in-sample residual, and the held-out tail's chi-square excess (windows refitted)."""
    d, detected, why = residual_tests(rf.result, rf.params, train, priors, cfg)
    ho = rf.heldout.excess if rf.heldout is not None else math.inf
    held = not ho <= cfg.z_max
    if held:
        why = why + [f'held-out chi-square excess {ho:.1f} sd (windows refitted)']
    tests = {'in_sample_chi2_excess': d.chi2_excess if d is not None else None,
             'heldout_chi2_excess': ho, 'reasons': why}
    text = None
    if detected or held:
        text = ('extended model residual: ' + describe_unexplained(d)) if d is not None \
            else 'the extended model could not be simulated on the training span'
    return bool(detected or held), text, tests


def _second_stage(best: Refit, refits: Sequence[Refit], base_free: Mapping, cands, cfg,
                  refit, say, train: FitData, priors: Sequence[Prior]
                  ) -> tuple[dict | None, Refit | None]:
    """Refit the cause jointly with each of the next ``second_k`` refitted effects (by BIC);
    the pair is kept when it fits the training span better than the cause alone (by bic_min)
    and predicts the held-out data better beyond noise on a channel than the cause alone,
    worse on none, and passes the held-out rule against the base model. Returns (the report's
    second_stage, the kept pair's refit or None)."""
    others = [rf for rf in sorted(refits, key=lambda x: x.delta_bic)
              if _reported(rf.effect) != _reported(best.effect)
              and rf.delta_bic < -cfg.bic_min][:cfg.second_k]
    if not others:
        return None, None
    e1 = cands[best.effect]
    tried = []
    for other in others:
        e2 = cands[other.effect]
        free = dict(base_free)
        for e in (e1, e2):
            free.update(_effect_free(e, best.params))
        start = dict(best.result.values)
        start[e2.param] = e2.value(other.params)
        if e2.param == 'mu_s':
            start[e2.param] = max(start[e2.param], start.get('mu', best.params.mu))
        else:
            try:        # the other's value with the cause's base parameters (its mu, ...)
                best.params.replace(**{e2.param: start[e2.param]})
            except ModelError:      # out of the model's range there: mid-plausible, same side
                start[e2.param] = _mid_plausible(e2, best.params, start[e2.param])
        say(f'second stage: {best.effect} + {other.effect}')
        rf = refit((best.effect, other.effect), [start], free)
        if rf is None:
            continue
        vs_single = compare_heldout(best.heldout, rf.heldout, best.result.sigma, cfg)
        ok = rf.delta_bic < best.delta_bic - cfg.bic_min and \
            any(v['improved'] for v in vs_single.values()) and \
            not any(v['worsened'] for v in vs_single.values()) and rf.credible_heldout
        tried.append((ok, rf, vs_single))
    if not tried:
        return None, None
    tried.sort(key=lambda x: (not x[0], x[1].delta_bic))
    ok, rf, vs_single = tried[0]
    out = {'effects': list(rf.effects), 'accepted': bool(ok),
           'params': {cands[e].param: cands[e].value(rf.params) for e in rf.effects},
           'delta_bic': rf.delta_bic, 'heldout_rmse_m': rf.heldout_rmse_m,
           'channel_gains': {c: v['free_run_gain'] for c, v in rf.channels.items()},
           'versus_cause_alone': vs_single}
    if ok:
        out['remaining_discrepancy'], out['remaining_description'], out['remaining_tests'] = \
            _remaining(rf, train, priors, cfg)
    return out, (rf if ok else None)


@dataclasses.dataclass
class BaseStage:
    """Stage 1, the base fit on the training span: the recording, its split, the noise levels,
    the fit options every later fit shares, the base fit and its parameters."""

    params0: BoardParams
    data: FitData
    train: FitData
    t_split: float
    sigma: dict[str, float]
    fit_kw: dict
    base_free: dict
    base: FitResult
    base_params: BoardParams
    priors: Sequence[Prior]
    hopeless: bool
    #: the held-out tail (every take's, in a joint recording) and per take (first sample,
    #: split, last sample) [s]
    tail: FitData | None = None
    splits: tuple[tuple[float, float, float], ...] = ()

    @property
    def rss(self) -> float:
        """The base fit's residual sum of squares (whitened)."""
        return 2.0 * self.base.cost


@dataclasses.dataclass
class ScreenStage:
    """Stages 2-3 at the base fit: the linearisation, the misfit test, the score screen of
    every candidate, the base model's held-out free run."""

    wset: WindowSet
    lin: Linearization
    diag: Diagnostics
    screens: list[Screen]
    free_run: dict[str, float]
    free_takes: list[dict[str, float]]
    detected: bool
    reasons: list[str]
    recommendations: list[dict]
    have: dict[str, bool]


@dataclasses.dataclass
class Selection:
    """Stage 5: the cause among the refits (None: unexplained), the refits that passed the
    rule (``good``), the ties, and the extension's remaining misfit and second stage."""

    best: Refit | None
    good: list[Refit]
    ties: list[str]
    remaining: bool
    remaining_description: str | None
    remaining_tests: dict | None
    second: dict | None


def base_stage(data: FitData, params0: BoardParams, calibration, total_mass: float | None,
               cfg: DoctorConfig, say) -> BaseStage:
    """Split the recording, estimate the noise, fit the base model on the training span (with
    the identification fit's robust warm-up restart when it ends far from any sensible fit)."""
    if not 0.05 <= cfg.holdout <= 0.6:
        raise DiagnosisError(f'holdout must be in [0.05, 0.6], got {cfg.holdout}')
    # every take split alike: its first 1 - holdout trains, its tail is held out
    spans = mm.take_spans(data) if len(data.takes) > 1 else [(data.t_start, data.t_end)]
    splits = []
    for k, (lo, hi) in enumerate(spans):
        cut = lo + (1.0 - cfg.holdout) * (hi - lo)
        if hi - cut < 1.0 or cut - lo < 3.0:
            what = data.source if len(spans) == 1 else data.takes[k].source
            raise DiagnosisError(f'{what}: recording of {hi - lo:.1f} s is too short '
                                 '(need >= 3 s of training and >= 1 s held out)')
        splits.append((lo, cut, hi))
    t_lo, t_split, t_hi = splits[0]
    if len(splits) == 1:
        train = data.segment(t_lo, t_split)
        tail_spans = [(t_split, data.t_end + 1.0)]
    else:
        train = data.select([(lo, cut) for lo, cut, _ in splits])
        tail_spans = [(cut, hi + 1e-9) for _, cut, hi in splits]
    try:
        tail = data.select(tail_spans)
    except IdentError:
        tail = None     # the windowed held-out test cannot run (_heldout_windowed)
    sigma = _sigma(data)
    fit_kw = dict(calibration=calibration, fixed_total_mass=total_mass, sigma=sigma,
                  rtol=cfg.rtol, warmup_window=None, window=cfg.window, workers=cfg.workers)
    base_free = default_free(train, params0)
    say(f'base fit: free {", ".join(base_free)} on '
        + ', '.join(f'[{lo:.2f}, {cut:.2f})' for lo, cut, _ in splits) + ' s')
    try:
        base = fit(train, params0, free=base_free, max_nfev=cfg.max_nfev, **fit_kw)
        if 2.0 * base.cost > cfg.restart_ratio * base.n_residuals:
            # far from any sensible fit (a local minimum from a far start): the ident fit's
            # robust start (a warm-up pass with short windows on the first seconds)
            say(f'base fit: RSS {2 * base.cost:.3g} for {base.n_residuals} residuals; '
                'restarting with the warm-up pass')
            kw = dict(fit_kw, warmup_window=0.3)
            again = fit(train, params0, free=base_free, max_nfev=cfg.max_nfev, **kw)
            if again.cost < base.cost:
                base = again
    except (IdentError, ModelError) as err:
        raise DiagnosisError(f'base fit failed: {err}') from err
    return BaseStage(params0, data, train, t_split, sigma, fit_kw, base_free, base,
                     _with_latency(base), prior_terms(calibration, total_mass),
                     2.0 * base.cost > cfg.hopeless_ratio * base.n_residuals, tail=tail,
                     splits=tuple(splits))


def screen_stage(st: BaseStage, cands: Mapping[str, Effect], cfg: DoctorConfig,
                 calibration, total_mass: float | None) -> ScreenStage:
    """Linearise at the base fit, test its misfit against the noise, screen every candidate,
    and predict the held-out tail with the base model (free run)."""
    base = st.base
    wset = WindowSet.from_fit(base)
    # a refinement has no effect at the base fit (it is refitted after what it refines)
    cands = {k: e for k, e in cands.items() if e.refines is None}
    try:
        lin = linearize(st.train, base, st.priors, list(st.base_free),
                        {k: (e.param, e.probe(base.params)) for k, e in cands.items()})
    except (ModelError, DiagnosisError) as err:
        raise DiagnosisError(f'linearisation at the base fit failed: {err}') from err
    diag = diagnose_residuals(lin, st.train)
    screens = screen(lin, base.params, list(st.base_free), cands, cfg.detect_min,
                     cfg.explained_min, cfg.lm_strong)
    free_run, free_takes = _free_runs(base, st.data)
    detected, reasons = diag.detected(z_max=cfg.z_max, lb_alpha=cfg.lb_alpha,
                                      prior_max=cfg.prior_max)
    headings = {t.heading for t in st.data.takes}
    have = {'staircase': not st.data.constant_torque, 'calibration': calibration is not None,
            'total_mass': total_mass is not None, 'turned_around': headings == {1, -1}}
    recommendations = [{'effect': s.effect, 'experiment': separating_experiment([s.effect], have),
                        'why': f'{s.effect} is absorbed by '
                               f'{CANDIDATES[s.effect].absorbed_by} in this recording'}
                       for s in screens if s.confounded]
    return ScreenStage(wset, lin, diag, screens, free_run, free_takes, detected, reasons,
                       recommendations, have)


class Refitter:
    """Stage 4's fits: an effect set refitted from several starts (the lowest cost kept) and
    tested on the held-out tail against the base model (:func:`compare_heldout`)."""

    def __init__(self, st: BaseStage, base_h: Heldout, n: int, cands: Mapping[str, Effect],
                 cfg: DoctorConfig, say) -> None:
        self.st = st
        self.base_h = base_h
        self.n = n
        self.cands = cands
        self.cfg = cfg
        self.say = say

    def __call__(self, effect_ids: tuple[str, ...], starts: list[dict], free: dict,
                 warmup: float | None = None, spread: Sequence[dict] = ()) -> Refit | None:
        """Fit from each start, keep the lowest cost, test it on the held-out tail
        (``warmup``: a first pass with windows that short [s] over the whole training span).

        ``spread``: further starts, each probed with ``probe_nfev`` evaluations only, unless
        a fit is already at the noise (:meth:`_at_noise`: no start could gain a misfit there
        is not); the probes within ``probe_keep`` times the best one's cost, if better than
        the full fits, are fitted again to ``refit_nfev``. A probe at the noise ends the
        probing."""
        st, cfg, say = self.st, self.cfg, self.say
        kw = dict(st.fit_kw)
        if warmup is not None:
            kw.update(warmup_window=warmup,
                      warmup_span=st.train.t_end - st.train.t_start + 1.0)
        res = None
        for start in starts:
            res = _lower(res, self._fit(effect_ids, free, start, cfg.refit_nfev, kw))
        probes = []
        if spread and not self._at_noise(res):
            for start in spread:
                trial = self._fit(effect_ids, free, start, cfg.probe_nfev, kw)
                if trial is None:
                    continue
                probes.append((trial, start))
                if self._at_noise(trial):
                    break
        best = min((r.cost for r, _ in probes), default=math.inf)
        for trial, start in probes:
            if trial.cost > cfg.probe_keep * best or (res is not None and trial.cost >= res.cost):
                continue
            res = _lower(res, trial)
            if trial.nfev >= cfg.probe_nfev:
                # stopped by the limit: that start again to the minimum (from the probe's
                # values the window states start afresh, and the fit can lose the basin)
                res = _lower(res, self._fit(effect_ids, free, start, cfg.refit_nfev, kw))
        if res is None:
            return None
        p_ext = _with_latency(res)
        try:
            h = heldout_tests(res, p_ext, st.data, st.tail, st.sigma, cfg)
        except DiagnosisError as err:
            say(f'  refit of {"+".join(effect_ids)}: {err}')
            return None
        lr = st.rss - 2.0 * res.cost
        k = len(effect_ids)
        rf = Refit(effect_ids[0], res, p_ext, self.cands[effect_ids[0]].value(p_ext),
                   -lr + k * math.log(self.n), lr, h.free_rmse['x1'], h.windowed_total, h,
                   compare_heldout(self.base_h, h, st.sigma, cfg), effect_ids)
        say(f'  delta BIC {rf.delta_bic:.1f}, held-out RMSE {rf.heldout_rmse_m * 1e3:.3f} mm, '
            f'held-out chi-square (windows refitted) {rf.heldout_windowed:.0f} (base '
            f'{self.base_h.windowed_total:.0f}); better beyond noise on '
            f'{[c for c, v in rf.channels.items() if v["improved"]]}, worse on '
            f'{[c for c, v in rf.channels.items() if v["worsened"]]}')
        return rf

    def _at_noise(self, res) -> bool:
        """A fit whose misfit is not beyond noise (RSS <= floor_ratio x its residuals, and the
        base fit's misfit test passes on it): no other start could show more."""
        if res is None or 2.0 * res.cost > self.cfg.floor_ratio * res.n_residuals:
            return False
        return not residual_tests(res, _with_latency(res), self.st.train, self.st.priors,
                                  self.cfg)[1]

    def _fit(self, effect_ids, free: dict, start: dict, max_nfev: int, kw: dict):
        """One fit of the training span (None, said, when it fails)."""
        try:
            return fit(self.st.train, self.st.params0, free=free, start=start,
                       max_nfev=max_nfev, **kw)
        except (IdentError, ModelError) as err:
            self.say(f'  refit of {"+".join(effect_ids)} failed: {err}')
            return None


def _lower(a, b):
    """The fit of lower cost of two (either may be None)."""
    if a is None or (b is not None and b.cost < a.cost):
        return b
    return a


def refit_stage(st: BaseStage, sc: ScreenStage, refitter: Refitter,
                cands: Mapping[str, Effect], cfg: DoctorConfig, say) -> list[Refit]:
    """Refit the strongest eligible candidates (and the threshold effects whatever their
    score), each from its line search, the middle of its plausible range and, for static
    friction where stick phases dominate, the spread starts."""
    ranked = sorted((s for s in sc.screens if s.eligible and s.lm >= cfg.lm_min),
                    key=lambda s: -s.lm)[:cfg.top_k]
    # always refitted (static friction): its score and detectability come from a secant at
    # the base fit's window states, where a threshold effect can look absent
    ranked += [s for s in sc.screens if s.effect in cfg.always_refit and s not in ranked]
    # takes with both headings are there to separate the heading pair: both refitted, also
    # from the parameters file's masses, torque and mu (a floor slope of opposite sign in the
    # two takes leaves the base fit in a poor basin, mu near 0, where its score is weak)
    both = sc.have.get('turned_around', False)
    if both:
        ranked += [s for s in sc.screens if s.effect in _HEADING_PAIR and s not in ranked]
    stick_dominated = sc.diag.stick['measured_fraction'] > 0.3   # still a third of the time
    refits = []
    for s in ranked:
        e = cands[s.effect]
        free = dict(st.base_free)
        free.update(_effect_free(e, st.base.params))
        v0, rss0, mu0 = _line_search(e, st.base, s, st.train, sc.wset, st.priors, cfg.rtol)
        say(f'refit {s.effect} (LM {s.lm:.0f}; start {e.param} = {v0:.4g}, RSS {rss0:.0f})')
        starts = [_start_for(e, st.base, v, mu) for v, mu in _starts(e, st.base.params, v0, mu0)]
        if both and s.effect in _HEADING_PAIR:
            starts.append(_params_file_start(e, st.base, st.params0, st.base_free, v0))
        spread = []
        if e.param == 'mu_s' and stick_dominated:
            spread = _stuck_starts(st.base, st.params0, st.base_free)
            say(f'  stick phases dominate (measured {sc.diag.stick["measured_fraction"]:.2f}, '
                f'base model {sc.diag.stick["model_fraction_same_estimator"]:.2f}): '
                f'{len(starts)} starts and up to {len(spread)} spread ones probed')
        rf = refitter((s.effect,), starts, free, spread=spread)
        if rf is not None:
            refits.append(rf)
    # the other law of an effect that refines it (static friction's Stribeck law, viscous
    # friction's quadratic drag): from the
    # refit of the effect it refines, when that one fitted significantly and still misfits
    for e in cands.values():
        if e.refines is None:
            continue
        parent = next((rf for rf in refits
                       if rf.effect == e.refines and rf.delta_bic < -cfg.bic_min), None)
        if parent is None:
            continue
        # a parent's extension already at the noise: no finer law of it can show
        if not _remaining(parent, st.train, st.priors, cfg)[0]:
            say(f'{e.id} (the {e.form} law of {e.refines}) not refitted: the {e.refines} '
                'refit leaves no misfit beyond noise')
            continue
        say(f'refit {e.id} (the {e.form} law of {e.refines}, from its refit)')
        free = dict(st.base_free)
        free.update(_effect_free(e, st.base.params))
        # the laws of a threshold effect (stick-slip): rugged over the shooting windows
        rugged = e.refines in cfg.always_refit
        rf = refitter((e.id,), _refinement_starts(e, parent, st.params0, st.base_free), free,
                      warmup=cfg.refine_warmup if rugged else None)
        if rf is not None:
            refits.append(rf)
    return refits


def _beats(rf: Refit, best: Refit, cfg: DoctorConfig) -> bool:
    """Two held-out tests: the chi-square with the windows refitted (the dynamics on data no
    fit saw) and the free run's board RMSE (the twin's long-horizon prediction). A contender
    displaces the best in-sample fit only where both agree: clearly better on one (by
    heldout_decides), not worse on the other."""
    k = 1.0 - cfg.heldout_decides
    w_rf, w_best = rf.heldout_windowed, best.heldout_windowed
    f_rf, f_best = rf.heldout_rmse_m, best.heldout_rmse_m
    return (w_rf < k * w_best and f_rf <= f_best) or (f_rf < k * f_best and w_rf <= w_best)


def select_stage(st: BaseStage, refits: list[Refit], refitter: Refitter,
                 cands: Mapping[str, Effect], cfg: DoctorConfig, reasons: list[str],
                 recommendations: list[dict], have: Mapping[str, bool], say,
                 timings: dict[str, float]) -> Selection:
    """The cause: no false cause by construction (a significant in-sample gain AND a held-out
    prediction better beyond noise on one channel and worse beyond noise on none); among
    those, the best BIC unless the held-out tests favour another; then the extension's
    remaining misfit, the second stage, and the ties. Appends to ``reasons`` and
    ``recommendations``."""
    for rf in refits:
        if rf.delta_bic < -cfg.bic_min and not rf.credible_heldout:
            reasons.append(f'{rf.effect} fits the training span better (delta BIC '
                           f'{rf.delta_bic:.0f}) but does not predict the held-out data '
                           'better beyond noise on any channel without worsening one: '
                           f'{_channel_text(rf.channels)}')
    good = [rf for rf in sorted(refits, key=lambda x: x.delta_bic)
            if rf.delta_bic < -cfg.bic_min and rf.credible_heldout]
    best = None
    if good:
        best = good[0]
        # near-equivalent in-sample: the held-out error (data no fit saw) decides
        margin = max(cfg.tie_bic, cfg.contender_fraction * abs(best.delta_bic))
        contenders = [rf for rf in good if rf.delta_bic - best.delta_bic < margin]
        better = [rf for rf in contenders if rf is not best and _beats(rf, best, cfg)]
        if better:
            winner = min(better, key=lambda x: (x.heldout_windowed, x.heldout_rmse_m))
            say(f'{best.effect} fits the training span best (delta BIC {best.delta_bic:.0f} vs '
                f'{winner.delta_bic:.0f}); both held-out tests favour {winner.effect}')
            best = winner
    remaining, remaining_description, remaining_tests, second = True, None, None, None
    if best is not None:
        remaining, remaining_description, remaining_tests = _remaining(best, st.train,
                                                                       st.priors, cfg)
        say(f'extended with {best.effect}: misfit beyond noise remains: '
            f'{"yes" if remaining else "no"}')
        if remaining:
            # the next stage: the cause jointly with a second effect
            t3 = time.perf_counter()
            second, _ = _second_stage(best, refits, st.base_free, cands, cfg, refitter, say,
                                      st.train, st.priors)
            if second is not None and second['accepted']:
                remaining = second['remaining_discrepancy']
                remaining_description = second.get('remaining_description')
                remaining_tests = second.get('remaining_tests')
            timings['second_stage'] = time.perf_counter() - t3
    elif refits:
        # no single effect passes the held-out rule: two at once (the next stage before
        # stopping): the best in-sample refit jointly with the next; the pair is named only if
        # it passes the rule itself (a hidden effect pair: each alone leaves the other's
        # misfit, which the held-out tail can show as worse)
        fitted = sorted((rf for rf in refits if rf.delta_bic < -cfg.bic_min),
                        key=lambda x: x.delta_bic)
        firsts = fitted[:1]
        # a refit in the basin of a hidden pair's first effect can fit the training span
        # worse than the base model and still predict the held-out windows far better (the
        # second effect's misfit bends the training fit): that one is tried with the next too
        ho_best = min(refits, key=lambda x: x.heldout_windowed)
        if fitted and ho_best is not fitted[0] and ho_best.heldout_windowed < \
                (1.0 - cfg.heldout_decides) * min(refitter.base_h.windowed_total,
                                                  fitted[0].heldout_windowed):
            firsts.append(ho_best)
        t3 = time.perf_counter()
        pair = None
        for first in firsts:
            got, pair = _second_stage(first, refits, st.base_free, cands, cfg,
                                      refitter, say, st.train, st.priors)
            if got is not None and (second is None or pair is not None):
                second = got    # the pair named, else the in-sample best's attempt
            if pair is not None:
                break
        if firsts:
            timings['second_stage'] = time.perf_counter() - t3
        if pair is not None:
            best = pair
            remaining = second['remaining_discrepancy']
            remaining_description = second.get('remaining_description')
            remaining_tests = second.get('remaining_tests')
            reasons.append(f'no single effect predicts the held-out data better beyond '
                           f'noise without worsening a channel; {" and ".join(pair.effects)} '
                           'together do: ' + _channel_text(pair.channels))
    ties = []
    if best is None:
        reasons.append('no candidate effect gives a significant BIC gain and a held-out '
                       'prediction better beyond noise on a channel (worse on none)')
    else:
        tie = max(cfg.tie_bic, cfg.tie_fraction * abs(best.delta_bic))
        near = [rf for rf in good if rf is not best and abs(rf.delta_bic - best.delta_bic) < tie]
        # another law of the same effect is the same cause: its form is what stays open
        forms = [rf for rf in near if _reported(rf.effect) == _reported(best.effect)]
        if forms:
            reasons.append(f'the {", ".join(str(cands[rf.effect].form) for rf in forms)} law of '
                           f'{_reported(best.effect)} fits almost as well as the '
                           f'{cands[best.effect].form} one: its form is uncertain here')
        ties = [_reported(rf.effect) for rf in near if rf not in forms]
        if ties:
            reasons.append(f'{", ".join(ties)} explain(s) the data almost as well as '
                           f'{best.effect} (BIC within {tie:.0f}): confounded in this '
                           'recording')
            recommendations.append({'effect': best.effect,
                                    'experiment': separating_experiment([best.effect, *ties],
                                                                        have),
                                    'why': f'{best.effect} and {", ".join(ties)} are nearly '
                                           'equivalent here'})
        # named: the data did separate it
        recommendations[:] = [r for r in recommendations if r['effect'] != best.effect
                              or r['why'].endswith('equivalent here')]
    return Selection(best, good, ties, remaining, remaining_description, remaining_tests,
                     second)


def prepare_takes(experiments: Sequence, *, align_commands: bool = False,
                  headings: Sequence[int | None] | None = None) -> FitData:
    """One FitData of one recording (an Experiment or FitData), or of several takes of one
    board jointly (kf_board_ros.ident.measurement.join_takes: each take's heading from its
    board yaw relative to the first take's, unless ``headings`` gives it: +1, -1 or None
    per take)."""
    parts, yaws = [], []
    try:
        for exp in experiments:
            if isinstance(exp, FitData):
                parts.append(exp)
                yaws.append(math.nan)
            else:
                parts.append(prepare(exp, align_commands=align_commands))
                yaws.append(mm.board_yaw(exp.board.orientation))
        if len(parts) == 1 and not (headings and headings[0] is not None):
            return parts[0]
        return mm.join_takes(parts, yaws, headings)
    except IdentError as err:
        raise DiagnosisError(f'cannot use the recording: {err}') from err


def diagnose(experiment, params0: BoardParams, *, calibration=None,
             total_mass: float | None = None, config: DoctorConfig | None = None,
             effects: Sequence[str] | None = None, log=None,
             align_commands: bool = False,
             headings: Sequence[int | None] | None = None) -> Diagnosis:
    """Run the doctor on one recording, or on several takes of one board jointly:
    :func:`base_stage`, :func:`screen_stage`, :func:`refit_stage`, :func:`select_stage`.

    Args:
        experiment: a kf_board_ros.bag Experiment (or an ident FitData), or a sequence of
            them: takes of one board fitted jointly (one set of board parameters; window
            states and offsets per take; the held-out tail of every take; see
            :func:`prepare_takes`).
        params0: known constants and starting values.
        calibration: ident CalibrationResult of pulley takes (or None).
        total_mass: weighed M + m [kg] (or None).
        config: DoctorConfig; effects: the candidate ids (default: all of
            effects.CANDIDATES: the catalogue and the motor's command-proportional law,
            reported as motor_torque_speed with its form).
        log: callable(str) for progress lines (or None).
        align_commands: move command steps to the joint samples whose effort shows them
            (kf_board_ros.ident.data.prepare; right for motor_driver_node's ev3 back end).
        headings: per take +1 / -1 / None (from the board yaw), overriding the mocap's.
    """
    cfg = config or DoctorConfig()
    say = log or (lambda _msg: None)
    if params0.mu_s is not None and params0.mu_s <= params0.mu:
        # a parameters file states mu_s = mu explicitly: the base model has no static excess
        params0 = params0.replace(mu_s=None)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    several = isinstance(experiment, (list, tuple))
    data = prepare_takes(experiment if several else [experiment],
                         align_commands=align_commands, headings=headings)
    cands = {k: CANDIDATES[k] for k in (effects or CANDIDATES)}
    st = base_stage(data, params0, calibration, total_mass, cfg, say)
    timings['base_fit'] = time.perf_counter() - t0
    t1 = time.perf_counter()
    sc = screen_stage(st, cands, cfg, calibration, total_mass)
    timings['screening'] = time.perf_counter() - t1
    base_ho = sc.free_run['x1']
    diag, reasons, recommendations = sc.diag, sc.reasons, sc.recommendations
    say(f'misfit: {"yes" if sc.detected else "no"} (chi2 excess {diag.chi2_excess:.1f}); '
        f'base held-out RMSE {base_ho * 1e3:.3f} mm')
    inputs = {'source': data.source, 'duration_s': data.t_end - data.t_start,
              'constant_torque': bool(data.constant_torque),
              'calibration': calibration is not None, 'total_mass': total_mass,
              'holdout': cfg.holdout, 'base_free': list(st.base_free), 'sigma': st.sigma}
    if len(data.takes) > 1:
        inputs['take_splits'] = [list(sp) for sp in st.splits]
        inputs['base_heldout_takes'] = sc.free_takes
    common = dict(base=st.base, base_params=st.base_params, base_heldout_rmse_m=base_ho,
                  screens=sc.screens, diagnostics=diag, recommendations=recommendations,
                  data=data, train=st.train, t_split=st.t_split, timings=timings,
                  inputs=inputs, prediction=sc.lin.prediction)
    if not sc.detected:
        timings['total'] = time.perf_counter() - t0
        return Diagnosis(discrepancy_detected=False, cause=None, reasons=reasons, extended=None,
                         refits=[], description=None, remaining=False, **common)
    if st.hopeless:
        say(f'base fit: RSS {st.rss:.3g} for {st.base.n_residuals} residuals: a cause is named '
            'only when its extension leaves no misfit beyond noise')
    chi2, nc, ex, yhat = _heldout_windowed(st.base_params, st.tail, st.sigma, cfg)
    base_h = Heldout(sc.free_run, chi2, nc, ex, yhat, sc.free_takes)
    common['base_heldout'] = base_h
    inputs['heldout_windowed_base_chi2'] = base_h.windowed_total
    refitter = Refitter(st, base_h, sc.lin.n, cands, cfg, say)
    t2 = time.perf_counter()
    refits = refit_stage(st, sc, refitter, cands, cfg, say)
    timings['refits'] = time.perf_counter() - t2
    sel = select_stage(st, refits, refitter, cands, cfg, reasons, recommendations, sc.have,
                       say, timings)
    common.update(remaining=sel.remaining, remaining_description=sel.remaining_description,
                  remaining_tests=sel.remaining_tests, second_stage=sel.second)
    best, why = hopeless_gate(sel.best, sel.remaining, st.rss, st.base.n_residuals, cfg)
    ties = sel.ties
    if why is not None:
        reasons.append(why)
        common['second_stage'] = None
        ties = []
    timings['total'] = time.perf_counter() - t0
    return Diagnosis(discrepancy_detected=True,
                     cause=_reported(best.effect) if best else 'unexplained',
                     reasons=reasons, extended=best, refits=refits,
                     description=None if best is not None else describe_unexplained(diag),
                     ties=ties, **common)
