"""Keep-out constraints compared: the NMPCs and the QP linear MPC around posts, on the ideal plant and the twin.

``nmpc`` (IPOPT), ``nmpc-rti``, ``nmpc-dyn`` and ``lmpc-qp`` (the obstacles
linearised as half-planes) on the two obstacle problems: the waypoint course
(two posts standing on the path, an arena) and the thesis's sine with a post
on it. Each starts from three poses near the problem's own (all clear of the
posts), on the ideal plant (deterministic: one seed) and on the 120 ms twin
(3 seeds of camera noise). Every run records the smallest clearance to an
obstacle (``min_clearance_m``), the tracking errors, the largest keep-out
slack used (``max_slack_m``), the solve times and, on the course, the time to
finish at rest on the last waypoint (``time_to_finish_s``).

Run with ``nmpc-khepera sweep obstacles --workers 2 --report``: it writes
``out/sweep-obstacles/report.md``, whose "Obstacles" conclusions give every
controller's closest approach over all its runs. ``make demo`` runs
``REDUCED``. Groups are (problem, start pose, plant), labels "controller sSEED".
"""

from typing import Any

from nmpc_khepera.problem import PlantKind, load_problem
from nmpc_khepera.sweep import Experiment, RunSpec, main

#: The controllers that hold constraints (the registry's ``CONSTRAINED``); the others refuse obstacles.
CONTROLLERS = ("nmpc", "nmpc-rti", "nmpc-dyn", "lmpc-qp")
PROBLEMS = ("waypoint_course", "sine_obstacle")
#: (name, offset (dx, dy, dθ) from the problem's x0 in m, m, rad): on it, behind and left, ahead and right.
START_POSES: tuple[tuple[str, tuple[float, float, float]], ...] = (
    ("start A", (0.0, 0.0, 0.0)),
    ("start B", (-0.02, 0.015, 0.3)),
    ("start C", (0.015, -0.02, -0.3)),
)
#: (name, changes, sample time or None for the problem's own).
PLANTS: tuple[tuple[str, dict[str, Any], float | None], ...] = (
    ("ideal", {"plant": PlantKind.IDEAL, "ideal.saturate": True}, None),
    ("twin_120ms", {"plant": PlantKind.KHEPERA}, 0.12),
)
SEEDS = (0, 1, 2)


def grid(controllers=CONTROLLERS, problems=PROBLEMS, poses=START_POSES, plants=PLANTS, seeds=SEEDS,
         duration=None) -> tuple[RunSpec, ...]:
    """The runs: every controller × problem × start pose × plant × seed (one seed on the deterministic ideal plant).

    ``duration`` (s) shortens every run; by default each runs as long as its problem.
    """
    runs = []
    for problem_name in problems:
        base = load_problem(problem_name)
        for pose, offset in poses:
            x0 = tuple(start + delta for start, delta in zip(base.x0, offset))
            for plant, plant_changes, ts in plants:
                dt = ts or base.dt
                steps = max(int(round((duration or base.duration) / dt)), 1)
                changes = {**plant_changes, "dt": dt, "steps": steps, "x0": x0}
                for name in controllers:
                    for seed in (seeds if plant != "ideal" else seeds[:1]):
                        runs.append(RunSpec(f"{name} s{seed}", problem_name, name, changes,
                                            f"{problem_name}, {pose} / {plant}", seed))
    return tuple(runs)


EXPERIMENT = Experiment(
    name="obstacles",
    description=("keep-out constraints: nmpc, nmpc-rti, nmpc-dyn and lmpc-qp on the waypoint course and the sine "
                 "with a post, 3 start poses, ideal plant and 120 ms twin (3 seeds)"),
    runs=grid(),
)

#: ``make demo``'s part: the two RTIs on the course from its own start, ideal plant and twin, 1 seed (4 runs;
#: the demo's controller grid runs every controller on the course's ideal plant besides).
REDUCED = Experiment(
    name="obstacles_reduced",
    description="reduced obstacle comparison for the demo: the RTIs on the waypoint course, ideal plant and 120 ms "
                "twin, 1 seed",
    runs=grid(controllers=("nmpc-rti", "nmpc-dyn"), problems=PROBLEMS[:1], poses=START_POSES[:1], seeds=SEEDS[:1]),
)

if __name__ == "__main__":
    raise SystemExit(main(EXPERIMENT))
