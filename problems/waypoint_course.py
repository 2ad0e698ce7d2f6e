"""Beyond the thesis: a course through six waypoints in a walled arena, around two posts that stand on the path."""

from nmpc_khepera import thesis
from nmpc_khepera.problem import Horizon, Limits, Problem, Weights
from nmpc_khepera.references import Waypoints
from nmpc_khepera.world import Arena, Obstacle

#: An S-shaped course over 0.6 m × 0.4 m, 0.75 m long (curvature ≤ 6 /m), about 16.5 s at 0.05 m/s.
COURSE = Waypoints(points=((0.0, 0.0), (0.15, 0.05), (0.30, 0.15), (0.40, 0.30), (0.55, 0.38), (0.60, 0.40)),
                   speed=0.05)

PROBLEM = Problem(
    name="waypoint_course",
    description=("six waypoints over 0.6 x 0.4 m at 0.05 m/s, from rest to rest, in a walled arena, around two "
                 "posts standing on the path; dt=0.1 s; lmpc-qp: Np=20, Nc=19, Q=100 (converted)"),
    reference=COURSE,
    x0=(*COURSE.points[0], float(COURSE.pose(0.0)[0, 2])),  # on the first point, along the first tangent
    dt=0.1,
    steps=220,  # 22 s: the course, then 5 s at rest on the last point
    u0=thesis.INITIAL_INPUT,
    # lmpc-qp's (the nonlinear MPCs bring their own, the same 20 × 0.1 s): 2 s ahead, 10 cm at cruising speed,
    # enough to see a post and go round it.
    horizon=Horizon(Np=20, Nc=19),
    weights=Weights(Q=thesis.q_case("B", 20), Lambda=thesis.lambda_to_si(thesis.LAMBDA_THESIS)),
    # 15 cm/s per wheel (ω ≤ 5.7 rad/s), three times the path's speed: room for the detours, while a step of the
    # 120 ms twin (integer wheel speeds) stays small beside a post. At the actuator's 1 m/s the NMPCs sprinted
    # and spun in place (|ω| up to 38 rad/s) at the first post, touched it and diverged.
    limits=Limits(wheel_speed=0.15),
    # 8 cm between the path and every wall: room for the detours (at most 4.5 cm) beside a body of 2.75 cm.
    arena=Arena(-0.08, 0.68, -0.08, 0.48),
    # Each post's centre is 8 mm off the path: following the path would drive into it, so the keep-out
    # constraints must act. The first stands left of the path (the robot passes right), the second right.
    obstacles=(Obstacle(0.225, 0.10, 0.02), Obstacle(0.42, 0.305, 0.015)),
)
