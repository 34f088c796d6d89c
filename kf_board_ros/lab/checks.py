"""Checks of what a lab stage measured, stated in what was measured.

A stage that fails names the measurement, not a guess at its cause: a pulley take whose pull
fell into a gap of the mocap stream is reported as that gap (where, how long, against the
stream's usual frame interval), not as "no pull recorded".
"""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np


@dataclasses.dataclass(frozen=True)
class StreamSummary:
    """What a pose stream measured.

    Attributes:
        count: samples.
        span: last minus first stamp [s].
        interval: median stamp interval [s] (nan with fewer than 2 samples).
        gap: largest stamp interval [s] (0 with fewer than 2 samples).
        gap_start: stamp [s, from the first sample] where the largest gap begins.
        moved: largest |x - x[0]| [m].
        pull_gap: largest stamp interval [s] around the motion's onset (from 0.5 s before the
            first sample 2 mm off the first one to 0.6 s after it: where a pull is); 0 when
            the board never moved 2 mm.
        pull_gap_start: stamp [s, from the first sample] where that gap begins.
    """

    count: int
    span: float
    interval: float
    gap: float
    gap_start: float
    moved: float
    pull_gap: float = 0.0
    pull_gap_start: float = 0.0

    def describe(self) -> str:
        """One line: samples, rate, the largest gap and the displacement."""
        if self.count < 2:
            return f'{self.count} sample(s)'
        return (f'{self.count} poses over {self.span:.2f} s (median interval '
                f'{self.interval * 1e3:.1f} ms), largest gap {self.gap * 1e3:.0f} ms at '
                f't = {self.gap_start:.2f} s, board moved {self.moved * 1e3:.2f} mm')


def summarize_stream(stamps: np.ndarray, x: np.ndarray) -> StreamSummary:
    """Summary of a stream of stamps [s] (n,) and positions x [m] (n,)."""
    t = np.asarray(stamps, dtype=float)
    x = np.asarray(x, dtype=float)
    if t.size < 2:
        return StreamSummary(int(t.size), 0.0, float('nan'), 0.0, 0.0, 0.0)
    dt = np.diff(t)
    i = int(np.argmax(dt))
    off = np.nonzero(np.abs(x - x[0]) > 2e-3)[0]
    pull_gap, pull_start = 0.0, 0.0
    if off.size:
        onset = t[off[0]]
        # intervals ending after onset - 0.5 s and starting before onset + 0.6 s
        near = (t[1:] > onset - 0.5) & (t[:-1] < onset + 0.6)
        if np.any(near):
            j = int(np.argmax(np.where(near, dt, -1.0)))
            pull_gap, pull_start = float(dt[j]), float(t[j] - t[0])
    return StreamSummary(int(t.size), float(t[-1] - t[0]), float(np.median(dt)), float(dt[i]),
                         float(t[i] - t[0]), float(np.max(np.abs(x - x[0]))), pull_gap,
                         pull_start)


#: [m] a pulley take's board that moved less did not move
MIN_MOVED = 5e-3


def gap_limit(summary: StreamSummary) -> float:
    """The largest stamp interval [s] a healthy stream shows: 5 frames, at least 50 ms."""
    return max(0.05, 5.0 * summary.interval) if summary.count >= 2 else 0.05


class PulleyIssue(NamedTuple):
    """What is wrong with a pulley take: the measured description, and whether it is a gap in
    the recording (the pull may be in it, or is cut by it) that a repeat of the take can mend,
    rather than the board or too few poses."""

    problem: str
    stream_gap: bool


def pulley_take_issue(summary: StreamSummary, min_poses: int = 50,
                      min_moved: float = MIN_MOVED) -> PulleyIssue | None:
    """What is wrong with a pulley take's board stream, in measured terms (None: nothing).

    Checked in this order: too few poses; a board that did not move although the stream has a
    gap (the pull may be in it) or without one (the pull did not reach it); a gap around the
    motion's onset (the fit would see a hole in the pull). A gap elsewhere (the coast, the
    rest) is harmless: 0.15 s gaps happen on a loaded machine.
    """
    limit = gap_limit(summary)
    if summary.count < min_poses:
        return PulleyIssue(f'{summary.describe()}: too few board poses (need >= {min_poses})',
                           False)
    if summary.moved < min_moved:
        if summary.gap > limit:
            return PulleyIssue(
                f'the mocap stream has a gap of {summary.gap:.2f} s at t = '
                f'{summary.gap_start:.2f} s ({summary.describe()}): the pull may have fallen '
                'into it; check the mocap link and the CPU load, then repeat the take', True)
        return PulleyIssue(
            f'{summary.describe()}, no gap: the board did not move >= {min_moved * 1e3:.0f} mm '
            'although the stream is complete (mass too light for the static friction, string '
            'slack or caught?)', False)
    if summary.pull_gap > limit:
        return PulleyIssue(
            f'the mocap stream has a gap of {summary.pull_gap:.2f} s at t = '
            f'{summary.pull_gap_start:.2f} s, during the pull ({summary.describe()}): the pull '
            'is not fully recorded; check the mocap link and the CPU load, then repeat the '
            'take', True)
    return None


def pulley_take_problem(summary: StreamSummary, min_poses: int = 50,
                        min_moved: float = MIN_MOVED) -> str | None:
    """The description of :func:`pulley_take_issue` (None: nothing wrong)."""
    issue = pulley_take_issue(summary, min_poses, min_moved)
    return None if issue is None else issue.problem


def stream_gap_spoilt(summary: StreamSummary) -> bool:
    """Whether the take's issue (:func:`pulley_take_issue`) is a gap a repeat can mend."""
    issue = pulley_take_issue(summary)
    return issue is not None and issue.stream_gap


def motion_settled(stamps: Sequence[float], x: Sequence[float], *, moved: float = 5e-3,
                   speed: float = 5e-3, hold: float = 0.3) -> bool:
    """Whether a motion is over: x [m] moved at least ``moved`` from its first sample and the
    slope of a line through the last ``hold`` [s] is below ``speed`` [m/s] (a line's slope,
    not a difference of two noisy samples: 0.3 mm mocap noise stays well under 5 mm/s)."""
    if len(stamps) < 10:
        return False
    t, xs = np.asarray(stamps, dtype=float), np.asarray(x, dtype=float)
    if np.max(np.abs(xs - xs[0])) < moved or t[-1] - t[0] < hold:
        return False
    last = t >= t[-1] - hold
    if np.count_nonzero(last) < 5:
        return False
    slope = np.polyfit(t[last] - t[-1], xs[last], 1)[0]
    return bool(abs(slope) < speed)
