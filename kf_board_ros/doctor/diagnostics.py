"""What the base model gets wrong: residual statistics of a fit (pure numpy/scipy).

* residuals per channel against time and against the model states (crank phase, board
  velocity sign, contact mode);
* whiteness: the Ljung-Box portmanteau statistic per channel (hand-written);
* the excess of the residual sum of squares over the noise level (chi-square, normalised);
* cross-correlation of the board residual with candidate regressors (sgn v, v, omega, const,
  cos/sin of the crank angle and its double);
* frequency content: the dominant frequency of the board residual and its ratio to the crank
  (gait) frequency;
* stick phases and gait metrics (kf_board_ros.model.gait) measured vs simulated.

All residuals here are whitened: (model - data) / sigma of the channel.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import numpy as np
from scipy import stats

from kf_board_ros.doctor.shooting import CHANNELS, Linearization, Prediction
from kf_board_ros.ident.data import noise_estimate
from kf_board_ros.model.dynamics import STICK
from kf_board_ros.model.errors import SimulationError
from kf_board_ros.model.gait import gait_metrics


def ljung_box(x: np.ndarray, lags: int = 20, segments: np.ndarray | None = None
              ) -> tuple[float, float]:
    """Ljung-Box Q and its chi-square p-value for the series x (n,).

    Autocorrelations at lags 1..lags; with ``segments`` (n,) labels, products across segment
    borders are left out (residuals of different shooting windows are independent pieces).
    """
    x = np.asarray(x, float)
    n = x.size
    if n <= lags + 2:
        return float('nan'), float('nan')
    xc = x - x.mean()
    den = float(xc @ xc)
    if den == 0.0:
        return 0.0, 1.0
    q = 0.0
    for k in range(1, lags + 1):
        prod = xc[k:] * xc[:-k]
        if segments is not None:
            prod = prod[segments[k:] == segments[:-k]]
        rho = float(prod.sum()) / den
        q += rho * rho / (n - k)
    q *= n * (n + 2)
    return q, float(stats.chi2.sf(q, lags))


def chi2_excess(r: np.ndarray, dof: int) -> float:
    """Normalised excess (RSS - dof) / sqrt(2 dof) of a whitened residual (about N(0, 1) when
    the residual is noise of the assumed level)."""
    dof = max(int(dof), 1)
    return (float(r @ r) - dof) / math.sqrt(2.0 * dof)


def _uniform(t: np.ndarray, y: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    order = np.argsort(t)
    t, y = t[order], y[order]
    tu = np.arange(t[0], t[-1], dt)
    return tu, np.interp(tu, t, y)


def spectrum_peak(t: np.ndarray, y: np.ndarray, f_max: float = 30.0) -> tuple[float, float]:
    """(dominant frequency [Hz], its share of the residual power) from a periodogram."""
    if t.size < 32:
        return float('nan'), float('nan')
    dt = float(np.median(np.diff(np.sort(t))))
    tu, yu = _uniform(t, y, dt)
    yu = (yu - yu.mean()) * np.hanning(yu.size)
    p = np.abs(np.fft.rfft(yu)) ** 2
    f = np.fft.rfftfreq(yu.size, dt)
    sel = (f > 0) & (f <= f_max)
    if not np.any(sel) or p[sel].sum() == 0:
        return float('nan'), float('nan')
    i = int(np.argmax(np.where(sel, p, -1.0)))
    return float(f[i]), float(p[i] / p[sel].sum())


def regressors(theta: np.ndarray, v: np.ndarray, omega: np.ndarray) -> dict[str, np.ndarray]:
    """Candidate regressors of a residual on the model states (same shapes)."""
    return {'const': np.ones_like(v), 'sgn_v': np.sign(np.where(np.abs(v) < 1e-6, 0.0, v)),
            'v': v, 'omega': omega, 'cos_theta': np.cos(theta), 'sin_theta': np.sin(theta),
            'cos_2theta': np.cos(2 * theta), 'sin_2theta': np.sin(2 * theta)}


def cross_correlation(r: np.ndarray, x: np.ndarray, max_lag: int = 25) -> tuple[float, int]:
    """(largest |normalised cross-correlation| between r and x over lags +-max_lag, its lag)."""
    r = r - r.mean()
    x = x - x.mean()
    den = math.sqrt(float(r @ r) * float(x @ x))
    if den == 0.0:
        return 0.0, 0
    best, lag = 0.0, 0
    for k in range(-max_lag, max_lag + 1):
        c = float(r[max(k, 0):r.size + min(k, 0)] @ x[max(-k, 0):x.size + min(-k, 0)]) / den
        if abs(c) > abs(best):
            best, lag = c, k
    return best, lag


def _smooth(y: np.ndarray, n: int) -> np.ndarray:
    if y.size < n or n < 2:
        return y
    k = np.ones(n) / n
    ypad = np.concatenate([np.full(n // 2, y[0]), y, np.full(n - 1 - n // 2, y[-1])])
    return np.convolve(ypad, k, mode='valid')


def _gait(t: np.ndarray, x1: np.ndarray, te: np.ndarray, theta: np.ndarray,
          mode: np.ndarray | None) -> dict | None:
    """Gait metrics from board samples (t, x1) and encoder samples (te, theta)."""
    try:
        order = np.argsort(te)
        te, theta = te[order], theta[order]
        omega = np.gradient(theta, te)
        xs = np.interp(te, t, x1)
        g = gait_metrics(te, xs, theta, omega, mode, settle=float(te[0]))
    except (SimulationError, ValueError):
        return None
    return {k: float(v) for k, v in g.as_dict().items()}


@dataclasses.dataclass
class Diagnostics:
    """Residual statistics of one fit (JSON-ready via as_dict)."""

    rss: float
    n: int
    dof: int
    chi2_excess: float
    ljung_box: dict[str, dict[str, float]]
    channel_rms: dict[str, float]
    prior_residuals: list[float]
    cross_correlation: dict[str, dict[str, float]]
    spectrum: dict[str, float]
    by_phase: dict[str, list[float]]
    by_motion: dict[str, float]
    stick: dict[str, float]
    gait: dict[str, dict | None]

    def as_dict(self) -> dict:
        """Plain dict."""
        return dataclasses.asdict(self)

    def detected(self, *, z_max: float = 5.0, lb_alpha: float = 1e-4, prior_max: float = 4.0
                 ) -> tuple[bool, list[str]]:
        """Misfit beyond the noise? (verdict, reasons)."""
        reasons = []
        if self.chi2_excess > z_max:
            reasons.append(f'residual sum of squares {self.rss:.0f} exceeds the noise level '
                           f'({self.dof} dof; excess {self.chi2_excess:.1f} sd)')
        for c, lb in self.ljung_box.items():
            # the encoder residual is quantisation error, deterministic at a steady speed
            # (not white): only the motion-capture channels are tested
            if c != 'theta' and lb['p'] < lb_alpha:
                reasons.append(f'{c} residual is not white (Ljung-Box Q = {lb["Q"]:.0f}, '
                               f'p = {lb["p"]:.1e})')
        for i, v in enumerate(self.prior_residuals):
            if abs(v) > prior_max:
                reasons.append(f'prior (calibration / weighed mass) residual #{i} is '
                               f'{v:+.1f} standard errors')
        return bool(reasons), reasons


def diagnose_residuals(lin: Linearization, data, *, lags: int = 20) -> Diagnostics:
    """Statistics of the base fit's residual (see the module docstring)."""
    pred: Prediction = lin.prediction
    r = lin.r
    dof = max(lin.n - lin.n_params, 1)
    lb, rms = {}, {}
    for i, c in enumerate(CHANNELS):
        rc = r[lin.channel == i]
        q, p = ljung_box(rc, lags, pred.window[c])
        lb[c] = {'Q': q, 'p': p, 'n': int(rc.size)}
        rms[c] = float(np.sqrt(np.mean(rc ** 2))) if rc.size else float('nan')
    prior = [float(v) for v in r[lin.channel < 0]]
    st = pred.states['x1']
    rb = r[lin.channel == 0]
    xc = {}
    for name, x in regressors(st['theta'], st['v'], st['omega']).items():
        c0 = float(np.corrcoef(rb, x)[0, 1]) if np.std(x) > 0 else 0.0
        cmax, lag = cross_correlation(rb, x)
        xc[name] = {'lag0': c0, 'max': cmax, 'lag': lag}
    f_res, share = spectrum_peak(pred.t['x1'], rb)
    te = pred.t['theta']
    th = pred.yhat['theta']
    f_crank = float(abs(th[-1] - th[0]) / (2 * math.pi * max(te[-1] - te[0], 1e-9))) \
        if te.size > 1 else float('nan')
    spectrum = {'dominant_hz': f_res, 'power_share': share, 'crank_hz': f_crank,
                'ratio_to_crank': f_res / f_crank if f_crank > 0 else float('nan')}
    phase = np.mod(st['theta'], 2 * math.pi)
    bins = np.linspace(0, 2 * math.pi, 13)
    idx = np.clip(np.digitize(phase, bins) - 1, 0, 11)
    by_phase = {'mean': [float(np.mean(rb[idx == k])) if np.any(idx == k) else 0.0
                         for k in range(12)],
                'rms': [float(np.sqrt(np.mean(rb[idx == k] ** 2))) if np.any(idx == k) else 0.0
                        for k in range(12)]}
    v = st['v']
    by_motion = {f'{name}_mean': float(np.mean(rb[sel])) if np.any(sel) else 0.0
                 for name, sel in (('forward', v > 1e-6), ('backward', v < -1e-6),
                                   ('stick', st['mode'] == STICK))}
    # stick phases: measured from the smoothed board data, simulated from the model mode
    tb = pred.t['x1']
    order = np.argsort(tb)
    tbo = tb[order]
    dt = float(np.median(np.diff(tbo))) if tbo.size > 2 else 1.0 / 120
    n_s = max(3, int(round(0.025 / dt)))
    xs = _smooth(pred.y['x1'][order], n_s)
    xm = _smooth(pred.yhat['x1'][order], n_s)
    vm = np.gradient(xs, tbo)
    vh = np.gradient(xm, tbo)
    # the velocity noise from the data's own noise level (third differences), not from the
    # base fit's residual: a poor base fit (residuals of mm) raised the threshold to where
    # most of a viscous-friction take counted as stuck (0.89) and the static friction refit's
    # stick-phase starts ran where no stick phase dominates
    sigma_x = noise_estimate(tbo, pred.y['x1'][order], 2e-5) if tbo.size > 8 else 0.0
    sigma_v = 2.0 * math.sqrt(2.0) * sigma_x / (dt * math.sqrt(n_s)) if tbo.size > 3 else 0.0
    thr = max(3.0 * sigma_v, 2e-3)
    stick = {'measured_fraction': float(np.mean(np.abs(vm) < thr)),
             'model_fraction_same_estimator': float(np.mean(np.abs(vh) < thr)),
             'model_fraction': float(np.mean(st['mode'][order] == STICK)),
             'velocity_threshold': thr}
    gait = {'measured': _gait(tbo, xs, pred.t['theta'], pred.y['theta'], None),
            'model': _gait(tbo, xm, pred.t['theta'], pred.yhat['theta'], None)}
    return Diagnostics(rss=float(r @ r), n=lin.n, dof=dof, chi2_excess=chi2_excess(r, dof),
                       ljung_box=lb, channel_rms=rms, prior_residuals=prior,
                       cross_correlation=xc, spectrum=spectrum, by_phase=by_phase,
                       by_motion=by_motion, stick=stick, gait=gait)


def describe_unexplained(d: Diagnostics) -> str:
    """A sentence on what an unexplained residual looks like (states, frequency)."""
    ranked = sorted(d.cross_correlation.items(), key=lambda kv: -abs(kv[1]['max']))
    parts = [f'{name} (r = {v["max"]:+.2f} at lag {v["lag"]})' for name, v in ranked[:3]]
    s = d.spectrum
    freq = (f'dominant residual frequency {s["dominant_hz"]:.2f} Hz '
            f'({s["ratio_to_crank"]:.2f} x the crank frequency {s["crank_hz"]:.2f} Hz, '
            f'{100 * s["power_share"]:.0f} % of the residual power)'
            if math.isfinite(s.get('dominant_hz', float('nan'))) else 'no dominant frequency')
    return ('board residual correlates most with ' + ', '.join(parts) + '; ' + freq)


def metrics_table(d: Mapping[str, dict | None]) -> list[tuple[str, float, float]]:
    """(metric, measured, model) rows of the gait comparison (empty if unavailable)."""
    m, s = d.get('measured'), d.get('model')
    if not m or not s:
        return []
    return [(k, m[k], s[k]) for k in ('crank_speed', 'gait_frequency', 'displacement_per_cycle',
                                      'backward_per_cycle', 'average_velocity', 'speed_ripple')]
