"""Linear vs nonlinear MPC vs flatness vs classical baselines, on the ideal plant and the Khepera twin.

``nmpc-dyn`` (the RTI on the dynamic model, with the default motors: 30 ms
lags) runs beside ``nmpc-rti``; on the ideal plant its motor model is a
mismatch, on the twin it is the truth.

Run with ``nmpc-khepera sweep linear_vs_nonlinear --workers 2 --report``
(``--dask local`` or ``--dask ADDRESS`` for a cluster): it writes
``out/sweep-linear_vs_nonlinear/report.md``. ``make demo`` runs a reduced grid
(``REDUCED``) and writes ``out/report.md``.

Every cell of the report comes from these runs: groups are (scenario, plant),
labels are "controller sSEED".

Each family is compared as it is meant to be used: θ_ref is undefined at a
point target, so there the linear MPC is ``lmpc-thetameas`` (measured θ with
the §8 on-line trajectory generator); the θ_ref variants and the trajectory
trackers (``kanayama``, ``dfl``) refuse point targets and are written as
``not_applicable`` rows, not run.
"""

from typing import Any

from nmpc_khepera import thesis
from nmpc_khepera.controllers.ebcuf import TimeBase
from nmpc_khepera.problem import PlantKind, load_problem
from nmpc_khepera.sweep import Experiment, RunSpec, main

#: Controllers on every scenario (those refusing a point target are not_applicable rows there);
#: EBCUF case C only on fixed targets, ebcuf-track only on moving ones.
CONTROLLERS = ("lmpc-thetaref", "lmpc-thetameas", "lmpc-du", "lmpc-qp", "nmpc", "nmpc-rti", "nmpc-dyn", "kanayama",
               "dfl")
#: (name, problem, extra changes)
SCENARIOS: tuple[tuple[str, str, dict[str, Any]], ...] = (
    *((f"point_{case}", "point_to_point", {"x0": x0}) for case, x0 in thesis.INITIAL_STATES.items()),
    ("sine", "sine", {}),
    ("circle", "circle", {}),
    ("figure_eight", "figure_eight", {}),
    ("x_axis", "x_axis", {}),
)
#: (name, changes, sample time or None for the problem's own). The ideal plant saturates at the actuator's
#: 127 units, also on the thesis problems (sine, x_axis), whose files turn that off for the thesis tables.
PLANTS: tuple[tuple[str, dict[str, Any], float | None], ...] = (
    ("ideal", {"plant": PlantKind.IDEAL, "ideal.saturate": True}, None),
    ("twin_120ms", {"plant": PlantKind.KHEPERA}, 0.12),
    ("twin_160ms", {"plant": PlantKind.KHEPERA}, 0.16),
    ("twin_20ms", {"plant": PlantKind.KHEPERA}, 0.02),
)
SEEDS = tuple(range(10))


def grid(controllers=CONTROLLERS, scenarios=SCENARIOS, plants=PLANTS, seeds=SEEDS, duration=None) -> tuple:
    """The runs of a comparison grid (``duration`` in s shortens every run)."""
    runs = []
    for scenario, problem_name, extra in scenarios:
        base = load_problem(problem_name)
        point = base.reference.kind == "point"
        names = (*controllers, "ebcuf-c" if point else "ebcuf-track")
        for plant, plant_changes, ts in plants:
            dt = ts or base.dt
            length = duration or base.steps * base.dt
            timing = {"dt": dt, "steps": max(int(round(length / dt)), 1)}
            twin = plant != "ideal"
            for name in names:
                ebcuf_time = {"controller.time_base": TimeBase.SAMPLED} if name.startswith("ebcuf") and twin else {}
                for seed in (seeds if twin else seeds[:1]):  # the ideal plant is deterministic
                    runs.append(RunSpec(f"{name} s{seed}", problem_name, name,
                                        {**plant_changes, **timing, **extra, **ebcuf_time},
                                        f"{scenario} / {plant}", seed))
    return tuple(runs)


EXPERIMENT = Experiment(
    name="linear_vs_nonlinear",
    description="linear MPC family, NMPC, RTI, EBCUF and baselines on the ideal plant and the twin, 10 seeds",
    runs=grid(),
)

#: The headline of ``make demo``: a few controllers, two scenarios, the ideal plant and the 120 ms twin, 3 seeds.
REDUCED = Experiment(
    name="linear_vs_nonlinear_reduced",
    description="reduced comparison for the demo: 2 scenarios, ideal plant and 120 ms twin, 3 seeds",
    runs=grid(controllers=("lmpc-thetaref", "lmpc-thetameas", "nmpc-rti", "nmpc-dyn", "kanayama"),
              scenarios=(SCENARIOS[0], SCENARIOS[5]), plants=PLANTS[:2], seeds=(0, 1, 2), duration=8.0),
)

if __name__ == "__main__":
    raise SystemExit(main(EXPERIMENT))
