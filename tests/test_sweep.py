import csv

import pytest

from nmpc_khepera.errors import ProblemError, UnknownNameError
from nmpc_khepera.metrics import TIMING_KEYS
from nmpc_khepera.sweep import EXPERIMENTS, Experiment, ProgressBar, RunSpec, run_experiment, sweep

SMALL = Experiment(
    name="small",
    description="three short runs",
    runs=(
        RunSpec("a", "sine", "lmpc-thetaref", ("steps=30",), "g1"),
        RunSpec("b", "x_axis", "lmpc-du", ("steps=30", "x0=-0.04,0.06,3.93"), "g1"),
        # With the §8 generator lmpc-qp has a heading at the point target (θ_ref alone would be refused).
        RunSpec("c", "point_to_point", "lmpc-qp", ("steps=20", "controller.generator=true"), "g2"),
    ),
)


def comparable(results):
    return [{k: v for k, v in r.metrics.items() if k not in TIMING_KEYS} for r in results]


def test_one_and_two_workers_give_identical_metrics():
    one = run_experiment(SMALL, workers=1, progress=False)
    two = run_experiment(SMALL, workers=2, progress=False)
    assert comparable(one) == comparable(two)
    assert [r.spec.label for r in two] == ["a", "b", "c"]


def test_sweep_writes_csv_figures_and_summary(tmp_path, capsys):
    sweep(SMALL, tmp_path / "out", progress=False)
    out = tmp_path / "out"
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert [r["label"] for r in rows] == ["a", "b", "c"]
    assert rows[1]["overrides"] == "steps=30;x0=-0.04,0.06,3.93" and rows[2]["controller"] == "lmpc-qp"
    assert {row["outcome"] for row in rows} == {"tracking"}
    assert float(rows[0]["rms_position_error_m"]) > 0
    assert {p.name for p in (out / "g1").iterdir()} == {"path.png", "errors.png", "inputs.png", "a.csv", "b.csv"}
    assert {p.name for p in (out / "g2").iterdir()} == {"path.png", "errors.png", "inputs.png", "c.csv"}
    summary = (out / "summary.md").read_text()
    assert "## g1" in summary and "| b |" in summary
    assert summary in capsys.readouterr().out


def test_bad_runs_fail_before_anything_runs(tmp_path):
    bad = Experiment("bad", "", (RunSpec("a", "sine", "lmpc-thetaref", ("horizon.Nc=99",)),))
    with pytest.raises(ProblemError, match="horizon.Nc"):
        sweep(bad, tmp_path / "out", progress=False)
    with pytest.raises(UnknownNameError, match="controller"):
        sweep(Experiment("bad", "", (RunSpec("a", "sine", "nope"),)), tmp_path / "out", progress=False)
    with pytest.raises(ProblemError, match="--workers"):
        run_experiment(SMALL, workers=0)
    assert list(tmp_path.iterdir()) == []


def test_a_refused_pair_is_a_not_applicable_row_and_is_not_run(tmp_path, capsys):
    experiment = Experiment("refusals", "θ_ref and a tracker at a point target, beside runs that apply", (
        RunSpec("qp", "point_to_point", "lmpc-qp", ("steps=20",), "point"),
        RunSpec("meas", "point_to_point", "lmpc-thetameas", ("steps=20",), "point"),
        RunSpec("kanayama s1", "point_to_point", "kanayama", ("steps=20",), "point", seed=1),
        RunSpec("kanayama", "sine", "kanayama", ("steps=20",), "sine"),
    ))
    results = sweep(experiment, tmp_path / "out", workers=2, progress=False)
    refused = [r for r in results if r.trajectory is None]
    assert [r.spec.label for r in refused] == ["qp", "kanayama s1"]
    assert all(r.metrics["outcome"] == "not_applicable" for r in refused)
    assert refused[0].metrics["reason"].startswith("lmpc-qp: θ_ref is undefined at a point target")
    assert "use lmpc-thetameas" in refused[0].metrics["reason"]
    assert "trajectory tracker" in refused[1].metrics["reason"] and refused[1].metrics["seed"] == 1
    assert [r.reference_kind for r in results] == ["point", "point", "point", "sine"]
    out = tmp_path / "out"
    rows = {row["label"]: row for row in csv.DictReader(open(out / "results.csv"))}
    assert list(rows) == ["qp", "meas", "kanayama s1", "kanayama"]
    assert rows["qp"]["outcome"] == "not_applicable" and rows["qp"]["rms_position_error_m"] == ""
    assert rows["qp"]["reason"] == refused[0].metrics["reason"] and rows["meas"]["reason"] == ""
    assert rows["meas"]["outcome"] in ("reached", "tracking") and float(rows["meas"]["rms_position_error_m"]) > 0
    assert {p.name for p in (out / "point").iterdir()} == {"path.png", "errors.png", "inputs.png", "meas.csv"}
    summary = (out / "summary.md").read_text()
    assert "Not applicable, not run:" in summary and "- qp: lmpc-qp: θ_ref is undefined" in summary
    # Only refusals are rows: any other invalid setting still stops the sweep before it runs.
    bad = Experiment("bad", "", (*experiment.runs, RunSpec("x", "point_to_point", "lmpc-qp", ("horizon.Nc=99",))))
    with pytest.raises(ProblemError, match="horizon.Nc"):
        sweep(bad, tmp_path / "bad", progress=False)


def test_first_seed_only_keeps_one_line_per_controller():
    from nmpc_khepera.sweep import first_seed_only

    runs = [("a s0", 0), ("a s1", 1), ("b s3", 2), ("Q case A", 3), ("b s4", 4), ("Q case B", 5)]
    assert first_seed_only(runs) == [("a s0", 0), ("b s3", 2), ("Q case A", 3), ("Q case B", 5)]


def test_thesis_experiment_has_the_structure_of_tables_2_to_6():
    experiment = EXPERIMENTS.load("thesis_mpc")
    assert experiment.groups == ["table2_q_cases", "table3_horizons", "table4_sine", "table5_x_axis",
                                 "table6_y_axis"]
    by_group = {g: [r for r in experiment.runs if r.group == g] for g in experiment.groups}
    assert [r.label for r in by_group["table2_q_cases"]] == [f"Q case {c}" for c in "ABCDE"]
    assert len(by_group["table3_horizons"]) == 4
    assert all(len(by_group[g]) == 4 for g in ("table4_sine", "table5_x_axis", "table6_y_axis"))
    case_d = by_group["table2_q_cases"][3].build()
    assert len(case_d.weights.Q) == 18 and case_d.weights.Q[0] == 600e6 and case_d.weights.Q[-1] == 100.0
    assert by_group["table5_x_axis"][2].build().x0 == pytest.approx((-0.06, -0.04, -1.5707963267948966))


def test_progress_bar_in_a_log(tmp_path):
    log = open(tmp_path / "log.txt", "w+")
    bar = ProgressBar(20, "sweep x", stream=log)
    for done in range(1, 21):
        bar.update(done)
    log.seek(0)
    lines = log.read().splitlines()
    assert len(lines) == 11 and lines[-1].startswith("sweep x [") and "20/20" in lines[-1]


def test_an_interrupted_sweep_resumes_to_the_same_results(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    experiment_file = tmp_path / "slow.py"
    experiment_file.write_text(
        "from nmpc_khepera.sweep import Experiment, RunSpec\n"
        "EXPERIMENT = Experiment('slow', 'six NMPC runs', tuple(RunSpec(f'r{i}', 'sine', 'nmpc', "
        "('steps=250', f'x0=0.0{i},0.04,0.7')) for i in range(6)))\n"
    )
    command = [sys.executable, "-m", "nmpc_khepera", "sweep", str(experiment_file), "--out", str(tmp_path / "a")]
    partial = tmp_path / ".a.partial"
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and len(list(partial.glob("run-*.json"))) < 2:
        time.sleep(0.05)
    os.kill(process.pid, signal.SIGKILL)  # killed half way: no clean-up at all
    process.wait()
    done_before = len(list(partial.glob("run-*.json")))
    assert 2 <= done_before < 6 and not (tmp_path / "a").exists()
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    assert not partial.exists()
    uninterrupted = [sys.executable, "-m", "nmpc_khepera", "sweep", str(experiment_file), "--out", str(tmp_path / "b")]
    subprocess.run(uninterrupted, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def rows(folder):
        table = list(csv.DictReader(open(folder / "results.csv")))
        return [{k: v for k, v in row.items() if k not in TIMING_KEYS} for row in table]

    assert rows(tmp_path / "a") == rows(tmp_path / "b")


WITH_TWIN = Experiment(
    name="with_twin",
    description="the small grid plus a seeded twin run",
    runs=(*SMALL.runs, RunSpec("d s3", "circle", "kanayama", ("plant=khepera", "steps=40"), "g3 / twin", seed=3)),
)


def test_dask_local_cluster_and_process_pool_give_identical_metrics(capsys):
    pytest.importorskip("distributed")
    pool = run_experiment(WITH_TWIN, workers=2, progress=False)
    dask = run_experiment(WITH_TWIN, workers=2, progress=True, dask="local")
    assert comparable(dask) == comparable(pool)
    assert [r.spec.label for r in dask] == ["a", "b", "c", "d s3"]
    # The seeded camera noise reached the Dask workers: the twin run is not the ideal one.
    assert comparable(dask)[3]["rms_position_error_m"] > 0
    err = capsys.readouterr().err
    assert "sweep with_twin [" in err and "4/4" in err


def test_dask_progress_bar_reaches_the_end(capsys):
    pytest.importorskip("distributed")
    run_experiment(SMALL, workers=1, progress=True, dask="local")
    err = capsys.readouterr().err
    assert "sweep small [" in err and "3/3" in err


def test_dask_without_the_extra_says_how_to_install(tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed → ImportError
    with pytest.raises(ProblemError, match=r"--dask: Dask is not installed; pip install 'nmpc-khepera\[cluster\]'"):
        sweep(SMALL, tmp_path / "out", progress=False, dask="local")
    assert list(tmp_path.iterdir()) == []


def test_dask_bad_address_is_a_clear_error(tmp_path, monkeypatch):
    pytest.importorskip("distributed")
    monkeypatch.setattr("nmpc_khepera.cluster.CONNECT_TIMEOUT_S", 1.0)
    with pytest.raises(ProblemError, match="--dask: expected 'local' or a scheduler address"):
        sweep(SMALL, tmp_path / "out", progress=False, dask="nowhere")
    with pytest.raises(ProblemError, match="--dask: cannot reach the scheduler at tcp://127.0.0.1:9"):
        sweep(SMALL, tmp_path / "out2", progress=False, dask="tcp://127.0.0.1:9")
    assert list(tmp_path.iterdir()) == []  # not even an empty resume store


def test_sweep_with_report_writes_report_md(tmp_path):
    sweep(WITH_TWIN, tmp_path / "out", progress=False, report=True)
    report = (tmp_path / "out" / "report.md").read_text()
    assert "## g3 / twin" in report and "| d | 1 |" in report  # labels "NAME sSEED" group by NAME
    assert (tmp_path / "out" / "g3___twin" / "d_s3.csv").is_file()  # a group's folder name is file-safe
    assert (tmp_path / "out" / "report" / "error_boxplot.png").is_file() and "](report/error_boxplot.png)" in report


def test_dask_local_cluster_listens_on_loopback_only():
    pytest.importorskip("distributed")
    from nmpc_khepera.cluster import dask_client

    with dask_client("local", workers=1) as client:
        addresses = [client.scheduler.address, *client.scheduler_info()["workers"]]
    assert addresses and all(a.startswith("tcp://127.0.0.1:") for a in addresses)


@pytest.mark.parametrize("name", sorted(EXPERIMENTS.files()))
def test_every_packaged_experiment_validates(name):
    from nmpc_khepera.sweep import validate

    validate(EXPERIMENTS.load(name))  # every run's problem, overrides and controller


def test_sigterm_ends_the_sweep_and_its_workers(tmp_path):
    import subprocess
    import sys
    import time

    psutil = pytest.importorskip("psutil")
    experiment_file = tmp_path / "slow.py"
    experiment_file.write_text(
        "from nmpc_khepera.sweep import Experiment, RunSpec\n"
        "EXPERIMENT = Experiment('slow', 'NMPC runs', tuple(RunSpec(f'r{i}', 'sine', 'nmpc', "
        "('steps=400', f'x0=0.0{i},0.04,0.7')) for i in range(8)))\n"
    )
    process = subprocess.Popen([sys.executable, "-m", "nmpc_khepera", "sweep", str(experiment_file), "--workers", "2",
                                "--out", str(tmp_path / "a")], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    parent = psutil.Process(process.pid)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and len(parent.children()) < 2:
        time.sleep(0.1)
    workers = parent.children(recursive=True)
    assert workers
    time.sleep(1.0)
    process.terminate()  # SIGTERM
    assert process.wait(timeout=30) == 130
    gone, alive = psutil.wait_procs(workers, timeout=10)
    assert not alive, [p.pid for p in alive]
    assert "interrupted" in process.stderr.read().decode()


def test_a_damaged_resume_entry_is_discarded_and_rerun(tmp_path, caplog):
    from nmpc_khepera.sweep import ResumeStore

    store = ResumeStore(tmp_path / ".out.partial", SMALL)
    fresh = run_experiment(SMALL, progress=False, store=store)
    (tmp_path / ".out.partial" / "run-00001.json").write_text('{"steps": 30, "rms')  # cut short
    (tmp_path / ".out.partial" / "run-00002.json").write_text("[]")  # not a metrics object
    reopened = ResumeStore(tmp_path / ".out.partial", SMALL)
    with caplog.at_level("WARNING"):
        assert sorted(reopened.load()) == [0]
    assert "run-00001.json" in caplog.text and "run-00002.json" in caplog.text
    resumed = run_experiment(SMALL, progress=False, store=ResumeStore(tmp_path / ".out.partial", SMALL))
    assert comparable(resumed) == comparable(fresh)


def test_a_resume_store_that_is_not_ours_is_never_cleared(tmp_path):
    from nmpc_khepera.sweep import ResumeStore

    foreign = tmp_path / ".out.partial"
    foreign.mkdir()
    (foreign / "manifest.json").write_text('{"key": "abc"}')  # looks alike, is not a store of ours
    (foreign / "data.txt").write_text("mine")
    with pytest.raises(ProblemError, match="did not write"):
        sweep(SMALL, tmp_path / "out", progress=False)
    assert sorted(p.name for p in foreign.iterdir()) == ["data.txt", "manifest.json"]
    with pytest.raises(ProblemError, match="did not write"):
        ResumeStore(foreign, SMALL)
