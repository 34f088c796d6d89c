"""The paper's own formulations of the base model, kept literal for cross-checks.

* :func:`kkt_accelerations`: Eq. 8-14, the constrained system in x = (x1, x2, y2, theta)
  with the constraint force lambda_f (the projection method's starting point).
* :func:`projected_accelerations`: Eq. 15-17, Q^T D Q qdd = Q^T (-D Qdot qd + h + b u).
* :func:`explicit_accelerations`: Eq. 18 (or Eq. 19 for lambda -> 0) as printed, with the
  gravity sign of the crank row selectable: ``printed_sign=True`` is the erratum
  (NOTES.md erratum 1), ``False`` the corrected equation.

These cover the paper's model only (one slider mass, kinetic friction sgn(x1dot) mu N, slip
in a given direction s); the simulator's compiled kernel (dynamics.accelerations) generalises
them and must agree with them, which the tests check. numpy only, for clarity, not speed.
"""
from __future__ import annotations

import numpy as np

from kf_board_ros.model.kinematics import x_factor, x_factor_derivative
from kf_board_ros.model.params import BoardParams


def _x_terms(theta: float, p: BoardParams, small: bool) -> tuple[float, float]:
    if small:
        return float(np.sin(theta)), float(np.cos(theta))
    return float(x_factor(theta, p.lam)), float(x_factor_derivative(theta, p.lam))


def kkt_accelerations(q: np.ndarray, qd: np.ndarray, u: float, p: BoardParams, s: float,
                      small: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Solve Eq. 14 for xdd = (x1dd, x2dd, y2dd, thetadd) and the constraint force lambda_f.

    Args:
        q: (x1, theta); qd: (x1dot, thetadot); u: crank torque [N m]; s: sgn(x1dot) = +-1.
    Returns:
        xdd shape (4,), lambda_f shape (2,).
    """
    M, m, r, g, phi, mu = p.M, p.m, p.r, p.g, p.slider_angle, p.mu
    X, dX = _x_terms(q[1], p, small)
    w = qd[1]
    D = np.array([[M, 0.0, s * mu * m, 0.0],
                  [0.0, m, 0.0, 0.0],
                  [0.0, 0.0, m, 0.0],
                  [0.0, 0.0, 0.0, p.I]])
    h = np.array([-s * mu * (M + m) * g, 0.0, -m * g, -p.d_c * w])
    b = np.array([0.0, 0.0, 0.0, 1.0])
    J = np.array([[-1.0, 1.0, 0.0, r * np.cos(phi) * X],
                  [0.0, 0.0, 1.0, r * np.sin(phi) * X]])
    jdot_xdot = np.array([r * np.cos(phi) * dX * w * w, r * np.sin(phi) * dX * w * w])
    kkt = np.zeros((6, 6))
    kkt[:4, :4] = D
    kkt[:4, 4:] = J.T
    kkt[4:, :4] = J
    sol = np.linalg.solve(kkt, np.concatenate([h + b * u, -jdot_xdot]))
    return sol[:4], sol[4:]


def projected_accelerations(q: np.ndarray, qd: np.ndarray, u: float, p: BoardParams, s: float,
                            small: bool = False) -> np.ndarray:
    """Eq. 17: qdd = (x1dd, thetadd) from the orthogonal complement Q of J."""
    M, m, r, g, phi, mu = p.M, p.m, p.r, p.g, p.slider_angle, p.mu
    X, dX = _x_terms(q[1], p, small)
    w = qd[1]
    D = np.diag([M, m, m, p.I])
    D[0, 2] = s * mu * m
    h = np.array([-s * mu * (M + m) * g, 0.0, -m * g, -p.d_c * w])
    b = np.array([0.0, 0.0, 0.0, 1.0])
    Q = np.array([[1.0, 0.0],
                  [1.0, -r * np.cos(phi) * X],
                  [0.0, -r * np.sin(phi) * X],
                  [0.0, 1.0]])
    qdot_qd = np.array([0.0, -r * np.cos(phi) * dX * w * w, -r * np.sin(phi) * dX * w * w, 0.0])
    lhs = Q.T @ D @ Q
    rhs = Q.T @ (-D @ qdot_qd + h + b * u)
    return np.linalg.solve(lhs, rhs)


def explicit_accelerations(q: np.ndarray, qd: np.ndarray, u: float, p: BoardParams, s: float,
                           small: bool = False, printed_sign: bool = False) -> np.ndarray:
    """Eq. 18 (Eq. 19 with ``small``) solved for (x1dd, thetadd).

    ``printed_sign`` uses the paper's printed gravity term -m r g sin(varphi) X (wrong);
    the default uses the corrected +m r g sin(varphi) X.
    """
    M, m, r, g, phi, mu = p.M, p.m, p.r, p.g, p.slider_angle, p.mu
    X, dX = _x_terms(q[1], p, small)
    w = qd[1]
    xdot_factor = dX * w  # Xdot = dX/dtheta * thetadot (erratum 3)
    a = np.array([[M + m, -m * r * np.cos(phi) * X - mu * m * r * s * np.sin(phi) * X],
                  [-m * r * np.cos(phi) * X, m * r * r * X * X + p.I]])
    grav = m * r * g * np.sin(phi) * X
    if printed_sign:
        grav = -grav
    rhs = np.array([
        m * r * np.cos(phi) * xdot_factor * w
        + mu * s * (m * r * np.sin(phi) * xdot_factor * w - (M + m) * g),
        -m * r * r * X * xdot_factor * w + grav - p.d_c * w + u])
    return np.linalg.solve(a, rhs)
