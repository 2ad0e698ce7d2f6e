import csv

import pytest

from nmpc_khepera.controllers import CONSTRAINED, CONTROLLERS
from nmpc_khepera.demo import run_demo
from nmpc_khepera.errors import ProblemError
from nmpc_khepera.problem import list_problems


def test_demo_writes_every_run_and_the_summary(tmp_path, capsys):
    summary = run_demo(tmp_path / "out", steps=30, workers=2)  # both cores: the longest test
    out = tmp_path / "out"
    rows = {(row["group"], row["controller"]): row for row in csv.DictReader(open(out / "all_controllers" /
                                                                                   "results.csv"))}
    problems = list_problems()
    assert {"waypoint_course", "sine_obstacle"} <= {problem.name for problem in problems}
    for problem in problems:
        folder = out / "all_controllers" / problem.name
        assert (folder / "path.png").is_file()
        point = problem.reference.kind == "point"
        for controller in CONTROLLERS:
            # A θ_ref MPC or a trajectory tracker at a point target is a row, not a run; so is a controller
            # without constraints facing obstacles.
            refused = (point and controller in ("lmpc-thetaref", "lmpc-du", "lmpc-offset-free", "lmpc-qp",
                                                "kanayama", "dfl")) or (bool(problem.obstacles)
                                                                         and controller not in CONSTRAINED)
            assert (rows[problem.name, controller]["outcome"] == "not_applicable") == refused, (problem, controller)
            assert (folder / f"{controller}.csv").is_file() != refused
        assert f"## {problem.name}" in summary
    assert (out / "sweep-thesis_mpc" / "table5_x_axis" / "errors.png").is_file()
    assert (out / "sweep-mpc_mismatch" / "results.csv").is_file()
    assert (out / "sweep-wheel_pi_low_speed" / "results.csv").is_file()
    assert (out / "vision" / "thesis-0.png").is_file() and "| blobs |" in summary
    assert (out / "summary.md").read_text().startswith(summary)
    # The headline compares each family as it is meant to be used: lmpc-thetameas at the point target.
    report = (out / "report.md").read_text()
    assert "## Point targets" in report and "## Trajectories" in report and "| lmpc-thetameas |" in report
    assert "](report/point_summary.png)" in report and (out / "report" / "trajectory_summary.png").is_file()
    # The constrained controllers on the waypoint course, with a report of their own that has the obstacle columns.
    obstacles = (out / "obstacles" / "report.md").read_text()
    assert "| min clearance [mm] |" in obstacles and "### Obstacles" in obstacles
    assert "](report/group_00/path.png)" in obstacles and (out / "obstacles" / "report" / "group_00" / "path.png").is_file()
    assert {row["controller"] for row in csv.DictReader(open(out / "obstacles" / "results.csv"))} <= set(CONSTRAINED)
    assert summary in capsys.readouterr().out


@pytest.mark.parametrize("mine", ["report/notes.txt", "summary.md"])
def test_demo_refuses_to_write_over_a_users_files_before_running(tmp_path, mine):
    out = tmp_path / "out"
    (out / mine).parent.mkdir(parents=True, exist_ok=True)
    (out / mine).write_text("my own notes")
    (out / "keep.txt").write_text("also mine")
    with pytest.raises(ProblemError, match="--out"):
        run_demo(out, steps=30, workers=1)
    assert (out / mine).read_text() == "my own notes" and (out / "keep.txt").read_text() == "also mine"
    assert sorted(p.name for p in out.iterdir()) == sorted({mine.split("/")[0], "keep.txt"})
