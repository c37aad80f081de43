"""Success statistics for closed-loop evaluation, against hand values and scipy."""

import pytest
from scipy import stats

from torchrl_flowvla.evaluation.statistics import mcnemar_exact, paired_bootstrap, wilson_interval


@pytest.mark.parametrize("k, n", [(0, 10), (3, 10), (10, 10), (37, 50), (1, 1), (499, 1000)])
def test_wilson_matches_scipy(k, n):
    ci = stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    assert wilson_interval(k, n) == pytest.approx((ci.low, ci.high), abs=1e-9)


def test_wilson_hand_value_and_bad_input():
    # 8 of 10: centre (0.8 + 1.92/10) / 1.384, the textbook (0.490, 0.943)
    low, high = wilson_interval(8, 10)
    assert low == pytest.approx(0.4902, abs=1e-4) and high == pytest.approx(0.9433, abs=1e-4)
    with pytest.raises(ValueError, match="successes must be an integer in \\[0, n=10\\]"):
        wilson_interval(11, 10)
    with pytest.raises(ValueError, match="n must be an integer >= 1"):
        wilson_interval(0, 0)


def test_mcnemar_exact_matches_the_binomial_test():
    a = [1] * 20 + [0] * 10 + [1] * 3 + [0] * 2  # 3 episodes a-only, 10 b-only
    b = [1] * 20 + [1] * 10 + [0] * 3 + [0] * 2
    out = mcnemar_exact(a, b)
    assert (out["b01"], out["b10"]) == (10, 3)
    assert out["p_value"] == pytest.approx(stats.binomtest(3, 13, 0.5).pvalue, abs=1e-12)
    # hand value: 2 * sum_{i<=1} C(6, i) / 2^6 = 2 * 7 / 64
    assert mcnemar_exact([1, 1, 1, 1, 1, 0], [0, 0, 0, 0, 0, 1])["p_value"] == pytest.approx(
        14 / 64
    )
    assert mcnemar_exact([1, 0], [1, 0]) == {"b01": 0, "b10": 0, "p_value": 1.0}
    with pytest.raises(ValueError, match="equal length"):
        mcnemar_exact([1], [1, 0])


def test_paired_bootstrap_centres_on_the_mean_difference():
    a = [0, 1, 0, 1, 1, 0, 0, 1, 0, 0] * 5
    b = [1, 1, 0, 1, 1, 1, 0, 1, 1, 0] * 5
    out = paired_bootstrap(a, b, n_boot=4000, seed=1)
    assert out["mean"] == pytest.approx(0.3)
    assert out["low"] < 0.3 < out["high"] and out["low"] > 0.1
    assert paired_bootstrap(a, b, n_boot=4000, seed=1) == out  # seeded
    same = paired_bootstrap(a, a, n_boot=100)
    assert same == {"mean": 0.0, "low": 0.0, "high": 0.0}


def test_the_suite_figure_draws_a_cell_where_every_episode_succeeded(tmp_path):
    """Ten successes of ten: Wilson's upper bound is 1 - 1e-16 in floating point, which
    matplotlib refused as a negative error bar before the figure clamped it."""
    from torchrl_flowvla.evaluation.statistics import wilson_interval
    from torchrl_flowvla.evaluation.tables import plot_suite_trends

    assert wilson_interval(10, 10)[1] < 1.0  # the rounding the figure must absorb
    rows = [
        {"suite": "goal", "task": 0, "init_index": i, "fs": 1, "schedule": "s", "success": True}
        for i in range(10)
    ]
    path = plot_suite_trends(rows, tmp_path / "figure.png")
    assert path.exists() and path.stat().st_size > 0
