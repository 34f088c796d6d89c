"""The EV3 link: one combined direct command per control tick, with health statistics.

Per tick: ``opOUTPUT_POWER + opOUTPUT_START`` (or ``opOUTPUT_STOP``) ``+ opOUTPUT_GET_COUNT +
opTIMER_READ_US + opUI_READ GET_VBATT`` in ONE direct command, then wait for its reply. The count
is stamped on the brick's timer, mapped to the host clock by :class:`BrickClock` (a reply held
up by the scheduler or the radio does not move the stamp). Any bad input from the wire
(wrong length, foreign counter, error status, garbage, closed socket, timeout) is counted as a
drop, followed by a best-effort motor stop, and re-raised as an :class:`Ev3Error`; the transport
is closed after a link failure or repeated errors and re-opened with exponential backoff.
"""
from __future__ import annotations

import collections
import math
import time
from dataclasses import dataclass, field
from typing import Callable

from kf_board_ros.ev3 import protocol
from kf_board_ros.ev3.errors import (
    CounterMismatchError, Ev3Error, LinkError, ProtocolError, ReplyStatusError, TransportError,
    TransportTimeoutError)
from kf_board_ros.ev3.transport import Transport

Clock = Callable[[], float]


@dataclass
class Backoff:
    """Exponential reconnect backoff: ``initial`` [s] doubling up to ``maximum`` [s]."""

    initial: float = 0.1
    maximum: float = 2.0
    factor: float = 2.0
    delay: float = field(default=0.0, init=False)
    next_attempt: float = field(default=-math.inf, init=False)

    def ready(self, now: float) -> bool:
        """True when an attempt is allowed at ``now``."""
        return now >= self.next_attempt

    def failed(self, now: float) -> None:
        """Record a failed attempt: wait longer before the next."""
        self.delay = (self.initial if self.delay <= 0
                      else min(self.maximum, self.delay * self.factor))
        self.next_attempt = now + self.delay

    def succeeded(self) -> None:
        """Record success: the next failure starts from ``initial`` again."""
        self.delay = 0.0
        self.next_attempt = -math.inf


@dataclass
class LinkStats:
    """Counters of the link since construction; RTTs of the last ``window`` good exchanges [s]."""

    window: int = 1000
    commands: int = 0
    replies: int = 0
    drops: int = 0
    stale_replies: int = 0
    stops: int = 0
    connects: int = 0
    reconnects: int = 0
    connect_failures: int = 0
    last_error: str = ''
    battery_voltage: float = math.nan
    rtts: collections.deque = field(default_factory=collections.deque, repr=False)

    def add_rtt(self, rtt: float) -> None:
        """Remember one round-trip time [s]."""
        self.rtts.append(rtt)
        while len(self.rtts) > self.window:
            self.rtts.popleft()

    def rtt_percentile(self, q: float) -> float:
        """The ``q`` quantile (0..1) of the recent RTTs [s]; NaN without data."""
        if not self.rtts:
            return math.nan
        ordered = sorted(self.rtts)
        index = min(len(ordered) - 1, max(0, math.ceil(q * len(ordered)) - 1))
        return ordered[index]


@dataclass(frozen=True)
class LinkSample:
    """One good exchange: tacho count [deg], battery [V], sample time [s] (the count's time on
    the host clock, from the brick's timer: see BrickClock), RTT [s]."""

    count: int
    battery_voltage: float
    time: float
    rtt: float


class BrickClock:
    """Host time of the brick's timer readings (so of the tacho count read next to them).

    A reading b [s on the brick, unwrapped] answers a command sent at ``t_send`` and received at
    ``t_recv`` [s on the host], so the offset host - brick lies in [t_send - b, t_recv - b].
    Over a sliding ``window`` [s] the offset is the middle of the intersection of these
    intervals (NTP's minimum-delay idea, with both bounds): a reply held back by the scheduler
    or the network widens its own interval only and does not move the estimate. Crystal drift
    (tens of ppm) stays far below the bound over a window of seconds. When the intervals stop
    intersecting (brick rebooted, timer jumped) or the timer runs backwards, the estimate
    restarts from the newest exchange (counted in ``resets``).

    The 32-bit microsecond timer wraps every 71.6 min; consecutive readings are unwrapped (the
    link reads it every tick, far more often than that).
    """

    WRAP = 1 << 32

    def __init__(self, window: float = 2.0) -> None:
        if not window > 0:
            raise ValueError(f'window must be > 0 s, got {window}')
        self.window = window
        self.resets = 0
        self.bound = math.nan          # half-width of the offset interval [s] (time uncertainty)
        self._raw: int | None = None
        self._brick = 0.0
        self._host = 0.0
        self._lower: collections.deque[tuple[float, float]] = collections.deque()  # (t, bound)
        self._upper: collections.deque[tuple[float, float]] = collections.deque()

    def reset(self) -> None:
        """Forget the offset (a new connection may be another boot of the brick)."""
        self._raw = None
        self._lower.clear()
        self._upper.clear()
        self.bound = math.nan

    def update(self, t_send: float, t_recv: float, raw_us: int) -> float:
        """Host time [s] of the brick reading ``raw_us`` (unsigned 32 bits) of one exchange."""
        if not (math.isfinite(t_send) and math.isfinite(t_recv) and t_recv >= t_send):
            raise ValueError(f'exchange times must be finite and ordered, got {t_send}, {t_recv}')
        raw = int(raw_us) % self.WRAP
        if self._raw is not None:
            step = (raw - self._raw) % self.WRAP
            # a step of more than half the range is the timer running backwards: a reboot; a
            # step far beyond the host time that passed is a jump
            if step >= self.WRAP // 2 or step * 1e-6 > (t_recv - self._host) + 1.0:
                self.resets += 1
                self.reset()
        if self._raw is None:
            self._brick = raw * 1e-6
        else:
            self._brick += ((raw - self._raw) % self.WRAP) * 1e-6
        self._raw, self._host = raw, t_recv
        low, high = t_send - self._brick, t_recv - self._brick
        if self._lower and (low > self._upper[0][1] or high < self._lower[0][1]):
            self.resets += 1                       # no offset agrees with every interval
            self._lower.clear()
            self._upper.clear()
        while self._lower and self._lower[-1][1] <= low:     # running max of the lower bounds
            self._lower.pop()
        self._lower.append((t_recv, low))
        while self._upper and self._upper[-1][1] >= high:    # running min of the upper bounds
            self._upper.pop()
        self._upper.append((t_recv, high))
        for queue in (self._lower, self._upper):
            while queue[0][0] < t_recv - self.window:
                queue.popleft()
        lo, hi = self._lower[0][1], self._upper[0][1]
        self.bound = 0.5 * (hi - lo)
        return self._brick + 0.5 * (lo + hi)


class Ev3Link:
    """Drives one motor port of one brick through a :class:`Transport`.

    Args:
        transport: the byte link (owned: the link opens and closes it).
        port: motor port 'A'..'D'.
        clock: monotonic time source [s].
        reply_timeout: how long to wait for each reply [s].
        backoff: reconnect policy.
        max_consecutive_errors: protocol errors in a row after which the transport is re-opened.
    """

    def __init__(self, transport: Transport, port: str = 'A', clock: Clock = time.monotonic,
                 reply_timeout: float = 0.1, backoff: Backoff | None = None,
                 max_consecutive_errors: int = 3) -> None:
        if port not in protocol.PORT_BITS:
            raise ValueError(f'motor port must be one of A, B, C, D, got {port!r}')
        if not reply_timeout > 0:
            raise ValueError(f'reply_timeout must be > 0 s, got {reply_timeout}')
        self.transport = transport
        self.port = port
        self.clock = clock
        self.reply_timeout = reply_timeout
        self.backoff = backoff or Backoff()
        self.max_consecutive_errors = max_consecutive_errors
        self.stats = LinkStats()
        self.brick_clock = BrickClock()
        self._counter = 0
        self._abandoned: collections.deque[int] = collections.deque(maxlen=16)
        self._consecutive_errors = 0
        self._ever_connected = False

    @property
    def connected(self) -> bool:
        """True while the transport is open."""
        return self.transport.is_open

    @property
    def state(self) -> str:
        """'connected' or 'disconnected'."""
        return 'connected' if self.connected else 'disconnected'

    def _next_counter(self) -> int:
        self._counter = (self._counter + 1) & 0xFFFF
        return self._counter

    def connect(self) -> bool:
        """Open the transport if the backoff allows; probe it with a stop + read.

        True if connected. This can take connect_timeout (connect + unlock): call it from a
        thread that may block, not from an executor callback.
        """
        if self.connected:
            return True
        now = self.clock()
        if not self.backoff.ready(now):
            return False
        try:
            self.transport.open()
            self.brick_clock.reset()
            self._abandoned.clear()
            self._consecutive_errors = 0
            self._exchange_once(None)
        except Ev3Error as err:
            self.close()                 # opened but the probe failed: stop, then close
            self.stats.connect_failures += 1
            self.stats.last_error = f'connect: {err}'
            self.backoff.failed(self.clock())
            return False
        self.backoff.succeeded()
        self.stats.connects += 1
        if self._ever_connected:
            self.stats.reconnects += 1
        self._ever_connected = True
        return True

    def exchange(self, power: int | None) -> LinkSample:
        """Send one tick command (``power`` [%] -100..100, None = stop); return its reply sample.

        Raises LinkError when disconnected (and reconnecting is not yet allowed or fails), another
        Ev3Error after a counted drop (the motor has been sent a stop).
        """
        if not self.connected and not self.connect():
            raise LinkError(f'{self.transport.describe()} disconnected ({self.stats.last_error})')
        try:
            sample = self._exchange_once(power)
        except Ev3Error as err:
            self.stats.drops += 1
            self.stats.last_error = f'{type(err).__name__}: {err}'
            self._consecutive_errors += 1
            if isinstance(err, TransportError) and not isinstance(err, TransportTimeoutError):
                self.close()             # broken link: the stop is best effort
            elif self._consecutive_errors >= self.max_consecutive_errors:
                self.close()             # the brick may still run at the last power: stop it
            else:
                self.transport.flush_input()
                self.stop()
            if not self.connected:
                self.backoff.failed(self.clock())
            raise
        self._consecutive_errors = 0
        return sample

    def _exchange_once(self, power: int | None) -> LinkSample:
        counter = self._next_counter()
        frame = protocol.build_tick_command(counter, self.port, power)
        t_send = self.clock()
        self.transport.send(frame)
        self.stats.commands += 1
        deadline = t_send + self.reply_timeout
        while True:
            remaining = deadline - self.clock()
            if remaining <= 0:
                self._abandoned.append(counter)
                raise TransportTimeoutError(
                    f'no reply to command {counter} within {self.reply_timeout * 1e3:.0f} ms')
            try:
                reply = self.transport.receive_frame(remaining)
            except TransportTimeoutError:
                self._abandoned.append(counter)
                raise
            t_recv = self.clock()
            try:
                tick = protocol.parse_tick_reply(reply, counter)
            except CounterMismatchError as err:
                if err.received in self._abandoned:      # late answer to a command we gave up on
                    self.stats.stale_replies += 1
                    continue
                raise
            except ReplyStatusError:
                raise
            except ProtocolError as err:
                raise ProtocolError(f'reply to command {counter} '
                                    f'({protocol.hexdump(reply[:16])}): {err}') from err
            break
        rtt = t_recv - t_send
        self.stats.replies += 1
        self.stats.add_rtt(rtt)
        self.stats.battery_voltage = tick.battery_voltage
        return LinkSample(tick.count, tick.battery_voltage,
                          self.brick_clock.update(t_send, t_recv, tick.brick_us), rtt)

    def stop(self) -> bool:
        """Best effort: send opOUTPUT_STOP without reply. Never raises; True if it was sent."""
        if not self.connected:
            return False
        try:
            self.transport.send(protocol.build_stop_command(self._next_counter(), self.port))
        except Ev3Error as err:
            self.stats.last_error = f'stop: {err}'
            return False
        self.stats.stops += 1
        return True

    def close(self) -> None:
        """Stop the motor (best effort), then close the transport. Every close of the link
        (shutdown, re-open after errors, failed probe) goes through here."""
        self.stop()
        self.transport.close()

