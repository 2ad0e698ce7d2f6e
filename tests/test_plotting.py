import matplotlib.pyplot as plt

from nmpc_khepera.loop import run
from nmpc_khepera.plotting import FIGURES, errors_figure, inputs_figure, path_figure, plot_all
from nmpc_khepera.problem import apply_overrides, load_problem


def runs():
    trajectory, _ = run(apply_overrides(load_problem("sine"), ["steps=50"]), "lmpc-thetaref")
    return [("a", trajectory), ("b", trajectory)]


def test_figures_have_units_legends_and_reference():
    data = runs()
    fig = path_figure(data)
    (ax,) = fig.axes
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("x [m]", "y [m]")
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels[:4] == ["reference", "reference end", "a", "b"] and "start" in labels and "end" in labels
    fig = errors_figure(data, log_time=True)
    assert [a.get_ylabel() for a in fig.axes] == ["x − x_ref [mm]", "y − y_ref [mm]", "θ − θ_ref [rad]"]
    assert fig.axes[-1].get_xlabel().startswith("t [s]") and fig.axes[-1].get_xscale() == "symlog"
    fig = inputs_figure(data, wheel_limit=0.5)
    assert [a.get_ylabel() for a in fig.axes] == ["v [m/s]", "ω [rad/s]", "max(|V_l|, |V_r|) [m/s]"]
    assert "reference" in [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert "wheel-speed limit" in [t.get_text() for t in fig.axes[2].get_legend().get_texts()]
    # Overlaid runs differ in line style, so one cannot hide the other.
    styles = [line.get_linestyle() for line in path_figure(data).axes[0].get_lines()[2:4]]
    assert styles[0] != styles[1]
    plt.close("all")


def test_plot_all_writes_pngs(tmp_path):
    paths = plot_all(runs(), tmp_path, "title")
    assert [p.name for p in paths] == list(FIGURES)
    for path in paths:
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
