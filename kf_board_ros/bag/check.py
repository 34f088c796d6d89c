"""Validate an experiment: every problem reported by topic name, kind and count.

Kinds (severity):

================  =========  ==========================================================
kind              severity   meaning
================  =========  ==========================================================
missing           error      a required topic is not in the bag
empty             error      a required topic is in the bag with 0 usable messages
undecodable       error      messages that could not be decoded / have the wrong type
nan_stamp         error      NaN/inf stamps, or zero ones (an unset header.stamp: header
                             stamps are integers in a bag, so this is how a missing
                             measurement time shows up there)
nan_value         error      NaN/inf values (a field absent in *every* message is not one)
non_monotonic     error      a stamp smaller than its predecessor (unsorted stream)
duplicate         warning    a stamp equal to its predecessor
gap               warning    an interval longer than ``gap_factor`` x the median interval
outlier           warning    a sample far from its neighbours (Hampel test, see below)
truncated         warning    the bag was unfinished and read with ``recover=True``
================  =========  ==========================================================

Outlier test (robust jump test, :func:`_jumps`): for each position channel (pose x, y, z and
crank angle; not quaternions, whose sign may flip) the deviation of a sample from the mean of
its two neighbours, against ``outlier_threshold`` x a robust noise scale (1.4826 MAD), floored
by what a plausible acceleration (``max_accel``, ``max_angular_accel``) can produce at the
median sample interval.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from .errors import BagCheckError
from .experiment import (Experiment, full_topic, PLANT_TOPICS, PoseSeries, ScalarSeries,
                         TOPIC_FIELDS)

ERROR_KINDS = frozenset({'missing', 'empty', 'undecodable', 'nan_stamp', 'nan_value',
                         'non_monotonic'})


@dataclass(frozen=True)
class Issue:
    """One problem of one topic. ``topic`` is the absolute name ('' for the whole bag)."""

    topic: str
    kind: str
    count: int
    detail: str = ''

    @property
    def severity(self) -> str:
        return 'error' if self.kind in ERROR_KINDS else 'warning'

    def __str__(self) -> str:
        detail = f': {self.detail}' if self.detail else ''
        return f'{self.severity} {self.topic or "<bag>"} {self.kind} x{self.count}{detail}'


@dataclass(frozen=True)
class CheckReport:
    """Result of a check. ``ok`` is True when there is no error (warnings allowed)."""

    source: str
    issues: tuple[Issue, ...]

    @property
    def errors(self) -> tuple[Issue, ...]:
        return tuple(i for i in self.issues if i.severity == 'error')

    @property
    def warnings(self) -> tuple[Issue, ...]:
        return tuple(i for i in self.issues if i.severity == 'warning')

    @property
    def ok(self) -> bool:
        return not self.errors

    def count(self, topic: str, kind: str) -> int:
        """Count of an issue kind on a topic (absolute or relative name); 0 if absent."""
        return sum(i.count for i in self.issues
                   if i.kind == kind and (i.topic == topic or i.topic.endswith('/' + topic)))

    def summary(self) -> str:
        if not self.issues:
            return f'bag {self.source}: OK'
        head = f'bag {self.source}: {len(self.errors)} error(s), {len(self.warnings)} warning(s)'
        return '\n'.join([head, *('  ' + str(i) for i in self.issues)])

    def to_dict(self) -> dict:
        return {'source': self.source, 'ok': self.ok,
                'issues': [{'topic': i.topic, 'kind': i.kind, 'count': i.count,
                            'severity': i.severity, 'detail': i.detail} for i in self.issues]}

    def raise_for_errors(self) -> None:
        """Raise :class:`BagCheckError` (message = summary) if there is any error."""
        if not self.ok:
            raise BagCheckError(self.summary(), self)


def _jumps(x: np.ndarray, dt: float, threshold: float, max_accel: float) -> tuple[int, float]:
    """Count spikes/jumps of a 1-D finite series sampled every ``dt`` [s].

    r[i] = x[i] - (x[i-1] + x[i+1]) / 2 is the deviation from the neighbours' mean (a spike of
    height A gives |r| = A there, A/2 beside it). A sample is an outlier if |r| is a local
    maximum above max(threshold x 1.4826 MAD(r), max_accel dt^2 / 2): the second bound is the
    deviation a physically possible acceleration [units/s^2] can produce, so smooth or
    noise-free motion (MAD = 0) is never flagged. Returns (count, largest |r|).
    """
    if x.shape[0] < 5:
        return 0, 0.0
    r = np.abs(x[1:-1] - 0.5 * (x[:-2] + x[2:]))
    scale = 1.4826 * float(np.median(np.abs(r - np.median(r))))
    limit = max(threshold * scale, 0.5 * max_accel * dt * dt)
    padded = np.pad(r, 1)
    peak = (r >= padded[:-2]) & (r >= padded[2:])
    bad = (r > limit) & peak
    return int(np.count_nonzero(bad)), float(r.max())


def _check_stamps(topic: str, stamp: np.ndarray, gap_factor: float) -> list[Issue]:
    issues: list[Issue] = []
    finite = np.isfinite(stamp) & (stamp != 0.0)
    if not finite.all():
        issues.append(Issue(topic, 'nan_stamp', int(np.count_nonzero(~finite)),
                            'stamps that are NaN, infinite or zero (unset header.stamp)'))
    s = stamp[finite]
    if s.shape[0] < 2:
        return issues
    d = np.diff(s)
    back = int(np.count_nonzero(d < 0))
    if back:
        issues.append(Issue(topic, 'non_monotonic', back,
                            f'stamps go back in time (largest step back {-d.min():.6g} s)'))
    dup = int(np.count_nonzero(d == 0))
    if dup:
        issues.append(Issue(topic, 'duplicate', dup, 'stamps equal to the previous one'))
    pos = d[d > 0]
    if pos.shape[0]:
        med = float(np.median(pos))
        gaps = pos[pos > gap_factor * med]
        if gaps.shape[0]:
            issues.append(Issue(topic, 'gap', int(gaps.shape[0]),
                                f'intervals > {gap_factor:g} x median {med:.6g} s '
                                f'(largest {gaps.max():.6g} s)'))
    return issues


def _check_values(topic: str, series, threshold: float, max_accel: float) -> list[Issue]:
    issues: list[Issue] = []
    bad_total = 0
    channels: list[tuple[str, np.ndarray]] = []
    for name, arr in series.values().items():
        cols = arr.reshape(arr.shape[0], -1)
        for j in range(cols.shape[1]):
            col = cols[:, j]
            finite = np.isfinite(col)
            if not finite.any() and np.isnan(col).all():
                continue  # field absent from every message (e.g. JointState effort = [])
            bad_total += int(np.count_nonzero(~finite))
            label = name if cols.shape[1] == 1 else f'{name}[{j}]'
            if name == 'position':  # quaternion sign flips (q ~ -q) are legitimate
                channels.append((label, col[finite]))
    if bad_total:
        issues.append(Issue(topic, 'nan_value', bad_total, 'values that are NaN or infinite'))
    if isinstance(series, ScalarSeries):
        return issues  # a torque command may step: jumps are legitimate
    stamp = series.stamp[np.isfinite(series.stamp) & (series.stamp != 0.0)]
    steps = np.diff(stamp)
    steps = steps[steps > 0]
    if not steps.shape[0]:
        return issues
    dt = float(np.median(steps))
    outliers, names, largest = 0, [], 0.0
    for label, col in channels:
        count, big = _jumps(col, dt, threshold, max_accel)
        if count:
            outliers += count
            names.append(label)
            largest = max(largest, big)
    if outliers:
        issues.append(Issue(topic, 'outlier', outliers,
                            f'samples far from their neighbours in {", ".join(names)} '
                            f'(largest deviation {largest:.6g})'))
    return issues


def check_experiment(experiment: Experiment, required: Sequence[str] = PLANT_TOPICS, *,
                     gap_factor: float = 3.0, outlier_threshold: float = 10.0,
                     max_accel: float = 50.0, max_angular_accel: float = 2.0e4) -> CheckReport:
    """Check the plant topics of an experiment.

    Args:
        experiment: from :func:`kf_board_ros.bag.reader.read_experiment` (or built in memory).
        required: relative topics that must be present and non-empty (PLANT_TOPICS; use
            CALIBRATION_TOPICS for a pulley take).
        gap_factor: an interval longer than this many median intervals is a gap.
        outlier_threshold: jump threshold in robust standard deviations.
        max_accel: largest plausible acceleration of a pose [m/s^2] (floor of the jump test).
        max_angular_accel: the same for the crank angle [rad/s^2].
    """
    if gap_factor <= 1.0 or outlier_threshold <= 0 or max_accel <= 0 or max_angular_accel <= 0:
        raise ValueError('gap_factor must be > 1; outlier_threshold, max_accel, '
                         'max_angular_accel > 0')
    unknown = [r for r in required if r not in TOPIC_FIELDS]
    if unknown:
        raise ValueError(f'unknown required topics {unknown}; known: {list(TOPIC_FIELDS)}')
    issues: list[Issue] = []
    if experiment.recovered:
        issues.append(Issue('', 'truncated', 1, '; '.join(experiment.notes)))
    for rel in TOPIC_FIELDS:
        topic = full_topic(experiment.namespace, rel)
        series = experiment.series(rel)
        dropped = int(experiment.dropped.get(rel, 0))
        if dropped:
            why = next((n for n in experiment.notes if n.startswith(rel + ':')), '')
            issues.append(Issue(topic, 'undecodable', dropped, why))
        if not len(series):
            if rel in required:
                if experiment.source and topic not in experiment.topic_counts:
                    issues.append(Issue(topic, 'missing', 1, 'required topic is not in the bag'))
                else:
                    issues.append(Issue(topic, 'empty', 1, 'required topic has no usable message'))
            continue
        issues.extend(_check_stamps(topic, series.stamp, gap_factor))
        accel = max_accel if isinstance(series, PoseSeries) else max_angular_accel
        issues.extend(_check_values(topic, series, outlier_threshold, accel))
    return CheckReport(experiment.source, tuple(issues))


def check_bag(path: str | Path, namespace: str = '/kf_board',
              required: Sequence[str] = PLANT_TOPICS, *, recover: bool = False,
              **kwargs) -> tuple[Experiment, CheckReport]:
    """Read and check a bag. Returns (experiment, report); BagReadError for unreadable files."""
    from .reader import read_experiment  # noqa: PLC0415
    experiment = read_experiment(path, namespace, recover=recover)
    return experiment, check_experiment(experiment, required, **kwargs)


def read_checked(path: str | Path, namespace: str = '/kf_board',
                 required: Sequence[str] = PLANT_TOPICS, *, recover: bool = False,
                 **kwargs) -> Experiment:
    """Read a bag and raise :class:`BagCheckError` (listing every error) unless it passes."""
    experiment, report = check_bag(path, namespace, required, recover=recover, **kwargs)
    report.raise_for_errors()
    return experiment


def format_issues(issues: Iterable[Issue]) -> str:
    return '\n'.join(str(i) for i in issues)


__all__ = ['CheckReport', 'Issue', 'check_bag', 'check_experiment', 'format_issues',
           'read_checked']
