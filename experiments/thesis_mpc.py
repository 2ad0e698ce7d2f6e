"""Thesis §6, Tables 2–6: the linear MPC's Q cases, horizon cases and initial conditions.

Run with ``nmpc-khepera sweep thesis_mpc [--workers N]`` or ``python experiments/thesis_mpc.py``.
Every variant is an override of a built-in problem, with the thesis's weights
converted to SI (``nmpc_khepera.thesis``).
"""

from nmpc_khepera import thesis
from nmpc_khepera.sweep import Experiment, RunSpec, main

CONTROLLER = "lmpc-thetaref"


def _vector(values) -> str:
    return ",".join(f"{v:.17g}" for v in values)


def _horizon(Np: int, Nc: int) -> tuple[str, ...]:
    return (f"horizon.Np={Np}", f"horizon.Nc={Nc}")


def _q(case: str, Np: int) -> str:
    return f"weights.Q={_vector(thesis.q_case(case, Np))}"


def _runs():
    # Table 2: sine, Np = 6, Nc = 5, x0 case A, Q cases A–E.
    for case in thesis.Q_CASES:
        yield RunSpec(f"Q case {case}", "sine", CONTROLLER, (*_horizon(6, 5), _q(case, 6)), "table2_q_cases")
    # Table 3: sine, Q = 100, (Np, Nc) cases A–D.
    for case, (Np, Nc) in thesis.HORIZON_CASES.items():
        yield RunSpec(f"case {case}: Np={Np}, Nc={Nc}", "sine", CONTROLLER, (*_horizon(Np, Nc), _q("B", Np)),
                      "table3_horizons")
    # Tables 4–6: the four initial states on the sine, x-axis and y-axis references.
    settings = {"table4_sine": ("sine", 10, 9, "C"), "table5_x_axis": ("x_axis", 10, 9, "C"),
                "table6_y_axis": ("y_axis", 6, 5, "B")}
    for group, (problem, Np, Nc, q_case) in settings.items():
        for case, x0 in thesis.INITIAL_STATES.items():
            yield RunSpec(f"x0 case {case}", problem, CONTROLLER, (*_horizon(Np, Nc), _q(q_case, Np),
                                                                  f"x0={_vector(x0)}"), group)


EXPERIMENT = Experiment(
    name="thesis_mpc",
    description="thesis Tables 2-6: Q cases, horizon cases and initial conditions (lmpc-thetaref)",
    runs=tuple(_runs()),
    log_time_groups=("table4_sine", "table5_x_axis", "table6_y_axis"),
)

if __name__ == "__main__":
    raise SystemExit(main(EXPERIMENT))
