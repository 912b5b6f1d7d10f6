"""``visform.train.stats.iqm_ci``: the interquartile mean and its bootstrap interval."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from visform.train.stats import iqm_ci, mean_ci


def test_iqm_is_the_mean_of_the_middle_half():
    iqm, lo, hi = iqm_ci(range(1, 9))  # middle half 3, 4, 5, 6
    assert iqm == 4.5
    assert lo < iqm < hi
    assert 1 <= lo and hi <= 8


def test_one_outlier_moves_the_iqm_little_and_the_mean_a_lot():
    values = [1.0] * 9 + [50.0]
    assert iqm_ci(values)[0] == pytest.approx(1.0)
    assert mean_ci(values)[0] == pytest.approx(5.9)


def test_deterministic_for_a_seed_and_a_real_interval():
    x = np.random.default_rng(3).normal(size=10)
    first, again = iqm_ci(x), iqm_ci(x)
    assert first == again
    assert first[0] == pytest.approx(stats.trim_mean(x, 0.25))
    other = iqm_ci(x, seed=1)
    assert other[0] == first[0] and other[1:] != first[1:]  # the bounds are resampled
    # a 95% interval is wider than a 50% one
    narrow = iqm_ci(x, level=0.5)
    assert first[1] < narrow[1] < narrow[2] < first[2]


@pytest.mark.parametrize(
    ("values", "expected"),
    [([], (math.nan,) * 3), ([2.0], (2.0, 2.0, 2.0)), ([3.0] * 5, (3.0, 3.0, 3.0))],
)
def test_degenerate_samples(values, expected):
    got = iqm_ci(values)
    assert all(
        (math.isnan(a) and math.isnan(b)) or a == b for a, b in zip(got, expected, strict=True)
    )


def test_nan_values_are_dropped_and_a_bad_level_is_named():
    assert iqm_ci([1.0, math.nan, 2.0, 3.0, 4.0])[0] == iqm_ci([1.0, 2.0, 3.0, 4.0])[0]
    with pytest.raises(ValueError, match="level"):
        iqm_ci([1.0, 2.0], level=1.5)
