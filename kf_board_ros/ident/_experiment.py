"""The experiment container: the bag module's :class:`Experiment` when present.

Until ``kf_board_ros.bag`` lands on this branch, minimal equivalents with the same field names
are defined here (stamp/recv/position/orientation; stamp/recv/position/velocity/effort;
stamp/recv/value), so the identification code and its tests run on in-memory arrays.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

try:
    from kf_board_ros.bag.experiment import (  # noqa: F401
        Experiment, JointSeries, PoseSeries, ScalarSeries)
    HAVE_BAG = True
except ImportError:  # the bag module is not merged yet
    HAVE_BAG = False

    @dataclass(frozen=True)
    class PoseSeries:  # type: ignore[no-redef]
        """geometry_msgs/PoseStamped stream: stamp, recv (n,) [s]; position (n, 3) [m]."""

        stamp: np.ndarray
        recv: np.ndarray
        position: np.ndarray
        orientation: np.ndarray
        frame_id: str = 'world'

        @classmethod
        def from_arrays(cls, stamp, position, orientation=None, recv=None, frame_id='world'):
            stamp = np.asarray(stamp, float)
            n = stamp.shape[0]
            position = np.asarray(position, float).reshape(n, 3)
            if orientation is None:
                orientation = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
            recv = stamp.copy() if recv is None else np.asarray(recv, float)
            return cls(stamp, recv, position, np.asarray(orientation, float), frame_id)

        @classmethod
        def empty(cls):
            return cls.from_arrays(np.empty(0), np.empty((0, 3)), frame_id='')

        def __len__(self) -> int:
            return int(self.stamp.shape[0])

    @dataclass(frozen=True)
    class JointSeries:  # type: ignore[no-redef]
        """The crank joint of sensor_msgs/JointState: stamp, recv, position, velocity, effort."""

        stamp: np.ndarray
        recv: np.ndarray
        position: np.ndarray
        velocity: np.ndarray
        effort: np.ndarray
        name: str = 'crank'

        @classmethod
        def from_arrays(cls, stamp, position, velocity=None, effort=None, recv=None,
                        name='crank'):
            stamp = np.asarray(stamp, float)
            n = stamp.shape[0]
            nan = np.full(n, np.nan)
            pos = nan.copy() if position is None else np.asarray(position, float)
            vel = nan.copy() if velocity is None else np.asarray(velocity, float)
            eff = nan.copy() if effort is None else np.asarray(effort, float)
            recv = stamp.copy() if recv is None else np.asarray(recv, float)
            return cls(stamp, recv, pos, vel, eff, name)

        @classmethod
        def empty(cls):
            return cls.from_arrays(np.empty(0), np.empty(0))

        def __len__(self) -> int:
            return int(self.stamp.shape[0])

    @dataclass(frozen=True)
    class ScalarSeries:  # type: ignore[no-redef]
        """std_msgs/Float64 stream: stamp = recv (n,) [s], value (n,)."""

        stamp: np.ndarray
        recv: np.ndarray
        value: np.ndarray

        @classmethod
        def from_arrays(cls, stamp, value):
            stamp = np.asarray(stamp, float)
            return cls(stamp, stamp.copy(), np.asarray(value, float))

        @classmethod
        def empty(cls):
            return cls.from_arrays(np.empty(0), np.empty(0))

        def __len__(self) -> int:
            return int(self.stamp.shape[0])

    @dataclass(frozen=True)
    class Experiment:  # type: ignore[no-redef]
        """One recording of the plant topics (same fields as kf_board_ros.bag.experiment)."""

        board: PoseSeries = field(default_factory=PoseSeries.empty)
        slider: PoseSeries = field(default_factory=PoseSeries.empty)
        crank: JointSeries = field(default_factory=JointSeries.empty)
        torque_command: ScalarSeries = field(default_factory=ScalarSeries.empty)
        applied_torque: ScalarSeries = field(default_factory=ScalarSeries.empty)
        namespace: str = '/kf_board'
        source: str = ''
        topic_counts: Mapping[str, int] = field(default_factory=dict)
        dropped: Mapping[str, int] = field(default_factory=dict)
        notes: tuple[str, ...] = ()
        recovered: bool = False

        @classmethod
        def calibration(cls, board, namespace='/kf_board'):
            return cls(board=board, namespace=namespace)

__all__ = ['Experiment', 'JointSeries', 'PoseSeries', 'ScalarSeries', 'HAVE_BAG']
