"""The thesis's linearised MPC in closed form (§3.4–3.5, App. A, B.1, B.4, C.1).

Prediction model x(k+1) = A(k) x(k) + B(k) u(k), with A and B the Jacobians
of the CasADi Euler step evaluated at u = 0 (so A = I and B = B(θ), exactly
the thesis's model, eq. 8) and θ taken from the reference (Niederberger's
θ_ref approximation, eq. 23–25).

Stacking the horizon gives x̂ = Z x(k) + F û, where û = (u(k) … u(k+Nc))
holds Nc + 1 inputs and the last is held until Np (App. B.1/B.4). The cost

    J = (r − x̂)ᵀ Q (r − x̂) + ûᵀ Λ û + (D û − c)ᵀ R (D û − c)

is the thesis's J1 plus an optional App. A.4 term on the input increments
(D û − c = (u(k) − u(k−1), u(k+1) − u(k), …)); with R = 0 its minimiser is
û = K (r − Z x(k)), K = (FᵀQF + Λ)⁻¹ FᵀQ (eq. 19), and u(k) is its first
m rows (eq. 20).

The closed form is unconstrained: ``limits.wheel_speed`` is not enforced here
(the constrained QP form enforces it).
"""

from __future__ import annotations

import time

import numpy as np
import scipy.linalg

from ..model import NU, NX, Discretisation, UnicycleModel
from ..problem import Problem
from ..references import Reference
from .base import Command, Controller, SolveInfo, Status


def hold_matrix(Np: int, Nc: int, m: int = NU) -> np.ndarray:
    """Map û = (u_0 … u_Nc) to the Np inputs of the horizon, holding u_Nc to the end.

    Returns the (m·Np) × (m·(Nc+1)) matrix T with u_j = û_min(j, Nc); F = F̲ T.
    """
    T = np.zeros((m * Np, m * (Nc + 1)))
    eye = np.eye(m)
    for j in range(Np):
        i = min(j, Nc)
        T[j * m : (j + 1) * m, i * m : (i + 1) * m] = eye
    return T


def prediction_matrices(A_seq: np.ndarray, B_seq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Z and F̲ of x̂ = Z x(k) + F̲ (u(k) … u(k+Np−1)) for a time-varying model (App. B.4).

    Parameters
    ----------
    A_seq : ndarray, shape (Np, n, n)
        A(k) … A(k+Np−1).
    B_seq : ndarray, shape (Np, n, m)
        B(k) … B(k+Np−1).

    Returns
    -------
    Z : ndarray, shape (n·Np, n)
        Rows j: A(k+j) ⋯ A(k).
    F_full : ndarray, shape (n·Np, m·Np)
        Block (j, i), i ≤ j: A(k+j) ⋯ A(k+i+1) B(k+i); zero above the diagonal.
    """
    Np, n, m = B_seq.shape
    Z = np.zeros((n * Np, n))
    F_full = np.zeros((n * Np, m * Np))
    Z_prev = np.eye(n)
    F_prev = np.zeros((n, m * Np))
    for j in range(Np):
        # x̂(k+j+1) = A(k+j) x̂(k+j) + B(k+j) u(k+j): propagate the previous block row.
        Z_prev = A_seq[j] @ Z_prev
        F_prev = A_seq[j] @ F_prev
        F_prev[:, j * m : (j + 1) * m] = B_seq[j]
        Z[j * n : (j + 1) * n] = Z_prev
        F_full[j * n : (j + 1) * n] = F_prev
    return Z, F_full


def difference_matrix(Nc: int, m: int = NU) -> np.ndarray:
    """D with D û = (u_0, u_1 − u_0, …, u_Nc − u_{Nc−1}); subtract c = (u(k−1), 0, …)."""
    size = m * (Nc + 1)
    return np.eye(size) - np.eye(size, k=-m)


def mpc_gain(F: np.ndarray, Q: np.ndarray, Lambda: np.ndarray) -> np.ndarray:
    """K = (FᵀQF + Λ)⁻¹ FᵀQ (eq. 19b) for diagonal weights given as vectors."""
    FtQ = F.T * Q
    return scipy.linalg.solve(FtQ @ F + np.diag(Lambda), FtQ, assume_a="pos")


def solve_condensed(
    F: np.ndarray,
    error: np.ndarray,
    Q: np.ndarray,
    Lambda: np.ndarray,
    R: np.ndarray | None = None,
    u_prev: np.ndarray | None = None,
) -> np.ndarray:
    """Minimiser û of J for the prediction error ``error`` = r − Z x(k).

    Parameters
    ----------
    F : ndarray, shape (n·Np, m·(Nc+1))
    error : ndarray, shape (n·Np,)
    Q : ndarray, shape (n·Np,)
        Diagonal of Q.
    Lambda : ndarray, shape (m·(Nc+1),)
        Diagonal of Λ.
    R : ndarray, shape (m·(Nc+1),), optional
        Diagonal of the increment weight; ``None`` or zeros give J1.
    u_prev : ndarray, shape (m,), optional
        u(k−1), needed when R is non-zero.
    """
    FtQ = F.T * Q
    hessian = FtQ @ F + np.diag(Lambda)
    gradient = FtQ @ error
    if R is not None and np.any(R):
        m = len(u_prev)
        D = difference_matrix(len(Lambda) // m - 1, m)
        c = np.zeros(len(Lambda))
        c[:m] = u_prev
        DtR = D.T * R
        hessian = hessian + DtR @ D
        gradient = gradient + DtR @ c
    return scipy.linalg.solve(hessian, gradient, assume_a="pos")


class ThetaRefLinearMpc(Controller):
    """``lmpc-thetaref``: closed-form linear MPC with F built from θ_ref (thesis §3.5)."""

    name = "lmpc-thetaref"
    summary = "thesis linear MPC, closed form, F from the reference heading (§3.5)"

    def reset(self, problem: Problem) -> None:
        Np, Nc = problem.horizon.Np, problem.horizon.Nc
        self._Np = Np
        self._h = problem.prediction_dt
        self._Q = np.resize(np.asarray(problem.weights.Q, dtype=float), NX * Np)
        self._Lambda = np.resize(np.asarray(problem.weights.Lambda, dtype=float), NU * (Nc + 1))
        self._R = np.resize(np.asarray(problem.weights.R, dtype=float), NU * (Nc + 1))
        self._T = hold_matrix(Np, Nc)
        self._jacobians = UnicycleModel(problem.model.axle_length).jacobians(Discretisation.EULER)
        self._u_prev = np.asarray(problem.u0, dtype=float)

    def linear_model(self, headings: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A(k+j), B(k+j) of the Euler step at θ = ``headings[j]`` and u = 0; shapes (Np, 3, 3), (Np, 3, 2)."""
        count = len(headings)
        states = np.zeros((NX, count))
        states[2] = headings
        A, B = self._jacobians(states, np.zeros((NU, count)), self._h)
        A = np.asarray(A).reshape(NX, count, NX).transpose(1, 0, 2)
        B = np.asarray(B).reshape(NX, count, NU).transpose(1, 0, 2)
        return A, B

    def step(self, t: float, x_hat: np.ndarray, reference: Reference) -> Command:
        start = time.perf_counter()
        x_hat = np.asarray(x_hat, dtype=float)
        preview = reference.pose(t + self._h * np.arange(self._Np + 1))
        A, B = self.linear_model(preview[:-1, 2])
        Z, F_full = prediction_matrices(A, B)
        F = F_full @ self._T
        targets = preview[1:].copy()
        # Heading targets continue from the current heading without 2π jumps.
        targets[:, 2] = np.unwrap(np.concatenate([[x_hat[2]], targets[:, 2]]))[1:]
        error = targets.ravel() - Z @ x_hat
        u_hat = solve_condensed(F, error, self._Q, self._Lambda, self._R, self._u_prev)
        v, omega = u_hat[:NU]
        self._u_prev = u_hat[:NU].copy()
        return Command(float(v), float(omega), SolveInfo(Status.OK, 1, time.perf_counter() - start))
