"""Beyond the thesis: a figure-eight (0.2 m × 0.1 m, 30 s period) with the thesis's MPC settings."""

from nmpc_khepera import thesis
from nmpc_khepera.problem import Horizon, Problem, Weights
from nmpc_khepera.references import FigureEight

PROBLEM = Problem(
    name="figure_eight",
    description="figure-eight x=0.2 sin(2 pi t/30), y=0.1 sin(4 pi t/30), one period; Np=10, Nc=9, Q=100",
    reference=FigureEight(ax=0.2, ay=0.1, period=30.0),
    x0=(-0.02, 0.02, 0.0),  # 20 mm off the start, heading 45 degrees off the reference
    dt=thesis.SAMPLE_TIME_S,
    steps=3000,  # one period
    u0=thesis.INITIAL_INPUT,
    horizon=Horizon(Np=10, Nc=9),
    weights=Weights(Q=thesis.q_case("B", 10), Lambda=thesis.lambda_to_si(thesis.LAMBDA_THESIS)),
)
