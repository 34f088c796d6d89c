"""An experiment's torque profile: a staircase of commanded crank torques (zero-order hold).

From a ROS parameters file: ``torque_profile_times`` [s] (ascending, first 0) and
``torque_profile_values`` [N m] (same length), optional ``duration`` [s] (default: last step +
the mean step length). After ``duration`` the command is 0 (motor off).

A pure input description (the model's u(t)) in the model core: the experiment node
(``ros/torque_profile_node``), the virtual lab and the report all read it from here, so no ROS
node imports the lab that starts it.
"""
from __future__ import annotations

import bisect
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from kf_board_ros.model.errors import ModelError


class ProfileError(ModelError):
    """A torque profile is malformed (the message names the key)."""


@dataclass(frozen=True)
class TorqueProfile:
    """Staircase ``values[i]`` [N m] from ``times[i]`` [s] until the next step or ``duration``."""

    times: tuple[float, ...]
    values: tuple[float, ...]
    duration: float

    def __post_init__(self) -> None:
        if not self.times or len(self.times) != len(self.values):
            raise ProfileError(f'torque_profile_times ({len(self.times)}) and '
                               f'torque_profile_values ({len(self.values)}) must be non-empty '
                               'and of the same length')
        for key, seq in (('torque_profile_times', self.times),
                         ('torque_profile_values', self.values)):
            for v in seq:
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                    raise ProfileError(f'{key}: {v!r} is not a finite number')
        if self.times[0] != 0.0:
            raise ProfileError(f'torque_profile_times must start at 0, got {self.times[0]}')
        if any(b <= a for a, b in zip(self.times, self.times[1:])):
            raise ProfileError(f'torque_profile_times must increase strictly: {list(self.times)}')
        if any(abs(v) > 10.0 for v in self.values):
            raise ProfileError(f'torque_profile_values must be within +-10 N m: '
                               f'{list(self.values)}')
        if not (math.isfinite(self.duration) and self.times[-1] < self.duration <= 3600.0):
            raise ProfileError(f'duration {self.duration} s must be after the last step '
                               f'({self.times[-1]} s) and at most 3600 s')

    def value_at(self, t: float) -> float:
        """Commanded torque [N m] at ``t`` [s] since the start (0 before 0 and after the end)."""
        if t < 0.0 or t >= self.duration:
            return 0.0
        return float(self.values[bisect.bisect_right(self.times, t) - 1])

    def scaled(self, factor: float) -> TorqueProfile:
        """The same steps with every time (and the duration) multiplied by ``factor``."""
        return TorqueProfile(tuple(t * factor for t in self.times), self.values,
                             self.duration * factor)

    @classmethod
    def from_values(cls, values: Mapping[str, Any]) -> TorqueProfile:
        """From parameter values (keys torque_profile_times/values, optional duration)."""
        try:
            times = tuple(values['torque_profile_times'])
            torques = tuple(values['torque_profile_values'])
        except KeyError as err:
            raise ProfileError(f'missing parameter {err.args[0]}') from None
        except TypeError as err:
            raise ProfileError(f'torque profile must be lists of numbers: {err}') from err
        times = tuple(float(t) if isinstance(t, int) and not isinstance(t, bool) else t
                      for t in times)
        duration = values.get('duration')
        numeric = all(isinstance(t, float) and math.isfinite(t) for t in times)
        if duration is None or duration == 0.0:
            if times and numeric:
                step = (times[-1] / (len(times) - 1)) if len(times) > 1 else 5.0
                duration = times[-1] + step
            else:
                duration = math.nan        # the constructor names the bad times first
        if isinstance(duration, bool) or not isinstance(duration, (int, float)):
            raise ProfileError(f'duration: {duration!r} is not a number')
        return cls(times, torques, float(duration))

    @classmethod
    def from_file(cls, path: str | Path) -> TorqueProfile:
        """From a ROS parameters YAML (the ``/**`` section and any other)."""
        from kf_board_ros.model.errors import ParameterError
        from kf_board_ros.model.params import read_ros_parameters
        try:
            values = read_ros_parameters(path)
        except ParameterError as err:
            raise ProfileError(f'experiment file {path}: {err}') from err
        try:
            return cls.from_values(values)
        except ProfileError as err:
            raise ProfileError(f'experiment file {path}: {err}') from err

    def as_lists(self) -> tuple[list[float], list[float]]:
        """(times, values) as lists (for YAML / simulate)."""
        return list(self.times), list(self.values)


def profile_arrays(profile: TorqueProfile) -> tuple[Sequence[float], Sequence[float]]:
    """(times, values) for ``simulate(torque=...)`` including the final 0 step at duration."""
    return (list(profile.times) + [profile.duration], list(profile.values) + [0.0])
