"""Thesis §9: EBCUF to (450 mm, 450 mm) sampled at Ts = 160 ms, estimator integrated by Euler."""

from nmpc_khepera.problem import Problem
from nmpc_khepera.references import Point

PROBLEM = Problem(
    name="ebcuf_experiment",
    description="thesis §9: EBCUF to (0.45, 0.45) m from the origin, sampled at Ts=160 ms (Euler), Kp=5, poles -2",
    reference=Point(x=0.45, y=0.45),  # target (450 mm, 450 mm)
    x0=(0.0, 0.0, 0.0),
    dt=0.16,  # Ts = 160 ms
    steps=250,  # 40 s
    controller={"Kp": 5.0, "kx_poles": (-2.0, -2.0), "lx_poles": (-2.0, -2.0),  # §9.1: only poles near -2…-3 worked
                "ky_poles": (-2.0, -2.0), "ly_poles": (-2.0, -2.0), "time_base": "sampled"},
)
