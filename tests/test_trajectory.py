import numpy as np

from nmpc_khepera.loop import run
from nmpc_khepera.problem import apply_overrides, load_problem
from nmpc_khepera.trajectory import COLUMNS, Trajectory

DESIGN_COLUMNS = "t,x,y,theta,x_ref,y_ref,theta_ref,v,omega,v_left,v_right,solve_time_s,status".split(",")


def test_csv_columns_and_round_trip(tmp_path):
    trajectory, _ = run(apply_overrides(load_problem("sine"), ["steps=30"]), "lmpc-thetaref")
    path = tmp_path / "trajectory.csv"
    trajectory.write_csv(path)
    header = path.read_text().splitlines()[0].split(",")
    assert header[: len(DESIGN_COLUMNS)] == DESIGN_COLUMNS
    assert "iterations" in header and tuple(header) == COLUMNS
    assert len(path.read_text().splitlines()) == 32  # header + rows k = 0 … 30
    back = Trajectory.read_csv(path)
    np.testing.assert_allclose(back.pose, trajectory.pose, rtol=1e-11, atol=1e-14)
    assert list(back.status) == list(trajectory.status)


def test_estimation_columns_on_the_twin(tmp_path):
    from nmpc_khepera.controllers import configure

    problem = configure(load_problem("sine"), "lmpc-thetaref", ["plant=khepera", "steps=20"])
    trajectory, _ = run(problem, "lmpc-thetaref")
    path = tmp_path / "t.csv"
    trajectory.write_csv(path)
    header = path.read_text().splitlines()[0].split(",")
    assert header[-6:] == ["x_meas", "y_meas", "theta_meas", "x_est", "y_est", "theta_est"]
    back = Trajectory.read_csv(path)
    np.testing.assert_allclose(back.estimated, trajectory.estimated, rtol=1e-10, equal_nan=True)
