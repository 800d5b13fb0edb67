"""The study's statistics: t intervals, the seeded paired bootstrap, reduction and ratio."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.core.errors import UsageError
from training.study import stats

PAIRED_DRIVE = [0.71, 0.64, 0.80, 0.69, 0.75]
PAIRED_DCG = [0.60, 0.62, 0.66, 0.58, 0.70]


def test_bootstrap_matches_a_hand_computation_and_is_reproducible():
    diff = np.array(PAIRED_DRIVE) - np.array(PAIRED_DCG)
    rng = np.random.default_rng(42)
    means = [diff[rng.integers(0, 5, size=5)].mean() for _ in range(10_000)]
    low, high = np.percentile(means, [2.5, 97.5])
    got = stats.bootstrap_interval(stats.paired_differences(PAIRED_DRIVE, PAIRED_DCG), seed=42)
    assert got.mean == pytest.approx(diff.mean())
    assert got.low == pytest.approx(low, abs=1e-9)
    assert got.high == pytest.approx(high, abs=1e-9)
    again = stats.bootstrap_interval(diff, seed=42)
    assert again == got
    assert got.excludes_zero()  # DRIVE is above DCG on every seed


def test_mean_interval_is_t_based():
    values = [1.0, 2.0, 3.0, 4.0]
    got = stats.mean_interval(values)
    half = 3.1824 * np.std(values, ddof=1) / 2
    assert (got.low, got.high) == pytest.approx((2.5 - half, 2.5 + half))
    assert got.text(2) == f"2.50 [{2.5 - half:.2f}, {2.5 + half:.2f}]"
    one = stats.mean_interval([3.0, math.nan])
    assert (one.mean, one.low, one.high, one.n) == (3.0, 3.0, 3.0, 1)
    assert not one.excludes_zero()
    assert stats.mean_interval([]).text() == "n/a"
    assert stats.t_quantile_975(60) == pytest.approx(2.0003, abs=2e-4)


def test_reduction_ratio_and_bad_input():
    assert stats.instability_reduction(0.9, 0.6) == pytest.approx(0.75)
    assert math.isnan(stats.instability_reduction(0.9, 1.0))
    assert stats.mae_ratio(2.0, 4.0) == 0.5
    assert math.isnan(stats.mae_ratio(2.0, 0.0))
    with pytest.raises(UsageError, match="equal samples"):
        stats.paired_differences([1.0], [1.0, 2.0])
    with pytest.raises(UsageError, match="resamples"):
        stats.bootstrap_interval([1.0], resamples=0)


def test_an_interval_that_excludes_zero_never_prints_as_zero():
    tiny = stats.Interval(mean=-0.00003, low=-0.00005, high=-0.00001, n=5)
    assert tiny.excludes_zero()
    assert tiny.text() == "-0.000030 [-0.000050, -0.000010]"
    assert stats.Interval(mean=0.2, low=0.1, high=0.3, n=5).text() == "0.200 [0.100, 0.300]"
    assert stats.Interval(mean=0.0001, low=-0.0002, high=0.0004, n=5).text() == (
        "0.000 [-0.000, 0.000]"
    )
