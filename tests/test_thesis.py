import dataclasses

import pytest

from nmpc_khepera import thesis
from nmpc_khepera.problem import list_problems, load_problem


def test_weight_conversion_to_si():
    # 1 mm² error weighted 1 equals 1e-6 m² weighted 1e6; θ is unit-free.
    assert thesis.q_to_si((1, 2, 3)) == (1e6, 2e6, 3.0)
    # ω of 1 rad/ms is 1000 rad/s: the weight scales by 1e-6; v (mm/ms = m/s) is unchanged.
    assert thesis.lambda_to_si((1, 1)) == (1.0, 1e-6)


def test_q_cases_of_table_2():
    assert thesis.q_case("A", 6) == (1e6, 1e6, 1.0)
    assert thesis.q_case("C", 6) == (1e10, 1e10, 1e4)
    assert thesis.q_case("E", 6) == (50e6, 1000e6, 10.0)
    d = thesis.q_case("D", 4)
    assert len(d) == 12
    # Horizon step i = 0 … Np−1 weighs 100·(Np − i): nearest 400, last 100.
    assert d[:3] == (400e6, 400e6, 400.0)
    assert d[-3:] == (100e6, 100e6, 100.0)
    with pytest.raises(ValueError, match="Q case"):
        thesis.q_case("F", 4)


def test_initial_states_in_metres():
    assert thesis.INITIAL_STATES["A"][:2] == (0.060, 0.040)
    assert thesis.HORIZON_CASES == {"A": (2, 1), "B": (6, 5), "C": (10, 9), "D": (10, 1)}


#: The problem files that reproduce the thesis's simulations.
THESIS_PROBLEMS = ("sine", "x_axis", "y_axis", "ebcuf_origin", "ebcuf_origin_22", "ebcuf_experiment")


@pytest.mark.parametrize("name", THESIS_PROBLEMS)
def test_thesis_problems_simulate_the_unsaturated_plant(name):
    problem = load_problem(name)
    assert problem.ideal.saturate is False  # the thesis's simulations applied any wheel speed
    assert "unsaturated ideal plant" in problem.description


def test_every_other_problem_saturates_at_the_actuator():
    others = [p for p in list_problems() if p.name not in THESIS_PROBLEMS]
    assert {"circle", "figure_eight", "point_to_point"} <= {p.name for p in others}
    assert all(p.ideal.saturate for p in others)


# --------------------------------------------------------------------------
# The thesis sweeps are bit-identical to the committed goldens
# --------------------------------------------------------------------------

import csv  # noqa: E402
import json  # noqa: E402
from pathlib import Path  # noqa: E402

from nmpc_khepera.metrics import TIMING_KEYS  # noqa: E402
from nmpc_khepera.sweep import EXPERIMENTS, run_experiment  # noqa: E402

GOLDEN = Path(__file__).parent / "data"


def _golden(name: str) -> dict[tuple[str, str], dict]:
    """tests/data/NAME.csv: the non-timing metrics of every run, JSON-encoded, as the sweep gave them at
    commit badd0a5 (before settings became typed)."""
    with open(GOLDEN / f"{name}.csv", newline="") as handle:
        return {(row.pop("group"), row.pop("label")): {k: json.loads(v) for k, v in row.items()}
                for row in csv.DictReader(handle)}


@pytest.mark.parametrize("name, every_group_once", [("thesis_mpc", False), ("thesis_ebcuf", True)])
def test_thesis_sweeps_are_bit_identical_to_the_goldens(name, every_group_once):
    # thesis_ebcuf's 37 runs take about a minute: its first run of every group (9 runs) stands for it.
    experiment = EXPERIMENTS.load(name)
    runs = experiment.runs
    if every_group_once:
        runs = tuple({spec.group: spec for spec in reversed(runs)}.values())[::-1]
    golden = _golden(name)
    results = run_experiment(dataclasses.replace(experiment, runs=runs), workers=2, progress=False)
    assert len(results) == (len(experiment.groups) if every_group_once else len(golden))
    for result in results:
        assert {key for key in result.metrics if "_time_" in key} <= set(TIMING_KEYS)
        metrics = {k: v for k, v in result.metrics.items() if k not in TIMING_KEYS}
        assert metrics.pop("pose_source") == "truth"  # added after the goldens: what the errors are measured from
        for key in ("outcome", "reached", "time_to_5mm_s", "time_to_1mm_s", "path_length_m", "effort_m2_s",
                    "wheel_sign_changes_last_2s",  # added after the goldens (issue 17)
                    "min_clearance_m", "max_slack_m", "time_to_finish_s"):  # and issue 18
            metrics.pop(key)
        expected = dict(golden[result.spec.group, result.spec.label])
        expected.pop("omega_sign_changes_last_2s")  # replaced by wheel_sign_changes_last_2s (issue 17)
        assert metrics == expected, result.spec.label
