"""DC-motor model of the LEGO EV3 large motor (45502) between crank torque and EV3 power percent.

The brick's opOUTPUT_POWER sets an unregulated PWM duty cycle d = power / 100 in [-1, 1]. A DC
motor with a linear torque-speed curve then gives, at the motor output shaft,

    T_m = T_stall * (d - w_m / w_0)        [N m],   w_m motor speed [rad/s]

with T_stall about 0.4 N m and w_0 about 170 rpm (17.8 rad/s) no-load speed at a full battery
(robolab TU Dresden, philohome motor comparison). ``gear_ratio`` g = crank turns per motor turn,
so w_c = g w_m and, for lossless gearing, crank torque T_c = T_m / g. The encoder has 360
counts per motor turn (1 degree).
"""
from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class DcMotorModel:
    """EV3 large motor + gearing, all in SI units.

    Attributes:
        stall_torque: motor shaft torque at 100 % power and zero speed [N m].
        no_load_speed: motor shaft speed at 100 % power and zero torque [rad/s].
        gear_ratio: crank turns per motor turn [-], non-zero; negative reverses the direction.
        counts_per_turn: encoder counts per motor turn.
    """

    stall_torque: float = 0.4
    no_load_speed: float = 170.0 * 2.0 * math.pi / 60.0
    gear_ratio: float = 1.0
    counts_per_turn: int = 360

    def __post_init__(self) -> None:
        if not (math.isfinite(self.stall_torque) and self.stall_torque > 0):
            raise ValueError(f'stall_torque must be > 0 N m, got {self.stall_torque}')
        if not (math.isfinite(self.no_load_speed) and self.no_load_speed > 0):
            raise ValueError(f'no_load_speed must be > 0 rad/s, got {self.no_load_speed}')
        if not (math.isfinite(self.gear_ratio) and abs(self.gear_ratio) >= 1e-3):
            raise ValueError(f'gear_ratio must be finite with |g| >= 1e-3, got {self.gear_ratio}')
        if self.counts_per_turn <= 0:
            raise ValueError(f'counts_per_turn must be > 0, got {self.counts_per_turn}')

    @property
    def max_crank_torque(self) -> float:
        """Crank torque at 100 % power and standstill [N m]."""
        return self.stall_torque / abs(self.gear_ratio)

    @property
    def crank_no_load_speed(self) -> float:
        """Crank speed at 100 % power without load [rad/s]."""
        return self.no_load_speed * abs(self.gear_ratio)

    def motor_torque(self, power: float, motor_speed: float) -> float:
        """Motor shaft torque [N m] at ``power`` [%] (-100..100) and ``motor_speed`` [rad/s]."""
        duty = max(-1.0, min(1.0, power / 100.0))
        return self.stall_torque * (duty - motor_speed / self.no_load_speed)

    def crank_torque(self, power: float, crank_speed: float) -> float:
        """Crank torque [N m] at ``power`` [%] and ``crank_speed`` [rad/s]."""
        g = self.gear_ratio
        return self.motor_torque(power, crank_speed / g) / g

    def crank_damping(self) -> float:
        """|d(crank torque)/d(crank speed)|: the back-EMF damping seen at the crank [N m s]."""
        return self.stall_torque / (self.no_load_speed * self.gear_ratio ** 2)

    def torque_limits(self, crank_speed: float) -> tuple[float, float]:
        """Lowest and highest crank torque [N m] with |power| <= 100 at ``crank_speed``."""
        low = self.crank_torque(-100.0, crank_speed)
        high = self.crank_torque(100.0, crank_speed)
        return (min(low, high), max(low, high))

    def power_for_crank_torque(self, torque: float, crank_speed: float = 0.0,
                               compensate_back_emf: bool = True) -> float:
        """Power [%] in [-100, 100] that gives crank ``torque`` [N m] at ``crank_speed`` [rad/s].

        Without back-EMF compensation the speed term is ignored (torque exact at standstill only).
        The result saturates at +-100 when the torque is out of reach.
        """
        if not math.isfinite(torque) or not math.isfinite(crank_speed):
            raise ValueError(f'torque and speed must be finite, got {torque}, {crank_speed}')
        g = self.gear_ratio
        duty = torque * g / self.stall_torque
        if compensate_back_emf:
            duty += (crank_speed / g) / self.no_load_speed
        return max(-100.0, min(100.0, 100.0 * duty))

    def count_to_crank_angle(self, count: int | float) -> float:
        """Crank angle [rad] from the motor tacho ``count`` [encoder counts]."""
        return count * 2.0 * math.pi / self.counts_per_turn * self.gear_ratio

    def crank_angle_to_count(self, angle: float) -> int:
        """Encoder count (floor) of the motor for crank ``angle`` [rad]."""
        return math.floor(angle / self.gear_ratio * self.counts_per_turn / (2.0 * math.pi) + 1e-9)
