import control
import numpy as np
import pytest

from nmpc_khepera.controllers.pole_placement import (
    A_CHAIN,
    B_CHAIN,
    C_CHAIN,
    ackermann,
    feedback_gain,
    observer_gain,
    reduced_observer_gain,
)

POLES = [(-2.0, -2.0), (-1.4, -1.4), (-0.5, -0.5), (-30.0, -30.0), (-1.0, -4.0), (-3.0, -8.0)]


@pytest.mark.parametrize("poles", POLES)
def test_characteristic_polynomials_match_the_requested_poles(poles):
    K, L = feedback_gain(poles), observer_gain(poles)
    wanted = np.poly(poles)
    # The characteristic polynomial, not the eigenvalues: a double pole's eigenvalues are only √eps accurate.
    np.testing.assert_allclose(np.poly(A_CHAIN - B_CHAIN @ K), wanted, rtol=0, atol=1e-10 * max(1, wanted.max()))
    np.testing.assert_allclose(np.poly(A_CHAIN - L @ C_CHAIN), wanted, rtol=0, atol=1e-10 * max(1, wanted.max()))
    # Independent cross-check: python-control's Ackermann.
    np.testing.assert_allclose(K.ravel(), np.ravel(control.acker(A_CHAIN, B_CHAIN, list(poles))), rtol=1e-12)
    np.testing.assert_allclose(L.ravel(), np.ravel(control.acker(A_CHAIN.T, C_CHAIN.T, list(poles))), rtol=1e-12)


def test_double_integrator_gains_in_closed_form():
    # φ(s) = s² + 2a s + a² for a double pole at −a: K = (a², 2a), L = (2a, a²)ᵀ.
    np.testing.assert_allclose(feedback_gain((-3.0, -3.0)), [[9.0, 6.0]])
    np.testing.assert_allclose(observer_gain((-3.0, -3.0)), [[6.0], [9.0]])
    assert reduced_observer_gain(-5.0) == 5.0


def test_bad_requests_are_refused():
    with pytest.raises(ValueError, match="need 2 poles"):
        ackermann(A_CHAIN, B_CHAIN, [-1.0])
    with pytest.raises(ValueError, match="not controllable"):
        ackermann(np.eye(2), np.array([[1.0], [1.0]]), [-1.0, -2.0])
