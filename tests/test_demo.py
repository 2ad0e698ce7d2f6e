from nmpc_khepera.controllers import CONTROLLERS
from nmpc_khepera.demo import run_demo
from nmpc_khepera.problem import list_problems


def test_demo_writes_every_run_and_the_summary(tmp_path, capsys):
    summary = run_demo(tmp_path / "out", steps=30, workers=1)
    out = tmp_path / "out"
    for problem in list_problems():
        folder = out / "all_controllers" / problem.name
        assert (folder / "path.png").is_file()
        for controller in CONTROLLERS:
            assert (folder / f"{controller}.csv").is_file()
        assert f"## {problem.name}" in summary
    assert (out / "sweep-thesis_mpc" / "table5_x_axis" / "errors.png").is_file()
    assert (out / "sweep-mpc_mismatch" / "results.csv").is_file()
    assert (out / "sweep-wheel_pi_low_speed" / "results.csv").is_file()
    assert (out / "vision" / "thesis-0.png").is_file() and "| blobs |" in summary
    assert (out / "summary.md").read_text() == summary
    assert summary in capsys.readouterr().out
