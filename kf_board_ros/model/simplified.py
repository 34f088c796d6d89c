"""The Sec. 3.3 simplified model with 2-DOF inputs (paper Eq. 26-34, Eq. 27 corrected).

The outer frame m1 = M slides on the floor; the internal mass m2 = m is moved by the inputs
u1 (horizontal) and u2 (vertical) so that it follows x2 - x1 = alpha cos(omega t),
y2 = beta cos(omega t + p) (Eq. 29-30). The equations of motion (with Eq. 27 corrected to
m2 x2dd = -u1, NOTES erratum 2) are

    m1 x1dd + sgn(x1dot) mu (m1 g - u2) = u1        (26)
    m2 x2dd = -u1                                   (27, corrected)
    m2 y2dd + m2 g = -u2                            (28)

The simulator runs this model as the board kernel with ``mechanism='ellipse'`` and
``crank_drive='speed'`` (``BoardParams.paper_simplified``); this module gives the paper's
closed forms of the inputs and the normal force, to check against it and to plot Fig. 19b.
"""
from __future__ import annotations

import numpy as np

from kf_board_ros.model.params import BoardParams


def input_u2(t: np.ndarray, p: BoardParams) -> np.ndarray:
    """Eq. 31: vertical input u2 [N] that realises y2 = beta cos(omega t + p)."""
    w = p.crank_speed
    return -p.m * p.g + p.ellipse_beta * w * w * p.m * np.cos(w * t + p.ellipse_phase)


def input_u1(t: np.ndarray, sgn_v: np.ndarray, p: BoardParams) -> np.ndarray:
    """Eq. 33: horizontal input u1 [N] given the sign of the frame's velocity."""
    w = p.crank_speed
    m1, m2 = p.M, p.m
    return m2 / (m1 + m2) * (
        p.ellipse_alpha * w * w * m1 * np.cos(w * t)
        + sgn_v * p.mu * ((m1 + m2) * p.g
                          - p.ellipse_beta * w * w * m2 * np.cos(w * t + p.ellipse_phase)))


def normal_force(t: np.ndarray, p: BoardParams) -> np.ndarray:
    """Eq. 34: N = (m1 + m2) g - beta omega^2 m2 cos(omega t + p) [N]; contact needs N > 0."""
    w = p.crank_speed
    return (p.M + p.m) * p.g - p.ellipse_beta * w * w * p.m * np.cos(w * t + p.ellipse_phase)


def frame_acceleration(t: np.ndarray, sgn_v: np.ndarray, p: BoardParams) -> np.ndarray:
    """x1dd from Eq. 26 with the inputs of Eq. 31 and 33 [m/s^2]."""
    u1 = input_u1(t, sgn_v, p)
    u2 = input_u2(t, p)
    return (u1 - sgn_v * p.mu * (p.M * p.g - u2)) / p.M
