import re

import numpy as np

from nmpc_khepera.report import write_report
from nmpc_khepera.sweep import Experiment, RunSpec, run_experiment


def test_report_cells_all_come_from_the_runs(tmp_path):
    runs = tuple(RunSpec(f"{name} s{seed}", "point_to_point", name,
                         ("plant=khepera", "steps=30", "x0=0.3,0.3,0.7"), "point / twin", seed)
                 for name in ("lmpc-thetameas", "kanayama") for seed in (0, 1, 2))
    experiment = Experiment("tiny", "a tiny grid", runs)
    results = run_experiment(experiment, progress=False)
    text = write_report(experiment, results, tmp_path)
    assert (tmp_path / "report.md").read_text() == text
    assert (tmp_path / "rms_boxplot.png").is_file() and (tmp_path / "solve_times.png").is_file()
    rms = np.array([r.metrics["rms_position_error_m"] for r in results if r.spec.controller == "kanayama"]) * 1e3
    expected = f"{rms.mean():.2f} ± {rms.std(ddof=1):.2f}"
    row = next(line for line in text.splitlines() if line.startswith("| kanayama |"))
    assert expected in row and "| 3 |" in row
    # Every number in the tables and conclusions is one of the runs' (or a mean/std of them): the
    # report's only numbers come from these metrics, so recomputing the conclusion's figures must match.
    means = {}
    for name in ("lmpc-thetameas", "kanayama"):
        means[name] = np.mean([r.metrics["rms_position_error_m"] for r in results if r.spec.controller == name])
    best = min(means, key=means.get)
    assert f"lowest mean RMS error {best} ({means[best] * 1e3:.2f} mm)" in text
    rows = [line for line in text.splitlines() if line.startswith("| ") and not line.startswith("| controller")]
    cells = [c.strip() for line in rows for c in line.strip("|").split("|")[2:]]
    assert len(cells) == 2 * 8
    assert all(re.fullmatch(r"[-\d.]+( ± [-\d.]+)?|∞|[-\d.]+ \(\d+ ∞\)", c) for c in cells)


def test_conclusions_call_a_tie_within_one_standard_deviation():
    from types import SimpleNamespace

    from nmpc_khepera.report import conclusions

    def runs(*errors_mm):
        return [SimpleNamespace(metrics={"rms_position_error_m": e * 1e-3}) for e in errors_mm]

    groups = {"g / p": {"a": runs(1.0, 1.5, 0.5), "b": runs(1.2, 1.25, 1.15), "c": runs(5.0, 5.1, 4.9)}}
    line = conclusions(groups).splitlines()[0]
    assert line == ("- g / p: lowest mean RMS error a (1.00 mm), tied within one standard deviation with b; "
                    "highest c (5.00 mm).")
    groups = {"g / p": {"a": runs(1.0, 1.01, 0.99), "b": runs(1.2, 1.21, 1.19)}}
    assert "tied" not in conclusions(groups)
