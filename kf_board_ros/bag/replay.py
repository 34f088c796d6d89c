"""Replay scheduling (pure, no ROS): when to publish which recorded message.

The replayer node hands :class:`Player` a wall clock and a wait function and gets calls back for
every message and every ``/clock`` tick; this module owns the timing rules:

* message k of the bag (bag time ``t_k`` [ns]) is due ``(t_k - t_first - start_offset) / rate``
  seconds of wall time after the start of a pass; messages before ``start_offset`` are skipped;
* with ``loop`` the passes repeat back to back (pass p starts ``p x span / rate`` after the first,
  span = last - first bag time of the played part, plus one median message interval so the last
  and the first message do not coincide);
* the published clock (``/clock``) is the bag time being played: ``t_first + start_offset +
  elapsed x rate`` within a pass.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from .reader import RawMessage, decode

_EPS = 1e-6  # [s] timing tolerance (float rounding of the wall clock)


@dataclass(frozen=True)
class ReplayPlan:
    """The messages to play, in bag order, and the pass length.

    Attributes:
        messages: messages at or after the start offset.
        start_ns: bag time of the first played instant [ns] (first message + start offset).
        span_ns: length of one pass in bag time [ns].
    """

    messages: tuple[RawMessage, ...]
    start_ns: int
    span_ns: int

    @classmethod
    def build(cls, messages: Sequence[RawMessage], start_offset: float = 0.0,
              topics: Sequence[str] = ()) -> 'ReplayPlan':
        """Select messages (all topics if ``topics`` is empty) from ``start_offset`` [s] on."""
        if start_offset < 0 or not np.isfinite(start_offset):
            raise ValueError(f'start_offset must be finite and >= 0, got {start_offset}')
        msgs = [m for m in messages if not topics or m.topic in topics]
        if not msgs:
            raise ValueError('nothing to replay: the bag has no message on the selected topics')
        first = msgs[0].timestamp
        start = first + int(round(start_offset * 1e9))
        played = tuple(m for m in msgs if m.timestamp >= start)
        if not played:
            raise ValueError(f'start_offset {start_offset} s is past the end of the bag '
                             f'({(msgs[-1].timestamp - first) * 1e-9:.3f} s)')
        times = np.array([m.timestamp for m in played], dtype=np.int64)
        steps = np.diff(times)
        pad = int(np.median(steps[steps > 0])) if np.any(steps > 0) else 0
        return cls(played, start, int(times[-1] - start) + pad)

    def due(self, index: int, rate: float, pass_index: int = 0) -> float:
        """Wall time [s] after the start at which a message is due."""
        rel = self.messages[index].timestamp - self.start_ns + pass_index * self.span_ns
        return rel * 1e-9 / rate

    def bag_time(self, elapsed: float, rate: float) -> int:
        """Bag time [ns] played ``elapsed`` wall seconds after the start of the current pass."""
        span = self.span_ns
        rel = int(elapsed * rate * 1e9)
        if span > 0:
            rel %= span
        return self.start_ns + rel


class Player:
    """Runs a plan against a wall clock.

    Args:
        plan: what to play.
        rate: speed factor (> 0; 2 = twice as fast).
        loop: repeat forever (until ``stop``).
        clock_hz: rate of clock ticks [Hz] (0 = none).
        now: monotonic wall clock [s].
        wait: ``wait(seconds) -> bool``: sleep, return True if asked to stop.
    """

    def __init__(self, plan: ReplayPlan, rate: float = 1.0, loop: bool = False,
                 clock_hz: float = 0.0, *, now: Callable[[], float],
                 wait: Callable[[float], bool]) -> None:
        if not (rate > 0 and np.isfinite(rate)):
            raise ValueError(f'rate must be a finite factor > 0, got {rate}')
        if not (clock_hz >= 0 and np.isfinite(clock_hz)):
            raise ValueError(f'clock rate must be >= 0 Hz, got {clock_hz}')
        self.plan, self.rate, self.loop, self.clock_hz = plan, rate, loop, clock_hz
        self._now, self._wait = now, wait
        self.published = 0
        self.passes = 0
        self.max_lateness = 0.0

    def run(self, publish: Callable[[RawMessage, int], None],
            tick: Callable[[int], None] | None = None) -> bool:
        """Play; ``publish(message, pass_index)``, ``tick(bag_time_ns)``. True if stopped early."""
        t0 = self._now()
        period = 1.0 / self.clock_hz if self.clock_hz > 0 else None
        next_tick = 0.0
        n = len(self.plan.messages)
        p = 0
        while True:
            for i in range(n):
                due = self.plan.due(i, self.rate, p)
                while True:
                    elapsed = self._now() - t0 + _EPS   # due within 1 us counts as due
                    if period is not None and tick is not None and next_tick <= min(due, elapsed):
                        tick(self.plan.bag_time(next_tick, self.rate))
                        next_tick += period
                        continue
                    if elapsed >= due:
                        break
                    target = due if period is None else min(due, next_tick)
                    if self._wait(max(target - elapsed, _EPS)):
                        return True
                self.max_lateness = max(self.max_lateness, self._now() - t0 - due)
                publish(self.plan.messages[i], p)
                self.published += 1
            p += 1
            self.passes = p
            if not self.loop:
                return False


def restamp(typestore, raw: bytes, msgtype: str, shift_ns: int) -> bytes:
    """Shift ``header.stamp`` of a serialized message by ``shift_ns``; messages without a header
    (or with an unset, zero stamp) come back unchanged.

    Raises:
        ValueError: the bytes cannot be decoded as ``msgtype``.
    """
    msg = decode(typestore, raw, msgtype)
    header = getattr(msg, 'header', None)
    if header is None or not hasattr(header, 'stamp'):
        return raw
    ns = header.stamp.sec * 10**9 + header.stamp.nanosec
    if ns == 0:
        return raw
    sec, nsec = divmod(max(0, ns + shift_ns), 10**9)
    stamp = dataclasses.replace(header.stamp, sec=int(sec), nanosec=int(nsec))
    msg = dataclasses.replace(msg, header=dataclasses.replace(header, stamp=stamp))
    return bytes(typestore.serialize_cdr(msg, msgtype))
