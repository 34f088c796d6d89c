"""
motive_csv_to_bag: a Motive CSV take (+ optional encoder/command log) -> an experiment bag.

The bag (rosbag2, MCAP storage, metadata version 9 as in Jazzy) holds
``/kf_board/board/pose`` and ``/kf_board/slider/pose`` (geometry_msgs/msg/PoseStamped,
header.stamp = capture time = take start + Time column, REP-103 axes) and, with ``--log``,
``/kf_board/joint_states`` (sensor_msgs/msg/JointState, joint ``crank``: theta, omega,
torque) and ``/kf_board/motor/torque_command`` (std_msgs/msg/Float64) from a CSV with header
``t,theta,omega,torque`` (t [s] on the take's Time axis, shifted by ``--log-offset``).

Usage: ``motive_csv_to_bag TAKE.csv OUT_BAG [--log LOG.csv] [--up-axis y|z]
[--start-time EPOCH_S] [--log-offset S] [--namespace /kf_board]
[--rigid-bodies board:board/pose slider:slider/pose] [--frame-id world]``
"""
from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path
import sys
from typing import Any, Sequence

from kf_board_ros.mocap.csv_take import MotiveTake, read_motive_csv
from kf_board_ros.mocap.errors import ConversionError, MotiveCsvError

DEFAULT_RIGID_BODIES = ('board:board/pose', 'slider:slider/pose')
LOG_COLUMNS = ('t', 'theta', 'omega', 'torque')


def read_log(path: str | Path) -> list[tuple[float, float, float, float]]:
    """Rows (t, theta, omega, torque) of an encoder/command log CSV, t strictly increasing."""
    try:
        with open(path, newline='', encoding='utf-8-sig') as stream:
            reader = csv.DictReader(stream)
            fields = [f.strip() for f in (reader.fieldnames or [])]
            if not set(LOG_COLUMNS) <= set(fields):
                raise MotiveCsvError(f'log {path} needs columns {LOG_COLUMNS}, has {fields}')
            rows = []
            for line, raw in enumerate(reader, start=2):
                row = {k.strip(): v for k, v in raw.items() if k is not None}
                try:
                    values = tuple(float(row[c]) for c in LOG_COLUMNS)
                except (TypeError, ValueError) as err:
                    raise MotiveCsvError(f'log {path} line {line}: {err}') from err
                if not all(math.isfinite(v) for v in values):
                    raise MotiveCsvError(f'log {path} line {line}: non-finite value')
                if rows and values[0] <= rows[-1][0]:
                    raise MotiveCsvError(f'log {path} line {line}: t not increasing')
                rows.append(values)
    except OSError as err:
        raise MotiveCsvError(f'cannot read log {path}: {err}') from err
    return rows  # type: ignore[return-value]


def _stamp(typestore: Any, seconds: float) -> Any:
    ns = int(round(seconds * 1e9))
    sec, nanosec = divmod(ns, 1_000_000_000)
    return typestore.types['builtin_interfaces/msg/Time'](sec=sec, nanosec=nanosec), ns


def write_bag(take: MotiveTake, out: str | Path, *, topics: dict[str, str],
              log: Sequence[tuple[float, float, float, float]] = (), namespace: str = '/kf_board',
              frame_id: str = 'world', start_time: float | None = None,
              log_offset: float = 0.0) -> dict[str, int]:
    """Write the experiment bag; return message counts by topic.

    topics maps Motive rigid-body names to topics relative to namespace; every mapped body must
    be in the take.  The output path must not exist.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer  # lazy: only the converter needs it
    from rosbags.rosbag2.errors import WriterError
    from rosbags.typesys import Stores, get_typestore

    missing = sorted(set(topics) - set(take.bodies))
    if missing:
        raise ConversionError(
            f'rigid bodies {missing} not in the take (has {sorted(take.bodies)})')
    t0 = start_time if start_time is not None else (take.start_time or 0.0)
    ts = get_typestore(Stores.ROS2_JAZZY)
    types = ts.types
    ns = '/' + namespace.strip('/') if namespace.strip('/') else ''
    counts: dict[str, int] = {}
    try:
        with Writer(Path(out), version=9, storage_plugin=StoragePlugin.MCAP) as writer:
            pose_conns = {name: writer.add_connection(f'{ns}/{topic.strip("/")}',
                                                      'geometry_msgs/msg/PoseStamped',
                                                      typestore=ts)
                          for name, topic in topics.items()}
            messages: list[tuple[int, Any, bytes]] = []
            for sample in take.samples(t0):
                conn = pose_conns.get(sample.name)
                if conn is None:
                    continue
                stamp, stamp_ns = _stamp(ts, sample.stamp)
                msg = types['geometry_msgs/msg/PoseStamped'](
                    header=types['std_msgs/msg/Header'](stamp=stamp, frame_id=frame_id),
                    pose=types['geometry_msgs/msg/Pose'](
                        position=types['geometry_msgs/msg/Point'](*sample.position),
                        orientation=types['geometry_msgs/msg/Quaternion'](*sample.orientation)))
                messages.append((stamp_ns, conn,
                                 ts.serialize_cdr(msg, 'geometry_msgs/msg/PoseStamped')))
            if log:
                import numpy as np
                js_conn = writer.add_connection(f'{ns}/joint_states', 'sensor_msgs/msg/JointState',
                                                typestore=ts)
                cmd_conn = writer.add_connection(f'{ns}/motor/torque_command',
                                                 'std_msgs/msg/Float64', typestore=ts)
                for t, theta, omega, torque in log:
                    stamp, stamp_ns = _stamp(ts, t0 + t + log_offset)
                    js = types['sensor_msgs/msg/JointState'](
                        header=types['std_msgs/msg/Header'](stamp=stamp, frame_id=''),
                        name=['crank'], position=np.array([theta]), velocity=np.array([omega]),
                        effort=np.array([torque]))
                    messages.append((stamp_ns, js_conn,
                                     ts.serialize_cdr(js, 'sensor_msgs/msg/JointState')))
                    cmd = types['std_msgs/msg/Float64'](data=torque)
                    messages.append((stamp_ns, cmd_conn,
                                     ts.serialize_cdr(cmd, 'std_msgs/msg/Float64')))
            messages.sort(key=lambda m: m[0])
            for stamp_ns, conn, raw in messages:
                if stamp_ns < 0:
                    raise ConversionError(f'negative time stamp on {conn.topic}')
                writer.write(conn, stamp_ns, raw)
                counts[conn.topic] = counts.get(conn.topic, 0) + 1
    except (WriterError, OSError) as err:
        raise ConversionError(f'cannot write bag {out}: {err}') from err
    return counts


def parse_topics(entries: Sequence[str]) -> dict[str, str]:
    """['name:topic', ...] -> {name: topic}."""
    out = {}
    for entry in entries:
        name, sep, topic = entry.partition(':')
        if not sep or not name.strip() or not topic.strip():
            raise ConversionError(f"rigid body mapping {entry!r} is not 'NAME:TOPIC'")
        out[name.strip()] = topic.strip()
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point; returns the exit status (0 ok, 2 bad input)."""
    parser = argparse.ArgumentParser(prog='motive_csv_to_bag',
                                     description=__doc__.split('\n\n')[0])
    parser.add_argument('take', help='Motive CSV export')
    parser.add_argument('out', help='output bag directory (must not exist)')
    parser.add_argument('--log', help='encoder/command log CSV with columns t,theta,omega,torque')
    parser.add_argument('--log-offset', type=float, default=0.0,
                        help='seconds added to the log t column (default 0)')
    parser.add_argument('--up-axis', choices=('y', 'z'), default='y',
                        help='up axis of the export (default y, converted to z-up)')
    parser.add_argument('--start-time', type=float, default=None,
                        help='epoch seconds of frame time 0 (default: Capture Start Time, UTC)')
    parser.add_argument('--namespace', default='/kf_board')
    parser.add_argument('--frame-id', default='world')
    parser.add_argument('--rigid-bodies', nargs='+', default=list(DEFAULT_RIGID_BODIES),
                        metavar='NAME:TOPIC')
    args = parser.parse_args(argv)
    try:
        take = read_motive_csv(args.take, up_axis=args.up_axis)
        log = read_log(args.log) if args.log else ()
        counts = write_bag(take, args.out, topics=parse_topics(args.rigid_bodies), log=log,
                           namespace=args.namespace, frame_id=args.frame_id,
                           start_time=args.start_time, log_offset=args.log_offset)
    except (MotiveCsvError, ConversionError) as err:
        print(f'motive_csv_to_bag: {err}', file=sys.stderr)
        return 2
    for topic, count in sorted(counts.items()):
        print(f'{topic}: {count} messages')
    return 0


if __name__ == '__main__':
    sys.exit(main())
