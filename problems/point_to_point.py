"""Thesis §8: point-to-point to (450 mm, 450 mm) at Ts = 120 ms, Np = 6, Nc = 5, Q = 100 (Table 16 case A)."""

from nmpc_khepera import thesis
from nmpc_khepera.problem import Horizon, Problem, Weights
from nmpc_khepera.references import Point

PROBLEM = Problem(
    name="point_to_point",
    description="thesis §8: drive to (0.45, 0.45) m from (60 mm, 40 mm, pi/4), Ts=120 ms, Np=6, Nc=5, Q=100",
    reference=Point(x=0.45, y=0.45),  # target (450 mm, 450 mm)
    x0=thesis.INITIAL_STATES["A"],  # (60 mm, 40 mm, pi/4)
    dt=0.12,  # Ts = 120 ms in the MPC experiments
    steps=500,  # 60 s
    u0=thesis.INITIAL_INPUT,
    horizon=Horizon(Np=6, Nc=5),
    weights=Weights(Q=thesis.q_case("B", 6), Lambda=thesis.lambda_to_si(thesis.LAMBDA_THESIS)),
)
