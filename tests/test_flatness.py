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
