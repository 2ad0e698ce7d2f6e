"""The nonlinear tracking OCP of the unicycle, shared by ``nmpc`` and ``nmpc-rti``.

Multiple shooting on the controller's own grid (``horizon.dt``, ``horizon.Np``):
states X_0 … X_Np, inputs U_0 … U_Nc (held from Nc to the end), and the
discrete model x⁺ = F(x, u) from :mod:`nmpc_khepera.model` (RK4 or the exact
arcs map). The cost is a sum of squared residuals, so the same symbols serve
the full NLP and the Gauss–Newton real-time iteration:

* position: √Qx (x − x_r), √Qy (y − y_r);
* heading: √Qθ · 2 sin((θ − θ_r)/2), whose square 2 Qθ (1 − cos(θ − θ_r)) is
  continuous across ±π and equals Qθ (θ − θ_r)² near zero;
* inputs: √Λ ⊙ (u − u_r) about the reference's own (v, ω), and √R ⊙ (u_j − u_{j−1})
  on the increments (u_{−1} = the last applied input);
* terminal: the state residual at X_Np weighted by ``terminal_weight``.

Wheel bounds |V_l|, |V_r| ≤ ``limits.wheel_speed`` are the linear
inequalities −V ≤ W u ≤ V, with W the Jacobian of the CasADi wheel map.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..model import NU, NX, Discretisation, UnicycleModel, rk4_step
from ..problem import Problem


class Integrator(enum.Enum):
    """Discretisation of the OCP's dynamics."""

    RK4 = "rk4"
    ARCS = "arcs"


@dataclass(frozen=True)
class OcpLayout:
    """Sizes and the order of the decision vector w = (X_0, U_0, X_1, U_1, …, U_{N−1}, X_N).

    With Nc < Np − 1 the stages j > Nc reuse U_Nc, so only Nc + 1 input
    vectors are decision variables; they sit after the state of the same stage.
    """

    Np: int
    Nc: int

    @property
    def n_w(self) -> int:
        """Length of w."""
        return NX * (self.Np + 1) + NU * (self.Nc + 1)

    def state_index(self, j: int) -> slice:
        """Where X_j sits in w."""
        start = j * NX + min(j, self.Nc + 1) * NU
        return slice(start, start + NX)

    def input_index(self, j: int) -> slice:
        """Where the input used at stage j (U_min(j, Nc)) sits in w."""
        i = min(j, self.Nc)
        start = (i + 1) * NX + i * NU
        return slice(start, start + NU)

    def split(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """States (Np+1, 3) and stage inputs (Np, 2) of a decision vector."""
        X = np.array([w[self.state_index(j)] for j in range(self.Np + 1)])
        U = np.array([w[self.input_index(j)] for j in range(self.Np)])
        return X, U

    def join(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """The decision vector of states (Np+1, 3) and inputs (≥ Nc+1, 2)."""
        w = np.zeros(self.n_w)
        for j in range(self.Np + 1):
            w[self.state_index(j)] = X[j]
        for j in range(self.Nc + 1):
            w[self.input_index(j)] = U[j]
        return w


@dataclass(frozen=True)
class OcpWeights:
    """Square roots of the weights, as used in the residuals."""

    state: np.ndarray  # (3,) √Qx, √Qy, √Qθ
    inputs: np.ndarray  # (2,) √Λv, √Λω
    increments: np.ndarray  # (2,) √Rv, √Rω
    terminal: float  # √ of the terminal factor

    @classmethod
    def from_problem(cls, problem: Problem, terminal_weight: float) -> "OcpWeights":
        Q = np.asarray(problem.weights.Q, dtype=float)[:NX]
        Lambda = np.asarray(problem.weights.Lambda, dtype=float)[:NU]
        R = np.asarray(problem.weights.R, dtype=float)[:NU]
        return cls(np.sqrt(Q), np.sqrt(Lambda), np.sqrt(R), math.sqrt(terminal_weight))


def state_residual(x: ca.SX, reference: ca.SX, sqrt_q: np.ndarray) -> ca.SX:
    """√Q-weighted pose error, heading as 2 sin(Δθ/2)."""
    return ca.vertcat(
        sqrt_q[0] * (x[0] - reference[0]),
        sqrt_q[1] * (x[1] - reference[1]),
        sqrt_q[2] * 2 * ca.sin((x[2] - reference[2]) / 2),
    )


def discrete_dynamics(problem: Problem, integrator: Integrator, substeps: int) -> ca.Function:
    """``F(x, u) -> x⁺`` over one prediction step ``horizon.dt`` (or ``dt``)."""
    model = UnicycleModel(problem.model.axle_length)
    h = problem.prediction_dt
    x, u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
    if integrator is Integrator.ARCS:
        x_next = model.step(Discretisation.ARCS)(x, u, h)
    else:
        x_next = rk4_step(x, u, h, substeps)
    return ca.Function("F", [x, u], [x_next], ["x", "u"], ["x_next"])


@dataclass
class TrackingOcp:
    """The OCP's symbols: decision vector, parameters, residuals, constraints.

    Parameters p = (x̂, r_0 … r_Np (poses), u_r,0 … u_r,Np−1 (reference inputs), u_prev).
    """

    layout: OcpLayout
    w: ca.SX
    p: ca.SX
    residual: ca.SX  # stacked least-squares residuals
    equalities: ca.SX  # X_0 − x̂ and the shooting gaps
    wheels: ca.SX  # W U_i for i = 0 … Nc
    wheel_matrix: np.ndarray  # W of (V_l, V_r) = W (v, ω)
    wheel_limit: float
    dynamics: ca.Function
    constraints: ca.SX  # all of g, stage by stage: X_0 − x̂, then (W U_j, gap_j) for each stage
    is_equality: np.ndarray  # which rows of ``constraints`` are equalities

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lbg, ubg) of ``constraints``: zero for the equalities, ±wheel_limit for the wheels."""
        lower = np.where(self.is_equality, 0.0, -self.wheel_limit)
        return lower, -lower

    @property
    def n_p(self) -> int:
        """Length of the parameter vector."""
        return self.p.shape[0]

    @property
    def cost(self) -> ca.SX:
        """Σ of squared residuals (without the ½)."""
        return ca.sumsqr(self.residual)

    @classmethod
    def build(cls, problem: Problem, integrator: Integrator, substeps: int, terminal_weight: float) -> "TrackingOcp":
        Np, Nc = problem.horizon.Np, problem.horizon.Nc
        layout = OcpLayout(Np, Nc)
        weights = OcpWeights.from_problem(problem, terminal_weight)
        F = discrete_dynamics(problem, integrator, substeps)
        W = UnicycleModel(problem.model.axle_length).wheel_matrix
        w = ca.SX.sym("w", layout.n_w)
        x_hat = ca.SX.sym("x_hat", NX)
        refs = ca.SX.sym("refs", NX, Np + 1)
        u_refs = ca.SX.sym("u_refs", NU, Np)
        u_prev = ca.SX.sym("u_prev", NU)
        X = [w[layout.state_index(j)] for j in range(Np + 1)]
        U = [w[layout.input_index(j)] for j in range(Np)]
        residuals, equalities, wheels = [], [X[0] - x_hat], []
        constraints, kinds = [X[0] - x_hat], [True] * NX
        previous = u_prev
        for j in range(Np):
            residuals.append(state_residual(X[j], refs[:, j], weights.state))
            residuals.append(weights.inputs * (U[j] - u_refs[:, j]))
            if j <= Nc:
                if np.any(weights.increments):
                    residuals.append(weights.increments * (U[j] - previous))
                    previous = U[j]
                wheels.append(ca.mtimes(ca.DM(W), U[j]))
                constraints.append(wheels[-1])
                kinds += [False] * NU
            equalities.append(F(X[j], U[j]) - X[j + 1])
            constraints.append(equalities[-1])
            kinds += [True] * NX
        residuals.append(weights.terminal * state_residual(X[Np], refs[:, Np], weights.state))
        p = ca.vertcat(x_hat, ca.vec(refs), ca.vec(u_refs), u_prev)
        return cls(layout, w, p, ca.vertcat(*residuals), ca.vertcat(*equalities), ca.vertcat(*wheels), W,
                   problem.limits.wheel_speed, F, ca.vertcat(*constraints), np.array(kinds))

    def parameters(self, x_hat, reference_poses: np.ndarray, reference_inputs: np.ndarray, u_prev) -> np.ndarray:
        """Numeric p from the pose, reference poses (Np+1, 3), reference inputs (Np, 2) and u(k−1)."""
        return np.concatenate([np.asarray(x_hat, float), reference_poses.ravel(), reference_inputs.ravel(),
                               np.asarray(u_prev, float)])
