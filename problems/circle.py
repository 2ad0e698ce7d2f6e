"""Beyond the thesis: a 0.2 m circle at 0.05 m/s with the thesis's MPC settings."""

import math

from nmpc_khepera import thesis
from nmpc_khepera.problem import Horizon, Problem, Weights
from nmpc_khepera.references import Circle

PROBLEM = Problem(
    name="circle",
    description="circle of radius 0.2 m at 0.05 m/s, counter-clockwise from (0.2, 0); Np=10, Nc=9, Q=100",
    reference=Circle(radius=0.2, speed=0.05),
    x0=(0.23, -0.02, math.pi / 2),  # 30 mm outside the circle, 20 mm behind, heading along it
    dt=thesis.SAMPLE_TIME_S,
    steps=3000,  # 30 s: 60 % of a lap
    u0=thesis.INITIAL_INPUT,
    horizon=Horizon(Np=10, Nc=9),
    weights=Weights(Q=thesis.q_case("B", 10), Lambda=thesis.lambda_to_si(thesis.LAMBDA_THESIS)),
)
