"""Gains of the flat double-integrator chains (thesis §4.2, eq. 38–47).

Each flat output (x and y) is a chain ẍ = a with state (position, velocity):
A = [[0, 1], [0, 0]], B = [0, 1]ᵀ, C = [1, 0]. The thesis places *repeated*
real poles, which ``scipy.signal.place_poles`` refuses for a single input;
Ackermann's formula handles them: K = [0 … 0 1] 𝒞⁻¹ φ(A), with 𝒞 the
controllability matrix and φ the desired characteristic polynomial.
"""

from __future__ import annotations

import numpy as np

#: The double integrator of one flat output: state (position, velocity), input acceleration.
A_CHAIN = np.array([[0.0, 1.0], [0.0, 0.0]])
B_CHAIN = np.array([[0.0], [1.0]])
C_CHAIN = np.array([[1.0, 0.0]])


def ackermann(A: np.ndarray, B: np.ndarray, poles) -> np.ndarray:
    """State-feedback gain K (1 × n) with eig(A − B K) = ``poles``, for a single input.

    Raises
    ------
    ValueError
        If (A, B) is not controllable or the number of poles is not n.
    """
    n = A.shape[0]
    poles = np.asarray(poles, dtype=complex)
    if poles.shape != (n,):
        raise ValueError(f"need {n} poles, got {poles.size}")
    controllability = np.hstack([np.linalg.matrix_power(A, i) @ B for i in range(n)])
    if np.linalg.matrix_rank(controllability) < n:
        raise ValueError("the pair (A, B) is not controllable")
    coefficients = np.real(np.poly(poles))  # φ(s) = sⁿ + c₁ sⁿ⁻¹ + … + cₙ
    phi = sum(c * np.linalg.matrix_power(A, n - i) for i, c in enumerate(coefficients))
    last = np.zeros((1, n))
    last[0, -1] = 1.0
    return last @ np.linalg.solve(controllability, phi)


def feedback_gain(poles) -> np.ndarray:
    """K (1 × 2) of a chain: eig(A − B K) = poles."""
    return ackermann(A_CHAIN, B_CHAIN, poles)


def observer_gain(poles) -> np.ndarray:
    """L (2 × 1) of a chain's Luenberger observer: eig(A − L C) = poles (by duality)."""
    return ackermann(A_CHAIN.T, C_CHAIN.T, poles).T


def reduced_observer_gain(pole: float) -> float:
    """l of the reduced-order velocity observer: the estimation error decays as e^{pole·t}."""
    return -float(pole)
