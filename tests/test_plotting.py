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


def drawn_lines(ax):
    """The lines of an axes drawn as lines (markers only, e.g. start and end, are not lines)."""
    return [line for line in ax.get_lines() if line.get_linestyle() not in ("None", "", " ")]


def look(line):
    """Colour and full dash pattern: ``get_linestyle`` says "--" for every custom dash."""
    from matplotlib.colors import to_hex

    return to_hex(line.get_color()), line.get_linestyle(), repr(getattr(line, "_unscaled_dash_pattern", None))


def assert_readable(fig):
    for ax in fig.axes:
        lines = drawn_lines(ax)
        assert len(lines) <= 8, (ax.get_title(), len(lines))
        looks = [look(line) for line in lines]
        assert len(set(looks)) == len(looks), (ax.get_title(), looks)


def test_many_runs_become_small_multiples_by_family_with_distinct_looks():
    from nmpc_khepera.controllers import CONTROLLERS
    from nmpc_khepera.plotting import RUNS_PER_PANEL, panels

    trajectory, _ = run(apply_overrides(load_problem("sine"), ["steps=20"]), "lmpc-thetaref")
    data = [(name, trajectory) for name in CONTROLLERS] + [(f"lmpc-du s{seed}", trajectory) for seed in range(6)]
    split = panels(data)
    assert [title for title, _ in split][:2] == ["linear MPC (1/2)", "linear MPC (2/2)"]
    assert {"nonlinear MPC", "flatness / EBCUF", "baselines"} <= {title for title, _ in split}
    assert all(len(members) <= RUNS_PER_PANEL for _, members in split)
    assert sorted(label for _, members in split for label, _ in members) == sorted(label for label, _ in data)
    fig = path_figure(data, "many")
    assert len(fig.axes) == len(split)
    for ax in fig.axes:
        labels = [t.get_text() for t in ax.get_legend().get_texts()]
        assert labels[:2] == ["reference", "reference end"]  # the reference and the target in every panel
        assert (ax.get_xlabel(), ax.get_ylabel()) == ("x [m]", "y [m]")
    assert_readable(fig)
    for figure in (errors_figure(data), inputs_figure(data, wheel_limit=0.5)):
        assert len(figure.axes) == 3 * len(split)
        assert all(ax.get_ylabel().endswith("]") for ax in figure.axes)
        assert_readable(figure)
    plt.close("all")


def test_a_few_runs_share_one_panel_each_in_its_own_colour_and_style():
    trajectory, _ = run(apply_overrides(load_problem("sine"), ["steps=20"]), "lmpc-thetaref")
    data = [(f"run {i}", trajectory) for i in range(7)]  # labels of no controller: one panel while they fit
    for figure in (path_figure(data), errors_figure(data), inputs_figure(data, wheel_limit=0.5)):
        assert_readable(figure)
    (ax,) = path_figure(data).axes
    assert len(drawn_lines(ax)) == 8  # seven runs and the reference
    assert len(path_figure(data * 2).axes) == 2  # fourteen: two panels of the other runs
    plt.close("all")


def test_path_figures_draw_the_arena_and_each_obstacle_with_its_clearance_under_the_paths():
    from matplotlib.patches import Circle, Rectangle

    from nmpc_khepera.world import BODY_RADIUS_M, Arena, Obstacle

    data = runs()
    posts = (Obstacle(0.1, 0.02, 0.02), Obstacle(0.2, -0.03, 0.01))
    (ax,) = path_figure(data, arena=Arena(-0.1, 0.6, -0.2, 0.2), obstacles=posts).axes
    circles = [p for p in ax.patches if isinstance(p, Circle)]
    filled = [c for c in circles if c.get_fill()]
    dashed = [c for c in circles if not c.get_fill()]
    assert [(c.center, c.radius) for c in filled] == [((p.x, p.y), p.radius) for p in posts]
    assert [(c.center, c.radius) for c in dashed] == [((p.x, p.y), p.radius + BODY_RADIUS_M) for p in posts]
    assert all(c.get_linestyle() == "--" for c in dashed)
    (box,) = [p for p in ax.patches if isinstance(p, Rectangle) and p.get_label() == "arena walls"]
    assert (box.get_x(), box.get_y(), box.get_width(), box.get_height()) == (-0.1, -0.2, 0.7, 0.4)
    assert max(p.get_zorder() for p in ax.patches) < min(line.get_zorder() for line in ax.get_lines())
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels.count("obstacle") == 1 and labels.count("body clearance") == 1 and "arena walls" in labels
    (plain,) = path_figure(data).axes
    assert not [p for p in plain.patches if isinstance(p, Circle)]  # no world given: none drawn
    plt.close("all")
