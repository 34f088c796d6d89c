"""Slider-crank kinematics (paper Eq. 1-5, 9 and the 2D orbit variant Eq. 22-25).

Conventions (paper Fig. 5 and 17): theta is the crank angle, the slider moves along the guide
axis; p is the slider's distance from the crank axis along the guide. A point on the connecting
rod at a fraction k of its length from the crank pin (k = 1: the slider) has guide coordinates
(p_x, p_y) (Eq. 22). The guide is inclined by varphi; the board frame has x horizontal and y
(ROS z) vertical, and the point's position relative to the crank axis is R(varphi) (p_x, p_y)
(Eq. 25).

All functions take scalars or numpy arrays (SI units) and are compiled by numba when present.
"""
from __future__ import annotations

import numpy as np

from kf_board_ros.model._jit import njit


@njit
def crank_ratio(r, l):  # noqa: E741
    """lambda = r / l (dimensionless)."""
    return r / l


@njit
def slider_position(theta, r, l):  # noqa: E741
    """Slider position p(theta) [m], exact (Eq. 2)."""
    lam = r / l
    return r * (np.cos(theta) + np.sqrt(1.0 - lam * lam * np.sin(theta) ** 2) / lam)


@njit
def slider_position_small(theta, r, l):  # noqa: E741
    """Slider position p ~ r cos(theta) + l for lambda -> 0 [m] (Eq. 4)."""
    return r * np.cos(theta) + l


@njit
def x_factor(theta, lam):
    """X(theta) = sin(theta) + lambda sin(2 theta) / (2 sqrt(1 - lambda^2 sin^2 theta)) (Eq. 9)."""
    s = np.sqrt(1.0 - lam * lam * np.sin(theta) ** 2)
    return np.sin(theta) + lam * np.sin(2.0 * theta) / (2.0 * s)


@njit
def x_factor_derivative(theta, lam):
    """dX/dtheta (so that Xdot = dX/dtheta * thetadot, NOTES erratum 3)."""
    s = np.sqrt(1.0 - lam * lam * np.sin(theta) ** 2)
    s2t = np.sin(2.0 * theta)
    return np.cos(theta) + lam * (np.cos(2.0 * theta) / s + lam * lam * s2t * s2t / (4.0 * s ** 3))


@njit
def slider_velocity(theta, thetadot, r, l):  # noqa: E741
    """Slider velocity pdot [m/s], exact (Eq. 3): pdot = -r X(theta) thetadot."""
    return -r * x_factor(theta, r / l) * thetadot


@njit
def slider_velocity_small(theta, thetadot, r):
    """Slider velocity for lambda -> 0 [m/s] (Eq. 5)."""
    return -r * np.sin(theta) * thetadot


@njit
def orbit_position(theta, r, l, k):  # noqa: E741
    """Guide coordinates (p_x, p_y) [m] of the point at fraction k of the rod (Eq. 22)."""
    lam = r / l
    px = r * (np.cos(theta) + k * np.sqrt(1.0 - lam * lam * np.sin(theta) ** 2) / lam)
    py = r * (1.0 - k) * np.sin(theta)
    return px, py


@njit
def orbit_velocity(theta, thetadot, r, l, k):  # noqa: E741
    """Guide velocities (p_x dot, p_y dot) [m/s] of the rod point (Eq. 24)."""
    lam = r / l
    s = np.sqrt(1.0 - lam * lam * np.sin(theta) ** 2)
    pxd = -r * (np.sin(theta) + k * lam * np.sin(2.0 * theta) / (2.0 * s)) * thetadot
    pyd = r * (1.0 - k) * np.cos(theta) * thetadot
    return pxd, pyd


@njit
def to_board_frame(px, py, varphi):
    """Rotate guide coordinates by the slider angle (Eq. 25): (horizontal, vertical) [m]."""
    c = np.cos(varphi)
    s = np.sin(varphi)
    return c * px - s * py, s * px + c * py


@njit
def rod_point(theta, r, l, k, varphi, small):  # noqa: E741
    """Position of a rod point relative to the crank axis and its theta-derivatives.

    Returns (xi, dxi, ddxi, eta, deta, ddeta): horizontal xi and vertical eta [m] and their
    first and second derivatives with respect to theta [m/rad, m/rad^2]. ``small`` selects the
    lambda -> 0 kinematics (Eq. 4/23, with X = sin, dX/dtheta = cos as in Eq. 19).
    """
    lam = r / l
    st = np.sin(theta)
    ct = np.cos(theta)
    if small:
        px = r * ct + k * l
        xk = st
        dxk = ct
    else:
        s = np.sqrt(1.0 - lam * lam * st * st)
        s2t = 2.0 * st * ct
        px = r * (ct + k * s / lam)
        xk = st + k * lam * s2t / (2.0 * s)
        dxk = ct + k * lam * ((ct * ct - st * st) / s + lam * lam * s2t * s2t / (4.0 * s ** 3))
    dpx = -r * xk
    ddpx = -r * dxk
    py = r * (1.0 - k) * st
    dpy = r * (1.0 - k) * ct
    ddpy = -r * (1.0 - k) * st
    c = np.cos(varphi)
    s_ = np.sin(varphi)
    return (c * px - s_ * py, c * dpx - s_ * dpy, c * ddpx - s_ * ddpy,
            s_ * px + c * py, s_ * dpx + c * dpy, s_ * ddpx + c * ddpy)


@njit
def ellipse_point(theta, alpha, beta, phase):
    """Sec. 3.3 path: xi = alpha cos(theta), eta = beta cos(theta + phase), with derivatives."""
    return (alpha * np.cos(theta), -alpha * np.sin(theta), -alpha * np.cos(theta),
            beta * np.cos(theta + phase), -beta * np.sin(theta + phase),
            -beta * np.cos(theta + phase))
