"""Beyond the thesis: the thesis's sine (problems/sine.py) with a post on the path at t = 5 s, over 20 s."""

from nmpc_khepera import thesis
from nmpc_khepera.problem import Horizon, Limits, Problem, Weights
from nmpc_khepera.references import Sine
from nmpc_khepera.world import Obstacle

PROBLEM = Problem(
    name="sine_obstacle",
    description=("the thesis sine from (60 mm, 40 mm, pi/4) with a post of radius 15 mm on the path at t=5 s, 20 s; "
                 "dt=0.1 s; lmpc-qp: Np=20, Nc=19, Q=100 (converted)"),
    reference=Sine(),  # x = 0.05 t, y = (0.25/pi) sin(2 pi t / 10): through (0.25, 0) at t = 5 s, heading -pi/4
    x0=thesis.INITIAL_STATES["A"],  # (60 mm, 40 mm, pi/4)
    # 0.1 s, not the thesis's 10 ms: the nonlinear MPCs' own step (they look 20 × 0.1 s ahead, controllers/
    # __init__.py's nmpc_adapt), and lmpc-qp's Np = 20 then looks as far: 14 cm, enough to see the post and go round.
    dt=0.1,
    steps=200,  # 20 s: the post is passed by about 7 s, the second half shows the rejoined path
    u0=thesis.INITIAL_INPUT,
    horizon=Horizon(Np=20, Nc=19),  # lmpc-qp's; the nonlinear MPCs bring their own
    weights=Weights(Q=thesis.q_case("B", 20), Lambda=thesis.lambda_to_si(thesis.LAMBDA_THESIS)),
    # 15 cm/s per wheel (ω ≤ 5.7 rad/s), about twice the sine's fastest wheel: room for the detour, while a step
    # of the 120 ms twin (integer wheel speeds) stays small beside the post. At the actuator's 1 m/s the NMPCs sprinted
    # and spun in place (|ω| up to 38 rad/s) at the post, touched it and diverged.
    limits=Limits(wheel_speed=0.15),
    # 2.8 mm left of the path (its normal at t = 5 s is (1, 1)/sqrt 2): the side to pass on is not a tie.
    obstacles=(Obstacle(0.25, 0.004, 0.015),),
)
