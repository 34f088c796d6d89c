"""Slider-crank kinematics against geometry and calculus (paper Eq. 1-5, 9, 22-25)."""
import math

import numpy as np
import pytest

from kf_board_ros.model import kinematics as K

R, L = 0.025, 0.085
TH = np.linspace(-7.0, 7.0, 401)


def test_eq2_is_the_geometry_of_eq1():
    phi = np.arcsin(R / L * np.sin(TH))          # rod angle, sin(phi) = lambda sin(theta)
    p_geom = R * np.cos(TH) + L * np.cos(phi)       # Eq. 1
    np.testing.assert_allclose(K.slider_position(TH, R, L), p_geom, rtol=0, atol=1e-15)


def test_stroke_is_twice_the_crank():
    p = K.slider_position(np.linspace(0, 2 * math.pi, 20001), R, L)
    assert p.max() - p.min() == pytest.approx(2 * R, rel=1e-9)
    assert p.max() == pytest.approx(R + L) and p.min() == pytest.approx(L - R)


def test_eq3_is_the_derivative_of_eq2():
    h = 1e-6
    num = (K.slider_position(TH + h, R, L) - K.slider_position(TH - h, R, L)) / (2 * h)
    np.testing.assert_allclose(K.slider_velocity(TH, 1.0, R, L), num, atol=1e-9)


def test_dx_dtheta_is_the_derivative_of_x():
    h = 1e-6
    lam = R / L
    num = (K.x_factor(TH + h, lam) - K.x_factor(TH - h, lam)) / (2 * h)
    np.testing.assert_allclose(K.x_factor_derivative(TH, lam), num, atol=1e-7)


def test_small_lambda_limit():
    r, l_big = 0.001, 10.0
    np.testing.assert_allclose(K.slider_position(TH, r, l_big),
                               K.slider_position_small(TH, r, l_big),
                               atol=1e-7)
    np.testing.assert_allclose(K.slider_velocity(TH, 3.0, r, l_big),
                               K.slider_velocity_small(TH, 3.0, r), atol=1e-6)


def test_orbit_reduces_to_slider_at_k1_and_to_crank_pin_at_k0():
    px, py = K.orbit_position(TH, R, L, 1.0)
    np.testing.assert_allclose(px, K.slider_position(TH, R, L), atol=1e-15)
    np.testing.assert_allclose(py, 0.0, atol=1e-15)
    px, py = K.orbit_position(TH, R, L, 0.0)
    np.testing.assert_allclose(np.hypot(px, py), R, atol=1e-15)   # on the crank circle


def test_orbit_rod_length_is_kept():
    k = 0.4
    px, py = K.orbit_position(TH, R, L, k)
    pin = np.stack([R * np.cos(TH), R * np.sin(TH)])
    slider = np.stack([K.slider_position(TH, R, L), np.zeros_like(TH)])
    np.testing.assert_allclose(np.hypot(px - pin[0], py - pin[1]), k * L, atol=1e-14)
    np.testing.assert_allclose(np.hypot(slider[0] - px, slider[1] - py), (1 - k) * L, atol=1e-14)


def test_eq24_is_the_derivative_of_eq22():
    h = 1e-6
    k = 0.3
    a = np.array(K.orbit_position(TH + h, R, L, k))
    b = np.array(K.orbit_position(TH - h, R, L, k))
    np.testing.assert_allclose(np.array(K.orbit_velocity(TH, 1.0, R, L, k)), (a - b) / (2 * h),
                               atol=1e-9)


def test_rod_point_derivatives_and_rotation():
    phi = math.pi / 7
    h = 1e-5
    for k in (1.0, 0.5):
        for small in (False, True):
            xi, dxi, ddxi, eta, deta, ddeta = K.rod_point(TH, R, L, k, phi, small)
            p = K.rod_point(TH + h, R, L, k, phi, small)
            m = K.rod_point(TH - h, R, L, k, phi, small)
            np.testing.assert_allclose(dxi, (p[0] - m[0]) / (2 * h), atol=1e-8)
            np.testing.assert_allclose(ddxi, (p[1] - m[1]) / (2 * h), atol=1e-7)
            np.testing.assert_allclose(deta, (p[3] - m[3]) / (2 * h), atol=1e-8)
            np.testing.assert_allclose(ddeta, (p[4] - m[4]) / (2 * h), atol=1e-7)
    # Eq. 9: for the slider, x2 - x1 = p cos(varphi), y2 = p sin(varphi)
    xi, _, _, eta, _, _ = K.rod_point(TH, R, L, 1.0, phi, False)
    p = K.slider_position(TH, R, L)
    np.testing.assert_allclose(xi, p * math.cos(phi), atol=1e-15)
    np.testing.assert_allclose(eta, p * math.sin(phi), atol=1e-15)
