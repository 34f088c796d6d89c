"""Read a rosbag2 recording (MCAP or sqlite3) into an :class:`Experiment`.

* Accepts a bag directory (with or without ``metadata.yaml``) or a single ``.mcap``/``.db3``
  file; split bags (several files) are read in order.
* Tolerates extra topics (counted in ``Experiment.topic_counts``), never modifies the bag.
* A bag that was not closed (recorder killed: MCAP without footer, sqlite3 with a hot journal,
  a bag directory without metadata.yaml, fewer messages than metadata.yaml announces) raises
  :class:`BagReadError` unless ``recover=True``: then everything that was flushed is read,
  ``Experiment.recovered`` is set and ``Experiment.notes`` says what was lost. ``recovered``
  means "this bag was unfinished or damaged": a bag directory without metadata.yaml is always
  recovered, even when each storage file happens to be intact (a sqlite3 file killed between a
  commit and the next insert, an MCAP file killed after its footer). A single storage file
  given by its own path is read as it is (no metadata expected) and is recovered only if it is
  damaged.
* Messages are decoded with the ROS 2 Jazzy typestore of rosbags. Undecodable messages are
  counted in ``Experiment.dropped`` (reported by the checker), never returned as values.
"""
from __future__ import annotations

import shutil
import sqlite3
import struct
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from .errors import BagReadError
from .experiment import (
    JOINT_STATES, TOPIC_FIELDS, TOPIC_TYPES, CRANK_JOINT, Experiment, JointSeries, PoseSeries,
    ScalarSeries, full_topic)
from .mcap_scan import McapScanError, has_footer, scan_mcap

SQLITE_MAGIC = b'SQLite format 3\x00'


@dataclass
class RawMessage:
    """One serialized message: absolute topic, 'pkg/msg/Type', bag timestamp [ns], CDR bytes."""

    topic: str
    msgtype: str
    timestamp: int
    data: bytes


@dataclass
class RawBag:
    """The serialized content of a bag.

    Attributes:
        path: the path given. files: the storage files read. storage: 'mcap' | 'sqlite3'.
        topics: absolute topic -> msgtype. qos: absolute topic -> list of rosbags Qos offered.
        messages: in bag-time order. recovered, notes: see module doc.
    """

    path: Path
    files: list[Path]
    storage: str
    topics: dict[str, str] = field(default_factory=dict)
    qos: dict[str, list] = field(default_factory=dict)
    messages: list[RawMessage] = field(default_factory=list)
    recovered: bool = False
    notes: list[str] = field(default_factory=list)


def _load_metadata(bagdir: Path) -> dict | None:
    meta = bagdir / 'metadata.yaml'
    if not meta.exists():
        return None
    from ruamel.yaml import YAML, YAMLError  # noqa: PLC0415  (rosbags' own dependency)
    try:
        doc = YAML(typ='safe').load(meta.read_text(encoding='utf8'))
        info = doc['rosbag2_bagfile_information']
        _ = info['relative_file_paths'], info['storage_identifier']
    except (OSError, UnicodeDecodeError, YAMLError, KeyError, TypeError) as err:
        raise BagReadError(f'bag {bagdir}: metadata file {meta} is not a rosbag2 metadata.yaml: '
                           f'{err!r}') from err
    return info


def _storage_of(file: Path) -> str:
    try:
        with file.open('rb') as f:
            head = f.read(16)
    except OSError as err:
        raise BagReadError(f'cannot read bag file {file}: {err}') from err
    if head[:8] == b'\x89MCAP0\r\n':
        return 'mcap'
    if head == SQLITE_MAGIC:
        return 'sqlite3'
    if not head:
        raise BagReadError(f'bag file {file} is empty (0 bytes): not a rosbag2 storage file')
    raise BagReadError(f'bag file {file} is neither MCAP nor sqlite3 (starts with {head[:8]!r})')


def _locate(path: Path) -> tuple[list[Path], dict | None]:
    """Storage files of a bag and its metadata (None when metadata.yaml is absent)."""
    if not path.exists():
        raise BagReadError(f'bag {path} does not exist')
    if path.is_file():
        if path.name == 'metadata.yaml':
            return _locate(path.parent)
        return [path], None
    info = _load_metadata(path)
    if info is not None:
        files = [path / Path(str(p)).name for p in info['relative_file_paths']]
        missing = [str(f) for f in files if not f.exists()]
        if missing:
            raise BagReadError(f'bag {path}: storage files listed in metadata.yaml are missing: '
                               f'{missing}')
        return files, info
    files = sorted([*path.glob('*.mcap'), *path.glob('*.db3')],
                   key=lambda p: (len(p.name), p.name))
    if not files:
        raise BagReadError(f'{path} is not a rosbag2 bag: no metadata.yaml and no .mcap/.db3 '
                           'file in it')
    return files, None


def _rosbags_read(target: Path, bag: RawBag, label: Path) -> None:
    """Read a footered MCAP / closed sqlite3 (or a whole directory) with rosbags."""
    from rosbags.rosbag2 import Reader  # noqa: PLC0415
    from rosbags.rosbag2.errors import ReaderError  # noqa: PLC0415
    try:
        import apsw  # noqa: PLC0415
        db_errors: tuple = (apsw.Error,)
    except ImportError:  # pragma: no cover
        db_errors = ()
    try:
        with Reader(target) as reader:
            for conn in reader.connections:
                bag.topics.setdefault(conn.topic, conn.msgtype)
                bag.qos.setdefault(conn.topic, list(conn.ext.offered_qos_profiles))
            for conn, t, raw in reader.messages():
                bag.messages.append(RawMessage(conn.topic, conn.msgtype, int(t), bytes(raw)))
    except (ReaderError, OSError, struct.error, ValueError, KeyError, EOFError, *db_errors) as err:
        raise BagReadError(f'bag file {label} is corrupt or unreadable: '
                           f'{type(err).__name__}: {err}') from err


def _mcap_recover(file: Path, bag: RawBag, recover: bool) -> None:
    from rosbags.rosbag2.metadata import parse_qos  # noqa: PLC0415
    try:
        scan = scan_mcap(file)
    except McapScanError as err:
        raise BagReadError(f'bag file {file}: {err}') from err
    except OSError as err:
        raise BagReadError(f'cannot read bag file {file}: {err}') from err
    lost = scan.size - scan.good_bytes
    if not recover:
        raise BagReadError(
            f'bag file {file} is truncated or was not closed ({scan.problem}); it looks like the '
            f'recorder was killed. {len(scan.messages)} messages are intact: read with '
            f'recover=True to use them')
    bag.recovered = True
    bag.notes.append(f'{file}: recovered {len(scan.messages)} messages; {scan.problem}; '
                     f'{lost} trailing bytes unusable')
    for cid, (topic, sid, _enc, meta) in scan.channels.items():
        schema = scan.schemas.get(sid)
        bag.topics.setdefault(topic, schema[0] if schema else '')
        try:
            qos = parse_qos(meta.get('offered_qos_profiles', ''))
        except (ValueError, TypeError, KeyError, AttributeError) as err:
            bag.notes.append(f'{file}: channel {topic}: unreadable QoS metadata ({err})')
            qos = []
        bag.qos.setdefault(topic, qos)
    for t, cid, data in scan.messages:
        if cid not in scan.channels:
            continue
        topic = scan.channels[cid][0]
        bag.messages.append(RawMessage(topic, bag.topics[topic], t, data))


def _sqlite_hot(file: Path) -> bool:
    for suffix in ('-journal', '-wal'):
        side = file.with_name(file.name + suffix)
        if side.exists() and side.stat().st_size > 0:
            return True
    return False


def _sqlite_truncation(file: Path) -> str:
    """'' if the db3 file is as long as its header says, else what is wrong."""
    with file.open('rb') as f:
        head = f.read(100)
    size = file.stat().st_size
    if len(head) < 100:
        return f'{size} bytes, shorter than an sqlite header'
    (page,) = struct.unpack('>H', head[16:18])
    page = 65536 if page == 1 else page
    (pages,) = struct.unpack('>I', head[28:32])
    if page < 512 or size % page or (pages and size < pages * page):
        return f'{size} bytes, the header announces {pages} pages of {page} bytes'
    return ''


def _sqlite_recover(file: Path, bag: RawBag, recover: bool) -> None:
    """A db3 with a hot journal: roll it back on a private copy, then read the copy."""
    if not recover:
        raise BagReadError(
            f'bag file {file} was not closed (a hot sqlite journal is next to it); it looks like '
            f'the recorder was killed: read with recover=True to use the committed messages')
    with tempfile.TemporaryDirectory(prefix='kf_bag_recover_') as tmp:
        copy = Path(tmp) / file.name
        for suffix in ('', '-journal', '-wal'):
            src = file.with_name(file.name + suffix)
            if src.exists():
                shutil.copyfile(src, Path(tmp) / src.name)
        try:
            con = sqlite3.connect(copy)
            con.execute('SELECT count(*) FROM messages').fetchone()  # triggers the rollback
            con.close()
        except sqlite3.Error as err:
            raise BagReadError(f'bag file {file} is corrupt: {err}') from err
        bag.recovered = True
        before = len(bag.messages)
        _rosbags_read(copy, bag, file)
        bag.notes.append(f'{file}: recovered {len(bag.messages) - before} committed messages '
                         f'(uncommitted ones rolled back)')


def _expected_count(info: dict | None) -> int | None:
    if info is None:
        return None
    try:
        return int(info['message_count'])
    except (KeyError, TypeError, ValueError):
        return None


def read_raw(path: str | Path, *, recover: bool = False) -> RawBag:
    """Read every message of a bag as serialized bytes (any topic, any type).

    Raises:
        BagReadError: the bag is missing, not a bag, corrupt, or unfinished and not ``recover``.
    """
    path = Path(path)
    files, info = _locate(path)
    storages = {_storage_of(f) for f in files}
    if len(storages) != 1:
        raise BagReadError(f'bag {path} mixes storages {sorted(storages)}')
    storage = storages.pop()
    bag = RawBag(path, files, storage)
    intact = all(has_footer(f) if storage == 'mcap' else not _sqlite_hot(f) for f in files)
    if info is None and path.is_dir() and not recover:
        raise BagReadError(
            f'bag {path} has no metadata.yaml: it was not closed (recorder killed?). Its storage '
            f'files {[f.name for f in files]} can be read with recover=True')
    if info is not None and intact:
        _rosbags_read(path if path.is_dir() else path.parent, bag, path)
    else:
        if info is None and path.is_dir():
            # an unfinished bag (the recorder was killed): whether its last transaction or
            # chunk was complete at that instant is chance (a sqlite3 file killed between a
            # commit and the next insert has no hot journal), its being unfinished is not
            bag.recovered = True
            bag.notes.append(f'bag {path}: no metadata.yaml, rebuilt from the storage files')
        for f in files:
            if storage == 'mcap' and not has_footer(f):
                _mcap_recover(f, bag, recover)
            elif storage == 'sqlite3' and _sqlite_hot(f):
                _sqlite_recover(f, bag, recover)
            else:
                _rosbags_read(f, bag, f)
    if storage == 'sqlite3':
        for f in files:
            problem = _sqlite_truncation(f)
            if problem and not recover:
                raise BagReadError(f'bag file {f} is truncated ({problem})')
            if problem:
                bag.recovered = True
                bag.notes.append(f'{f}: truncated ({problem}), read as far as sqlite could')
    expected = _expected_count(info)
    if expected is not None and len(bag.messages) != expected:
        if not recover:
            raise BagReadError(f'bag {path} is truncated: metadata.yaml announces {expected} '
                               f'messages, the storage holds {len(bag.messages)}')
        bag.recovered = True
        bag.notes.append(f'bag {path}: metadata.yaml announces {expected} messages, '
                         f'{len(bag.messages)} read')
    bag.messages.sort(key=lambda m: m.timestamp)  # stable: keeps file order on ties
    return bag


# ------------------------------------------------------------------------------------- decode

def decode(typestore, raw: bytes, msgtype: str):
    """Deserialize CDR bytes with rosbags, tolerating the padding rclpy's serialize_message adds.

    ``rclpy.serialization.serialize_message`` of a JointState whose last array is empty yields 4
    extra trailing bytes that ``Typestore.deserialize_cdr`` rejects (research notes, sec. 4);
    the payload itself is intact, so decode it directly and accept up to 8 trailing bytes.

    Raises:
        ValueError: the bytes are not a valid message of that type.
    """
    from rosbags.serde import SerdeError  # noqa: PLC0415
    try:
        return typestore.deserialize_cdr(raw, msgtype)
    except SerdeError as err:
        if len(raw) < 4 or raw[:2] != b'\x00\x01' or 'size mismatch' not in str(err):
            raise ValueError(f'undecodable {msgtype}: {err}') from err
        md = typestore.get_msgdef(msgtype)
        msg, pos = md.deserialize_cdr_le(memoryview(raw)[4:], 0, md.cls, typestore)
        if len(raw) - 4 - pos > 8:
            raise ValueError(f'undecodable {msgtype}: {err}') from err
        return msg


def _stamp(header) -> float:
    return header.stamp.sec + header.stamp.nanosec * 1e-9


class _Collector:
    def __init__(self) -> None:
        self.rows: dict[str, list] = {rel: [] for rel in TOPIC_FIELDS}
        self.dropped: dict[str, int] = {}
        self.notes: list[str] = []
        self.frames: dict[str, str] = {}

    def drop(self, rel: str, why: str) -> None:
        if rel not in self.dropped:
            self.notes.append(f'{rel}: dropped message(s): {why}')
        self.dropped[rel] = self.dropped.get(rel, 0) + 1

    def add(self, rel: str, msg, recv: float) -> None:
        if TOPIC_TYPES[rel] == 'geometry_msgs/msg/PoseStamped':
            p, q = msg.pose.position, msg.pose.orientation
            self.frames.setdefault(rel, msg.header.frame_id)
            self.rows[rel].append((_stamp(msg.header), recv, p.x, p.y, p.z, q.x, q.y, q.z, q.w))
        elif rel == JOINT_STATES:
            names = list(msg.name)
            if CRANK_JOINT in names:
                i = names.index(CRANK_JOINT)
            elif not names and len(msg.position) == 1:
                i = 0
            else:
                self.drop(rel, f'no joint {CRANK_JOINT!r} in {names}')
                return

            def get(arr) -> float:
                return float(arr[i]) if len(arr) > i else float('nan')
            self.rows[rel].append((_stamp(msg.header), recv, get(msg.position),
                                   get(msg.velocity), get(msg.effort)))
        else:
            self.rows[rel].append((recv, float(msg.data)))

    def series(self, rel: str):
        rows = np.array(self.rows[rel], dtype=np.float64)
        kind = TOPIC_TYPES[rel]
        if kind == 'geometry_msgs/msg/PoseStamped':
            if not len(rows):
                return PoseSeries.empty()
            return PoseSeries(rows[:, 0], rows[:, 1], rows[:, 2:5], rows[:, 5:9],
                              self.frames.get(rel, ''))
        if rel == JOINT_STATES:
            if not len(rows):
                return JointSeries.empty()
            return JointSeries(rows[:, 0], rows[:, 1], rows[:, 2], rows[:, 3], rows[:, 4])
        if not len(rows):
            return ScalarSeries.empty()
        return ScalarSeries(rows[:, 0], rows[:, 0].copy(), rows[:, 1])


def iter_plant(bag: RawBag, namespace: str) -> Iterator[tuple[str, RawMessage]]:
    """(relative topic, message) for the plant topics of ``namespace``, in bag order."""
    wanted = {full_topic(namespace, rel): rel for rel in TOPIC_FIELDS}
    for m in bag.messages:
        rel = wanted.get(m.topic)
        if rel is not None:
            yield rel, m


def experiment_from_raw(bag: RawBag, namespace: str = '/kf_board', typestore=None) -> Experiment:
    """Decode the plant topics of a :class:`RawBag`."""
    if typestore is None:
        from .writer import jazzy_typestore  # noqa: PLC0415
        typestore = jazzy_typestore()
    col = _Collector()
    col.notes.extend(bag.notes)
    for rel, m in iter_plant(bag, namespace):
        if m.msgtype != TOPIC_TYPES[rel]:
            col.drop(rel, f'{m.topic} has type {m.msgtype}, expected {TOPIC_TYPES[rel]}')
            continue
        try:
            msg = decode(typestore, m.data, m.msgtype)
        except ValueError as err:
            col.drop(rel, str(err))
            continue
        col.add(rel, msg, m.timestamp // 10**9 + (m.timestamp % 10**9) * 1e-9)
    counts: dict[str, int] = {t: 0 for t in bag.topics}
    for m in bag.messages:
        counts[m.topic] = counts.get(m.topic, 0) + 1
    return Experiment(
        **{TOPIC_FIELDS[rel]: col.series(rel) for rel in TOPIC_FIELDS},
        namespace=namespace, source=str(bag.path), topic_counts=counts,
        dropped=dict(col.dropped), notes=tuple(col.notes), recovered=bag.recovered)


def read_experiment(path: str | Path, namespace: str = '/kf_board', *,
                    recover: bool = False) -> Experiment:
    """Read the plant topics of a recording (MCAP or sqlite3) under ``namespace``.

    Args:
        path: bag directory, or one .mcap/.db3 file.
        namespace: namespace of the plant topics ('/kf_board').
        recover: read an unfinished bag (recorder killed) as far as it was flushed.

    Returns:
        the Experiment; absent topics give empty series (check them with
        :func:`kf_board_ros.bag.check.check_experiment`).

    Raises:
        BagReadError: missing path, not a bag, corrupt or truncated file (named in the message).
    """
    return experiment_from_raw(read_raw(path, recover=recover), namespace)
