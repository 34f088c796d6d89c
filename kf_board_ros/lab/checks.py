"""Checks of what a lab stage measured, stated in what was measured.

A stage that fails names the measurement, not a guess at its cause: a pulley take whose pull
fell into a gap of the mocap stream is reported as that gap (where, how long, against the
stream's usual frame interval), not as "no pull recorded".
"""
from __future__ import annotations

import dataclasses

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
    """

    count: int
    span: float
    interval: float
    gap: float
    gap_start: float
    moved: float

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
    return StreamSummary(int(t.size), float(t[-1] - t[0]), float(np.median(dt)), float(dt[i]),
                         float(t[i] - t[0]), float(np.max(np.abs(x - x[0]))))


def gap_limit(summary: StreamSummary) -> float:
    """The largest stamp interval [s] a healthy stream shows: 5 frames, at least 50 ms."""
    return max(0.05, 5.0 * summary.interval) if summary.count >= 2 else 0.05


def pulley_take_problem(summary: StreamSummary, min_poses: int = 50,
                        min_moved: float = 5e-3) -> str | None:
    """What is wrong with a pulley take's board stream, in measured terms (None: nothing).

    Checked in this order: too few poses, a gap in the stream (the pull may be in it), a
    board that did not move (the pull did not reach it: mass, friction, string).
    """
    if summary.count < min_poses:
        return f'{summary.describe()}: too few board poses (need >= {min_poses})'
    if summary.gap > gap_limit(summary):
        return (f'the mocap stream has a gap of {summary.gap:.2f} s at t = '
                f'{summary.gap_start:.2f} s ({summary.describe()}): the pull may have fallen '
                'into it; check the mocap link and the CPU load, then repeat the take')
    if summary.moved < min_moved:
        return (f'{summary.describe()}, no gap: the board did not move >= '
                f'{min_moved * 1e3:.0f} mm although the stream is complete (mass too light '
                'for the static friction, string slack or caught?)')
    return None
