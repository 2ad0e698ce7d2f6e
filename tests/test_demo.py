from nmpc_khepera.controllers import CONTROLLERS
from nmpc_khepera.demo import run_demo


def test_demo_writes_every_run_and_the_summary(tmp_path, capsys):
    summary = run_demo(tmp_path / "out", steps=40)
    out = tmp_path / "out"
    for problem in ("sine", "x_axis", "y_axis", "circle", "figure_eight"):
        for controller in CONTROLLERS:
            assert (out / f"{problem}-{controller}" / "trajectory.csv").is_file()
            assert f"| {problem} / {controller} |" in summary
    assert (out / "thesis_table5_x_axis" / "errors.png").is_file()
    assert (out / "thesis_table3_sine" / "summary.md").is_file()
    assert (out / "summary.md").read_text() == summary
    assert summary in capsys.readouterr().out
