"""
Plausibility gate of the NatNet stream: which frames may change what the client publishes.

A frame that parses can still be a lie (a forged or bit-flipped packet from the server's
address): a frame number far ahead would make the real frames that follow look like
duplicates, host ticks far ahead would pull the clock mapping and shift every later stamp, a
body 5 m away would be published.  :class:`StreamGuard` compares each parsed frame with the
last accepted one before anything is adopted:

* frame number and capture time advance together: ``capture - last_capture`` must equal
  ``(frame - last_frame) * period`` within a fraction of a period (the period is learnt from
  accepted consecutive frames); ``frame_jump`` when the capture time agrees with the arrival
  time (so the number lies), else ``tick_jump``;
* host time and local time advance together: a frame may not arrive earlier, relative to its
  transmit time, than the clock mapping allows by more than ``max_clock_step`` (it would
  move the offset), nor later than ``max_frame_delay`` (``tick_jump``).  Start-up: the
  mapping is seeded from the first frame, which may have been sent late after its transmit
  tick was taken (a starved sender) or read from a backlog, so the frames after it look
  early; for the first ``settle_frames`` accepted frames after a (re)set the early bound is
  ``max_settle_step`` and the clock's own two-frame agreement decides whether its offset
  drops (a single early frame cannot move it);
* no tracked body moves faster than ``max_speed`` since its last accepted pose
  (``implausible_motion``).

Rejected frames are not adopted: the last accepted frame stays the reference.  Only a repeat
of the last frame number is a duplicate; an older number is a backward ``frame_jump``.  A real
discontinuity (Motive restarted, a new host clock epoch, a recorded take looped) shows up as a
run of rejected frames that agree with each other: after ``confirm_frames`` of them spanning
at least ``confirm_time`` of arrival time, with no accepted frame in between, the guard
switches to the new stream and says so (the client then resets its clock and re-requests the
server description).  Forged packets, even a self-consistent burst, cannot make such a run
while the real stream flows: every real frame is accepted and ends the run.  Pure: no I/O,
times passed in.
"""
from __future__ import annotations

import math
from typing import Mapping, NamedTuple

ACCEPT = 'accept'
DUPLICATE = 'duplicate'
RESYNC = 'resync'
FRAME_JUMP = 'frame_jump'
TICK_JUMP = 'tick_jump'
IMPLAUSIBLE_MOTION = 'implausible_motion'

#: A backward frame-number step larger than this is not a duplicate but a discontinuity.
FRAME_RESET_GAP = 1000

Position = tuple[float, float, float]


class GuardLimits(NamedTuple):
    """What the rig can do (SI units).

    max_speed [m/s]: fastest plausible body (the board crawls at cm/s, the slider's crank tip
    stays below 1 m/s); position_slack [m]: tracking noise allowed on top of it;
    period_tolerance: allowed error of the capture time, in frame periods;
    max_clock_step [s]: largest allowed drop of (arrival - transmit) below the mapped offset;
    max_frame_delay [s]: a frame later than this (relative to the mapping) is stale or forged;
    confirm_frames, confirm_time [s]: consecutive self-consistent rejected frames, and the
    arrival time they must span, that prove a new stream;
    max_first_step: largest frame-number step accepted before the period is known (it is
    known after that many frames);
    settle_frames, max_settle_step [s]: for this many accepted frames after a (re)set, a
    frame may arrive up to max_settle_step early relative to the mapping (it is still
    being seeded).
    """

    max_speed: float = 5.0
    position_slack: float = 0.02
    period_tolerance: float = 0.45
    max_clock_step: float = 0.05
    max_frame_delay: float = 10.0
    confirm_frames: int = 10
    confirm_time: float = 0.25
    max_first_step: int = 10
    settle_frames: int = 30
    max_settle_step: float = 1.0

    def validate(self) -> GuardLimits:
        """Return self, or raise ValueError on a limit that cannot work."""
        if not (0.0 < self.max_speed < 1e3 and 0.0 <= self.position_slack < 10.0
                and 0.0 < self.period_tolerance < 0.5 and 0.0 < self.max_clock_step <= 1.0
                and 0.0 < self.max_frame_delay <= 3600.0 and 2 <= self.confirm_frames <= 1000
                and 0.0 <= self.confirm_time <= 60.0
                and 1 <= self.max_first_step <= FRAME_RESET_GAP
                and 0 <= self.settle_frames <= 10_000
                and self.max_clock_step <= self.max_settle_step <= 10.0):
            raise ValueError(f'bad stream guard limits {self}')
        return self


class FrameFacts(NamedTuple):
    """What the guard needs of a parsed frame (times in seconds).

    capture / transmit: host-clock times (ticks / clock frequency); arrival: local time;
    positions: Motive-frame positions [m] of the tracking-valid bodies by streaming id.
    """

    frame: int
    capture: float
    transmit: float
    arrival: float
    positions: Mapping[int, Position]


class StreamGuard:
    """Decide per frame: ACCEPT, DUPLICATE, RESYNC or a rejection reason (see module doc)."""

    def __init__(self, limits: GuardLimits | None = None) -> None:
        self.limits = (limits or GuardLimits()).validate()
        self.period: float | None = None
        self._anchor: FrameFacts | None = None
        self._ref: FrameFacts | None = None
        self._poses: dict[int, tuple[float, Position]] = {}
        self._candidate: FrameFacts | None = None
        self._run = 0
        self._run_start = 0.0
        self._accepted = 0

    def reset(self) -> None:
        """Forget the stream (new server info)."""
        self.period = None
        self._anchor = None
        self._ref = None
        self._poses = {}
        self._candidate = None
        self._run = 0
        self._accepted = 0

    def _timing(self, ref: FrameFacts, new: FrameFacts, period: float | None) -> str | None:
        """Reason why new cannot follow ref in time (with this frame period, None: unknown),
        None if it can."""
        step = new.frame - ref.frame
        if step <= 0:
            return DUPLICATE if step == 0 else FRAME_JUMP
        elapsed = new.capture - ref.capture
        if not elapsed > 0.0:  # a newer number on an old capture: one of the two lies
            return FRAME_JUMP if step > 1 else TICK_JUMP
        if period is not None:
            expected = step * period
            if abs(elapsed - expected) <= self.limits.period_tolerance * period + 1e-4 * expected:
                return None
        elif self._clock_agrees(ref, new, elapsed) and (
                step <= self.limits.max_first_step or self._fits_first_rate(ref, step, elapsed)):
            return None
        return FRAME_JUMP if self._clock_agrees(ref, new, elapsed) else TICK_JUMP

    def _fits_first_rate(self, ref: FrameFacts, step: int, elapsed: float) -> bool:
        """Before the period is known: True if a long step (frames skipped by a sender that
        fell behind) advances the capture time at the rate of the frames accepted so far
        (within 40 %: one step of +-0.15 period capture jitter; a frame number +900 on a
        capture one period later is far off)."""
        anchor = self._anchor
        if anchor is None or ref.frame <= anchor.frame:
            return False
        rate = (ref.capture - anchor.capture) / (ref.frame - anchor.frame)
        return rate > 0.0 and abs(elapsed / step - rate) <= 0.4 * rate

    @staticmethod
    def _clock_agrees(ref: FrameFacts, new: FrameFacts, elapsed: float) -> bool:
        """True if the host time elapsed matches the local time elapsed (jitter allowed)."""
        local = new.arrival - ref.arrival
        return abs(elapsed - local) <= max(0.25, 0.1 * abs(local))

    def _motion(self, new: FrameFacts) -> str | None:
        lim = self.limits
        for rb_id, p in new.positions.items():
            last = self._poses.get(rb_id)
            if last is None:
                continue
            t, q = last
            reach = lim.max_speed * max(new.capture - t, 0.0) + lim.position_slack
            if math.dist(p, q) > reach:
                return IMPLAUSIBLE_MOTION
        return None

    def check(self, new: FrameFacts, clock_offset: float | None) -> str:
        """Verdict on a parsed frame; clock_offset: the client's local - host offset [s]."""
        ref = self._ref
        if ref is None:
            self._adopt(new)
            return ACCEPT
        reason = self._timing(ref, new, self.period)
        if reason is None and clock_offset is not None:
            excess = new.arrival - new.transmit - clock_offset
            lim = self.limits
            early = (lim.max_settle_step if self._accepted < lim.settle_frames
                     else lim.max_clock_step)
            if not -early <= excess <= lim.max_frame_delay:
                reason = TICK_JUMP
        if reason is None:
            reason = self._motion(new)
        if reason is None:
            self._adopt(new)
            return ACCEPT
        if reason == DUPLICATE:
            return DUPLICATE
        return RESYNC if self._offer(new) else reason

    def _offer(self, new: FrameFacts) -> bool:
        """Extend the run of rejected frames; True (and switch to it) once it is confirmed."""
        cand = self._candidate
        # the run is judged without the learnt period: Motive's frame rate may have changed
        if cand is not None and self._timing(cand, new, None) is None:
            self._run += 1
        else:
            self._run = 1
            self._run_start = new.arrival
        self._candidate = new
        if (self._run < self.limits.confirm_frames
                or new.arrival - self._run_start < self.limits.confirm_time):
            return False
        self.reset()
        self._adopt(new)
        return True

    def _adopt(self, new: FrameFacts) -> None:
        # the period over the longest baseline since the stream (re)started: capture jitter
        # averages out, so the frame count across a long outage is still predicted exactly
        anchor = self._anchor
        if anchor is None:
            self._anchor = new
        elif new.frame - anchor.frame >= self.limits.max_first_step:
            self.period = (new.capture - anchor.capture) / (new.frame - anchor.frame)
        self._ref = new
        self._candidate = None
        self._run = 0
        self._accepted += 1
        for rb_id, p in new.positions.items():
            self._poses[rb_id] = (new.capture, p)
