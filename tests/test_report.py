import re
from types import SimpleNamespace

import matplotlib.pyplot as plt
import numpy as np

from nmpc_khepera.report import conclusions, group_table, holds_own_lines, summary_figure, write_report
from nmpc_khepera.sweep import Experiment, RunSpec, run_experiment

POINT_TWIN = ("plant=khepera", "steps=30", "x0=0.3,0.3,0.7")


def test_report_cells_all_come_from_the_runs(tmp_path):
    runs = tuple(RunSpec(f"{name} s{seed}", "point_to_point", name,
                         (*POINT_TWIN, *(("controller.time_base=sampled",) if name == "ebcuf-c" else ())),
                         "point / twin", seed)
                 for name in ("lmpc-thetameas", "ebcuf-c", "kanayama") for seed in (0, 1, 2))
    runs += tuple(RunSpec(f"{name} s0", "sine", name, ("steps=30",), "sine / ideal")
                  for name in ("lmpc-thetaref", "kanayama"))
    experiment = Experiment("tiny", "a tiny grid", runs)
    results = run_experiment(experiment, progress=False)
    text = write_report(experiment, results, tmp_path)
    assert (tmp_path / "report.md").read_text() == text
    for name in ("error_boxplot.png", "solve_times.png", "point_summary.png", "trajectory_summary.png"):
        assert (tmp_path / name).read_bytes()[:4] == b"\x89PNG", name
    # One section per task type, each group under its own.
    assert text.index("## Point targets") < text.index("### point / twin") < text.index("## Trajectories") \
        < text.index("### sine / ideal")
    # kanayama refuses the point target: three not-applicable runs, no numbers.
    row = next(line for line in text.splitlines() if line.startswith("| kanayama | 3 |"))
    assert row.split(" | ")[2:7] == ["0", "0", "0", "0", "3"] and row.count("—") == 8
    final = np.array([r.metrics["final_position_error_m"] for r in results if r.spec.controller == "ebcuf-c"]) * 1e3
    row = next(line for line in text.splitlines() if line.startswith("| ebcuf-c |"))
    assert f"{final.mean():.2f} ± {final.std(ddof=1):.2f} (n=3)" in row
    tail = next(r.metrics["rms_position_error_tail_m"] for r in results if r.spec.label == "kanayama s0"
                and r.spec.group == "sine / ideal")
    assert f"| kanayama | 1 | 0 | 1 | 0 | 0 | 0 | {tail * 1e3:.2f} (n=1) |" in text
    # The conclusions' numbers are the runs' own.
    finals = {name: np.mean([r.metrics["final_position_error_m"] for r in results if r.spec.controller == name
                             and r.spec.group == "point / twin"]) for name in ("lmpc-thetameas", "ebcuf-c")}
    best = min(finals, key=finals.get)
    assert f"lowest final error {best} ({finals[best] * 1e3:.2f} mm)" in text
    rows = [line for line in text.splitlines() if line.startswith("| ") and not line.startswith("| controller")]
    cells = [c.strip() for line in rows for c in line.strip("|").split("|")[7:]]
    assert cells and all(re.fullmatch(r"[-\d.]+( ± [-\d.]+)? \(n=\d+\)|—", c) for c in cells)


def runs(*values, key="rms_position_error_tail_m", dt=0.1, outcome="tracking", **extra):
    return [SimpleNamespace(metrics={key: v * 1e-3, "dt": dt, "outcome": outcome, **extra}, trajectory=None,
                            reference_kind="sine") for v in values]


def test_conclusions_call_a_tie_within_one_standard_deviation():
    groups = {"g / p": {"a": runs(1.0, 1.5, 0.5), "b": runs(1.2, 1.25, 1.15), "c": runs(5.0, 5.1, 4.9)}}
    line = conclusions(groups).splitlines()[2]
    assert line == ("- g / p: lowest tail RMS error a (1.00 mm), tied within one standard deviation with b; "
                    "highest c (5.00 mm).")
    groups = {"g / p": {"a": runs(1.0, 1.01, 0.99), "b": runs(1.2, 1.21, 1.19)}}
    assert "tied" not in conclusions(groups)


def test_diverged_runs_are_counted_not_averaged():
    by_controller = {"a": runs(1.0, 3.0) + runs(900.0, outcome="diverged")}
    table = group_table(by_controller, "trajectory")
    assert "| a | 3 | 0 | 2 | 1 | 0 | 0 | 2.00 ± 1.41 (n=2) |" in table
    assert "diverged: a (1/3)" in conclusions({"g": by_controller})


def test_where_the_linear_mpc_holds_its_own_is_computed_from_the_numbers():
    # The linear MPC matches the RTI at the long sample time and is far behind at the short one.
    groups = {"long / twin": {"lmpc-thetaref": runs(2.0, dt=0.16), "nmpc-rti": runs(1.8, dt=0.16)},
              "short / twin": {"lmpc-thetaref": runs(9.0, dt=0.02), "nmpc-rti": runs(1.5, dt=0.02)}}
    lines = holds_own_lines(groups)
    assert "in 1 of 2 groups: long / twin." in lines[0]
    assert any("at long sample times (dt ≥ 0.09 s): 1 of 1 group; at short ones: 0 of 1." in line for line in lines)
    assert lines[-1] == ("- In plain words: the linear MPC holds its own at long sample times (trajectories), "
                         "more often than elsewhere.")
    flipped = {"long / twin": {"lmpc-thetaref": runs(9.0, dt=0.16), "nmpc-rti": runs(1.5, dt=0.16)},
               "short / twin": {"lmpc-thetaref": runs(2.0, dt=0.02), "nmpc-rti": runs(1.8, dt=0.02)}}
    assert holds_own_lines(flipped)[-1].startswith("- In plain words: none of")
    assert "### Where the linear MPC holds its own" in conclusions(groups)


def test_summary_figures_have_one_marker_per_controller_and_labelled_axes():
    point = {"p / ideal": {"lmpc-thetameas": [SimpleNamespace(
        metrics={"final_position_error_m": e, "time_to_1mm_s": t, "outcome": "reached"}, trajectory=None,
        reference_kind="point") for e, t in ((1e-3, 2.0), (2e-3, 3.0))],
        "nmpc-rti": [SimpleNamespace(metrics={"final_position_error_m": 5e-3, "time_to_1mm_s": None,
                                              "outcome": "tracking"}, trajectory=None, reference_kind="point")]}}
    fig = summary_figure(point, "point")
    (ax,) = [a for a in fig.axes if a.get_visible()]
    assert ax.get_xlabel().startswith("time to 1 mm [s]") and ax.get_ylabel() == "final position error [mm]"
    markers = [line for line in ax.get_lines() if line.get_marker() not in ("None", "", "|", "_")]
    assert len(markers) == 2 and len({(line.get_color(), line.get_marker()) for line in markers}) == 2
    assert [t.get_text() for t in fig.legends[0].get_texts()] == ["lmpc-thetameas", "nmpc-rti"]
    trajectories = {"s / ideal": {"a": runs(1.0, effort_m2_s=0.2), "b": runs(2.0, effort_m2_s=0.1)}}
    (ax,) = [a for a in summary_figure(trajectories, "trajectory").axes if a.get_visible()]
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("effort [m²/s]", "tail RMS error [mm]")
    assert summary_figure(trajectories, "point") is None
    plt.close("all")


def test_a_group_with_obstacles_gets_clearance_slack_and_finish_columns():
    from nmpc_khepera.world import Obstacle

    def course(clearances, outcome="reached", slack=0.0):
        return [SimpleNamespace(metrics={"rms_position_error_tail_m": 1e-3, "min_clearance_m": c, "max_slack_m": slack,
                                         "time_to_finish_s": 20.0 + i, "outcome": outcome},
                                trajectory=None, reference_kind="waypoints", obstacles=(Obstacle(0.2, 0.1, 0.02),))
                for i, c in enumerate(clearances)]

    posts = {"nmpc": course((0.004, 0.006)), "lmpc-qp": course((-0.001,), "collision", 0.002)}
    table = group_table(posts, "trajectory")
    header = table.splitlines()[0]
    assert header.endswith("| min clearance [mm] | max slack [mm] | time to finish [s] |")
    assert "| nmpc | 2 | 2 | 0 | 0 | 0 | 0 |" in table
    assert table.splitlines()[2].endswith("| 5.00 ± 1.41 (n=2) | 0.00 ± 0.00 (n=2) | 20.50 ± 0.71 (n=2) |")
    assert "| lmpc-qp | 1 | 0 | 0 | 0 | 1 | 0 |" in table and "| -1.00 (n=1) | 2.00 (n=1) | 20.00 (n=1) |" in table
    text = conclusions({"course / ideal": posts})
    assert ("### Obstacles\n\n- course / ideal: smallest clearance to an obstacle per controller (over every run): "
            "nmpc 4.00 mm, lmpc-qp -1.00 mm (1/1 collided).") in text
    # A group without obstacles keeps its table and has no obstacle conclusions.
    plain = {"a": runs(1.0, 2.0)}
    assert "clearance" not in group_table(plain, "trajectory") and "### Obstacles" not in conclusions({"g": plain})
