"""Write a diagnosis: report.json (interfaces.md), extended.yaml, report.md and PNG plots."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from kf_board_ros.doctor.diagnostics import metrics_table
from kf_board_ros.doctor.doctor import Diagnosis
from kf_board_ros.doctor.errors import ReportWriteError
from kf_board_ros.ident.errors import IdentError
from kf_board_ros.ident.fit import heldout_traces, join_traces
from kf_board_ros.model.errors import ModelError
from kf_board_ros.model.params import to_ros_yaml


def _heldout_traces(result, data):
    return join_traces(heldout_traces(result, data))


def plot(diag: Diagnosis, out: Path) -> list[str]:
    """residuals.png (base residual per channel vs time and vs crank phase) and heldout.png
    (held-out board position: measured, base, extended). Returns the file names written."""
    import matplotlib  # noqa: PLC0415  (plotting is optional for the core)
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt  # noqa: PLC0415
    files = []
    pred = diag.prediction
    fig, axes = plt.subplots(4, 2, figsize=(12, 10), constrained_layout=True)
    units = {'x1': ('mm', 1e3), 'slider_x': ('mm', 1e3), 'slider_z': ('mm', 1e3),
             'theta': ('deg', 180 / math.pi)}
    for i, c in enumerate(('x1', 'slider_x', 'slider_z', 'theta')):
        u, k = units[c]
        res = (pred.yhat[c] - pred.y[c]) * k
        axes[i, 0].plot(pred.t[c], res, '.', ms=1.5)
        axes[i, 0].set_ylabel(f'{c} residual [{u}]')
        if pred.states:
            ph = np.mod(pred.states[c]['theta'], 2 * math.pi)
            axes[i, 1].plot(ph, res, '.', ms=1.5)
        axes[i, 1].set_xlabel('crank phase [rad]' if i == 3 else '')
    axes[3, 0].set_xlabel('time [s]')
    fig.suptitle('base model residuals (model - measured), training span')
    fig.savefig(out / 'residuals.png', dpi=90)
    plt.close(fig)
    files.append('residuals.png')
    try:
        base_tr = _heldout_traces(diag.base, diag.data)['x1']
        ext_tr = (_heldout_traces(diag.extended.result, diag.data)['x1']
                  if diag.extended is not None else None)
    except (IdentError, ModelError):
        return files
    fig, ax = plt.subplots(2, 1, figsize=(12, 7), constrained_layout=True, sharex=True)
    ax[0].plot(base_tr.t, base_tr.y * 1e3, 'k.', ms=2, label='measured')
    ax[0].plot(base_tr.t, base_tr.yhat * 1e3, '-', label='base model')
    ax[1].plot(base_tr.t, (base_tr.yhat - base_tr.y) * 1e3, '-', label='base')
    if ext_tr is not None:
        ax[0].plot(ext_tr.t, ext_tr.yhat * 1e3, '-', label=f'extended ({diag.extended.effect})')
        ax[1].plot(ext_tr.t, (ext_tr.yhat - ext_tr.y) * 1e3, '-', label='extended')
    ax[0].set_ylabel('board x [mm]')
    ax[1].set_ylabel('prediction error [mm]')
    ax[1].set_xlabel('time [s] (held-out tail, free-run prediction)')
    ax[0].legend()
    ax[1].legend()
    fig.savefig(out / 'heldout.png', dpi=90)
    plt.close(fig)
    files.append('heldout.png')
    return files


def markdown(diag: Diagnosis, rep: dict, images: list[str]) -> str:
    """The human report."""
    d = diag.diagnostics
    lines = [f'# Model doctor: {rep["inputs"].get("source") or "recording"}', '']
    if not rep['discrepancy_detected']:
        lines += ["**No discrepancy beyond the sensor noise**: the paper's model, fitted, "
                  'explains this recording (cause: none).', '']
    elif rep['cause'] == 'unexplained':
        lines += ['**Discrepancy detected, cause unexplained** by the candidate effects.', '',
                  f'Residual: {rep.get("unexplained_description")}', '']
    else:
        g = rep['gain']
        form = rep['extended'].get('form')
        lines += [f'**Cause: `{rep["cause"]}`**' + (f' ({form} law)' if form else '')
                  + f' -- {_meaning(rep["extended"].get("candidate", rep["cause"]))}', '',
                  f'Held-out RMSE of the board position: base '
                  f'{rep["baseline"]["heldout_rmse_m"] * 1e3:.3f} mm, extended '
                  f'{rep["extended"]["heldout_rmse_m"] * 1e3:.3f} mm (gain {g:.2f}).', '']
        cg = rep.get('channel_gains') or {}
        lines += ['Held-out gain per channel (free run): ' + ', '.join(
            f'{c} {v:+.2f}' for c, v in cg.items() if v is not None) + '.', '']
        if rep.get('second_cause'):
            lines += [f'Second stage: jointly with `{rep["second_cause"]}` the model predicts '
                      'the held-out data better still.', '']
        if rep.get('remaining_discrepancy'):
            lines += ['**Not the whole story**: the extended model still misfits beyond the '
                      f'sensor noise. {rep.get("remaining_description") or ""}', '']
        else:
            lines += ['The extended model explains the recording to the sensor noise.', '']
    if rep.get('takes'):
        def mm_(part, key):
            v = (part or {}).get(key)
            return f'{v * 1e3:.3f}' if v is not None else '-'
        lines += ['## Takes (fitted jointly)', '',
                  '| take | heading | yaw [deg] | fit RMSE x1 base / ext [mm] | held-out RMSE '
                  'x1 base / ext [mm] |', '| --- | --- | --- | --- | --- |']
        for t in rep['takes']:
            fit, ho = t['fit_rmse'], t['heldout_rmse']
            yaw = f'{t["yaw_deg"]:.0f}' if t['yaw_deg'] is not None else '-'
            lines.append(f'| {t["source"]} | {t["heading"]:+d} ({t["heading_from"]}) | {yaw} | '
                         f'{mm_(fit["baseline"], "x1")} / {mm_(fit["extended"], "x1")} | '
                         f'{mm_(ho["baseline"], "x1")} / {mm_(ho["extended"], "x1")} |')
        lines.append('')
    lines += ['## Evidence', ''] + [f'- {r}' for r in rep['reasons']] + ['']
    lines += ['## Residual statistics (base fit, training span)', '',
              f'- chi-square excess {d.chi2_excess:.1f} sd (RSS {d.rss:.0f}, {d.dof} dof)',
              *(f'- {c}: rms {d.channel_rms[c]:.2f} sigma, Ljung-Box Q {lb["Q"]:.0f} '
                f'(p {lb["p"]:.1e})' for c, lb in d.ljung_box.items()),
              f'- stick fraction: measured {d.stick["measured_fraction"]:.2f}, model (same '
              f'estimator) {d.stick["model_fraction_same_estimator"]:.2f}, model modes '
              f'{d.stick["model_fraction"]:.2f}',
              f'- residual spectrum: {d.spectrum["dominant_hz"]:.2f} Hz dominant '
              f'(crank {d.spectrum["crank_hz"]:.2f} Hz)', '']
    rows = metrics_table(d.gait)
    if rows:
        lines += ['| gait metric | measured | base model |', '| --- | --- | --- |']
        lines += [f'| {k} | {a:.4g} | {b:.4g} |' for k, a, b in rows] + ['']
    lines += ['## Candidates (score test from the base fit, refits)', '',
              '| effect | score LM | explained fraction | identifiable | delta BIC | '
              'held-out RMSE [mm] |', '| --- | --- | --- | --- | --- | --- |']
    refit = {r.get('candidate', r['effect']): r for r in rep['ranking']}
    for s in rep['screening']:
        r = refit.get(s['effect'])
        lines.append(f'| {s["effect"]} | {s["lm"]:.1f} | {s["explained_fraction"]:.3f} | '
                     f'{"no (confounded)" if s["confounded"] else "yes"} | '
                     f'{r["delta_bic"]:.1f} | {r["heldout_rmse_m"] * 1e3:.3f} |' if r else
                     f'| {s["effect"]} | {s["lm"]:.1f} | {s["explained_fraction"]:.3f} | '
                     f'{"no (confounded)" if s["confounded"] else "yes"} | - | - |')
    lines.append('')
    if rep['confounded']:
        lines += ['## Confounded in this recording', '']
        for c in rep['confounded']:
            big = sorted(c['absorbed_by'].items(), key=lambda kv: -abs(kv[1]))[:3]
            lines.append(f'- `{c["effect"]}`: absorbed by {c["description"]} (a smallest '
                         'plausible instance looks like '
                         + ', '.join(f'{k} {v:+.3g}' for k, v in big)
                         + f'). Separate it with: {c["experiment"]}.')
        lines.append('')
    lines += [f'![{name}]({name})' for name in images]
    return '\n'.join(lines) + '\n'


def _meaning(effect_id: str) -> str:
    from kf_board_ros.doctor.effects import CANDIDATES  # noqa: PLC0415
    return CANDIDATES[effect_id].meaning


def write(diag: Diagnosis, out: str | Path, *, plots: bool = True) -> dict:
    """Write report.json, extended.yaml (the extended or, without a cause, the base model),
    report.md and the plots into ``out``. Returns the report dict."""
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        rep = diag.report()
        (out / 'report.json').write_text(json.dumps(rep, indent=2) + '\n')
        params = diag.extended.params if diag.extended is not None else diag.base_params
        header = (f'model doctor: base model extended with {diag.extended.effect}'
                  if diag.extended is not None else
                  'model doctor: no effect named; this is the fitted base model')
        (out / 'extended.yaml').write_text(to_ros_yaml(params, header=header))
        images = plot(diag, out) if plots else []
        (out / 'report.md').write_text(markdown(diag, rep, images))
    except OSError as err:
        raise ReportWriteError(f'cannot write the doctor report to {out}: {err}') from err
    return rep
