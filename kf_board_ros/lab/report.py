"""The lab report: markdown + PNG (measured vs the twins before/after, the cause, the gain)."""
from __future__ import annotations

import datetime
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from kf_board_ros.lab.compare import gain
from kf_board_ros.lab.errors import StageError

LABELS = {'before': 'twin before (its own parameters)',
          'identified': 'twin identified (base model)',
          'extended': 'twin after: extended by the doctor (= identified if no effect named)'}


def live_scores(bag: Path, namespace: str, twins: tuple[str, ...]) -> dict[str, float]:
    """RMSE [m] of each live twin's board x against the replayed measurement in ``bag``.

    Both are aligned on the first non-zero replayed command (the twins start moving when it
    arrives); displacements from that instant; header stamps (replay restamped to now).
    """
    from kf_board_ros.bag.reader import read_experiment
    meas = read_experiment(bag, namespace)
    if len(meas.torque_command) == 0 or len(meas.board) == 0:
        raise StageError(f'replay bag {bag}: the replayed board/pose or command is missing')
    cmd_t = np.asarray(meas.torque_command.stamp)
    nz = np.flatnonzero(np.abs(np.asarray(meas.torque_command.value)) > 0)
    if nz.size == 0:
        raise StageError(f'replay bag {bag}: no non-zero torque command was replayed')
    t0 = float(cmd_t[nz[0]])
    end = float(cmd_t[nz[-1]])
    mt = np.asarray(meas.board.stamp)
    mx = np.asarray(meas.board.position[:, 0])
    before = mt <= t0
    x0 = float(np.median(mx[before][-30:])) if before.any() else float(mx[0])
    win = (mt >= t0) & (mt <= end)
    out = {}
    for name in twins:
        twin = read_experiment(bag, f'/twin/{name}')
        if len(twin.board) < 10:
            raise StageError(f'replay bag {bag}: the {name} twin published '
                             f'{len(twin.board)} board poses')
        tt = np.asarray(twin.board.stamp)
        tx = np.asarray(twin.board.position[:, 0])
        order = np.argsort(tt)
        tt, tx = tt[order], tx[order]
        xt0 = float(np.interp(t0, tt, tx))
        pred = np.interp(mt[win], tt, tx) - xt0
        out[name] = float(np.sqrt(np.mean((pred - (mx[win] - x0)) ** 2)))
    return out


def _fmt(value: Any, scale: float = 1.0, digits: int = 4) -> str:
    if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
        return f'{value * scale:.{digits}g}'
    return '-' if value is None else str(value)


def _plots(pipeline_data: Any, predictions: dict[str, Any], run_dir: Path) -> list[Path]:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    paths = []
    colors = {'before': 'tab:red', 'identified': 'tab:orange', 'extended': 'tab:green'}
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True,
                             gridspec_kw={'height_ratios': [3, 2, 1]})
    first = next(iter(predictions.values()))
    axes[0].plot(first.t, first.x_meas * 1e3, 'k', lw=2, label='measured (mocap, held-out run)')
    for name, pred in predictions.items():
        axes[0].plot(pred.t, pred.x_twin * 1e3, color=colors.get(name), lw=1.2,
                     label=f'{LABELS.get(name, name)}: RMSE {pred.rmse * 1e3:.2f} mm')
        axes[1].plot(pred.t, (pred.x_twin - pred.x_meas) * 1e3, color=colors.get(name), lw=1.2,
                     label=name)
    data = pipeline_data
    axes[2].step(data.t_cmd, data.u_cmd, where='post', color='0.3', lw=1.0)
    axes[2].set_ylabel('command [N m]')
    axes[0].set_ylabel('board displacement x [mm]')
    axes[0].legend(loc='upper left', fontsize=8)
    axes[0].set_title('Held-out validation run: measured board vs the twins (open loop)')
    axes[1].axhline(0, color='k', lw=0.5)
    axes[1].set_ylabel('twin - measured [mm]')
    axes[2].set_xlabel('time since the first command [s]')
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    path = run_dir / 'report_validation.png'
    fig.savefig(path, dpi=110)
    plt.close(fig)
    paths.append(path)
    return paths


def write_report(result: Any, options: Any, pipeline: Any | None = None) -> Path:
    """Write RUN/report.md (+ PNGs, report.json) from a LabResult; return the markdown path."""
    run = Path(result.run_dir)
    doctor = result.doctor_report or {}
    ident = result.identify_report or {}
    truth = result.truth
    hidden = list(result.hidden_effects)
    cause = doctor.get('cause')
    ties = list(doctor.get('equally_explained_by') or [])
    # a hidden effect the doctor reports as explaining the data equally well (BIC within its
    # tie margin: e.g. floor_slope and direction_dependent_friction at one operating point)
    verdict = 'MATCH' if cause in hidden else \
        'MATCH (equally explained)' if set(ties) & set(hidden) else 'MISMATCH'
    s = result.scores
    gain_total = gain(s.get('before', float('nan')), s.get('extended', float('nan')))
    gain_ext = gain(s.get('identified', float('nan')), s.get('extended', float('nan')))
    lines = [
        '# Virtual lab report', '',
        f'Run: `{run}`, {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M:%S} UTC.',
        '',
        '## Verdict', '',
        f'- Hidden cause (the lab\'s truth): **{", ".join(hidden) or "none"}**',
        f'- Cause named by the doctor: **{cause}** '
        f'(discrepancy detected: {doctor.get("discrepancy_detected")})'
        + (f', equally explained by {", ".join(ties)}' if ties else '') + f' -> **{verdict}**',
        f'- Held-out RMSE of board x (validation run, open loop): before '
        f'{_fmt(s.get("before"), 1e3)} mm, identified {_fmt(s.get("identified"), 1e3)} mm, '
        f'identified + extended {_fmt(s.get("extended"), 1e3)} mm',
        f'- Gain (1 - after/before): **{_fmt(gain_total, 1, 3)}**; gain of the extension alone '
        f'(1 - extended/identified): {_fmt(gain_ext, 1, 3)}; the doctor\'s own gain (its '
        f'held-out split of the identification run): {_fmt(doctor.get("gain"), 1, 3)}',
        '- Held-out RMSE averaged over each crank revolution (walking progress, insensitive to '
        'the phase within a cycle): ' + ', '.join(
            f'{k} {_fmt(v, 1e3)} mm' for k, v in result.cycle_scores.items()),
    ]
    if result.live_scores:
        lines.append('- Live twins (sim_node) beside the replayed validation run, RMSE of board '
                     'x: ' + ', '.join(f'{k} {_fmt(v, 1e3)} mm'
                                       for k, v in result.live_scores.items()))
    lines += ['', '## Parameters', '',
              '| parameter | hidden truth | twin before | identified | extended |',
              '| --- | --- | --- | --- | --- |']
    params = {}
    if pipeline is not None:
        try:
            params = pipeline.twin_params()
        except (OSError, ValueError):
            params = {}
    keys = ['M', 'm', 'mu', 'torque', 'mu_s', 'viscous_friction', 'mu_backward_delta',
            'floor_slope', 'sensor_latency', 'wheel_inertia', 'rod_mass_fraction',
            'guide_friction', 'motor_torque_speed', 'torque_gain']
    for key in keys:
        row = [getattr(truth.params, key, None) if truth else None]
        row += [getattr(params.get(n), key, None) if params.get(n) is not None else None
                for n in ('before', 'identified', 'extended')]
        if key == 'mu_s' and truth is not None:
            row[0] = truth.params.mu_static
        if key == 'torque':
            row[0] = 'commanded profile'
        lines.append(f'| {key} | ' + ' | '.join(_fmt(v) for v in row) + ' |')
    if 'intervals' in ident:
        lines += ['', f'Identify intervals: `{json.dumps(ident["intervals"])[:400]}`']
    ranking = doctor.get('ranking') or []
    if ranking:
        lines += ['', '## Doctor ranking', '', '| effect | delta BIC | held-out RMSE [mm] |',
                  '| --- | --- | --- |']
        for entry in ranking[:10]:
            lines.append(f'| {entry.get("effect")} | {_fmt(entry.get("delta_bic"))} | '
                         f'{_fmt(entry.get("heldout_rmse_m"), 1e3)} |')
    figures = []
    if pipeline is not None and getattr(pipeline, 'predictions', None):
        figures = _plots(pipeline.validation_data, pipeline.predictions, run)
    if figures:
        lines += ['', '## Figures', ''] + [f'![{p.stem}]({p.name})' for p in figures]
    lines += ['', '## Files', '']
    for name, bag in result.bags.items():
        lines.append(f'- bag `{name}`: `{bag}`')
    for label, path in (('identified parameters', result.identified_yaml),
                        ('extended parameters', result.extended_yaml),
                        ('doctor report', run / 'doctor' / 'report.json'),
                        ('hidden truth', run / 'truth' / 'truth.yaml'),
                        ('child logs', run / 'logs')):
        if path is not None:
            lines.append(f'- {label}: `{path}`')
    if result.stage_times:
        lines += ['', '## Stage times', '', ' | '.join(
            f'{k} {v:.1f} s' for k, v in result.stage_times.items())]
    md = run / 'report.md'
    md.write_text('\n'.join(lines) + '\n')
    summary = {
        'hidden_effects': hidden, 'cause': cause, 'equally_explained_by': ties,
        'match': verdict.startswith('MATCH'),
        'heldout_rmse_m': s, 'heldout_cycle_rmse_m': result.cycle_scores, 'gain': gain_total, 'gain_extension': gain_ext,
        'doctor_gain': doctor.get('gain'), 'live_rmse_m': result.live_scores,
        'figures': [str(p) for p in figures], 'bags': {k: str(v) for k, v in result.bags.items()},
        'stage_times_s': result.stage_times,
    }
    (run / 'report.json').write_text(json.dumps(summary, indent=2, default=str))
    return md
