"""The visible board: the latest plant state of each source -> shapes (markers) and transforms.

A *source* is one namespace offering the plant topics (interfaces.md): the twin (``sim_node``)
or the real board (``mocap_node`` + ``motor_driver_node``), so twin and measurement can be
drawn side by side. Everything is in the fixed frame (``world``, REP-103: x along the board's
locomotion, z up), SI units.

Geometry (paper Eq. 1-2, 22, 25; ``kf_board_ros.model.kinematics``): the crank axis is the board
reference point of ``board/pose`` plus ``crank_offset`` in the board frame (the twin's offset is
0; a real marker sits elsewhere). A point at fraction k of the rod from the crank pin has guide
coordinates (p_x, p_y) and board-frame coordinates R(slider_angle) (p_x, p_y) in the board's
(x, z) plane, so the crank pin (k = 0) and the slider (k = 1) at crank angle theta are::

    pin    = axis + R_board (xi_0, 0, eta_0)
    slider = axis + R_board (xi_1, 0, eta_1) = axis + R_board p(theta) (cos phi, 0, sin phi)

The slider drawn is the measured ``slider/pose`` where one arrived (else the model's); the rod
joins the crank pin to the model's slider. The board's path is a bounded polyline.

Malformed input (non-finite or absurd positions, a zero quaternion, joint_states without a
finite ``crank`` position) is never drawn: each is refused, counted per topic in ``dropped``.
"""
from __future__ import annotations

import collections
from collections.abc import Iterable, Sequence
import dataclasses
import math
from typing import Any

from kf_board_ros.model.kinematics import orbit_position, to_board_frame
from kf_board_ros.viz.errors import VizError

JOINT_NAME = 'crank'
TOPICS = ('board/pose', 'slider/pose', 'joint_states')
SHAPE_NAMES = ('board', 'slider', 'crank', 'rod', 'guide', 'path', 'label')
MAX_ABS_POSITION = 1.0e4       # [m] a position beyond this is not a board in a lab: refused
DEFAULT_COLORS = ('#1f77b4', '#d62728', '#2ca02c', '#ff7f0e', '#9467bd', '#8c564b')

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]     # (x, y, z, w), as geometry_msgs
Color = tuple[float, float, float, float]    # (r, g, b, a) in [0, 1]


def parse_color(text: str) -> Color:
    """'#rrggbb', '#rrggbbaa' or 'r,g,b[,a]' (floats in [0, 1]) -> (r, g, b, a)."""
    s = str(text).strip()
    try:
        if s.startswith('#') and len(s) in (7, 9):
            vals = [int(s[i:i + 2], 16) / 255.0 for i in range(1, len(s), 2)]
        else:
            vals = [float(v) for v in s.split(',')]
    except ValueError as err:
        raise VizError(f'colour {text!r}: not #rrggbb[aa] nor r,g,b[,a]') from err
    if len(vals) == 3:
        vals.append(1.0)
    if len(vals) != 4 or not all(math.isfinite(v) and 0.0 <= v <= 1.0 for v in vals):
        raise VizError(f'colour {text!r}: need 3 or 4 components in [0, 1]')
    return (vals[0], vals[1], vals[2], vals[3])


def _finite(values: Iterable[float]) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


@dataclasses.dataclass(frozen=True)
class Geometry:
    """What is drawn: r, l [m] (r < l), slider_angle [rad] (the model's), board_size (x, y, z)
    [m] of the board box, slider_size [m] (cube edge), crank_offset [m] (crank axis in the
    board frame, relative to the board pose's point)."""

    r: float
    l: float  # noqa: E741
    slider_angle: float
    board_size: Vec3 = (0.20, 0.12, 0.04)
    slider_size: float = 0.03
    crank_offset: Vec3 = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        for name in ('r', 'l', 'slider_angle', 'slider_size'):
            if not _finite([getattr(self, name)]):
                raise VizError(f'{name}: {getattr(self, name)!r} is not a finite number')
        if not 0.0 < self.r < self.l:
            raise VizError(f'r, l: need 0 < r < l, got r = {self.r}, l = {self.l}')
        if abs(self.slider_angle) > math.pi / 2:
            raise VizError(f'slider_angle {self.slider_angle} rad: beyond +-pi/2')
        for name in ('board_size', 'crank_offset'):
            value = getattr(self, name)
            if len(value) != 3 or not _finite(value):
                raise VizError(f'{name}: need 3 finite numbers [m], got {list(value)!r}')
        if not (all(v > 0 for v in self.board_size) and self.slider_size > 0):
            raise VizError('board_size and slider_size must be > 0')

    @classmethod
    def from_params(cls, params: Any, **kwargs: Any) -> Geometry:
        """From a BoardParams (its r, l, slider_angle); kwargs: the drawing sizes."""
        return cls(float(params.r), float(params.l), float(params.slider_angle), **kwargs)

    def points(self, theta: float) -> tuple[tuple[float, float], tuple[float, float]]:
        """Crank pin and slider at crank angle ``theta`` [rad], each (x, z) [m] in the board
        frame relative to the crank axis (paper Eq. 22 with k = 0 and k = 1, Eq. 25)."""
        px0, py0 = orbit_position(theta, self.r, self.l, 0.0)
        px1, py1 = orbit_position(theta, self.r, self.l, 1.0)
        pin = to_board_frame(px0, py0, self.slider_angle)
        slider = to_board_frame(px1, py1, self.slider_angle)
        return (float(pin[0]), float(pin[1])), (float(slider[0]), float(slider[1]))


def quat_multiply(a: Quat, b: Quat) -> Quat:
    """Hamilton product a * b of (x, y, z, w) quaternions."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz)


def quat_rotate(q: Quat, v: Vec3) -> Vec3:
    """Rotate vector v by the unit quaternion q."""
    x, y, z, w = quat_multiply(quat_multiply(q, (v[0], v[1], v[2], 0.0)),
                               (-q[0], -q[1], -q[2], q[3]))
    return (x, y, z)


def about_y(angle: float) -> Quat:
    """Rotation by ``angle`` [rad] about +y. The board's (x, z) plane: x -> (cos, 0, -sin)."""
    return (0.0, math.sin(angle / 2.0), 0.0, math.cos(angle / 2.0))


def _add(a: Vec3, b: Vec3) -> Vec3:
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def _inverse_rotate(q: Quat, v: Vec3) -> Vec3:
    return quat_rotate((-q[0], -q[1], -q[2], q[3]), v)


@dataclasses.dataclass(frozen=True)
class Shape:
    """One drawable: ``kind`` 'cube' | 'sphere' | 'line_strip' | 'text'; position [m],
    orientation (x, y, z, w); scale [m] (lines: scale[0] is the width); points [m] of a line;
    colour (r, g, b, a)."""

    name: str
    kind: str
    position: Vec3 = (0.0, 0.0, 0.0)
    orientation: Quat = (0.0, 0.0, 0.0, 1.0)
    scale: Vec3 = (1.0, 1.0, 1.0)
    color: Color = (1.0, 1.0, 1.0, 1.0)
    points: tuple[Vec3, ...] = ()
    text: str = ''


@dataclasses.dataclass(frozen=True)
class Transform:
    """parent -> child: translation [m] and rotation (x, y, z, w) of the child in the parent;
    stamp [s] of the state it shows."""

    parent: str
    child: str
    translation: Vec3
    rotation: Quat
    stamp: float


class SourceScene:
    """One source's latest state (board pose, slider pose, crank angle), its path and counters.

    ``label``: the source's name in frames and marker namespaces ('twin/identified');
    ``offset`` [m]: added to every world position of this source (lanes side by side);
    ``path_length``: most points kept; ``path_min_step`` [m]: a new point needs this distance.
    """

    def __init__(self, label: str, geometry: Geometry, color: Color,
                 offset: Vec3 = (0.0, 0.0, 0.0), path_length: int = 2000,
                 path_min_step: float = 0.001) -> None:
        if not label or label.startswith('/'):
            raise VizError(f'source label {label!r}: must be non-empty without a leading /')
        if int(path_length) < 2:
            raise VizError(f'path_length {path_length}: need at least 2 points')
        if not (_finite([path_min_step]) and path_min_step >= 0):
            raise VizError(f'path_min_step {path_min_step}: need a finite value >= 0 [m]')
        self.label = label
        self.geometry = geometry
        self.color = color
        self.offset = offset
        self.path_min_step = float(path_min_step)
        self.path: collections.deque[Vec3] = collections.deque(maxlen=int(path_length))
        self.path_total = 0          # points ever appended (the path's revision)
        self.received = dict.fromkeys(TOPICS, 0)
        self.dropped = dict.fromkeys(TOPICS, 0)
        self.board_position: Vec3 | None = None
        self.board_orientation: Quat = (0.0, 0.0, 0.0, 1.0)
        self.slider_position: Vec3 | None = None
        self.theta: float | None = None
        self.stamp: float | None = None

    # -- input --------------------------------------------------------------------------------
    def _pose(self, topic: str, position: Sequence[float], orientation: Sequence[float]
              ) -> tuple[Vec3, Quat] | None:
        self.received[topic] += 1
        p = tuple(float(v) for v in position)
        q = tuple(float(v) for v in orientation)
        if len(p) != 3 or len(q) != 4 or not _finite(p + q) \
                or max(abs(v) for v in p) > MAX_ABS_POSITION:
            self.dropped[topic] += 1
            return None
        norm = math.sqrt(sum(v * v for v in q))
        if norm < 1e-6:
            self.dropped[topic] += 1
            return None
        return (p[0], p[1], p[2]), (q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm)

    def board(self, stamp: float, position: Sequence[float], orientation: Sequence[float]
              ) -> bool:
        """A board/pose: position [m], orientation (x, y, z, w); False (counted) if refused."""
        pose = self._pose('board/pose', position, orientation)
        if pose is None:
            return False
        self.board_position, self.board_orientation = pose
        if _finite([stamp]):
            self.stamp = float(stamp)
        if not self.path or math.dist(self.path[-1], pose[0]) >= self.path_min_step:
            self.path.append(pose[0])
            self.path_total += 1
        return True

    def path_since(self, total: int) -> list[Vec3]:
        """World points [m] (lane offset included) appended after the path had ``total``
        points ever (at most the kept ones): lets a caller extend its own copy of the path
        instead of converting all of it every time."""
        new = min(self.path_total - int(total), len(self.path))
        if new <= 0:
            return []
        off = self.offset
        n = len(self.path)
        return [_add(self.path[i], off) for i in range(n - new, n)]

    def slider(self, position: Sequence[float], orientation: Sequence[float] = (0, 0, 0, 1)
               ) -> bool:
        """A slider/pose (position [m]); False (counted) if refused."""
        pose = self._pose('slider/pose', position, orientation)
        if pose is None:
            return False
        self.slider_position = pose[0]
        return True

    def joints(self, names: Sequence[str], positions: Sequence[float]) -> bool:
        """A joint_states message: the ``crank`` position [rad]; False (counted) if it has none
        or it is not finite."""
        self.received['joint_states'] += 1
        names = list(names)
        if JOINT_NAME not in names or names.index(JOINT_NAME) >= len(positions):
            self.dropped['joint_states'] += 1
            return False
        theta = positions[names.index(JOINT_NAME)]
        if not _finite([theta]):
            self.dropped['joint_states'] += 1
            return False
        self.theta = float(theta)
        return True

    # -- output -------------------------------------------------------------------------------
    def crank_axis(self) -> Vec3 | None:
        """World position [m] of the crank axis (without the lane offset), None before a pose."""
        if self.board_position is None:
            return None
        return _add(self.board_position,
                    quat_rotate(self.board_orientation, self.geometry.crank_offset))

    def model_points(self) -> tuple[Vec3, Vec3] | None:
        """World positions [m] (without the lane offset) of the crank pin and the model's
        slider, None before a board pose and a crank angle arrived."""
        axis = self.crank_axis()
        if axis is None or self.theta is None:
            return None
        (xp, zp), (xs, zs) = self.geometry.points(self.theta)
        q = self.board_orientation
        return (_add(axis, quat_rotate(q, (xp, 0.0, zp))),
                _add(axis, quat_rotate(q, (xs, 0.0, zs))))

    def shapes(self, path: bool = True) -> list[Shape]:
        """What to draw now (nothing before the first board pose); see SHAPE_NAMES.
        ``path`` False gives the path's style without its points (a caller keeping its own
        copy of them, see path_since)."""
        axis = self.crank_axis()
        if axis is None:
            return []
        g = self.geometry
        off = self.offset
        q = self.board_orientation
        r, gr, b, a = self.color
        guide_q = quat_multiply(q, about_y(-g.slider_angle))
        out = [Shape('board', 'cube', _add(self.board_position, off), q, g.board_size,
                     (r, gr, b, 0.35 * a)),
               Shape('label', 'text', _add(axis, _add(off, (0.0, 0.0, g.board_size[2] + 0.08))),
                     scale=(0.03, 0.03, 0.03), color=(1.0, 1.0, 1.0, a), text=self.label)]
        points = self.model_points()
        slider = self.slider_position if self.slider_position is not None else \
            (points[1] if points is not None else None)
        if slider is not None:
            out.append(Shape('slider', 'cube', _add(slider, off), guide_q,
                             (g.slider_size,) * 3, (r, gr, b, a)))
        if points is not None:
            pin, model_slider = points
            out.append(Shape('crank', 'line_strip', scale=(0.006, 0.0, 0.0),
                             color=(0.6 * r, 0.6 * gr, 0.6 * b, a),
                             points=(_add(axis, off), _add(pin, off))))
            out.append(Shape('rod', 'line_strip', scale=(0.004, 0.0, 0.0), color=(r, gr, b, a),
                             points=(_add(pin, off), _add(model_slider, off))))
        reach = g.r + g.l + g.slider_size
        end = _add(axis, quat_rotate(q, (reach * math.cos(g.slider_angle), 0.0,
                                         reach * math.sin(g.slider_angle))))
        out.append(Shape('guide', 'line_strip', scale=(0.002, 0.0, 0.0),
                         color=(0.5, 0.5, 0.5, 0.6 * a), points=(_add(axis, off), _add(end, off))))
        if len(self.path) >= 2:
            out.append(Shape('path', 'line_strip', scale=(0.003, 0.0, 0.0),
                             color=(r, gr, b, 0.8 * a),
                             points=tuple(_add(p, off) for p in self.path) if path else ()))
        return out

    def transforms(self, fixed_frame: str) -> list[Transform]:
        """fixed -> LABEL/board (the pose, lane offset included), LABEL/board -> LABEL/crank
        (at the crank axis, x towards the crank pin), LABEL/board -> LABEL/slider (x along the
        guide). Nothing before the first board pose; no crank frame before a crank angle."""
        if self.board_position is None:
            return []
        stamp = self.stamp if self.stamp is not None else 0.0
        g = self.geometry
        board = f'{self.label}/board'
        out = [Transform(fixed_frame, board, _add(self.board_position, self.offset),
                         self.board_orientation, stamp)]
        points = self.model_points()
        if self.theta is not None:
            # the pin's board-frame direction is at angle theta + phi in the (x, z) plane
            out.append(Transform(board, f'{self.label}/crank', g.crank_offset,
                                 about_y(-(self.theta + g.slider_angle)), stamp))
        slider = self.slider_position if self.slider_position is not None else \
            (points[1] if points is not None else None)
        if slider is not None:
            rel = (slider[0] - self.board_position[0], slider[1] - self.board_position[1],
                   slider[2] - self.board_position[2])
            out.append(Transform(board, f'{self.label}/slider',
                                 _inverse_rotate(self.board_orientation, rel),
                                 about_y(-g.slider_angle), stamp))
        return out


def source_label(namespace: str) -> str:
    """A source's label from its namespace: '/twin/identified' -> 'twin/identified'."""
    label = str(namespace).strip().strip('/')
    if not label:
        raise VizError(f'source namespace {namespace!r}: empty (give e.g. /kf_board)')
    if any(not (c.isalnum() or c in '_/') for c in label) or '//' in label:
        raise VizError(f'source namespace {namespace!r}: not a ROS namespace')
    return label


def build_sources(namespaces: Sequence[str], colors: Sequence[str], geometry: Geometry,
                  spacing: float = 0.0, path_length: int = 2000, path_min_step: float = 0.001
                  ) -> list[SourceScene]:
    """One SourceScene per namespace; colours by position (missing ones from DEFAULT_COLORS);
    source i drawn ``i * spacing`` [m] along world y (0: on top of each other)."""
    if not namespaces:
        raise VizError('sources: give at least one namespace')
    labels = [source_label(ns) for ns in namespaces]
    if len(set(labels)) != len(labels):
        raise VizError(f'sources: a namespace is given twice: {list(namespaces)}')
    if len(colors) > len(namespaces):
        raise VizError(f'colors: {len(colors)} colours for {len(namespaces)} sources')
    if not _finite([spacing]):
        raise VizError(f'spacing {spacing!r}: not a finite number [m]')
    out = []
    for i, label in enumerate(labels):
        text = colors[i] if i < len(colors) and colors[i] else \
            DEFAULT_COLORS[i % len(DEFAULT_COLORS)]
        out.append(SourceScene(label, geometry, parse_color(text), (0.0, i * spacing, 0.0),
                               path_length, path_min_step))
    return out
