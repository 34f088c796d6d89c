"""The lab report: markdown + PNG (measured vs the twins before/after, the cause, the gain)."""
from __future__ import annotations

import dataclasses
import datetime
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from kf_board_ros.lab.compare import gain
from kf_board_ros.lab.errors import StageError
from kf_board_ros.model import registry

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


# The parameters the report shows: the base model's identified ones, identify's applied torque
# ``u``, then every effect's parameter; units and meanings from the registry (each defined
# once there), ``u`` being identify's output, not a parameter.
_U_UNIT = 'N m'
_U_MEANING = "applied crank torque at the take's command level (identify)"
TABLE_KEYS = ('M', 'm', 'mu', 'u', 'torque_gain') + tuple(e.param for e in registry.EFFECT_SPECS)


def unit_of(name: str) -> str:
    """SI unit of a parameter shown in the report ('-': dimensionless; '?' unknown)."""
    if name == 'u':
        return _U_UNIT
    unit = registry.unit_of(name)
    return '?' if unit is None else unit


def _meaning(name: str, default: str = '') -> str:
    if name == 'u':
        return _U_MEANING
    spec = registry.PARAMETER.get(name)
    return default if spec is None else spec.label


def format_interval(interval: Any, digits: int = 4) -> str:
    """``[lo, hi]`` of a report.json as text: '[0.1102, 0.1157]' (more digits where 4 would
    print both ends alike), 'not determined' when a bound is missing or infinite (JSON null),
    '-' without an interval."""
    if interval is None:
        return '-'
    try:
        lo, hi = interval
    except (TypeError, ValueError):
        return f'malformed ({interval!r:.40})'
    ok = [isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
          for v in (lo, hi)]
    if not all(ok):
        return 'not determined'
    # a narrow interval gets the digits that tell its ends apart (at most 8)
    while digits < 8 and lo != hi and f'{lo:.{digits}g}' == f'{hi:.{digits}g}':
        digits += 1
    return f'[{lo:.{digits}g}, {hi:.{digits}g}]'


def parameter_table(truth_params: Any, twins: dict[str, Any], ident: dict[str, Any]
                    ) -> list[str]:
    """Markdown table: parameter, unit, meaning, hidden truth, the three twins, identify's 95 %
    interval. ``truth_params``: the truth's BoardParams-like (None: a real rig, no truth
    column); ``twins``: name -> BoardParams of before/identified/extended (missing ones shown
    '-'); ``ident``: identify's report.json (its ``params`` give ``u``, its ``intervals`` the
    last column)."""
    conf = ident.get('confidence', 0.95)
    conf_text = f'{conf * 100:g} %' if isinstance(conf, (int, float)) else str(conf)
    lines = [f'| parameter | unit | meaning | hidden truth | twin before | identified | '
             f'extended | identify {conf_text} interval |',
             '| --- | --- | --- | ---: | ---: | ---: | ---: | --- |']
    intervals = ident.get('intervals') or {}
    ident_params = ident.get('params') or {}
    for key in TABLE_KEYS:
        if key == 'u':
            row = [None, None, ident_params.get('u'), None]
        else:
            row = [getattr(truth_params, key, None) if truth_params is not None else None]
            row += [getattr(twins.get(n), key, None) for n in ('before', 'identified',
                                                                'extended')]
            spec = registry.PARAMETER.get(key)
            if spec is not None and spec.excess_over and truth_params is not None \
                    and row[0] is None:     # unset: it is the value it is an excess over
                row[0] = getattr(truth_params, spec.excess_over, None)
        lines.append(f'| {key} | {unit_of(key)} | {_meaning(key)} | '
                     + ' | '.join(_fmt(v) for v in row)
                     + f' | {format_interval(intervals.get(key))} |')
    levels = ident.get('command_levels')
    for level in levels if isinstance(levels, list) else []:
        if not isinstance(level, dict):
            continue
        held = level.get('duration_s')
        lines.append(f'| u at {_fmt(level.get("command"))} N m | N m | applied torque at this '
                     'command level' + (f' (held {_fmt(held, digits=3)} s)' if held else '')
                     + f' | - | - | {_fmt(level.get("u"))} | - | '
                     f'{format_interval(level.get("interval"))} |')
    extra = sorted(k for k in intervals if k not in TABLE_KEYS and k != 'u_levels')
    for key in extra:
        lines.append(f'| {key} | {unit_of(key)} | {_meaning(key, "(identify)")} | - | - | '
                     f'{_fmt(ident_params.get(key))} | - | {format_interval(intervals[key])} |')
    if truth_params is None:          # a real rig: no hidden truth, no column for it
        lines = ['|'.join(cells[:4] + cells[5:]) for cells in (ln.split('|') for ln in lines)]
    return lines


def refit_verdict(entry: dict[str, Any], cause: Any, ties: list[str]) -> str:
    """How to read one refit of the doctor's ranking."""
    dbic = entry.get('delta_bic')
    lr = entry.get('likelihood_ratio')
    if not isinstance(dbic, (int, float)) or not math.isfinite(dbic):
        return '**refit failed** (no delta BIC)'
    if dbic > 0:
        if isinstance(lr, (int, float)) and lr < 0:
            return ('**refit failed** (delta BIC > 0: the extended fit ended worse than the '
                    'base fit it started from)')
        return ('**rejected** (delta BIC > 0: the extra parameter does not pay for itself; '
                'the data give no evidence of this effect)')
    if entry.get('effect') == cause:
        return 'named cause'
    if entry.get('effect') in ties:
        return 'explains the data equally well (tie)'
    return 'improves the fit, not chosen (the cause fits better or its held-out test failed)'


def ranking_table(doctor: dict[str, Any], limit: int = 10) -> list[str]:
    """The doctor's refits as a markdown table with a verdict per row."""
    ranking = doctor.get('ranking') or []
    if not ranking:
        return []
    cause = doctor.get('cause')
    ties = list(doctor.get('equally_explained_by') or [])
    lines = ['| effect | delta BIC | held-out RMSE [mm] | verdict |',
             '| --- | ---: | ---: | --- |']
    for entry in ranking[:limit]:
        lines.append(f'| {entry.get("effect")} | {_fmt(entry.get("delta_bic"))} | '
                     f'{_fmt(entry.get("heldout_rmse_m"), 1e3)} | '
                     f'{refit_verdict(entry, cause, ties)} |')
    failed = [e for e in ranking[:limit] if not (isinstance(e.get('delta_bic'), (int, float))
                                                 and e['delta_bic'] <= 0)]
    lines += ['', 'delta BIC = BIC(extended) - BIC(base) on the identification run: negative '
              'means the effect explains the data beyond its extra parameter.'
              + (f' {len(failed)} refit(s) with delta BIC > 0 are not evidence of anything.'
                 if failed else '')]
    return lines


@dataclasses.dataclass(frozen=True)
class Take:
    """What the identification take (the recording identify and the doctor saw) consisted of.

    levels: distinct non-zero commanded torques [N m] in their order; staircase: more than one
    command level (as the doctor saw it where it says); calibration_takes: pulley takes given;
    weighed_mass: total mass given [kg] (None: not weighed).
    """

    levels: tuple[float, ...] = ()
    staircase: bool = False
    calibration_takes: int = 0
    weighed_mass: float | None = None

    def describe(self) -> str:
        """One line: 'a torque staircase of 3 levels (0.13-0.2 N m), 2 pulley takes, ...'."""
        if self.staircase:
            span = (f' ({_fmt(min(self.levels), digits=3)}-{_fmt(max(self.levels), digits=3)} '
                    'N m)') if self.levels else ''
            n = f'{len(self.levels)} ' if self.levels else 'several '
            parts = [f'a torque staircase of {n}levels{span}']
        elif self.levels:
            parts = [f'a constant torque command ({_fmt(self.levels[0], digits=3)} N m)']
        else:
            parts = ['a constant torque command']
        parts.append(f'{self.calibration_takes} pulley calibration take(s)'
                     if self.calibration_takes else 'no pulley calibration take')
        parts.append(f'the weighed total mass ({_fmt(self.weighed_mass)} kg)'
                     if self.weighed_mass is not None else 'no weighed mass')
        return ', '.join(parts)


def take_of(result: Any, options: Any, doctor: dict[str, Any]) -> Take:
    """The identification take from the lab's experiment file, its pulley takes and what the
    doctor's report.json says it saw (``inputs``: constant_torque, calibration, total_mass)."""
    levels: list[float] = []
    path = getattr(options, 'experiment', None)
    if path is not None:
        from kf_board_ros.lab.profile import ProfileError, TorqueProfile
        try:
            for v in TorqueProfile.from_file(path).values:
                if v != 0.0 and v not in levels:
                    levels.append(float(v))
        except (ProfileError, OSError):
            levels = []
    inputs = doctor.get('inputs') or {}
    constant = inputs.get('constant_torque')
    staircase = (not constant) if isinstance(constant, bool) else len(levels) > 1
    takes = len(getattr(result, 'takes', ()) or ())
    if not takes and inputs.get('calibration'):
        takes = 1
    mass = inputs.get('total_mass')
    return Take(tuple(levels), staircase, takes,
                float(mass) if isinstance(mass, (int, float)) else None)


_NEEDS = {'staircase': 'a torque staircase (several command levels, e.g. 4 steps of 2-3 s)',
          'calibration': 'pulley calibration takes (paper Eq. 20-21, two or more hanging '
                         'masses: the inertial mass)',
          'total_mass': 'the weighed total mass M + m (--total-mass)'}


def advice(doctor: dict[str, Any], take: Take) -> list[str]:
    """What to measure next, from the doctor's recommendations, worded for this take: what
    the doctor's catalogue asks for and the take already has is never asked for again."""
    from kf_board_ros.doctor.effects import EFFECTS
    have = {'staircase': take.staircase, 'calibration': take.calibration_takes > 0,
            'total_mass': take.weighed_mass is not None}
    lines = []
    for rec in doctor.get('recommendations') or []:
        effect = str(rec.get('effect'))
        text = str(rec.get('experiment') or '')
        why = str(rec.get('why') or f'{effect} is not separated in this take')
        needs = list(EFFECTS[effect].needs) if effect in EFFECTS else []
        if 'staircase' in text and 'staircase' not in needs:
            needs.append('staircase')
        missing = [n for n in needs if not have.get(n, False)]
        if missing:
            already = [n for n in needs if n not in missing]
            line = f'- `{effect}`: {why}. Add ' + '; '.join(_NEEDS[n] for n in missing) + '.'
            if already:
                line += ' (The take already has ' + ', '.join(
                    _NEEDS[n].split(' (')[0] for n in already) + '.)'
            elif text:
                line += f" The doctor's catalogue: {text}."
        elif needs:
            nxt = []
            if 'staircase' in needs:
                span = (f'{_fmt(min(take.levels), digits=3)}-{_fmt(max(take.levels), digits=3)}'
                        ' N m' if take.levels else 'its levels')
                nxt.append(f'a staircase over a wider command range than this one ({span}: '
                           'other crank speeds) with longer steps')
            if 'calibration' in needs:
                nxt.append('pulley takes with more and heavier hanging masses (a wider force '
                           'range)')
            only = text.find('only a ')
            if only >= 0:
                nxt.append(text[only:].rstrip('.'))
            nxt = nxt or ['a take at another operating point']
            line = (f"- `{effect}`: {why}, although the take already is what the doctor's "
                    f'catalogue asks for ({take.describe()}). Next: ' + '; '.join(nxt) + '.')
        else:
            line = f'- `{effect}`: {why}. ' + (f'{text[0].upper()}{text[1:]}.' if text else '')
        lines.append(line)
    if not lines:
        lines.append('- Nothing to add: the doctor found no effect this take leaves confounded.')
    return lines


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


def _link(run: Path, rel: str, label: str) -> str:
    """A relative markdown link to RUN/rel, or a note that the stage did not write it."""
    return f'[{label}]({rel})' if (run / rel).exists() else f'{label} (`{rel}` not written)'


# figures of the other stages embedded in the lab report (relative to RUN), when written
STAGE_FIGURES = (('identify/fit.png', 'identify: the fit'),
                 ('identify/residuals.png', 'identify: residuals'),
                 ('doctor/residuals.png', 'doctor: residuals of the base model'),
                 ('doctor/heldout.png', 'doctor: held-out prediction, base vs extended'))


@dataclasses.dataclass(frozen=True)
class Outcome:
    """What a lab run concluded, for the report's verdict and its report.json.

    hidden: the lab's hidden effects (empty on a real rig); cause: the doctor's; ties: the
    effects the doctor reports as explaining the data equally well; verdict: 'MATCH',
    'MATCH (equally explained)', 'MISSED' (no cause named: 'unexplained' or no discrepancy
    detected, never a wrong cause), 'MISMATCH' (a cause named that the lab did not hide) or
    None (a real rig: no truth to judge by);
    gain: 1 - RMSE(extended) / RMSE(before); gain_extension: 1 - RMSE(extended) /
    RMSE(identified) (held-out board x of the validation run).
    """

    hidden: list[str]
    cause: Any
    ties: list[str]
    verdict: str | None
    gain: float
    gain_extension: float


def outcome_of(result: Any, doctor: dict[str, Any]) -> Outcome:
    """The Outcome of a LabResult given the doctor's report.json."""
    hidden = list(result.hidden_effects)
    cause = doctor.get('cause')
    ties = list(doctor.get('equally_explained_by') or [])
    # a hidden effect the doctor reports as explaining the data equally well (BIC within its
    # tie margin: e.g. floor_slope and direction_dependent_friction at one operating point)
    # a real rig (real_lab) has no hidden truth: the doctor's cause is reported, no verdict
    verdict = None if result.truth is None else 'MATCH' if cause in hidden else \
        'MATCH (equally explained)' if set(ties) & set(hidden) else \
        'MISSED' if cause in (None, 'unexplained') else 'MISMATCH'
    s = result.scores
    nan = float('nan')
    return Outcome(hidden, cause, ties, verdict,
                   gain(s.get('before', nan), s.get('extended', nan)),
                   gain(s.get('identified', nan), s.get('extended', nan)))


def _head_lines(run: Path, virtual: bool) -> list[str]:
    """Title, run directory and time, links to the stage reports."""
    return [
        '# Virtual lab report' if virtual else '# Lab report', '',
        f'Run: `{run}`, {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M:%S} UTC.',
        '', 'Stage reports: ' + _link(run, 'identify/report.md', 'identification report')
        + ', ' + _link(run, 'doctor/report.md', 'model doctor report') + '.',
        '']


def _one_take_lines(result: Any) -> list[str]:
    """What the one-take diagnosis left tied, when the lab recorded the separating takes."""
    one = getattr(result, 'doctor_one_take', None)
    if not one:
        return []
    return [f'- The identification take alone: **{one.get("cause")}**, equally explained by '
            f'{", ".join(one.get("equally_explained_by") or []) or "-"}; the lab then recorded '
            'the board turned around (bag `turned`) and the doctor named the cause above from '
            'both takes (RUN/doctor_one_take: the one-take report).']


def _verdict_lines(result: Any, doctor: dict[str, Any], outcome: Outcome, take: Take
                   ) -> list[str]:
    """The '## Verdict' section: the take, the cause (and the hidden one), RMSEs and gains."""
    ties = outcome.ties
    named = (f'- Cause named by the doctor: **{outcome.cause}** '
             f'(discrepancy detected: {doctor.get("discrepancy_detected")})'
             + (f', equally explained by {", ".join(ties)}' if ties else ''))
    cause_lines = [named] if outcome.verdict is None else [
        f'- Hidden cause (the lab\'s truth): **{", ".join(outcome.hidden) or "none"}**',
        named + f' -> **{outcome.verdict}**']
    s = result.scores
    lines = [
        '## Verdict', '',
        f'- Identification take: {take.describe()}.',
        *cause_lines,
        *_one_take_lines(result),
        f'- Held-out RMSE of board x (validation run, open loop): before '
        f'{_fmt(s.get("before"), 1e3)} mm, identified {_fmt(s.get("identified"), 1e3)} mm, '
        f'identified + extended {_fmt(s.get("extended"), 1e3)} mm',
        f'- **Gain: {_fmt(outcome.gain, 1, 3)}**, defined as 1 - RMSE(after) / RMSE(before): '
        'the held-out RMSE of board x on the validation run (which identify and the doctor '
        "never saw), after = the identified + extended twin, before = the twin's own "
        'parameters file. 1 = the misfit is gone, 0 = no better, < 0 = worse.',
        "- Other ratios (not the gain above): the extension's share, 1 - RMSE(extended) / "
        f'RMSE(identified) on the same run: {_fmt(outcome.gain_extension, 1, 3)}; the '
        "doctor's held-out score (its report's `gain`: 1 - extended / base model RMSE on the "
        f'held-out tail of the identification run): {_fmt(doctor.get("gain"), 1, 3)}.',
        '- Held-out RMSE averaged over each crank revolution (walking progress, insensitive to '
        'the phase within a cycle): ' + (', '.join(
            f'{k} {_fmt(v, 1e3)} mm' for k, v in result.cycle_scores.items()) or '-'),
    ]
    if result.live_scores:
        lines.append('- Live twins (sim_node) beside the replayed validation run, RMSE of board '
                     'x: ' + ', '.join(f'{k} {_fmt(v, 1e3)} mm'
                                       for k, v in result.live_scores.items()))
    return lines


def _parameter_lines(result: Any, ident: dict[str, Any], pipeline: Any | None) -> list[str]:
    """The '## Parameters' section: the truth, the three twins and identify's intervals."""
    params = {}
    if pipeline is not None:
        try:
            params = pipeline.twin_params()
        except (OSError, ValueError, AssertionError):
            params = {}
    truth = result.truth
    return (['', '## Parameters', '']
            + parameter_table(truth.params if truth else None, params, ident)
            + ['', "Units SI (- : dimensionless). Intervals: identify's, conditional on the "
               'fixed parameters; "not determined": the data do not bound it.'])


def _figure_lines(run: Path, figures: list[Path]) -> list[str]:
    """The '## Figures' section: the report's own figures, then the stages' ones written."""
    embedded = [(p.name, p.stem.replace('_', ' ')) for p in figures]
    embedded += [(rel, label) for rel, label in STAGE_FIGURES if (run / rel).exists()]
    if not embedded:
        return []
    lines = ['', '## Figures', '']
    for rel, label in embedded:
        lines += [f'![{label}]({rel})', '']
    return lines


def _file_lines(result: Any, run: Path) -> list[str]:
    """The '## Files' section (bags, parameter files, JSON reports, logs) and stage times."""
    lines = ['', '## Files', '']
    for name, bag in result.bags.items():
        lines.append(f'- bag `{name}`: `{bag}`')
    for label, path in (('identified parameters', result.identified_yaml),
                        ('extended parameters', result.extended_yaml),
                        ('identification report (JSON)', run / 'identify' / 'report.json'),
                        ('doctor report (JSON)', run / 'doctor' / 'report.json'),
                        ('hidden truth', run / 'truth' / 'truth.yaml' if result.truth else None),
                        ('child logs', run / 'logs')):
        if path is not None:
            lines.append(f'- {label}: `{path}`')
    if result.stage_times:
        lines += ['', '## Stage times', '', ' | '.join(
            f'{k} {v:.1f} s' for k, v in result.stage_times.items())]
    return lines


def _summary(result: Any, doctor: dict[str, Any], outcome: Outcome, figures: list[Path]
             ) -> dict[str, Any]:
    """The content of RUN/report.json."""
    return {
        'hidden_effects': outcome.hidden, 'cause': outcome.cause,
        'equally_explained_by': outcome.ties,
        'match': None if outcome.verdict is None else outcome.verdict.startswith('MATCH'),
        'heldout_rmse_m': result.scores, 'heldout_cycle_rmse_m': result.cycle_scores,
        'gain': outcome.gain,
        'gain_definition': '1 - heldout_rmse_m.extended / heldout_rmse_m.before',
        'gain_extension': outcome.gain_extension, 'doctor_gain': doctor.get('gain'),
        'live_rmse_m': result.live_scores,
        'figures': [str(p) for p in figures], 'bags': {k: str(v) for k, v in result.bags.items()},
        'stage_times_s': result.stage_times,
        'doctor_one_take': ({k: (getattr(result, 'doctor_one_take') or {}).get(k)
                             for k in ('cause', 'equally_explained_by')}
                            if getattr(result, 'doctor_one_take', None) else None),
    }


def write_report(result: Any, options: Any, pipeline: Any | None = None) -> Path:
    """Write RUN/report.md (+ PNGs, report.json) from a LabResult; return the markdown path.

    ``options``: the LabOptions (its ``experiment`` file describes the take; may be None);
    ``pipeline``: gives ``twin_params()``, ``predictions`` and ``validation_data`` (None: no
    twin columns, no validation figure)."""
    run = Path(result.run_dir)
    doctor = result.doctor_report or {}
    outcome = outcome_of(result, doctor)
    take = take_of(result, options, doctor)
    lines = _head_lines(run, result.truth is not None)
    lines += _verdict_lines(result, doctor, outcome, take)
    lines += _parameter_lines(result, result.identify_report or {}, pipeline)
    ranking = ranking_table(doctor)
    if ranking:
        lines += ['', '## Doctor ranking (refits on the identification run)', ''] + ranking
    lines += ['', '## What to measure next', ''] + advice(doctor, take)
    figures = []
    if pipeline is not None and getattr(pipeline, 'predictions', None):
        figures = _plots(pipeline.validation_data, pipeline.predictions, run)
    lines += _figure_lines(run, figures)
    lines += _file_lines(result, run)
    md = run / 'report.md'
    md.write_text('\n'.join(lines) + '\n')
    summary = _summary(result, doctor, outcome, figures)
    (run / 'report.json').write_text(json.dumps(summary, indent=2, default=str))
    return md
