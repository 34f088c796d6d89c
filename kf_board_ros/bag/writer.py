"""Write rosbag2 bags (MCAP or sqlite3, metadata version 9) with the pure-Python ``rosbags``.

Two layers:

* :class:`BagSink`: a bag being written from serialized CDR messages (what the recorder node
  gets from a raw subscription). It checks the target before creating anything (exists,
  unwritable, too little free space: :class:`BagWriteError` at once), can ``flush()`` so that a
  hard kill loses at most what arrived since the last flush, and closes cleanly.
* :func:`write_experiment` / :func:`write_calibration_take`: turn an in-memory
  :class:`~kf_board_ros.bag.experiment.Experiment` (synthetic or edited data) into a bag.

Durability of rosbags 0.11.9 (read from its source, ``rosbag2/storage_mcap.py`` and
``storage_sqlite3.py``): the MCAP writer keeps the current chunk in memory until it exceeds
1 MiB and only then writes it; schemas and channels live in the first chunk; the summary, footer
and ``metadata.yaml`` are written by ``close()``. The sqlite3 writer keeps one transaction open
until ``close()``. Without flushing, a SIGKILL therefore loses up to 1 MiB of MCAP data (about
25 s of plant topics) and *everything* of a sqlite3 bag. ``BagSink.flush()`` closes the pending
MCAP chunk and flushes the file, or commits the sqlite3 transaction.
"""
from __future__ import annotations

import errno
import os
import shutil
import sqlite3
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from .errors import BagWriteError
from .experiment import (
    SENSOR_DATA_TOPICS, TOPIC_FIELDS, TOPIC_TYPES, Experiment,
    JointSeries, PoseSeries, ScalarSeries, full_topic)

STORAGES = ('mcap', 'sqlite3')
#: refuse to start a recording with less free space than this [bytes].
DEFAULT_MIN_FREE_BYTES = 16 * 1024 * 1024
#: what a failing disk raises through rosbags (sqlite3 errors are not OSErrors).
_IO_ERRORS = (OSError, sqlite3.Error)


def _rosbags():
    """Import rosbags lazily (keeps ``import kf_board_ros.bag`` cheap)."""
    from rosbags import interfaces, rosbag2, typesys  # noqa: PLC0415
    return interfaces, rosbag2, typesys


def jazzy_typestore():
    """The rosbags typestore of ROS 2 Jazzy's standard messages."""
    _, _, typesys = _rosbags()
    return typesys.get_typestore(typesys.Stores.ROS2_JAZZY)


def make_qos(reliable: bool = True, depth: int = 10, transient_local: bool = False):
    """A rosbags ``Qos`` for ``offered_qos_profiles`` (keep_last, automatic liveliness)."""
    interfaces, _, _ = _rosbags()
    zero = interfaces.QosTime(0, 0)
    return interfaces.Qos(
        history=interfaces.QosHistory.KEEP_LAST, depth=int(depth),
        reliability=(interfaces.QosReliability.RELIABLE if reliable
                     else interfaces.QosReliability.BEST_EFFORT),
        durability=(interfaces.QosDurability.TRANSIENT_LOCAL if transient_local
                    else interfaces.QosDurability.VOLATILE),
        deadline=zero, lifespan=zero, liveliness=interfaces.QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=zero, avoid_ros_namespace_conventions=False)


def sensor_data_qos():
    """rmw's sensor-data profile: keep_last 5, best effort, volatile."""
    return make_qos(reliable=False, depth=5)


def check_target(path: Path, min_free_bytes: int = DEFAULT_MIN_FREE_BYTES) -> None:
    """Refuse a bag path that exists, whose parent is not a writable directory, or lacks space.

    Raises:
        BagWriteError: with errno set (EEXIST, ENOTDIR, ENOENT, EACCES, ENOSPC).
    """
    if path.exists() or path.is_symlink():
        raise BagWriteError(errno.EEXIST, f'bag path {path} exists already, not overwriting')
    parent = path.parent
    if not parent.exists():
        raise BagWriteError(errno.ENOENT,
                            f'cannot create bag {path}: directory {parent} does not exist')
    if not parent.is_dir():
        raise BagWriteError(errno.ENOTDIR,
                            f'cannot create bag {path}: {parent} is not a directory')
    if not os.access(parent, os.W_OK | os.X_OK):
        raise BagWriteError(errno.EACCES,
                            f'cannot create bag {path}: directory {parent} is not writable')
    free = shutil.disk_usage(parent).free
    if free < min_free_bytes:
        raise BagWriteError(
            errno.ENOSPC,
            f'cannot create bag {path}: only {free} bytes free on the disk of {parent}, '
            f'need at least {min_free_bytes} (parameter min_free_bytes)')


class BagSink:
    """A rosbag2 bag being written from serialized (CDR) messages.

    Args:
        path: bag directory to create (must not exist).
        storage: 'mcap' (default, as Jazzy) or 'sqlite3'.
        min_free_bytes: refuse to start with less free disk space [bytes].
        fsync: also ``os.fsync`` on every flush (survives power loss, costs latency).

    Raises:
        BagWriteError: the target is refused or the bag cannot be created.
    """

    def __init__(self, path: str | os.PathLike, storage: str = 'mcap', *,
                 min_free_bytes: int = DEFAULT_MIN_FREE_BYTES, fsync: bool = False,
                 typestore=None) -> None:
        _, rosbag2, _ = _rosbags()
        if storage not in STORAGES:
            raise BagWriteError(errno.EINVAL,
                                f'unknown bag storage {storage!r}, expected one of {STORAGES}')
        self.path = Path(path)
        self.storage = storage
        self.fsync = fsync
        self.typestore = typestore if typestore is not None else jazzy_typestore()
        check_target(self.path, min_free_bytes)
        plugin = rosbag2.StoragePlugin.MCAP if storage == 'mcap' else rosbag2.StoragePlugin.SQLITE3
        self._writer = rosbag2.Writer(self.path, version=9, storage_plugin=plugin)
        self._connections: dict[str, object] = {}
        self.counts: dict[str, int] = {}
        self._open = False
        self._failed = False     # a write or flush failed: the counts may exceed the storage
        try:
            self._writer.open()
        except (*_IO_ERRORS, rosbag2.WriterError) as err:
            self._cleanup_failed_open()
            raise BagWriteError(getattr(err, 'errno', None) or errno.EIO,
                                f'cannot create bag {self.path}: {err}') from err
        self._open = True

    def _cleanup_failed_open(self) -> None:
        """Remove what a failed open created (only files this sink made)."""
        if self.path.is_dir():
            for child in self.path.iterdir():
                child.unlink()
            self.path.rmdir()

    @property
    def is_open(self) -> bool:
        return self._open

    def add_topic(self, topic: str, msgtype: str, qos: Sequence = ()) -> None:
        """Register a topic (absolute name, 'pkg/msg/Type') with its offered QoS profiles."""
        if topic in self._connections:
            return
        try:
            conn = self._writer.add_connection(topic, msgtype, typestore=self.typestore,
                                               offered_qos_profiles=list(qos))
        except KeyError as err:
            raise BagWriteError(errno.EINVAL, f'bag {self.path}: unknown message type {msgtype!r} '
                                f'for topic {topic}: {err}') from err
        except _IO_ERRORS as err:
            raise self._io_error(err) from err
        self._connections[topic] = conn
        self.counts[topic] = 0

    def has_topic(self, topic: str) -> bool:
        return topic in self._connections

    def write(self, topic: str, timestamp_ns: int, data: bytes | memoryview) -> None:
        """Append one serialized message received at ``timestamp_ns`` [ns since epoch]."""
        try:
            self._writer.write(self._connections[topic], int(timestamp_ns), data)
        except KeyError as err:
            raise BagWriteError(errno.EINVAL,
                                f'bag {self.path}: topic {topic} was not added') from err
        except _IO_ERRORS as err:
            self._failed = True
            raise self._io_error(err) from err
        self.counts[topic] += 1

    def flush(self) -> None:
        """Make everything written so far survive a hard kill of this process.

        MCAP: close the pending chunk (a complete, CRC-free chunk record) and flush the file.
        sqlite3: commit the open transaction.
        """
        storage = self._writer.storage
        if storage is None:
            return
        try:
            if self.storage == 'mcap':
                if storage.chunk.bio.tell():
                    storage.close_chunk()
                storage.bio.flush()
                if self.fsync:
                    os.fsync(storage.bio.fileno())
            else:
                storage.conn.commit()
        except _IO_ERRORS as err:
            self._failed = True
            raise self._io_error(err) from err

    def _count_what_sqlite_holds(self) -> None:
        """After a failed write or commit: the counts and time span of what the database holds.

        A size-capped (disk full) sqlite3 recording rolls back the transaction that failed, yet
        the writer counted its messages: metadata.yaml would claim more messages than the
        storage holds. The pending rows are rolled back and the counts taken from the table.
        """
        conn = self._writer.storage.conn
        try:
            conn.rollback()
            rows = conn.execute('SELECT topic_id, COUNT(*), MIN(timestamp), MAX(timestamp) '
                                'FROM messages GROUP BY topic_id').fetchall()
        except sqlite3.Error:
            return       # close() fails on the same error and the bag is aborted
        held = {topic_id: count for topic_id, count, _, _ in rows}
        for topic, connection in self._connections.items():
            self.counts[topic] = self._writer.counts[connection.id] = held.get(connection.id, 0)
        self._writer.min_timestamp = min((r[2] for r in rows), default=2**63 - 1)
        self._writer.max_timestamp = max((r[3] for r in rows), default=0)

    def close(self) -> None:
        """Write index, footer and metadata.yaml. Idempotent."""
        if not self._open:
            return
        self._open = False
        if self._failed and self.storage == 'sqlite3':
            self._count_what_sqlite_holds()
        try:
            self._writer.close()
        except _IO_ERRORS as err:
            raise self._io_error(err) from err

    def abort(self) -> None:
        """Stop writing without finishing the bag (what was flushed stays readable)."""
        if self._open:
            self._open = False
            self._writer.abort()

    def _io_error(self, err: BaseException) -> BagWriteError:
        code = getattr(err, 'errno', None) or errno.EIO
        hint = ''
        sqlite_io = isinstance(err, sqlite3.Error) and any(
            w in str(err) for w in ('disk I/O error', 'full'))  # sqlite hides the errno
        if code in (errno.ENOSPC, errno.EFBIG, errno.EDQUOT) or sqlite_io:
            hint = ' (disk full or file size limit reached)'
        return BagWriteError(code, f'writing bag {self.path} failed{hint}: {err}')

    def __enter__(self) -> 'BagSink':
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


# ----------------------------------------------------------------------------- Experiment -> bag

def _stamp(ts, t: float):
    sec = int(np.floor(t))
    nsec = int(round((t - sec) * 1e9))
    if nsec >= 1_000_000_000:
        sec, nsec = sec + 1, nsec - 1_000_000_000
    return ts.types['builtin_interfaces/msg/Time'](sec=sec, nanosec=nsec)


def _header(ts, t: float, frame_id: str):
    return ts.types['std_msgs/msg/Header'](stamp=_stamp(ts, t), frame_id=frame_id)


def _pose_messages(ts, series: PoseSeries) -> Iterable[tuple[float, object]]:
    types = ts.types
    for i in range(len(series)):
        p, q = series.position[i], series.orientation[i]
        pose = types['geometry_msgs/msg/Pose'](
            position=types['geometry_msgs/msg/Point'](x=float(p[0]), y=float(p[1]), z=float(p[2])),
            orientation=types['geometry_msgs/msg/Quaternion'](
                x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))
        yield float(series.recv[i]), types['geometry_msgs/msg/PoseStamped'](
            header=_header(ts, float(series.stamp[i]), series.frame_id), pose=pose)


def _joint_messages(ts, series: JointSeries) -> Iterable[tuple[float, object]]:
    cls = ts.types['sensor_msgs/msg/JointState']
    # a field that is NaN over the whole series was absent: write it as an empty array
    present = {k: not np.all(np.isnan(v)) for k, v in series.values().items()}
    for i in range(len(series)):
        arrays = {k: (np.array([v[i]], dtype=np.float64) if present[k]
                      else np.empty(0, np.float64))
                  for k, v in series.values().items()}
        yield float(series.recv[i]), cls(
            header=_header(ts, float(series.stamp[i]), ''), name=[series.name], **arrays)


def _scalar_messages(ts, series: ScalarSeries) -> Iterable[tuple[float, object]]:
    cls = ts.types['std_msgs/msg/Float64']
    for i in range(len(series)):
        yield float(series.recv[i]), cls(data=float(series.value[i]))


def experiment_messages(experiment: Experiment, typestore=None
                        ) -> list[tuple[int, str, str, bytes]]:
    """All messages of an experiment as (recv time [ns], absolute topic, msgtype, CDR bytes),
    sorted by receive time (stable: ties keep topic order)."""
    ts = typestore if typestore is not None else jazzy_typestore()
    out: list[tuple[int, int, str, str, bytes]] = []
    makers: dict[type, Callable] = {PoseSeries: _pose_messages, JointSeries: _joint_messages,
                                    ScalarSeries: _scalar_messages}
    for order, rel in enumerate(TOPIC_FIELDS):
        series = experiment.series(rel)
        if not len(series):
            continue
        msgtype = TOPIC_TYPES[rel]
        topic = full_topic(experiment.namespace, rel)
        for recv, msg in makers[type(series)](ts, series):
            out.append((int(round(recv * 1e9)), order, topic, msgtype,
                        bytes(ts.serialize_cdr(msg, msgtype))))
    out.sort(key=lambda m: (m[0], m[1]))
    return [(t, topic, msgtype, raw) for t, _, topic, msgtype, raw in out]


def topic_qos(relative_topic: str):
    """The QoS the plant publishes a topic with (sensor data for poses, else reliable 10)."""
    return sensor_data_qos() if relative_topic in SENSOR_DATA_TOPICS else make_qos(True, 10)


def write_experiment(path: str | os.PathLike, experiment: Experiment, storage: str = 'mcap', *,
                     min_free_bytes: int = 0) -> Path:
    """Write the non-empty series of ``experiment`` to a new bag at ``path``.

    Topics are ``experiment.namespace`` + the relative names; the bag timestamp of a message is
    its ``recv`` time; pose topics carry the sensor-data QoS in the metadata. A series whose
    ``velocity``/``effort`` is NaN throughout is written as empty JointState arrays.

    Returns:
        the bag directory.
    Raises:
        BagWriteError: path exists / unwritable / disk full.
        ValueError: a stamp or receive time is negative or not finite.
    """
    for rel in TOPIC_FIELDS:
        series = experiment.series(rel)
        for name, times in (('receive times', series.recv), ('stamps', series.stamp)):
            if len(times) and not (np.all(np.isfinite(times)) and np.all(times >= 0)):
                raise ValueError(f'{rel}: {name} must be finite and >= 0 to be written to a bag '
                                 f'(an unknown stamp is written as 0)')
    ts = jazzy_typestore()
    messages = experiment_messages(experiment, ts)
    with BagSink(path, storage, min_free_bytes=min_free_bytes, typestore=ts) as sink:
        for rel in TOPIC_FIELDS:
            if len(experiment.series(rel)):
                sink.add_topic(full_topic(experiment.namespace, rel), TOPIC_TYPES[rel],
                               [topic_qos(rel)])
        for t_ns, topic, _, raw in messages:
            sink.write(topic, t_ns, raw)
    return Path(path)


def write_calibration_take(path: str | os.PathLike, board: PoseSeries, storage: str = 'mcap', *,
                           namespace: str = '/kf_board') -> Path:
    """Write a calibration take: a bag with ``<namespace>/board/pose`` only (paper Eq. 20-21)."""
    if not len(board):
        raise ValueError(f'calibration take {path}: the board pose series is empty')
    return write_experiment(path, Experiment.calibration(board, namespace), storage)


__all__ = ['BagSink', 'STORAGES', 'check_target', 'experiment_messages', 'jazzy_typestore',
           'make_qos', 'sensor_data_qos', 'topic_qos', 'write_calibration_take',
           'write_experiment']
