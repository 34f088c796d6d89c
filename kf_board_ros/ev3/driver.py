"""Pure cores of the motor driver's two back ends (no rclpy): sim actuator and EV3 driver."""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from kf_board_ros.ev3.link import Ev3Link
from kf_board_ros.ev3.motor import DcMotorModel


class CommandWatchdog:
    """Holds the latest torque command and forgets it after ``timeout`` [s]."""

    def __init__(self, timeout: float) -> None:
        if not timeout > 0:
            raise ValueError(f'command timeout must be > 0 s, got {timeout}')
        self.timeout = timeout
        self._value: float | None = None
        self._stamp = -math.inf
        self.rejected = 0

    def update(self, value: float, now: float) -> bool:
        """Accept a command [N m] received at ``now`` [s]; non-finite ones are rejected (False)."""
        if not math.isfinite(value):
            self.rejected += 1
            return False
        self._value = float(value)
        self._stamp = now
        return True

    def current(self, now: float) -> float | None:
        """The command if it is fresh at ``now``, else None (stale or never received)."""
        if self._value is None or now - self._stamp > self.timeout:
            return None
        return self._value

    def age(self, now: float) -> float:
        """Seconds since the last accepted command (inf if none)."""
        return now - self._stamp

    def clear(self) -> None:
        """Forget the command (e.g. on deactivate)."""
        self._value = None
        self._stamp = -math.inf


def clamp(value: float, limit: float) -> float:
    """``value`` limited to [-limit, limit]."""
    return max(-limit, min(limit, value))


@dataclass
class SimActuator:
    """The sim back end: applied torque = command clamped to ``max_torque`` [N m], cut to the
    motor's torque-speed band when ``torque_speed_curve`` is set, zero when stale."""

    motor: DcMotorModel
    max_torque: float
    watchdog: CommandWatchdog
    torque_speed_curve: bool = False

    def applied_torque(self, now: float, crank_speed: float = 0.0) -> float:
        """Torque the actuator applies at ``now`` [s] with the crank at ``crank_speed`` [rad/s]."""
        command = self.watchdog.current(now)
        if command is None:
            return 0.0
        torque = clamp(command, self.max_torque)
        if self.torque_speed_curve and math.isfinite(crank_speed):
            low, high = self.motor.torque_limits(crank_speed)
            torque = max(low, min(high, torque))
        return torque


#: [s] shortest time over which the driver's back-EMF speed is measured. One tick's count
#: difference is quantised to a count per tick: 1 degree in 5 ms is 3.5 rad/s, a back-EMF term
#: of 0.08 N m (a quarter of a 0.3 N m command) at the EV3 large motor, so one tick's torque
#: was off by that much whenever a tick held one count fewer or more than its share. Over
#: 20 ms the error is at most 0.9 rad/s (20 mN m), the lag half of that (10 ms).
SPEED_BASELINE = 0.02


class VelocityFilter:
    """Crank speed from successive angles: finite differences through a first-order low pass.

    ``time_constant`` [s]; 0 gives the raw difference. ``value`` is the filtered speed,
    ``raw`` the last tick's difference (half a tick of lag, no more), ``speed`` the difference
    over the last ``baseline`` [s] or more (the newest sample at least that old to now): its
    count quantisation is one count per baseline instead of one per tick, its lag half the
    baseline, and like ``raw`` (unlike ``value``) its errors telescope instead of accumulating
    (the time integral of ``speed`` follows the angle travelled within a count and the lag).
    """

    def __init__(self, time_constant: float, baseline: float = 0.0) -> None:
        self.time_constant = max(0.0, time_constant)
        self.baseline = max(0.0, baseline)
        self.reset()

    def reset(self) -> None:
        """Forget the history (after a reconnect, whose count may jump)."""
        self._last: tuple[float, float] | None = None
        self._window: deque[tuple[float, float]] = deque()
        self.value = 0.0
        self.raw = 0.0
        self.speed = 0.0

    def update(self, t: float, angle: float) -> float:
        """Feed the angle [rad] sampled at ``t`` [s]; return the filtered speed [rad/s]."""
        if self._last is not None:
            dt = t - self._last[0]
            if dt > 0:
                self.raw = (angle - self._last[1]) / dt
                alpha = dt / (self.time_constant + dt)
                self.value += alpha * (self.raw - self.value)
        if self._last is None or t > self._last[0]:
            window = self._window
            window.append((t, angle))
            # keep as the first sample the newest earlier one at least a baseline old
            # (baseline 0 or shorter than the tick: the previous sample, the raw difference)
            while len(window) > 2 and window[1][0] <= t - self.baseline:
                window.popleft()
            t0, angle0 = window[0]
            if t > t0:
                self.speed = (angle - angle0) / (t - t0)
        self._last = (t, angle)
        return self.value


@dataclass(frozen=True)
class JointSample:
    """What the EV3 back end publishes per tick (all SI)."""

    time: float          # sample time on the link clock [s]
    angle: float         # unwrapped crank angle [rad]
    velocity: float      # filtered crank speed [rad/s]
    effort: float        # crank torque applied by the motor (model) [N m]
    power: int | None    # power sent [%], None = stopped
    rtt: float           # round trip of this exchange [s]


class Ev3Driver:
    """The EV3 back end: torque command -> power -> one exchange -> crank joint sample."""

    def __init__(self, link: Ev3Link, motor: DcMotorModel, max_torque: float,
                 watchdog: CommandWatchdog, velocity_filter: float = 0.02,
                 compensate_back_emf: bool = True, dither: bool = True,
                 speed_baseline: float = SPEED_BASELINE) -> None:
        self.link = link
        self.motor = motor
        self.max_torque = max_torque
        self.watchdog = watchdog
        self.velocity = VelocityFilter(velocity_filter, speed_baseline)
        self.compensate_back_emf = compensate_back_emf
        self.dither = dither
        self._carry = 0.0          # rounding error carried to the next tick [%]
        self._connects_seen = 0

    def power_for(self, now: float, drive: bool) -> int | None:
        """Power [%] for the current command, None (stop) when not driving or stale.

        The brick takes whole percents: 1 % of a 0.3-0.4 N m stall torque is 3-4 mN m, a few
        percent of a typical crank torque. Plain rounding leaves a torque error that follows the
        speed ripple and does not average out (the crank phase drifts by centiradians over a
        second). So the rounding error is fed back (first-order sigma-delta): the power of
        successive ticks averages to the exact power, the torque error stays within one tick.
        """
        command = self.watchdog.current(now) if drive else None
        if command is None:
            self._carry = 0.0
            return None
        torque = clamp(command, min(self.max_torque, self.motor.max_crank_torque))
        # the back-EMF term uses the speed over the last SPEED_BASELINE: the filtered one lags
        # by its time constant, and from rest (the crank reaches speed in a few ms) the missing
        # term is a torque deficit of k_w * omega for that long; the baseline difference's
        # count quantisation telescopes (successive errors cancel) instead of accumulating in
        # the crank angle, and is a count per baseline, not a count per (short) tick
        exact = self.motor.power_for_crank_torque(torque, self.velocity.speed,
                                                  self.compensate_back_emf)
        if not self.dither or abs(exact) >= 100.0:
            self._carry = 0.0
            return int(round(exact))
        wanted = exact + self._carry
        power = int(max(-100, min(100, round(wanted))))
        self._carry = max(-1.0, min(1.0, wanted - power))
        return power

    def tick(self, now: float, drive: bool) -> JointSample:
        """One control tick at ``now`` [s]; ``drive`` False sends stops but still measures.

        Raises Ev3Error on a drop (the link counted it and stopped the motor).
        """
        power = self.power_for(now, drive)
        sample = self.link.exchange(power)
        if self.link.stats.connects != self._connects_seen:
            self._connects_seen = self.link.stats.connects
            self.velocity.reset()
        angle = self.motor.count_to_crank_angle(sample.count)
        velocity = self.velocity.update(sample.time, angle)
        effort = 0.0 if power is None else self.motor.crank_torque(power, self.velocity.speed)
        return JointSample(sample.time, angle, velocity, effort, power, sample.rtt)

    def stop(self) -> None:
        """Best-effort motor stop (never raises)."""
        self.watchdog.clear()
        self.link.stop()
