"""Screening of the fitted channels: spikes and jumps beyond what the board can do.

Per channel (board x, slider x, slider z, crank angle; each on its own stamps), two physical
limits, so that clean data with sensor noise, quantisation, stamp jitter and dropped frames
never trips them:

* **speed**: between consecutive samples a channel cannot move faster than ``v_max`` (a pose
  5 m/s, the crank 500 rad/s; the board walks at centimetres per second, the slider circles at
  r omega < 1 m/s). A larger step is a spike when a later step within ``max_spike`` samples
  returns to where the motion could have gone (the samples between are dropped), else a jump:
  the record itself is displaced from that sample on (a marker swap, a re-zeroed encoder).
* **acceleration**: a sample off the line through its two neighbours (at the real stamps, so a
  dropped frame doubles the allowance) by more than ``a_max`` (the board 100 m/s^2, the slider
  200 m/s^2: r omega^2 is 90 m/s^2 at 60 rad/s; the crank 2e4 rad/s^2) can produce, plus 8
  robust noise sd, is a spike.

What the tools do with them: ``identify`` and ``doctor`` stop with one line naming the channel,
time and sample of each, unless asked to drop them (``--drop-outliers``): then spike samples
are removed from their channel and the take is cut to the longest span free of jumps in which
the board and slider markers agree (all channels), and the report lists what was dropped.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from kf_board_ros.bag.experiment import Experiment, JointSeries, PoseSeries
from kf_board_ros.ident.errors import DataError

#: channel -> (relative topic, what, column, v_max, a_max, unit, noise floor)
CHANNEL_LIMITS = {
    'x1': ('board/pose', 'position.x', 0, 5.0, 100.0, 'm', 1e-5),
    'slider_x': ('slider/pose', 'position.x', 0, 5.0, 200.0, 'm', 1e-5),
    'slider_z': ('slider/pose', 'position.z', 2, 5.0, 200.0, 'm', 1e-5),
    'theta': ('joint_states', 'crank position', None, 500.0, 2.0e4, 'rad', 1e-4),
}
NOISE_SIGMAS = 8.0
MAX_SPIKE = 5          # samples: a longer excursion that returns is two jumps
MIN_KEPT = 0.25        # --drop-outliers refuses to keep less than this part of the take
MAX_SEPARATION = 0.5   # [m] slider marker x - board marker x can be no larger (on the board)


@dataclasses.dataclass(frozen=True)
class Anomaly:
    """One spike (``samples`` dropped when asked) or jump (from ``index`` on) in a channel.

    time: relative to the first stamp of the take [s]; stamp: absolute [s]; size: the step
    or the deviation [unit]; limit: what the board could have done there [unit]; rate: the
    implied speed (jump) [unit/s].
    """

    channel: str
    topic: str
    kind: str
    index: int
    stamp: float
    time: float
    size: float
    limit: float
    unit: str
    samples: tuple[int, ...] = ()

    def text(self) -> str:
        what = CHANNEL_LIMITS[self.channel][1]
        where = (f'{self.topic} {what} ({self.channel}) at t = {self.time:.3f} s '
                 f'(sample {self.index}, stamp {self.stamp:.6f} s)')
        if self.kind == 'jump':
            return (f'{where}: jump of {self.size:+.6g} {self.unit} between two samples, the '
                    f'board can move at most {self.limit:.3g} {self.unit} there')
        n = len(self.samples)
        return (f'{where}: spike of {self.size:+.6g} {self.unit} ({n} sample{"s" * (n > 1)}), '
                f'the board can deviate at most {self.limit:.3g} {self.unit} there')

    def to_dict(self) -> dict:
        return {'channel': self.channel, 'topic': self.topic, 'kind': self.kind,
                'index': self.index, 'stamp': self.stamp, 'time': self.time, 'size': self.size,
                'limit': self.limit, 'unit': self.unit, 'samples': list(self.samples),
                'text': self.text()}


@dataclasses.dataclass(frozen=True)
class Screening:
    """Result of :func:`screen`: anomalies in time order; t_ref: absolute stamp of time 0."""

    source: str
    anomalies: tuple[Anomaly, ...]
    t_ref: float
    noise: dict

    @property
    def ok(self) -> bool:
        return not self.anomalies

    def error_line(self, limit: int = 3) -> str:
        """One line naming the first anomalies (for an exit message)."""
        shown = '; '.join(a.text() for a in self.anomalies[:limit])
        more = len(self.anomalies) - limit
        tail = f'; and {more} more' if more > 0 else ''
        return (f'{self.source}: {len(self.anomalies)} sample problem(s) beyond what the board '
                f'can do: {shown}{tail} (--drop-outliers fits without them)')

    def spans(self) -> list[tuple[float, float]]:
        """Absolute stamp spans [lo, hi) between jumps (one open span when there is none)."""
        jumps = sorted(a.stamp for a in self.anomalies if a.kind == 'jump')
        edges = [-math.inf, *jumps, math.inf]
        return [(edges[i], edges[i + 1]) for i in range(len(edges) - 1)]

    @property
    def _span(self) -> tuple[float, float]:
        return self.noise.get('_span', (0.0, 0.0))

    def to_dict(self, dropped: dict | None = None) -> dict:
        return {'ok': self.ok, 'limits': {c: {'v_max': v[3], 'a_max': v[4], 'unit': v[5]}
                                          for c, v in CHANNEL_LIMITS.items()},
                'noise': {c: s for c, s in self.noise.items() if not c.startswith('_')},
                'anomalies': [a.to_dict() for a in self.anomalies],
                'dropped': dropped}


def _overlap(a: tuple[float, float], b: tuple[float, float]) -> float:
    return max(0.0, min(a[1], b[1]) - max(a[0], b[0]))


def _noise(y: np.ndarray, floor: float) -> float:
    """Robust white-noise sd from third differences, floored by the record's quantum."""
    if y.size < 8:
        return floor
    d3 = np.diff(y, 3)
    sigma = 1.4826 * float(np.median(np.abs(d3 - np.median(d3)))) / math.sqrt(20.0)
    steps = np.abs(np.diff(y))
    steps = steps[steps > 0]
    quantum = float(steps.min()) if steps.size else 0.0
    return max(sigma, floor, quantum / math.sqrt(12.0))


def _channel(t: np.ndarray, y: np.ndarray, v_max: float, a_max: float, sigma: float
             ) -> tuple[list[tuple[int, float, float]], list[tuple[list[int], float, float]]]:
    """Jumps [(first displaced index, step, allowed)] and spikes [(indices, size, allowed)]."""
    n = y.size
    tol = NOISE_SIGMAS * sigma
    bad = np.zeros(n, dtype=bool)
    jumps: list[tuple[int, float, float]] = []
    spikes: list[tuple[list[int], float, float]] = []
    dt = np.diff(t)
    step = np.diff(y)
    allowed = v_max * dt + 2 * tol
    fast = np.nonzero(np.abs(step) > allowed)[0]
    i = 0
    fast_list = list(fast)
    while i < len(fast_list):
        k = fast_list[i]            # step from sample k to k + 1
        back = None
        for j in fast_list[i + 1:]:
            if j - k > MAX_SPIKE:
                break
            if abs(y[j + 1] - y[k]) <= v_max * (t[j + 1] - t[k]) + 2 * tol:
                back = j
                break
        if back is not None:
            idx = list(range(k + 1, back + 1))
            size = float(y[idx][np.argmax(np.abs(y[idx] - y[k]))] - y[k])
            spikes.append((idx, size, float(v_max * (t[back + 1] - t[k]) + 2 * tol)))
            bad[idx] = True
            i = fast_list.index(back) + 1
        else:
            jumps.append((k + 1, float(step[k]), float(allowed[k])))
            i += 1
    # acceleration test on the samples that passed, at their real stamps
    jump_at = {j for j, _, _ in jumps}
    for _ in range(3):
        keep = np.nonzero(~bad)[0]
        if keep.size < 5:
            break
        tk, yk = t[keep], y[keep]
        h1, h2 = tk[1:-1] - tk[:-2], tk[2:] - tk[1:-1]
        w = h1 / (h1 + h2)
        r = yk[1:-1] - ((1 - w) * yk[:-2] + w * yk[2:])
        limit = 0.5 * a_max * h1 * h2 + tol * np.sqrt(1 + w * w + (1 - w) ** 2)
        ratio = np.abs(r) / limit
        near_jump = np.array([any(abs(int(keep[m]) - j) <= 1 for j in jump_at)
                              for m in range(1, keep.size - 1)]) if jump_at else None
        if near_jump is not None:
            ratio[near_jump] = 0.0
        over = np.nonzero(ratio > 1.0)[0]
        if not over.size:
            break
        # the local maxima of the deviation are the spikes (a spike of A shows A/2 beside it)
        peaks = [m for m in over if ratio[m] >= ratio[max(m - 1, 0)]
                 and ratio[m] >= ratio[min(m + 1, ratio.size - 1)]]
        for m in peaks:
            idx = int(keep[m + 1])
            bad[idx] = True
            spikes.append(([idx], float(r[m]), float(limit[m])))
    spikes.sort(key=lambda s: s[0][0])
    return jumps, spikes


def screen(experiment: Experiment) -> Screening:
    """Find spikes and jumps in the fitted channels of an experiment (see the module doc).

    Streams that are absent (a pulley take has only board/pose) are skipped; stamps must be
    finite and sorted (bag.check errors come first).
    """
    source = getattr(experiment, 'source', '') or 'experiment'
    starts = [s.stamp[0] for s in (experiment.board, experiment.slider, experiment.crank)
              if len(s)]
    ends = [s.stamp[-1] for s in (experiment.board, experiment.slider, experiment.crank)
            if len(s)]
    if not starts:
        raise DataError(f'{source}: nothing to screen (no board, slider or crank samples)')
    t_ref = float(min(starts))
    anomalies: list[Anomaly] = []
    noise: dict = {'_span': (t_ref, float(max(ends)))}
    for name, (topic, _what, col, v_max, a_max, unit, floor) in CHANNEL_LIMITS.items():
        series = experiment.series(topic)
        if len(series) < 5:
            continue
        t = np.asarray(series.stamp, dtype=float)
        y = np.asarray(series.position if col is None else series.position[:, col], dtype=float)
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(y)) and np.all(np.diff(t) > 0)):
            continue            # bag.check reports these as errors
        with np.errstate(over='ignore', invalid='ignore'):   # 1e300 garbage: flagged
            sigma = _noise(y, floor)
            jumps, spikes = _channel(t, y, v_max, a_max, sigma)
        noise[name] = sigma
        full = experiment.topic(topic)
        for index, size, limit in jumps:
            anomalies.append(Anomaly(name, full, 'jump', index, float(t[index]),
                                     float(t[index] - t_ref), size, limit, unit))
        for idx, size, limit in spikes:
            anomalies.append(Anomaly(name, full, 'spike', idx[0], float(t[idx[0]]),
                                     float(t[idx[0]] - t_ref), size, limit, unit, tuple(idx)))
    anomalies.sort(key=lambda a: (a.stamp, a.channel))
    return Screening(source, tuple(anomalies), t_ref, noise)


def _subset(series, keep: np.ndarray):
    fields = {f.name: getattr(series, f.name) for f in dataclasses.fields(series)}
    for key, value in fields.items():
        if isinstance(value, np.ndarray) and value.shape[:1] == keep.shape:
            fields[key] = value[keep]
    return dataclasses.replace(series, **fields)


def _consistent(experiment: Experiment, span: tuple[float, float]) -> bool:
    """The board and slider markers agree within the span: the slider is on the board (its
    marker within MAX_SEPARATION of the board marker along x), so a span where one of them
    has jumped away is not a side to keep."""
    b, s = experiment.board, experiment.slider
    if not (len(b) and len(s)):
        return True
    ib = (b.stamp >= span[0]) & (b.stamp < span[1])
    js = (s.stamp >= span[0]) & (s.stamp < span[1])
    if ib.sum() < 2 or js.sum() < 2:
        return False
    with np.errstate(over='ignore', invalid='ignore'):
        sep = s.position[js, 0] - np.interp(s.stamp[js], b.stamp[ib], b.position[ib, 0])
        return bool(abs(float(np.median(sep))) <= MAX_SEPARATION)


def keep_span(experiment: Experiment, screening: Screening) -> tuple[float, float] | None:
    """The longest span between jumps in which the board and slider markers agree (None: no
    jump); raises DataError when no span is consistent."""
    if not any(a.kind == 'jump' for a in screening.anomalies):
        return None
    spans = [sp for sp in screening.spans() if _consistent(experiment, sp)]
    if not spans:
        raise DataError(f'{screening.source}: no span between the jumps has the board and '
                        'slider markers together: cannot tell which side is right')
    return max(spans, key=lambda sp: _overlap(sp, screening._span))


def drop(experiment: Experiment, screening: Screening) -> tuple[Experiment, dict]:
    """The experiment without the anomalies: spike samples removed from their stream, every
    stream cut to the longest span free of jumps. Returns (experiment, what was dropped:
    {'samples': {topic: [[index, stamp], ...]} (spikes), 'span': [lo, hi] absolute stamps kept
    (None: no cut, a null end: open), 'cut': {topic: samples outside the span}}).

    The span kept is the longest one between jumps where the board and slider markers agree
    (a side where one has jumped 10 m away is wrong however long it is). Raises DataError when
    that keeps less than MIN_KEPT of the take.
    """
    span = keep_span(experiment, screening)
    total = screening._span[1] - screening._span[0]
    if span is not None:
        kept = _overlap(span, screening._span)
        if total > 0 and kept < MIN_KEPT * total:
            raise DataError(f'{screening.source}: the longest span without a jump is '
                            f'{kept:.2f} s of {total:.2f} s (the part where the markers '
                            'agree): too little to fit even with '
                            '--drop-outliers (cut the take)')
    spike_idx: dict[str, set[int]] = {}
    for a in screening.anomalies:
        if a.kind == 'spike':
            spike_idx.setdefault(CHANNEL_LIMITS[a.channel][0], set()).update(a.samples)
    out: dict = {'samples': {}, 'cut': {}, 'span': None if span is None else [
        None if math.isinf(span[0]) else span[0], None if math.isinf(span[1]) else span[1]]}
    changes = {}
    for attr, topic in (('board', 'board/pose'), ('slider', 'slider/pose'),
                        ('crank', 'joint_states'), ('torque_command', 'motor/torque_command'),
                        ('applied_torque', 'motor/applied_torque')):
        series = getattr(experiment, attr)
        if not len(series):
            continue
        keep = np.ones(len(series), dtype=bool)
        if isinstance(series, (PoseSeries, JointSeries)):
            spikes = sorted(spike_idx.get(topic, ()))
            keep[spikes] = False
            if spikes:
                out['samples'][experiment.topic(topic)] = [[int(i), float(series.stamp[i])]
                                                           for i in spikes]
            if span is not None:
                inside = (series.stamp >= span[0]) & (series.stamp < span[1])
                out['cut'][experiment.topic(topic)] = int(np.count_nonzero(keep & ~inside))
                keep &= inside
        elif span is not None:
            # the command is a zero-order hold: keep the last one before the span
            inside = (series.stamp >= span[0]) & (series.stamp < span[1])
            before = np.nonzero(series.stamp < span[0])[0]
            if before.size:
                inside[before[-1]] = True
            keep &= inside
        changes[attr] = _subset(series, keep)
    return dataclasses.replace(experiment, **changes), out
