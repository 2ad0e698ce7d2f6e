import pytest

from nmpc_khepera.hardware.dithering import plan, quantise


def test_without_dithering_4_8_units_is_5():
    assert plan(4.8, -4.8, 0.16, None).segments == ((5, -5, 0.16),)
    assert quantise(4.5) == 5 and quantise(-4.5) == -5 and quantise(300) == 127


def test_dithering_realises_the_fraction_within_one_percent():
    # 115200 baud: a D command and its reply take about 1 ms.
    left, right = plan(4.8, 2.25, 0.16, 0.001).mean_units()
    assert left == pytest.approx(4.8, rel=0.01) and right == pytest.approx(2.25, rel=0.01)
    segments = plan(4.8, 4.8, 0.16, 0.001).segments
    assert segments[0][:2] == (5, 5) and segments[0][2] == pytest.approx(0.8 * 0.16)
    assert segments[-1][:2] == (4, 4) and sum(d for *_, d in segments) == pytest.approx(0.16)


def test_negative_and_slow_links():
    left, _ = plan(-3.3, 0.0, 0.12, 0.001).mean_units()
    assert left == pytest.approx(-3.3, rel=0.01)
    coarse = plan(4.8, 4.8, 0.16, 0.05).segments  # only 3 slots: the fraction rounds to 2/3
    assert [s[:2] for s in coarse] == [(5, 5), (4, 4)]
