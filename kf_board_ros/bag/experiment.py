"""Typed in-memory experiment: the plant topics of a recording as numpy arrays.

Topic names are relative to a namespace (default ``/kf_board``), as in
/work/shared/interfaces.md ("Plant topics"):

=====================  ==============================  =========================
relative topic         message type                    series
=====================  ==============================  =========================
board/pose             geometry_msgs/msg/PoseStamped   ``Experiment.board``
slider/pose            geometry_msgs/msg/PoseStamped   ``Experiment.slider``
joint_states           sensor_msgs/msg/JointState      ``Experiment.crank``
motor/torque_command   std_msgs/msg/Float64            ``Experiment.torque_command``
motor/applied_torque   std_msgs/msg/Float64            ``Experiment.applied_torque``
=====================  ==============================  =========================

Every series is always present; a topic that is absent from the bag gives a series of length 0
(``Experiment.topic_counts`` says what the bag held). Times are float64 seconds: ``stamp`` is
``header.stamp`` (measurement time), ``recv`` is the bag receive time (rosbag2 timestamp). Float64
messages have no header, so their ``stamp`` is the receive time. Absolute epoch seconds in
float64 resolve 2.4e-7 s (one ulp at 1.7e9 s): subtract a reference time before differencing.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

BOARD_POSE = 'board/pose'
SLIDER_POSE = 'slider/pose'
JOINT_STATES = 'joint_states'
TORQUE_COMMAND = 'motor/torque_command'
APPLIED_TORQUE = 'motor/applied_torque'

#: relative topic -> message type, for every topic the Experiment knows.
TOPIC_TYPES: Mapping[str, str] = {
    BOARD_POSE: 'geometry_msgs/msg/PoseStamped',
    SLIDER_POSE: 'geometry_msgs/msg/PoseStamped',
    JOINT_STATES: 'sensor_msgs/msg/JointState',
    TORQUE_COMMAND: 'std_msgs/msg/Float64',
    APPLIED_TORQUE: 'std_msgs/msg/Float64',
}
#: relative topic -> Experiment attribute.
TOPIC_FIELDS: Mapping[str, str] = {
    BOARD_POSE: 'board',
    SLIDER_POSE: 'slider',
    JOINT_STATES: 'crank',
    TORQUE_COMMAND: 'torque_command',
    APPLIED_TORQUE: 'applied_torque',
}
#: the four topics every experiment needs (interfaces.md, "Recordings").
PLANT_TOPICS: tuple[str, ...] = (BOARD_POSE, SLIDER_POSE, JOINT_STATES, TORQUE_COMMAND)
#: a calibration take (pulley, paper Eq. 20-21) needs the board pose only.
CALIBRATION_TOPICS: tuple[str, ...] = (BOARD_POSE,)
#: topics recorded with the sensor-data QoS profile (best effort).
SENSOR_DATA_TOPICS: tuple[str, ...] = (BOARD_POSE, SLIDER_POSE)

CRANK_JOINT = 'crank'


def full_topic(namespace: str, relative: str) -> str:
    """Join a namespace ('/kf_board', '' or '/') and a relative topic name into an absolute one."""
    namespace = '/' + namespace.strip('/') if namespace.strip('/') else ''
    return f'{namespace}/{relative}'


def _vector(values: object, name: str) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim != 1:
        raise ValueError(f'{name} must be 1-D, got shape {arr.shape}')
    return arr


def _matrix(values: object, name: str, cols: int, n: int) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float64)
    if arr.shape != (n, cols):
        raise ValueError(f'{name} must have shape ({n}, {cols}), got {arr.shape}')
    return arr


def _optional_vector(values: object, name: str, n: int, default: np.ndarray) -> np.ndarray:
    if values is None:
        return default.copy()
    arr = _vector(values, name)
    if arr.shape != (n,):
        raise ValueError(f'{name} must have shape ({n},), got {arr.shape}')
    return arr


@dataclass(frozen=True)
class PoseSeries:
    """A geometry_msgs/PoseStamped stream.

    Attributes:
        stamp: (n,) header stamps [s].
        recv: (n,) bag receive times [s].
        position: (n, 3) x, y, z [m] (REP-103, z up).
        orientation: (n, 4) quaternion x, y, z, w.
        frame_id: header.frame_id of the first message ('' if none).
    """

    stamp: np.ndarray
    recv: np.ndarray
    position: np.ndarray
    orientation: np.ndarray
    frame_id: str = 'world'

    @classmethod
    def from_arrays(cls, stamp: object, position: object, orientation: object = None,
                    recv: object = None, frame_id: str = 'world') -> 'PoseSeries':
        """Build a series; orientation defaults to identity, recv to the stamps."""
        stamp = _vector(stamp, 'stamp')
        n = stamp.shape[0]
        position = _matrix(position, 'position', 3, n)
        if orientation is None:
            orientation = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
        orientation = _matrix(orientation, 'orientation', 4, n)
        recv = _optional_vector(recv, 'recv', n, stamp)
        return cls(stamp, recv, position, orientation, frame_id)

    @classmethod
    def empty(cls) -> 'PoseSeries':
        return cls.from_arrays(np.empty(0), np.empty((0, 3)), frame_id='')

    def __len__(self) -> int:
        return int(self.stamp.shape[0])

    @property
    def x(self) -> np.ndarray:
        """(n,) position x [m]."""
        return self.position[:, 0]

    @property
    def z(self) -> np.ndarray:
        """(n,) position z [m]."""
        return self.position[:, 2]

    def values(self) -> dict[str, np.ndarray]:
        """Named numeric channels (used by the checker)."""
        return {'position': self.position, 'orientation': self.orientation}


@dataclass(frozen=True)
class JointSeries:
    """The ``crank`` joint of a sensor_msgs/JointState stream (NaN where a field was absent).

    Attributes:
        stamp: (n,) header stamps [s]. recv: (n,) bag receive times [s].
        position: (n,) crank angle theta [rad] (unwrapped). velocity: (n,) [rad/s].
        effort: (n,) applied torque [N m].
    """

    stamp: np.ndarray
    recv: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray
    name: str = CRANK_JOINT

    @classmethod
    def from_arrays(cls, stamp: object, position: object, velocity: object = None,
                    effort: object = None, recv: object = None,
                    name: str = CRANK_JOINT) -> 'JointSeries':
        """Build a series; absent velocity/effort are NaN (written as empty arrays)."""
        stamp = _vector(stamp, 'stamp')
        n = stamp.shape[0]
        nan = np.full(n, np.nan)
        position = _optional_vector(position, 'position', n, nan)
        velocity = _optional_vector(velocity, 'velocity', n, nan)
        effort = _optional_vector(effort, 'effort', n, nan)
        recv = _optional_vector(recv, 'recv', n, stamp)
        return cls(stamp, recv, position, velocity, effort, name)

    @classmethod
    def empty(cls) -> 'JointSeries':
        return cls.from_arrays(np.empty(0), np.empty(0))

    def __len__(self) -> int:
        return int(self.stamp.shape[0])

    def values(self) -> dict[str, np.ndarray]:
        return {'position': self.position, 'velocity': self.velocity, 'effort': self.effort}


@dataclass(frozen=True)
class ScalarSeries:
    """A std_msgs/Float64 stream. stamp = recv = bag receive time [s]; value: (n,) [N m]."""

    stamp: np.ndarray
    recv: np.ndarray
    value: np.ndarray

    @classmethod
    def from_arrays(cls, stamp: object, value: object) -> 'ScalarSeries':
        """stamp: (n,) receive times [s]; value: (n,) values."""
        stamp = _vector(stamp, 'stamp')
        value = _vector(value, 'value')
        if value.shape != stamp.shape:
            raise ValueError(f'value must have shape {stamp.shape}, got {value.shape}')
        return cls(stamp, stamp.copy(), value)

    @classmethod
    def empty(cls) -> 'ScalarSeries':
        return cls.from_arrays(np.empty(0), np.empty(0))

    def __len__(self) -> int:
        return int(self.stamp.shape[0])

    def values(self) -> dict[str, np.ndarray]:
        return {'value': self.value}


@dataclass(frozen=True)
class Experiment:
    """One recording of the plant topics.

    Attributes:
        board, slider: PoseSeries of board/pose and slider/pose.
        crank: JointSeries of joint_states (joint ``crank``).
        torque_command, applied_torque: ScalarSeries of motor/torque_command, motor/applied_torque.
        namespace: the namespace the topics were read under.
        source: the bag path ('' if built in memory).
        topic_counts: absolute topic name -> number of messages in the bag (all topics, extras
            too).
        dropped: relative topic -> number of messages that could not be used (undecodable, or a
            JointState without the crank joint), with the reason in ``notes``.
        notes: human-readable remarks of the reader (recovered truncated file, ...).
        recovered: True when the bag was truncated/unfinished and read as far as it was intact.
    """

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

    def series(self, relative_topic: str) -> PoseSeries | JointSeries | ScalarSeries:
        """The series of a relative topic name (KeyError for unknown names)."""
        return getattr(self, TOPIC_FIELDS[relative_topic])

    def topic(self, relative_topic: str) -> str:
        """Absolute topic name of a relative one under this experiment's namespace."""
        return full_topic(self.namespace, relative_topic)

    def present_topics(self) -> tuple[str, ...]:
        """Relative names of the plant topics with at least one message."""
        return tuple(t for t in TOPIC_FIELDS if len(self.series(t)))

    def time_span(self) -> tuple[float, float]:
        """(first, last) stamp over all non-empty series [s]; (nan, nan) if all are empty."""
        stamps = [self.series(t).stamp for t in TOPIC_FIELDS if len(self.series(t))]
        if not stamps:
            return (float('nan'), float('nan'))
        return (float(min(np.nanmin(s) for s in stamps)), float(max(np.nanmax(s) for s in stamps)))

    @classmethod
    def calibration(cls, board: PoseSeries, namespace: str = '/kf_board') -> 'Experiment':
        """A calibration take: board pose only (paper Eq. 20-21)."""
        return cls(board=board, namespace=namespace)
