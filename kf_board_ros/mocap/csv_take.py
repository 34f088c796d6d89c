"""
Import of Motive's CSV export (Format Version 1.2x) into pose samples.

Layout of an export (first cells of each row shown)::

    Format Version,1.23,Take Name,...,Capture Frame Rate,120.000000,Export Frame Rate,120...,
        Capture Start Time,2023-06-02 12.09.45.344 PM,...,Rotation Type,Quaternion,
        Length Units,Meters,Coordinate Space,Global
    (empty)
    ,Type,Rigid Body,Rigid Body,...,Marker,...
    ,Name,board,board,...
    ,ID,1,1,...
    ,Parent,...                          (newer exports; optional)
    ,,Rotation,Rotation,Rotation,Rotation,Position,Position,Position,Mean Marker Error,...
    Frame,Time (Seconds),X,Y,Z,W,X,Y,Z,,...
    0,0.000000,0.0,0.0,0.0,1.0,0.1,0.02,0.3,0.0001,...

The ``Frame,Time (Seconds)`` row is located by content; the Type/Name/ID/Parent rows by their
label in the second column; columns are matched by their labels, never by position.  Blank
cells mean the body was occluded in that frame.  Positions (and the mean marker error) are
converted from the file's Length Units to metres; poses are rotated from Motive's axes to
REP-103 like the live stream (``up_axis``).  Only Rotation Type ``Quaternion`` and Coordinate
Space ``Global`` are supported (other export options raise MotiveCsvError).
"""
from __future__ import annotations

import csv
import dataclasses
import datetime
import io
import math
from pathlib import Path
from typing import Iterator

import numpy as np

from kf_board_ros.mocap.client import PoseSample
from kf_board_ros.mocap.errors import MotiveCsvError
from kf_board_ros.mocap.frames import UpAxis, check_up_axis, motive_to_rep103

LENGTH_UNITS = {'meters': 1.0, 'centimeters': 0.01, 'millimeters': 0.001}
_START_TIME_FORMATS = ('%Y-%m-%d %I.%M.%S.%f %p', '%Y-%m-%d %H.%M.%S.%f', '%Y-%m-%d %I.%M.%S %p')
# a rigid body's pose columns (quaternion x, y, z, w; position x, y, z)
POSE_FIELDS = ('qx', 'qy', 'qz', 'qw', 'px', 'py', 'pz')
# a row whose quaternion norm differs from 1 by more than this is rejected (Motive exports
# unit quaternions with 6 decimals)
QUATERNION_NORM_TOL = 1e-3


@dataclasses.dataclass
class BodySeries:
    """One rigid body of a take: arrays over the N exported frames.

    frames (N,) int; times (N,) [s since take start]; positions (N, 3) [m, REP-103] and
    orientations (N, 4) (x, y, z, w), NaN where occluded; mean_error (N,) [m] (NaN if not
    exported or occluded); valid (N,) bool.
    """

    name: str
    id: str
    parent: str
    frames: np.ndarray
    times: np.ndarray
    positions: np.ndarray
    orientations: np.ndarray
    mean_error: np.ndarray
    valid: np.ndarray


@dataclasses.dataclass
class MotiveTake:
    """A parsed take: header key/values, frame rate [Hz], start time (epoch s or None), bodies."""

    header: dict[str, str]
    frame_rate: float
    start_time: float | None
    length_scale: float
    bodies: dict[str, BodySeries]

    @property
    def take_name(self) -> str:
        """The Take Name header value ('' if absent)."""
        return self.header.get('Take Name', '')

    def samples(self, start_time: float | None = None) -> Iterator[PoseSample]:
        """Valid pose samples of all bodies, time-ordered; stamp = start_time + Time [s].

        start_time defaults to the take's Capture Start Time (0.0 if the header has none).
        """
        t0 = start_time if start_time is not None else (self.start_time or 0.0)
        rows = []
        for body in self.bodies.values():
            for k in np.flatnonzero(body.valid):
                rows.append(PoseSample(body.name, t0 + float(body.times[k]),
                                       tuple(body.positions[k]), tuple(body.orientations[k]),
                                       float(body.mean_error[k]), int(body.frames[k])))
        rows.sort(key=lambda s: (s.stamp, s.name))
        return iter(rows)


def _header_pairs(row: list[str]) -> dict[str, str]:
    out = {}
    for i in range(0, len(row) - 1, 2):
        key = row[i].strip()
        if key:
            out[key] = row[i + 1].strip()
    return out


def parse_start_time(text: str) -> float | None:
    """Epoch seconds of Motive's 'Capture Start Time' (taken as UTC), None if unparsable."""
    for fmt in _START_TIME_FORMATS:
        try:
            stamp = datetime.datetime.strptime(text.strip(), fmt)
        except ValueError:
            continue
        return stamp.replace(tzinfo=datetime.timezone.utc).timestamp()
    return None


def _number(cell: str, row: int, col: int) -> float:
    try:
        value = float(cell)
    except ValueError as err:
        raise MotiveCsvError(f'row {row + 1}, column {col + 1}: {cell!r} is not a number') from err
    if not math.isfinite(value):
        raise MotiveCsvError(f'row {row + 1}, column {col + 1}: non-finite value {cell!r}')
    return value


@dataclasses.dataclass(frozen=True)
class TakeHeader:
    """The first row of an export: its key/values, the length scale [m per file unit], the
    frame rate [Hz] (Export, else Capture; NaN without either) and the Capture Start Time
    (epoch s, None if absent or unparsable)."""

    values: dict[str, str]
    length_scale: float
    frame_rate: float
    start_time: float | None


@dataclasses.dataclass(frozen=True)
class BodyColumns:
    """Where one rigid body's values are in the rows: field ('qx', 'qy', 'qz', 'qw', 'px',
    'py', 'pz', 'err') -> column index; its ID and Parent cells."""

    name: str
    columns: dict[str, int]
    id: str
    parent: str


@dataclasses.dataclass(frozen=True)
class FrameRows:
    """The non-blank rows below the 'Frame,Time' row: (row index, cells) each, with their
    frame numbers (N,) and times (N,) [s since take start, strictly increasing]."""

    rows: list[tuple[int, list[str]]]
    frames: np.ndarray
    times: np.ndarray


def _cell(row: list[str], j: int) -> str:
    return row[j].strip() if j < len(row) else ''


def _read_rows(source: str | Path | io.TextIOBase) -> list[list[str]]:
    """The CSV rows of a path (UTF-8, with or without BOM) or an open text stream."""
    try:
        if isinstance(source, (str, Path)):
            with open(source, newline='', encoding='utf-8-sig') as stream:
                return list(csv.reader(stream))
        return list(csv.reader(source))
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise MotiveCsvError(f'cannot read Motive CSV {source}: {err}') from err


def parse_header(rows: list[list[str]]) -> TakeHeader:
    """The TakeHeader of an export's rows; MotiveCsvError for a file that is not an export or
    an export option that is not supported."""
    if not rows or not rows[0] or rows[0][0].strip() != 'Format Version':
        raise MotiveCsvError("not a Motive CSV export (first cell is not 'Format Version')")
    header = _header_pairs(rows[0])
    rotation = header.get('Rotation Type', 'Quaternion')
    if rotation.lower() != 'quaternion':
        raise MotiveCsvError(f"Rotation Type {rotation!r} not supported (export 'Quaternion')")
    space = header.get('Coordinate Space', 'Global')
    if space.lower() != 'global':
        raise MotiveCsvError(f"Coordinate Space {space!r} not supported (export 'Global')")
    units = header.get('Length Units', 'Meters')
    if units.lower() not in LENGTH_UNITS:
        raise MotiveCsvError(f'Length Units {units!r} not one of {sorted(LENGTH_UNITS)}')
    rate_text = header.get('Export Frame Rate') or header.get('Capture Frame Rate') or 'nan'
    try:
        frame_rate = float(rate_text)
    except ValueError as err:
        raise MotiveCsvError(f'bad frame rate {rate_text!r}: {err}') from err
    return TakeHeader(header, LENGTH_UNITS[units.lower()], frame_rate,
                      parse_start_time(header.get('Capture Start Time', '')))


def _frame_time_row(rows: list[list[str]]) -> int:
    """Index of the 'Frame,Time (Seconds)' row (located by content)."""
    head = next((i for i, r in enumerate(rows)
                 if len(r) >= 2 and r[0].strip() == 'Frame' and r[1].strip().startswith('Time')),
                None)
    if head is None:
        raise MotiveCsvError("no 'Frame,Time (Seconds)' row")
    return head


def _column_field(kind: str, axis: str) -> str | None:
    """The field of a rigid body column from its kind and axis labels (None: not used)."""
    key = {'Rotation': 'q', 'Position': 'p'}.get(kind)
    if key is not None:
        return key + axis.lower()
    return 'err' if kind == 'Mean Marker Error' else None


def column_map(rows: list[list[str]], head: int) -> dict[str, BodyColumns]:
    """The rigid bodies' columns, matched by the labels of the Type/Name/ID/Parent rows (by
    their label in the second column, above the 'Frame,Time' row at ``head``) and of the
    kind/axis rows; every body has all of its pose columns."""
    labelled = {r[1].strip(): r for r in rows[1:head] if len(r) >= 2 and not r[0].strip()
                and r[1].strip()}
    for needed in ('Type', 'Name'):
        if needed not in labelled:
            raise MotiveCsvError(f"no '{needed}' row above the 'Frame,Time' row")
    kinds = rows[head - 1]
    axes = rows[head]
    columns: dict[str, dict[str, int]] = {}
    meta: dict[str, tuple[str, str]] = {}
    for j in range(2, len(axes)):
        if _cell(labelled['Type'], j) != 'Rigid Body':
            continue
        name = _cell(labelled['Name'], j)
        if not name:
            raise MotiveCsvError(f'rigid body column {j + 1} has no name')
        kind, axis = _cell(kinds, j), _cell(axes, j)
        field = _column_field(kind, axis)
        if field is None:
            continue
        cols = columns.setdefault(name, {})
        if field in cols:
            raise MotiveCsvError(f'rigid body {name!r}: column {kind} {axis} appears twice')
        cols[field] = j
        meta[name] = (_cell(labelled.get('ID', []), j), _cell(labelled.get('Parent', []), j))
    if not columns:
        raise MotiveCsvError('the take has no rigid body columns')
    for name, cols in columns.items():
        missing = [f for f in POSE_FIELDS if f not in cols]
        if missing:
            raise MotiveCsvError(f'rigid body {name!r} lacks columns {missing}')
    return {name: BodyColumns(name, cols, *meta[name]) for name, cols in columns.items()}


def frame_rows(rows: list[list[str]], head: int) -> FrameRows:
    """The data rows below the 'Frame,Time' row at ``head`` (blank rows skipped), each with a
    frame number and a time."""
    data = [(i, r) for i, r in enumerate(rows[head + 1:], start=head + 1)
            if any(c.strip() for c in r)]
    n = len(data)
    frames = np.empty(n, dtype=np.int64)
    times = np.empty(n)
    for k, (i, r) in enumerate(data):
        if len(r) < 2 or not r[0].strip() or not r[1].strip():
            raise MotiveCsvError(f'row {i + 1}: frame or time missing')
        frames[k] = int(_number(r[0], i, 0))
        times[k] = _number(r[1], i, 1)
    if n > 1 and np.any(np.diff(times) <= 0):
        raise MotiveCsvError('time column is not strictly increasing')
    return FrameRows(data, frames, times)


def body_series(body: BodyColumns, data: FrameRows, scale: float, up_axis: UpAxis
                ) -> BodySeries:
    """One rigid body's poses over the frames: scaled to metres by ``scale`` and rotated to
    REP-103; a frame with a blank pose cell is occluded (not valid)."""
    cols = body.columns
    n = len(data.rows)
    pos = np.full((n, 3), np.nan)
    quat = np.full((n, 4), np.nan)
    err = np.full(n, np.nan)
    valid = np.zeros(n, dtype=bool)
    for k, (i, r) in enumerate(data.rows):
        cells = [_cell(r, cols[f]) for f in POSE_FIELDS]
        if any(c == '' for c in cells):
            continue  # occluded
        values = [_number(c, i, cols[f]) for c, f in zip(cells, POSE_FIELDS)]
        q = tuple(values[:4])
        norm = math.sqrt(sum(v * v for v in q))
        if abs(norm - 1.0) > QUATERNION_NORM_TOL:
            raise MotiveCsvError(f'row {i + 1}: rigid body {body.name!r} quaternion norm {norm}')
        p = tuple(v * scale for v in values[4:])
        p_ros, q_ros = motive_to_rep103(p, q, up_axis)  # type: ignore[arg-type]
        pos[k], quat[k], valid[k] = p_ros, q_ros, True
        if 'err' in cols and _cell(r, cols['err']):
            err[k] = _number(_cell(r, cols['err']), i, cols['err']) * scale
    return BodySeries(body.name, body.id, body.parent, data.frames.copy(), data.times.copy(),
                      pos, quat, err, valid)


def read_motive_csv(source: str | Path | io.TextIOBase, up_axis: UpAxis = 'y') -> MotiveTake:
    """Parse a Motive CSV export (path or open text stream) into a MotiveTake.

    Stages: the rows, the header (parse_header), the rigid bodies' columns (column_map), the
    frames (frame_rows), each body's poses (body_series); MotiveCsvError from any of them.
    """
    up_axis = check_up_axis(up_axis)
    rows = _read_rows(source)
    header = parse_header(rows)
    head = _frame_time_row(rows)
    bodies = column_map(rows, head)
    data = frame_rows(rows, head)
    return MotiveTake(header.values, header.frame_rate, header.start_time, header.length_scale,
                      {name: body_series(body, data, header.length_scale, up_axis)
                       for name, body in bodies.items()})
