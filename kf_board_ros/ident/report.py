"""Identification outputs: identified.yaml, report.json, report.md and plots.

``identified.yaml`` is a ROS 2 parameters file (:func:`kf_board_ros.model.params.to_ros_yaml`)
that :func:`load_params` and the simulator read as is. ``report.json`` holds at least
``{"params": {"M", "m", "u", "mu", ...}, "intervals": {...}}`` (interfaces.md) plus the data
checks, fit % per channel (fitted and held-out segments), covariance, correlations and the
poorly determined directions. Infinite values (undetermined) are written as null.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from kf_board_ros.ident.data import CHANNEL_UNITS, CHANNELS
from kf_board_ros.ident.errors import IdentError
from kf_board_ros.ident.pipeline import Identification
from kf_board_ros.model.params import to_ros_yaml

CHANNEL_TITLES = {'x1': 'board x1', 'slider_x': 'slider x2 - x1 (model)',
                  'slider_z': 'slider z2', 'theta': 'crank angle - mean rate t'}


def _display(channel: str, trace, rate: float) -> tuple[np.ndarray, np.ndarray]:
    """What a plot shows: the slider relative to the model board, theta detrended."""
    y, yhat = trace.shown()
    if channel == 'theta':
        return y - rate * trace.t, yhat - rate * trace.t
    return y, yhat


def _num(value: float) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


def json_safe(obj):
    """Recursively replace non-finite floats by None and numpy scalars/arrays by Python ones."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return _num(obj)
    return obj


def encoder_resolution(theta: np.ndarray) -> float:
    """Step of a quantised angle record [rad] (0 when the values are not on a grid)."""
    values = np.unique(np.round(theta, 9))
    if values.size < 3:
        return 0.0
    gaps = np.diff(values)
    for n in range(1, 65):   # the grid step divides every gap
        q = float(gaps.min()) / n
        if q < 1e-6:
            break
        k = (values - values[0]) / q
        if bool(np.all(np.abs(k - np.round(k)) < 1e-3)):
            return q
    return 0.0


def warnings_for(ident: Identification) -> list[str]:
    """Plain-language cautions about what limits this fit's intervals."""
    res = ident.fit
    out = []
    q = encoder_resolution(ident.data.theta)
    tr = res.train['theta']
    ripple = 0.0
    for ws, a, b, we in res.shooting:
        sel = (tr.t >= a) & (tr.t < b)
        if sel.sum() > 5:
            c = np.polyfit(tr.t[sel], tr.yhat[sel], 1)
            ripple = max(ripple, float(np.ptp(tr.yhat[sel] - np.polyval(c, tr.t[sel]))))
    ripple_free = [n for n in ('d_c', 'I', 'motor_torque_speed') if n in res.names]
    if q > 0 and ripple > 0 and q > 0.2 * ripple and ripple_free:
        out.append(f'the encoder resolution ({np.degrees(q):.3g} deg) is coarse against the '
                   f'crank speed ripple ({np.degrees(ripple):.3g} deg peak to peak) that fixes '
                   f'{", ".join(ripple_free)} (with the torque): their intervals are optimistic '
                   '(2-3x on synthetic data with a 1 deg encoder)')
    if res.scale.get('identifiable') is False:
        out.append('the common scale of ' + ', '.join(res.scale['members']) + ' is not '
                   'determined: give --calibration takes or --total-mass')
    if res.simulation_failures:
        out.append(f'{res.simulation_failures} simulations failed during the fit')
    at_bound = [n for n in res.names if n in res.values and res.std.get(n, 0) == 0]
    if at_bound:
        out.append(f'parameters with zero variance (at a bound?): {", ".join(at_bound)}')
    out.extend(ident.notes)
    out.extend(unmet_anchors(ident))
    return out


def unmet_anchors(ident: Identification) -> list[str]:
    """Mass information the fit did not meet (it then did not anchor the scale): the weighed
    M + m or the pulley's inertial mass, off by more than 5 se and 1 %."""
    res = ident.fit
    out = []
    if ident.total_mass is not None:
        got, want = res.params.M + res.params.m, ident.total_mass
        if abs(got - want) > max(5e-4 * want, 0.01 * want):
            out.append(f'the weighed total mass was NOT met: fitted M + m = {got:.5g} kg vs '
                       f'--total-mass {want:.5g} kg; it did not anchor the scale')
    cal = ident.calibration
    if cal is not None and math.isfinite(cal.inertial_mass):
        got = float(cal.model_estimate(res.params)[0])
        if abs(got - cal.inertial_mass) > max(5 * cal.inertial_mass_se,
                                              0.01 * cal.inertial_mass):
            out.append(f'the pulley inertial mass was NOT met: fitted {got:.5g} kg vs '
                       f'calibration {cal.inertial_mass:.5g} kg; it did not anchor the scale')
    return out


def applied_torque(ident: Identification) -> tuple[float, list[dict]]:
    """u and the command levels (interfaces.md): u is the torque gain x the take's command
    level while the board walks (over the whole take, a rest at zero command excluded; the
    time-weighted mean of the levels of a staircase); each level: command [N m], time held
    [s], applied torque u [N m]. A constant torque (no command log): u = gain x torque."""
    res = ident.fit
    gain = res.params.torque_gain
    if not ident.data.uu.size or ident.data.constant_torque:
        return gain * res.params.torque, []
    levels = [{'command': c, 'duration_s': dt, 'u': gain * c}
              for c, dt in ident.data.command_levels()]
    return gain * ident.data.walking_command(), levels


def report_dict(ident: Identification) -> dict:
    """The JSON report as a dict (JSON-safe: inf/NaN become None)."""
    res = ident.fit
    u, levels = applied_torque(ident)
    params = {'M': res.params.M, 'm': res.params.m, 'u': u, 'mu': res.params.mu}
    for name, value in res.values.items():
        params.setdefault(name, value)
    intervals = {n: [_num(lo), _num(hi)] for n, (lo, hi) in res.intervals.items()}
    std = {n: _num(v) for n, v in res.std.items()}
    # u's interval (and each level's): from torque (constant command) or torque_gain
    # (command log): u = k x the fitted value with k the torque gain or the command level
    for src in ('torque', 'torque_gain'):
        if src in res.values and res.values[src] > 0:
            lo, hi = res.intervals[src]
            k = u / res.values[src]
            intervals['u'] = [_num(k * lo), _num(k * hi)]
            std['u'] = _num(k * res.std[src])
            if src == 'torque_gain':
                for level in levels:
                    level['interval'] = [_num(level['command'] * lo),
                                         _num(level['command'] * hi)]
            break
    if levels:
        intervals['u_levels'] = [level.get('interval', [None, None]) for level in levels]
    warnings = warnings_for(ident)
    scale = {k: (_num(v) if isinstance(v, float) else v) for k, v in res.scale.items()}
    if unmet_anchors(ident):
        scale['anchors_met'] = False
    heldout_fp = ident.heldout_fit_percent()
    heldout_rmse = ident.heldout_rmse()
    return json_safe({
        'params': {k: _num(v) for k, v in params.items()},
        'intervals': intervals,
        'std': std,
        'confidence': 0.95,
        'free': list(res.names),
        'measurement': {k: _num(v) for k, v in res.measurement.items()},
        'u_levels': [level['u'] for level in levels] if levels else None,
        'command_levels': levels,
        'fit_percent': {'train': {c: _num(v) for c, v in res.fit_percent().items()},
                        'heldout': {c: _num(v) for c, v in heldout_fp.items()}},
        'rmse': {'train': {c: _num(tr.rmse()) for c, tr in res.train.items()},
                 'heldout': {c: _num(v) for c, v in heldout_rmse.items()}},
        'heldout_rmse_m': _num(heldout_rmse.get('x1', float('nan'))),
        'split_time': ident.split,
        'covariance': {'names': list(res.names),
                       'matrix': [[_num(v) for v in row] for row in res.covariance]},
        'correlations': {'names': list(res.names),
                         'matrix': [[_num(v) for v in row] for row in res.correlations]},
        'unidentifiable': [{'components': d.components, 'sd': _num(d.sd), 'kind': d.kind,
                            'combination': d.text} for d in res.directions],
        'scale': scale,
        'sigma': res.sigma,
        'priors': list(res.priors),
        'calibration': None if ident.calibration is None else ident.calibration.to_dict(),
        'total_mass': ident.total_mass,
        'data_checks': ident.checks,
        'warnings': warnings,
        'data': {'source': ident.data.source, 't_ref': ident.data.t_ref,
                 'span_s': [ident.data.t_start, ident.data.t_end],
                 'samples': {'board': int(ident.data.tb.size),
                             'slider': int(ident.data.ts.size),
                             'encoder': int(ident.data.te.size),
                             'command_changes': int(ident.data.tu.size)}},
        'solver': {'cost': res.cost, 'rss': res.rss, 'n_data': res.n_data,
                   'n_params': res.n_params, 'bic': res.bic(), 'nfev': res.nfev,
                   'success': res.success,
                   'message': res.message, 'wall_time_s': res.wall_time,
                   'n_residuals': res.n_residuals, 'windows': len(res.shooting),
                   'simulation_failures': res.simulation_failures, 'rtol': res.rtol},
    })


def markdown(ident: Identification, report: dict, plots: list[str]) -> str:
    """A human-readable report (markdown)."""
    res = ident.fit
    lines = [f'# Identification of {ident.data.source or "experiment"}', '']
    lines += ['## Parameters (95 % confidence intervals)', '',
              '| parameter | value | std | interval |', '| --- | --- | --- | --- |']
    for name, value in report['params'].items():
        sd = report['std'].get(name)
        iv = report['intervals'].get(name)
        ivs = '-' if iv is None else ('not determined' if None in iv else
                                      f'[{iv[0]:.6g}, {iv[1]:.6g}]')
        sds = '-' if name not in report['std'] else ('inf' if sd is None else f'{sd:.3g}')
        lines.append(f'| {name} | {value:.6g} | {sds} | {ivs} |' if value is not None
                     else f'| {name} | - | {sds} | {ivs} |')
    if report['u_levels']:
        lines += ['', 'u_levels (applied torque per command level): ' + ', '.join(
            f'{lv["command"]:.4g} N m x gain -> {lv["u"]:.5g} N m ({lv["duration_s"]:.2f} s)'
            for lv in report['command_levels'])]
    if report['warnings']:
        lines += ['', '**Warnings:**', ''] + [f'- {w}' for w in report['warnings']]
    lines += ['', 'Intervals are conditional on the fixed parameters (r, l, I, d_c, slider angle, '
              '...): an error in an assumed value moves the estimates by more than them.',
              '', '## Identifiability', '']
    sc = res.scale
    if sc.get('members'):
        if sc.get('identifiable'):
            lines.append(f'The common scale of {", ".join(sc["members"])} is fixed '
                         f'(sd {sc["sd_log"]:.2g} in log units) by: '
                         f'{"; ".join(sc["anchored_by"]) or "nothing"}.')
        else:
            lines.append(f'**The common scale of {", ".join(sc["members"])} is NOT determined '
                         '(the equations are invariant under it).** Give a calibration take '
                         '(--calibration TAKE:KG) or the weighed total mass (--total-mass KG).')
    if res.directions:
        lines += ['', 'Directions the data cannot fix (sd > threshold):', '']
        for d in res.directions:
            sd = 'inf' if not math.isfinite(d.sd) else f'{d.sd:.3g}'
            lines.append(f'- [{d.kind}] {d.text} (sd {sd})')
    else:
        lines.append('')
        lines.append('Every free parameter is determined by the data (no weak direction).')
    lines += ['', '## Fit (NRMSE fit %)', '', '| channel | fitted segment | held-out |',
              '| --- | --- | --- |']
    for c in CHANNELS:
        tr = report['fit_percent']['train'].get(c)
        ho = report['fit_percent']['heldout'].get(c)
        lines.append(f'| {c} | {"-" if tr is None else f"{tr:.2f}"} | '
                     f'{"-" if ho is None else f"{ho:.2f}"} |')
    lines += ['', f'Held-out segment from t = {ident.split:.2f} s (free-run simulation from the '
              'state at the end of the fitted segment).', '', '## Data checks', '']
    issues = ident.checks.get('issues', [])
    dropped = (ident.checks.get('screening') or {}).get('dropped')
    if dropped:
        for topic, rows in dropped['samples'].items():
            lines.append(f'- dropped from {topic}: ' + ', '.join(
                f'sample {i} (stamp {t:.6f} s)' for i, t in rows))
        if dropped['span'] is not None:
            lines.append(f'- cut to the span without a jump: stamps {dropped["span"]} '
                         f'(samples outside: {dropped["cut"]})')
    lines += ([f'- {i["severity"]} {i["topic"]} {i["kind"]} x{i["count"]} {i["detail"]}'
               for i in issues] or ['No issue found.'])
    lines += ['', '## Solver', '',
              f'{report["solver"]["nfev"]} evaluations, {report["solver"]["windows"]} '
              f'shooting windows, {report["solver"]["wall_time_s"]:.1f} s, '
              f'{report["solver"]["message"]}', '']
    for p in plots:
        lines.append(f'![{p}]({p})')
    return '\n'.join(lines) + '\n'


def plot(ident: Identification, out: Path) -> list[str]:
    """Measured vs simulated (like the paper's Fig. 15) and residuals per channel (PNGs)."""
    import matplotlib  # noqa: PLC0415
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt  # noqa: PLC0415
    res = ident.fit
    files = []
    th = res.train['theta']
    rate = float(np.polyfit(th.t, th.y, 1)[0]) if th.t.size > 1 else 0.0
    fig, axes = plt.subplots(len(CHANNELS), 1, figsize=(10, 9), sharex=True)
    for ax, c in zip(axes, CHANNELS):
        tr = res.train[c]
        y, yhat = _display(c, tr, rate)
        ax.plot(tr.t, y, '.', ms=2, color='0.4', label='measured')
        ax.plot(tr.t, yhat, '-', lw=1, color='C0', label='model (fitted)')
        if c in ident.heldout:
            ho = ident.heldout[c]
            y, yhat = _display(c, ho, rate)
            ax.plot(ho.t, y, '.', ms=2, color='0.6')
            ax.plot(ho.t, yhat, '-', lw=1, color='C3', label='model (held-out free run)')
        ax.axvline(ident.split, color='k', lw=0.5, ls='--')
        ax.set_ylabel(f'{CHANNEL_TITLES[c]} [{CHANNEL_UNITS[c]}]', fontsize=8)
    axes[0].legend(loc='best', fontsize=8)
    axes[-1].set_xlabel('time [s]')
    fig.suptitle('measured vs simulated')
    fig.tight_layout()
    fig.savefig(out / 'fit.png', dpi=110)
    plt.close(fig)
    files.append('fit.png')
    fig, axes = plt.subplots(len(CHANNELS), 1, figsize=(10, 9), sharex=True)
    for ax, c in zip(axes, CHANNELS):
        tr = res.train[c]
        scale = 1e3 if CHANNEL_UNITS[c] == 'm' else 1.0
        ax.plot(tr.t, scale * (tr.y - tr.yhat), '.', ms=2, color='C0')
        if c in ident.heldout:
            ho = ident.heldout[c]
            ax.plot(ho.t, scale * (ho.y - ho.yhat), '.', ms=2, color='C3')
        ax.axhline(0, color='k', lw=0.5)
        ax.set_ylabel(f'{c} [{"mm" if scale == 1e3 else CHANNEL_UNITS[c]}]')
    axes[-1].set_xlabel('time [s]')
    fig.suptitle('residuals (measured - model)')
    fig.tight_layout()
    fig.savefig(out / 'residuals.png', dpi=110)
    plt.close(fig)
    files.append('residuals.png')
    return files


def write(ident: Identification, out_dir: str | Path, *, plots: bool = True) -> dict:
    """Write identified.yaml, report.json, report.md (+ fit.png, residuals.png) to out_dir.

    Returns the report dict. Raises IdentError when out_dir cannot be written.
    """
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise IdentError(f'cannot create output directory {out}: {err}') from err
    report = report_dict(ident)
    res = ident.fit
    header = (f'identified by kf_board_ros identify from {ident.data.source}\n'
              f'M = {res.params.M:.6g} kg, m = {res.params.m:.6g} kg, '
              f'u = {report["params"]["u"]:.6g} N m, '
              f'mu = {res.params.mu:.6g}')
    extra = None
    if ident.data.tu.size and not ident.data.constant_torque:
        extra = {'torque_profile_times': [float(t - ident.data.tu[0]) for t in ident.data.tu],
                 'torque_profile_values': [float(v) for v in ident.data.uu]}
    files = []
    try:
        (out / 'identified.yaml').write_text(to_ros_yaml(res.params, extra=extra,
                                                         header=header))
        (out / 'report.json').write_text(json.dumps(report, indent=2, allow_nan=False))
        if plots:
            files = plot(ident, out)
        (out / 'report.md').write_text(markdown(ident, report, files))
    except OSError as err:
        raise IdentError(f'cannot write the report to {out}: {err}') from err
    return report

