import pytest

from nmpc_khepera.output import atomic_directory, markdown_table


def test_atomic_directory_appears_whole(tmp_path):
    target = tmp_path / "a" / "b"
    with atomic_directory(target) as scratch:
        (scratch / "f.txt").write_text("1")
        assert not target.exists()
    assert (target / "f.txt").read_text() == "1"
    with atomic_directory(target) as scratch:  # replaces an older run
        (scratch / "g.txt").write_text("2")
    assert [p.name for p in target.iterdir()] == ["g.txt"]


def test_atomic_directory_leaves_nothing_on_failure(tmp_path):
    with pytest.raises(RuntimeError):
        with atomic_directory(tmp_path / "new" / "deep" / "run") as scratch:
            (scratch / "half.txt").write_text("x")
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_markdown_table_units():
    metrics = {"rms_position_error_m": 0.0123, "max_position_error_m": 0.1, "final_position_error_m": 0.002,
               "final_lateral_error_m": -0.001, "rms_position_error_tail_m": 0.0, "final_heading_error_rad": 0.5,
               "solve_time_median_s": 2e-4, "solve_time_p99_s": 3e-4}
    table = markdown_table([("run", metrics)])
    assert "| run | 12.300 | 100.000 | 2.000 | -1.000 | 0.000 | 0.5000 | 200 | 300 | — |" in table
