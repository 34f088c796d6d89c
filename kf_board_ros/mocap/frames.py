"""
Motive axes -> REP-103 axes.

Motive streams a right-handed Y-up world by default.  REP-103 wants Z-up.  The two differ by a
proper +90 deg rotation about x (never a y/z swap, which is a reflection):

    p_ros = R p_motive,  R = Rx(+90 deg):  (x, y, z) -> (x, -z, y)
    q_ros = R q_motive R^-1 applied to the frame:  (qx, qy, qz, qw) -> (qx, -qz, qy, qw)

(the quaternion keeps its sense of rotation because det R = +1; the vector part is rotated like a
position).  With Motive's streaming "Up Axis" set to Z, no conversion is applied.
"""
from __future__ import annotations

from typing import Literal

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
UpAxis = Literal['y', 'z']

UP_AXES = ('y', 'z')


def check_up_axis(up_axis: str) -> UpAxis:
    """Return up_axis if it is 'y' or 'z', else raise ValueError."""
    if up_axis not in UP_AXES:
        raise ValueError(f"up_axis must be 'y' or 'z', got {up_axis!r}")
    return up_axis  # type: ignore[return-value]


def motive_to_rep103(position: Vec3, orientation: Quat, up_axis: UpAxis = 'y'
                     ) -> tuple[Vec3, Quat]:
    """Convert a Motive pose (position [m], quaternion x, y, z, w) to REP-103 (Z-up)."""
    if up_axis == 'z':
        return tuple(position), tuple(orientation)  # type: ignore[return-value]
    x, y, z = position
    qx, qy, qz, qw = orientation
    return (x, -z, y), (qx, -qz, qy, qw)


def rep103_to_motive(position: Vec3, orientation: Quat, up_axis: UpAxis = 'y'
                     ) -> tuple[Vec3, Quat]:
    """Inverse of motive_to_rep103 (a -90 deg rotation about x): what Motive would stream."""
    if up_axis == 'z':
        return tuple(position), tuple(orientation)  # type: ignore[return-value]
    x, y, z = position
    qx, qy, qz, qw = orientation
    return (x, z, -y), (qx, qz, -qy, qw)
