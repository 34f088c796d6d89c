"""Experiment -> aligned fit data: the measured channels on relative time.

Channels (all SI):
    x1       board marker x [m] at the mocap stamps (board/pose)
    slider_x slider marker x [m] (slider/pose); the model predicts it as the board marker x
             plus the slider's position relative to the crank axis plus a constant offset, so
             the noise of the two bodies stays independent (a difference of two noisy markers
             would correlate the channels); reports show it relative to the model board
    slider_z slider marker z [m]
    theta    encoder crank angle [rad] at the encoder stamps (joint_states, joint crank)
and the torque command as a zero-order-hold table. Times are seconds relative to ``t_ref``
(the first stamp of any stream), so epoch stamps keep their precision.

A command takes effect later than its stamp: the driver applies it at its next control tick
(up to one period, 10 ms at 100 Hz, plus the middleware's delivery). From rest, 8 ms of that at
0.16 N m are 0.1 rad of crank angle. Where joint_states carries the applied torque (effort, as
the EV3 back end stamps it at the tick that applied it), every clear command step can be moved
to the first sample whose effort shows it (:func:`applied_times`,
``prepare(align_commands=True)``).
"""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from kf_board_ros.ident.errors import DataError

CHANNELS = ('x1', 'slider_x', 'slider_z', 'theta')
CHANNEL_UNITS = {'x1': 'm', 'slider_x': 'm', 'slider_z': 'm', 'theta': 'rad'}


@dataclasses.dataclass(frozen=True)
class FitData:
    """Measured channels of one experiment on relative time [s].

    tb, x1: board stamps and board marker x (n_b,); ts, sx, sz: slider stamps and slider
    marker x, z (n_s,); te, theta: encoder stamps and crank angle (n_e,);
    tu, uu: torque command table (change points, ZOH) [s], [N m] (empty if no command log);
    t_ref: absolute stamp of relative 0 [s]; source: where the data came from;
    takes: several takes of one board on one time axis (kf_board_ros.ident.measurement.Take
    each, see ``join_takes`` there), empty for one recording.
    """

    tb: np.ndarray
    x1: np.ndarray
    ts: np.ndarray
    sx: np.ndarray
    sz: np.ndarray
    te: np.ndarray
    theta: np.ndarray
    tu: np.ndarray
    uu: np.ndarray
    t_ref: float = 0.0
    source: str = ''
    takes: tuple = ()

    @property
    def t_start(self) -> float:
        """First mocap/encoder time [s] (relative)."""
        return float(min(self.tb[0], self.te[0]))

    @property
    def t_end(self) -> float:
        """Last mocap/encoder time [s] (relative)."""
        return float(max(self.tb[-1], self.te[-1]))

    @property
    def constant_torque(self) -> bool:
        """True when the command log holds a single value (or is absent)."""
        return self.uu.size == 0 or bool(np.ptp(self.uu) <= 1e-12 * max(1.0, abs(self.uu[0])))

    def mean_command(self) -> float:
        """Time-weighted mean of the torque command over the data span [N m] (nan: none)."""
        if self.uu.size == 0:
            return float('nan')
        edges = np.clip(np.concatenate([self.tu, [self.t_end]]), self.t_start, self.t_end)
        w = np.diff(edges)
        if w.sum() <= 0:
            return float(self.uu[-1])
        return float(np.sum(w * self.uu) / w.sum())

    def command_levels(self) -> list[tuple[float, float]]:
        """The walking levels of the command table: (command [N m], time held [s]) of every
        distinct non-zero value held within the data span, in order of first appearance.

        A rest at zero command (before the motor starts, after it stops) is not a level: the
        board does not walk there (interfaces.md: u is the torque at the take's level).
        """
        if self.uu.size == 0:
            return []
        edges = np.clip(np.concatenate([self.tu, [self.t_end]]), self.t_start, self.t_end)
        held = np.diff(edges)
        tiny = 1e-12 * max(1.0, float(np.max(np.abs(self.uu))))
        levels: dict[float, float] = {}
        for value, dt in zip(self.uu, held):
            if abs(value) > tiny and dt > 0:
                levels[float(value)] = levels.get(float(value), 0.0) + float(dt)
        return list(levels.items())

    def walking_command(self) -> float:
        """The take's command level while the board walks [N m]: the single non-zero level,
        or the time-weighted mean of several (a staircase; see :meth:`command_levels`); a
        leading or trailing rest at zero does not dilute it. nan without a command log; the
        time mean when the command is zero throughout."""
        levels = self.command_levels()
        if not levels:
            return self.mean_command()
        total = sum(dt for _, dt in levels)
        return float(sum(v * dt for v, dt in levels) / total)

    def segment(self, t_lo: float, t_hi: float) -> FitData:
        """The samples with t_lo <= t < t_hi (the command table is kept whole)."""
        return self.select([(t_lo, t_hi)], f'segment [{t_lo:.3f}, {t_hi:.3f}) s holds')

    def select(self, spans: Sequence[tuple[float, float]], what: str | None = None
               ) -> FitData:
        """The samples with t_lo <= t < t_hi for any (t_lo, t_hi) of ``spans`` (the command
        table and the takes kept whole); too few samples: DataError (``what``: how the error
        names the spans)."""
        spans = list(spans)

        def mask(t: np.ndarray) -> np.ndarray:
            m = np.zeros(t.size, dtype=bool)
            for lo, hi in spans:
                m |= (t >= lo) & (t < hi)
            return m
        b, s, e = mask(self.tb), mask(self.ts), mask(self.te)
        if b.sum() < 10 or e.sum() < 10:
            what = what or f'spans {spans} hold'
            raise DataError(f'{self.source}: {what} too few samples (need >= 10 board and '
                            'encoder samples)')
        return dataclasses.replace(self, tb=self.tb[b], x1=self.x1[b], ts=self.ts[s],
                                   sx=self.sx[s], sz=self.sz[s], te=self.te[e],
                                   theta=self.theta[e])

    def first_motion(self, threshold: float = 0.05) -> float | None:
        """Time [s] the crank first moves by more than ``threshold`` [rad] (and three encoder
        steps) from its first reading; None if it never does."""
        if self.theta.size < 2:
            return None
        steps = np.diff(np.unique(np.round(self.theta, 9)))
        quantum = float(steps.min()) if steps.size else 0.0
        moved = np.abs(self.theta - self.theta[0]) > max(threshold, 3.0 * quantum)
        return float(self.te[np.argmax(moved)]) if moved.any() else None

    def channel(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(times, values) of one channel (CHANNELS)."""
        return {'x1': (self.tb, self.x1), 'slider_x': (self.ts, self.sx),
                'slider_z': (self.ts, self.sz), 'theta': (self.te, self.theta)}[name]


def _clean(name: str, source: str, stamp: np.ndarray, *values: np.ndarray) -> None:
    if stamp.size == 0:
        raise DataError(f'{source}: {name} is empty (required topic)')
    if not np.all(np.isfinite(stamp)):
        raise DataError(f'{source}: {name} has {int(np.sum(~np.isfinite(stamp)))} non-finite '
                        'stamps')
    for v in values:
        bad = int(np.sum(~np.isfinite(v)))
        if bad:
            raise DataError(f'{source}: {name} has {bad} NaN/inf values')
    d = np.diff(stamp)
    if np.any(d < 0):
        raise DataError(f'{source}: {name} stamps are not sorted ({int(np.sum(d < 0))} steps '
                        'back in time)')
    if np.any(d == 0):
        raise DataError(f'{source}: {name} has {int(np.sum(d == 0))} duplicate stamps')


def prepare(experiment, *, min_samples: int = 50, align_commands: bool = False,
            lead_in: float | None = 0.5) -> FitData:
    """Align an Experiment's plant streams for fitting (relative time, command change points;
    with ``align_commands`` each clear step moved to when the effort shows it applied: right for
    a source that stamps the effort at the instant it applied it, as motor_driver_node's ev3
    back end does; a source that samples a continuous effort would move steps late by up to
    one sample period, so it is off by default).

    A recording that starts with the board at rest (a recorder started well before the motor)
    keeps only ``lead_in`` [s] of that rest before the crank first moves (None: keep it all):
    seconds of rest tell nothing about the masses and friction, and would fill the fit's
    warm-up span (its first seconds) and the doctor's training span.

    Raises DataError naming the stream for empty streams, NaN stamps/values, unsorted or
    duplicate stamps, too few samples.
    """
    source = getattr(experiment, 'source', '') or 'experiment'
    board, slider, crank = experiment.board, experiment.slider, experiment.crank
    command = experiment.torque_command
    _clean('board/pose', source, board.stamp, board.position[:, 0])
    _clean('slider/pose', source, slider.stamp, slider.position[:, 0], slider.position[:, 2])
    _clean('joint_states', source, crank.stamp, crank.position)
    if len(command):
        _clean('motor/torque_command', source, command.stamp, command.value)
    for name, series in (('board/pose', board), ('slider/pose', slider),
                         ('joint_states', crank)):
        if len(series) < min_samples:
            raise DataError(f'{source}: {name} has {len(series)} samples (need >= '
                            f'{min_samples})')
    t_ref = float(min(board.stamp[0], slider.stamp[0], crank.stamp[0]))
    if len(command):
        tc = command.stamp - t_ref
        uc = command.value
        change = np.concatenate([[True], np.diff(uc) != 0])
        tu, uu = tc[change], uc[change]
        if align_commands:
            tu = applied_times(tu, uu, crank.stamp - t_ref, crank.effort)
    else:
        tu = uu = np.zeros(0)
    data = FitData(tb=board.stamp - t_ref, x1=board.position[:, 0].copy(),
                   ts=slider.stamp - t_ref, sx=slider.position[:, 0].copy(),
                   sz=slider.position[:, 2].copy(), te=crank.stamp - t_ref,
                   theta=crank.position.copy(), tu=tu, uu=uu.astype(float), t_ref=t_ref,
                   source=source)
    if lead_in is not None:
        t_move = data.first_motion()
        if t_move is not None and t_move - lead_in > data.t_start:
            try:
                data = data.segment(t_move - lead_in, data.t_end + 1.0)
            except DataError:
                pass            # too little left after the rest: keep the whole recording
    return data


def applied_times(tu: np.ndarray, uu: np.ndarray, te: np.ndarray, effort: np.ndarray,
                  max_lag: float = 0.1, lead: float = 0.02) -> np.ndarray:
    """Command change times [s] moved to when the applied torque (joint effort) shows them.

    For each change of the command table (tu, uu) from u_prev to u: the effort level before
    (median over the 0.1 s before tu) and after (median over 0.05-0.15 s after) it; a clear step
    (the levels differ by more than half the command step and by 6 robust sd of the effort's
    tick-to-tick noise) moves to the stamp of the first sample in [tu - lead, tu + max_lag]
    past the midpoint of the two levels. Other changes, and all of them when the effort is
    absent (NaN), keep their command stamps; the result stays strictly increasing.

    Args: tu, uu (k,) command table [s], [N m]; te, effort (n,) joint stamps [s] (same time
    base) and applied torque [N m].
    """
    tu = np.asarray(tu, dtype=float).copy()
    te = np.asarray(te, dtype=float)
    effort = np.asarray(effort, dtype=float)
    ok = np.isfinite(effort)
    if tu.size < 2 or ok.sum() < 10:
        return tu
    te, effort = te[ok], effort[ok]
    noise = 1.4826 * float(np.median(np.abs(np.diff(effort) - np.median(np.diff(effort)))))
    out = tu.copy()
    for i in range(1, tu.size):
        t_c, step = tu[i], float(uu[i] - uu[i - 1])
        end = tu[i + 1] if i + 1 < tu.size else np.inf
        before = effort[(te >= max(t_c - 0.1, tu[i - 1])) & (te < t_c - lead)]
        after = effort[(te >= t_c + 0.05) & (te < min(t_c + 0.15, end))]
        if before.size < 2 or after.size < 2:
            continue
        e0, e1 = float(np.median(before)), float(np.median(after))
        if abs(e1 - e0) < max(0.5 * abs(step), 6.0 * noise) or (e1 - e0) * step <= 0:
            continue
        window = (te >= t_c - lead) & (te <= t_c + max_lag)
        crossed = np.nonzero(window & ((effort - 0.5 * (e0 + e1)) * np.sign(e1 - e0) > 0))[0]
        if crossed.size:
            t_new = float(te[crossed[0]])
            if out[i - 1] < t_new < end:
                out[i] = t_new
    return out


def noise_estimate(t: np.ndarray, y: np.ndarray, floor: float) -> float:
    """Robust white-noise std of a sampled signal from its third differences [units of y]."""
    if y.size < 8:
        return floor
    d3 = np.diff(y, 3)
    sigma = 1.4826 * float(np.median(np.abs(d3 - np.median(d3)))) / np.sqrt(20.0)
    return max(sigma, floor)
