"""The nonlinear tracking OCP of the unicycle, shared by ``nmpc`` and ``nmpc-rti``.

Multiple shooting on the controller's own grid (``horizon.dt``, ``horizon.Np``):
states X_0 … X_Np, inputs U_0 … U_Nc (held from Nc to the end), and the
discrete model x⁺ = F(x, u) from :mod:`nmpc_khepera.model` (RK4 or the exact
arcs map). The cost is a sum of squared residuals, so the same symbols serve
the full NLP and the Gauss–Newton real-time iteration:

* position: √Qx (x − x_r), √Qy (y − y_r);
* heading: √Qθ · 2 sin((θ − θ_r)/2), whose square 2 Qθ (1 − cos(θ − θ_r)) is
  continuous across ±π and equals Qθ (θ − θ_r)² near zero; at a point target
  with a free arrival heading (``controller.point_heading=aim``) the same weight
  acts on the aim at the target instead (:func:`state_residual`);
* inputs: √Λ ⊙ (u − u_r) about the reference's own (v, ω), and √R ⊙ (u_j − u_{j−1})
  on the increments (u_{−1} = the last applied input);
* terminal: the state residual at X_Np weighted by ``terminal_weight``.

Wheel bounds |V_l|, |V_r| ≤ ``limits.wheel_speed`` are the linear
inequalities −V ≤ W u ≤ V, with W the Jacobian of the CasADi wheel map.
Obstacles and walls are soft keep-out rows h(F(X_j, U_j)) + S_j ≥ 0, S_j ≥ 0,
with slacks S_j priced in the cost (:mod:`.keepout`); the obstacles and walls
are parameters.
The NLP's constraints g are laid out stage by stage as fatrop's structure
detection needs: X_0 − x̂, then for each stage the gap X_{j+1} − F(X_j, U_j)
followed by the stage's wheel rows and keep-out rows; the NLP's decision
vector orders the slacks S_j after the stage's X_j and U_j
(:attr:`TrackingOcp.nlp_x`), and bounds them below by zero
(:attr:`TrackingOcp.nlp_lower`; fatrop converges with the bound, not with rows S_j ≥ 0).

Two prediction models (:class:`ModelKind`): the kinematic unicycle, and the
dynamic model of :class:`nmpc_khepera.model.DynamicModel` (``nmpc-dyn``) whose
states add the wheel speeds and whose inputs are the motor commands, bounded
directly (|c| ≤ ``limits.wheel_speed`` is |u| ≤ 127 units at the default
limit). Its input residuals act on T u = (v, ω) of the commands, about the
commands that hold the reference in steady state (dead zone included), so Λ
and R mean the same for both models.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..model import NU, NX, NX_DYNAMIC, SPEED_UNIT_M_S, Discretisation, DynamicModel, UnicycleModel, rk4_step
from ..problem import Problem
from .keepout import KeepOut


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
    nx: int = NX
    nu: int = NU

    @property
    def n_w(self) -> int:
        """Length of w."""
        return self.nx * (self.Np + 1) + self.nu * (self.Nc + 1)

    def state_index(self, j: int) -> slice:
        """Where X_j sits in w."""
        start = j * self.nx + min(j, self.Nc + 1) * self.nu
        return slice(start, start + self.nx)

    def input_index(self, j: int) -> slice:
        """Where the input used at stage j (U_min(j, Nc)) sits in w."""
        i = min(j, self.Nc)
        start = (i + 1) * self.nx + i * self.nu
        return slice(start, start + self.nu)

    def split(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """States (Np+1, nx) and stage inputs (Np, nu) of a decision vector."""
        if self.Nc == self.Np - 1:  # every stage has its own input: (X_j, U_j) row by row, then X_Np
            stages = w[: -self.nx].reshape(self.Np, self.nx + self.nu)
            return np.vstack([stages[:, : self.nx], w[-self.nx :]]), stages[:, self.nx :].copy()
        X = np.array([w[self.state_index(j)] for j in range(self.Np + 1)])
        U = np.array([w[self.input_index(j)] for j in range(self.Np)])
        return X, U

    def join(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """The decision vector of states (Np+1, nx) and inputs (≥ Nc+1, nu)."""
        if self.Nc == self.Np - 1:  # a reshape: (X_j, U_j) row by row, then X_Np
            return np.concatenate([np.hstack([X[:-1], U[: self.Np]]).ravel(), X[-1]])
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

    aim: bool = False  # heading residual: aim at the target (forward or backward), not a reference heading

    @classmethod
    def from_problem(cls, problem: Problem, terminal_weight: float, aim: bool = False) -> "OcpWeights":
        """The weights of ``problem`` (first step's Q and Λ), with the terminal factor.

        ``aim``: the heading weight acts on the aim at the target (:func:`state_residual`), for a point
        target whose arrival heading is free.
        """
        Q = np.asarray(problem.weights.Q, dtype=float)[:NX]
        Lambda = np.asarray(problem.weights.Lambda, dtype=float)[:NU]
        R = np.asarray(problem.weights.R, dtype=float)[:NU]
        return cls(np.sqrt(Q), np.sqrt(Lambda), np.sqrt(R), math.sqrt(terminal_weight), aim)


#: The aim residual's smoothing distance, m: sin(bearing error) · d / √(d² + AIM_SMOOTHING_M²).
AIM_SMOOTHING_M = 5e-3


def state_residual(x: ca.SX, reference: ca.SX, sqrt_q: np.ndarray, aim: bool = False) -> ca.SX:
    """√Q-weighted pose error, heading as 2 sin(Δθ/2); with ``aim``, as the aim at the reference position.

    The aim residual is the sine of the angle between the robot's axis and the line to the target,
    (−sin θ Δx + cos θ Δy)/√(Δx² + Δy² + ε²) (Δ: target − robot, ε = :data:`AIM_SMOOTHING_M`): zero
    facing the target or facing away from it, so a lateral error becomes one the wheels can drive off,
    and the robot parks with whatever heading its approach gave it.
    """
    dx, dy = reference[0] - x[0], reference[1] - x[1]
    if aim:
        heading = (-ca.sin(x[2]) * dx + ca.cos(x[2]) * dy) / ca.sqrt(dx**2 + dy**2 + AIM_SMOOTHING_M**2)
    else:
        heading = 2 * ca.sin((x[2] - reference[2]) / 2)
    return ca.vertcat(sqrt_q[0] * (x[0] - reference[0]), sqrt_q[1] * (x[1] - reference[1]), sqrt_q[2] * heading)


def discrete_dynamics(problem: Problem, integrator: Integrator, substeps: int) -> ca.Function:
    """``F(x, u) -> x⁺`` of the kinematic unicycle over one prediction step ``horizon.dt`` (or ``dt``)."""
    model = UnicycleModel(problem.model.axle_length)
    h = problem.prediction_dt
    x, u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
    if integrator is Integrator.ARCS:
        x_next = model.step(Discretisation.ARCS)(x, u, h)
    else:
        x_next = rk4_step(x, u, h, substeps)
    return ca.Function("F", [x, u], [x_next], ["x", "u"], ["x_next"])


class ModelKind(enum.Enum):
    """The prediction model of the nonlinear MPCs."""

    KINEMATIC = "kinematic"  # state (x, y, θ), input (v, ω)
    DYNAMIC = "dynamic"  # state (x, y, θ, V_l, V_r), input the wheel commands (c_l, c_r) in m/s = units · 8 mm/s


@dataclass(frozen=True)
class OcpModel:
    """What the OCP needs of its prediction model.

    Parameters
    ----------
    nx, nu : int
        State and input sizes; the first three states are the pose.
    dynamics : casadi.Function
        ``F(x, u) -> x⁺`` over one prediction step.
    to_unicycle : ndarray (2, nu)
        T with (v, ω) = T u: the input weights Λ and R act on T u, so they mean the same for both models.
    bound_matrix : ndarray (2, nu)
        B with the bounded wheel quantities B u (|B u| ≤ ``limits.wheel_speed``).
    input_reference : casadi.Function
        ``(v, ω) -> u``: the input that holds the reference's (v, ω) in steady state.
    flow : casadi.Function
        ``(x, u, τ) -> x(τ)``: the state τ s into a stage (τ = the prediction step gives ``dynamics``).
    """

    kind: ModelKind
    nx: int
    nu: int
    dynamics: ca.Function
    to_unicycle: np.ndarray
    bound_matrix: np.ndarray
    input_reference: ca.Function
    flow: ca.Function

    @classmethod
    def build(cls, problem: Problem, kind: ModelKind, integrator: Integrator, substeps: int) -> "OcpModel":
        """The model of ``kind`` for ``problem`` (its axle length and, for the dynamic model, ``model.motors``)."""
        unicycle = UnicycleModel(problem.model.axle_length)
        W = unicycle.wheel_matrix
        vw = ca.SX.sym("vw", NU)
        tau = ca.SX.sym("tau")
        if kind is ModelKind.KINEMATIC:
            x, u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
            partial = unicycle.step(Discretisation.ARCS)(x, u, tau) if integrator is Integrator.ARCS \
                else rk4_step(x, u, tau, substeps)
            return cls(kind, NX, NU, discrete_dynamics(problem, integrator, substeps), np.eye(NU), W,
                       ca.Function("input_reference", [vw], [vw]), ca.Function("flow", [x, u, tau], [partial]))
        motors = problem.model.motors
        dynamic = DynamicModel(motors, problem.model.axle_length)
        z, c = ca.SX.sym("z", NX_DYNAMIC), ca.SX.sym("c", NU)
        # Exponential-integrator substeps of at most 20 ms: the lag is exact, the pose's arcs accurate.
        substeps = max(substeps, int(math.ceil(problem.prediction_dt / 0.02 - 1e-9)))
        # The motors take units; the OCP's input is the same command in m/s (units · 8 mm/s).
        z_next = dynamic.smooth_step(z, c / SPEED_UNIT_M_S, problem.prediction_dt, substeps)
        F = ca.Function("F", [z, c], [z_next], ["x", "u"], ["x_next"])
        flow = ca.Function("flow", [z, c, tau], [dynamic.smooth_step(z, c / SPEED_UNIT_M_S, tau, substeps)])
        wheels = ca.mtimes(ca.DM(W), vw)
        # The steady-state command of each wheel: k s (|u| − d) = |V| ⇒ u = V/(k s) + d·sign V.
        commands = ca.vertcat(*[
            wheels[i] / motor.gain + SPEED_UNIT_M_S * motor.dead_zone_units * ca.sign(wheels[i])
            for i, motor in enumerate((motors.left, motors.right))
        ])
        return cls(kind, NX_DYNAMIC, NU, F, np.linalg.inv(W), np.eye(NU),
                   ca.Function("input_reference", [vw], [commands]), flow)


@dataclass
class TrackingOcp:
    """The OCP's symbols: decision vector, parameters, residuals, constraints.

    Parameters p = (x̂, r_0 … r_Np (poses), u_r,0 … u_r,Np−1 (reference inputs), u_prev, world), world the
    obstacles and walls of :meth:`.keepout.KeepOut.world_values` (empty without keep-out rows).
    """

    layout: OcpLayout
    model: OcpModel
    w: ca.SX
    p: ca.SX
    residual: ca.SX  # stacked least-squares residuals
    equalities: ca.SX  # X_0 − x̂ and the shooting gaps F(X_j, U_j) − X_{j+1} (the RTI's sign)
    wheels: ca.SX  # B U_i for i = 0 … Nc
    wheel_matrix: np.ndarray  # B of the bounded wheel quantities B u
    wheel_limit: float
    dynamics: ca.Function
    constraints: ca.SX  # all of g, stage by stage: X_0 − x̂, then (X_{j+1} − F(X_j, U_j), W U_j) for each stage
    is_equality: np.ndarray  # which rows of ``constraints`` are equalities
    weights: OcpWeights  # the residuals' weights (the structured RTI builds its stages from them)
    keepout: KeepOut  # the soft keep-out rows (obstacles, walls)
    slack: ca.SX  # S_0 … S_{Np−1}: the slacks of the keep-out rows of nodes 1 … Np
    keepout_rows: ca.Function  # (x, u, world) -> h: a stage's keep-out rows (inside it and at the node after it)
    lower: np.ndarray  # lbg of ``constraints``
    upper: np.ndarray  # ubg of ``constraints``
    nlp_x: ca.SX  # the NLP's decision vector: (w, slack) ordered stage by stage (X_j, U_j, S_j)
    nlp_order: np.ndarray  # nlp_x = vertcat(w, slack)[nlp_order]

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lbg, ubg) of ``constraints``: zero for the equalities, ±wheel_limit for the wheels, [0, ∞) for the rest."""
        return self.lower, self.upper

    @property
    def n_slack(self) -> int:
        """Number of slacks: slacks per stage (one per obstacle slot and wall) × Np."""
        return self.slack.shape[0]

    @property
    def world_index(self) -> slice:
        """Where the world parameters sit in p (at its end)."""
        return slice(self.n_p - self.keepout.n_world, self.n_p)

    @property
    def u_prev_index(self) -> slice:
        """Where u(k−1) sits in p."""
        end = self.n_p - self.keepout.n_world
        return slice(end - self.nu, end)

    @property
    def nlp_lower(self) -> np.ndarray:
        """The lower bounds (lbx) of the NLP's decision vector: −∞, and 0 for the slacks."""
        both = np.concatenate([np.full(self.layout.n_w, -np.inf), np.zeros(self.n_slack)])
        return both[self.nlp_order]

    @property
    def nlp_cost(self) -> ca.SX:
        """The NLP's cost: Σ of squared residuals plus the slacks' price."""
        return self.cost + self.keepout.penalty(self.slack)

    def to_nlp(self, w: np.ndarray, slack: np.ndarray) -> np.ndarray:
        """The NLP's decision vector of a decision vector w and slacks."""
        return np.concatenate([w, slack])[self.nlp_order]

    def from_nlp(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(w, slack) of the NLP's decision vector."""
        both = np.empty_like(x)
        both[self.nlp_order] = x
        return both[: self.layout.n_w], both[self.layout.n_w :]

    @property
    def n_p(self) -> int:
        """Length of the parameter vector."""
        return self.p.shape[0]

    @property
    def cost(self) -> ca.SX:
        """Σ of squared residuals (without the ½)."""
        return ca.sumsqr(self.residual)

    @classmethod
    def build(cls, problem: Problem, integrator: Integrator, substeps: int, terminal_weight: float,
              kind: ModelKind = ModelKind.KINEMATIC, aim: bool = False,
              keepout: KeepOut = KeepOut()) -> "TrackingOcp":
        """The multiple-shooting OCP of ``problem`` on the chosen model and integrator.

        ``aim``: the heading residual aims at the target (a point target with a free heading, :func:`state_residual`).
        ``keepout``: the soft keep-out rows (none by default).
        """
        Np, Nc = problem.horizon.Np, problem.horizon.Nc
        model = OcpModel.build(problem, kind, integrator, substeps)
        nx, nu = model.nx, model.nu
        layout = OcpLayout(Np, Nc, nx, nu)
        weights = OcpWeights.from_problem(problem, terminal_weight, aim)
        F, B, T = model.dynamics, ca.DM(model.bound_matrix), ca.DM(model.to_unicycle)
        w = ca.SX.sym("w", layout.n_w)
        x_hat = ca.SX.sym("x_hat", nx)
        refs = ca.SX.sym("refs", NX, Np + 1)
        u_refs = ca.SX.sym("u_refs", nu, Np)
        u_prev = ca.SX.sym("u_prev", nu)
        world = ca.SX.sym("world", keepout.n_world)
        rows, n_s = keepout.rows, keepout.slack_rows
        slack = ca.SX.sym("s", n_s * Np)
        S = [slack[n_s * j : n_s * (j + 1)] for j in range(Np)]
        E = ca.DM(keepout.expansion)
        x_s, u_s = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
        # The node after the stage is F itself (not the flow at τ = h: the same map, but the very same numbers).
        positions = [model.flow(x_s, u_s, tau)[:2] for tau in keepout.instants(problem.prediction_dt)[:-1]]
        positions.append(F(x_s, u_s)[:2])
        keepout_rows = ca.Function("keepout_rows", [x_s, u_s, world], [keepout.constraint(positions, world)],
                                   ["x", "u", "world"], ["h"])
        X = [w[layout.state_index(j)] for j in range(Np + 1)]
        U = [w[layout.input_index(j)] for j in range(Np)]
        residuals: list = []  # expressions and weighted numbers
        equalities, wheels = [X[0] - x_hat], []
        constraints, kinds = [X[0] - x_hat], [True] * nx
        lower, upper = [0.0] * nx, [0.0] * nx
        limit = problem.limits.wheel_speed
        nlp_pieces: list = []
        previous = u_prev
        for j in range(Np):
            residuals.append(state_residual(X[j], refs[:, j], weights.state, weights.aim))
            residuals.append(weights.inputs * ca.mtimes(T, U[j] - u_refs[:, j]))
            x_next = F(X[j], U[j])
            equalities.append(x_next - X[j + 1])
            # fatrop's structure detection wants the gap as X_{j+1} − F(X_j, U_j), before the stage's path rows.
            constraints.append(X[j + 1] - x_next)
            kinds += [True] * nx
            lower += [0.0] * nx
            upper += [0.0] * nx
            nlp_pieces.append(X[j])
            if j <= Nc:
                if np.any(weights.increments):
                    residuals.append(weights.increments * ca.mtimes(T, U[j] - previous))
                    previous = U[j]
                wheels.append(ca.mtimes(B, U[j]))
                constraints.append(wheels[-1])
                kinds += [False] * NU
                lower += [-limit] * NU
                upper += [limit] * NU
                nlp_pieces.append(U[j])
            if rows:
                # The node after the stage, on the stage's own prediction: rows of this stage's X_j and U_j only.
                constraints.append(keepout_rows(X[j], U[j], world) + ca.mtimes(E, S[j]))
                kinds += [False] * rows
                lower += [0.0] * rows
                upper += [math.inf] * rows
                nlp_pieces.append(S[j])
        residuals.append(weights.terminal * state_residual(X[Np], refs[:, Np], weights.state, weights.aim))
        nlp_pieces.append(X[Np])
        p = ca.vertcat(x_hat, ca.vec(refs), ca.vec(u_refs), u_prev, world)
        # Where each piece of the NLP's vector sits in vertcat(w, slack): the same symbols, reordered.
        both, nlp_x = ca.vertcat(w, slack), ca.vertcat(*nlp_pieces)
        order = np.asarray(ca.Function("order", [both], [nlp_x])(np.arange(both.shape[0]))).ravel().astype(int)
        return cls(layout, model, w, p, ca.vertcat(*residuals), ca.vertcat(*equalities), ca.vertcat(*wheels),
                   model.bound_matrix, limit, F, ca.vertcat(*constraints), np.array(kinds),
                   weights, keepout, slack, keepout_rows, np.array(lower), np.array(upper), nlp_x, order)

    @property
    def nx(self) -> int:
        """State size of the prediction model."""
        return self.layout.nx

    @property
    def nu(self) -> int:
        """Input size of the prediction model."""
        return self.layout.nu

    def parameters(self, x_hat, reference_poses: np.ndarray, reference_inputs: np.ndarray, u_prev,
                   world: np.ndarray | None = None) -> np.ndarray:
        """Numeric p from the state, reference poses (Np+1, 3), reference inputs (Np, nu), u(k−1) and the world.

        ``world``: :meth:`.keepout.KeepOut.world_values` (required when the OCP has keep-out rows).
        """
        world = np.zeros(0) if world is None else np.asarray(world, float)
        if world.size != self.keepout.n_world:
            raise ValueError(f"parameters: the world has {world.size} values, the OCP takes {self.keepout.n_world}")
        return np.concatenate([np.asarray(x_hat, float), reference_poses.ravel(), reference_inputs.ravel(),
                               np.asarray(u_prev, float), world])
