import casadi as ca
import numpy as np
import pytest

from nmpc_khepera.flatness import flat_to_unicycle


def evaluate(dx, dy, ddx, ddy):
    theta, v, omega = flat_to_unicycle(ca.DM(dx), ca.DM(dy), ca.DM(ddx), ca.DM(ddy))
    return float(theta), float(v), float(omega)


def test_flat_map_of_straight_motion():
    theta, v, omega = evaluate(0.03, 0.04, 0.0, 0.0)
    assert theta == pytest.approx(np.arctan2(0.04, 0.03), abs=1e-15)
    assert v == pytest.approx(0.05, abs=1e-15)
    assert omega == 0.0


def test_flat_map_heading_covers_all_quadrants():
    # atan2, not arctan(ẏ/ẋ): moving along −x has heading π.
    theta, _, _ = evaluate(-0.05, 0.0, 0.0, 0.0)
    assert theta == pytest.approx(np.pi)


def test_flat_map_standstill_gives_no_nan():
    theta, v, omega = evaluate(0.0, 0.0, 0.3, -0.2)
    assert (theta, v, omega) == (0.0, 0.0, 0.0)


def test_flat_maps_reproduce_circle_and_figure_eight_inputs():
    from nmpc_khepera.flatness import flat_functions

    to_unicycle, to_flat = flat_functions()
    t = np.linspace(0, 30, 61)
    # Circle of radius R at speed V: v = V, ω = V/R, analytically.
    R, V = 0.2, 0.05
    phi = V / R * t
    dx, dy = -V * np.sin(phi), V * np.cos(phi)
    ddx, ddy = -V * V / R * np.cos(phi), -V * V / R * np.sin(phi)
    theta, v, omega = (np.asarray(o).ravel() for o in to_unicycle(dx, dy, ddx, ddy))
    np.testing.assert_allclose(v, V, atol=1e-10)
    np.testing.assert_allclose(omega, V / R, atol=1e-10)
    # Figure-eight: x = a sin(wt), y = b sin(2wt); v and ω from the analytic derivatives by hand.
    a, b, w = 0.2, 0.1, 2 * np.pi / 30
    dx, dy = a * w * np.cos(w * t), 2 * b * w * np.cos(2 * w * t)
    ddx, ddy = -a * w**2 * np.sin(w * t), -4 * b * w**2 * np.sin(2 * w * t)
    theta, v, omega = (np.asarray(o).ravel() for o in to_unicycle(dx, dy, ddx, ddy))
    np.testing.assert_allclose(v, np.sqrt(dx**2 + dy**2), atol=1e-10)
    np.testing.assert_allclose(omega, (dx * ddy - dy * ddx) / (dx**2 + dy**2), atol=1e-10)
    # And back: the inverse map returns the derivatives (dv from the analytic speed's derivative).
    dv = (dx * ddx + dy * ddy) / np.sqrt(dx**2 + dy**2)
    back = [np.asarray(o).ravel() for o in to_flat(theta, v, omega, dv)]
    for got, expected in zip(back, (dx, dy, ddx, ddy)):
        np.testing.assert_allclose(got, expected, atol=1e-12)
