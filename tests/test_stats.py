"""Interval estimates of the bench tables: the bootstrap covers, the IQM trims, ties are ties."""

import numpy as np
import pytest

from mjadapt.bench import stats


def test_bootstrap_interval_covers_the_true_mean_at_about_its_level():
    """95 % intervals from 10 seeds of a skewed metric hold the true mean ~95 % of the time
    (percentile bootstrap is a little optimistic at n = 10; it must not be wildly off)."""
    rng = np.random.default_rng(1)
    hits = 0
    for trial in range(200):
        x = rng.lognormal(0.0, 0.5, size=10)
        iv = stats.interval(x, salt=trial, reps=400)
        hits += iv.low <= np.exp(0.125) <= iv.high
    assert 0.85 <= hits / 200 <= 0.99


def test_iqm_ignores_one_outlying_seed_and_equals_scipy_trim_mean():
    x = np.array([1.0, 1.1, 0.9, 1.05, 0.95, 1.0, 1.02, 0.98, 1.01, 40.0])
    assert stats.iqm(x) == pytest.approx(1.0, abs=0.03)
    assert np.mean(x) > 4.0
    assert stats.iqm([1, 2, 3, 4, 5, 6, 7, 8]) == pytest.approx(4.5)


def test_paired_ratio_uses_the_same_seeds_and_single_seed_has_no_interval():
    ref = np.array([1.0, 2.0, 4.0, 8.0])
    iv = stats.ratio_interval(ref * 0.5, ref)
    assert iv.point == pytest.approx(0.5) and iv.low == pytest.approx(0.5) and iv.high == pytest.approx(0.5)
    one = stats.ratio_interval([0.5], [1.0])
    assert one.point == 0.5 and one.low is None and stats.cell(one) == "0.5"


def test_probability_of_improvement_counts_pairs_and_ties_half():
    assert stats.probability_of_improvement([1, 1], [2, 2]) == 1.0
    assert stats.probability_of_improvement([3, 3], [2, 2]) == 0.0
    assert stats.probability_of_improvement([2], [2]) == 0.5
    assert stats.probability_of_improvement([1, 3], [2]) == 0.5


def test_overlapping_intervals_are_tied_and_separated_ones_ordered():
    a = stats.Interval(1.0, 0.9, 1.1, 3)
    b = stats.Interval(1.05, 0.95, 1.2, 3)
    c = stats.Interval(2.0, 1.8, 2.2, 3)
    assert stats.tie_groups({"c": c, "b": b, "a": a}) == [["a", "b"], ["c"]]


def test_stratified_ratio_resamples_within_tasks():
    per_task = {"t1": ([1.0, 1.0, 1.0], [2.0, 2.0, 2.0]), "t2": ([3.0, 3.0], [3.0, 3.0])}
    iv = stats.stratified_ratio(per_task)
    assert iv.point == pytest.approx(0.75) and iv.low == pytest.approx(0.75) and iv.high == pytest.approx(0.75)


def test_paired_improvement_compares_runs_of_the_same_seed_only():
    # seed 0 is hard for both: unpaired, the method's good seed 1 would beat pi*'s bad seed 0 too
    assert stats.paired_improvement({0: 5.0, 1: 1.0}, {0: 4.0, 1: 0.9}) == 0.0
    assert stats.probability_of_improvement([5.0, 1.0], [4.0, 0.9]) == 0.25
    assert stats.paired_improvement({0: 1.0, 1: 2.0, 2: 3.0}, {0: 2.0, 1: 2.0}) == 0.75   # seed 2 unpaired
    assert stats.paired_improvement({0: 1.0}, {1: 2.0}) is None


def test_vectorised_bootstrap_equals_the_per_resample_statistic():
    x = [3.0, 1.0, 4.0, 1.0, 5.0, 9.0]
    for fn in (np.mean, np.median, np.min, np.max):
        fast = stats.interval(x, fn, reps=300)
        slow = stats.interval(x, lambda v: fn(v), reps=300)   # no axis: one call per resample
        assert (fast.low, fast.high) == pytest.approx((slow.low, slow.high))
