"""Tests for the localization benchmark's bootstrap intervals of median errors (benchmarks/localize.py)."""

from __future__ import annotations

import numpy as np

from benchmarks.localize import median_intervals


def test_the_interval_holds_the_median_and_narrows_with_more_queries():
    rng = np.random.default_rng(3)
    few = {f"q{i}": float(v) for i, v in enumerate(rng.lognormal(0.0, 0.5, 9))}
    many = {f"q{i}": float(v) for i, v in enumerate(rng.lognormal(0.0, 0.5, 400))}
    (low, high), ratio = median_intervals(few)
    assert ratio is None and low <= np.median(list(few.values())) <= high
    (low_many, high_many), _ = median_intervals(many)
    assert low_many <= np.median(list(many.values())) <= high_many
    assert high_many - low_many < (high - low) / 2  # ~1/sqrt(n)
    assert median_intervals(few) == median_intervals(few)  # seeded: a table reproduces
    # an odd number of queries: every resampled median is one of the errors, so are the bounds
    assert {low, high} <= set(few.values())


def test_the_ratio_interval_is_paired_over_the_same_queries():
    """A method off by the same factor on every query has that ratio on every resample, however the queries
    spread; unpaired intervals of the two medians would overlap."""
    rng = np.random.default_rng(0)
    reference = {f"q{i}": float(v) for i, v in enumerate(rng.lognormal(0.0, 1.0, 20))}
    (low, high), ratio = median_intervals({k: 0.8 * v for k, v in reference.items()}, reference)
    assert np.allclose(ratio, (0.8, 0.8))
    (ref_low, ref_high), _ = median_intervals(reference)
    assert low < ref_high and ref_low < high  # the medians' own intervals overlap
    # an unlocalized query is inf in both: it widens the median's interval, and a ratio of two inf medians is nan
    failed = {**reference, "q0": float("inf")}
    (_, high_failed), _ = median_intervals(failed)
    assert high_failed >= ref_high
    _, ratio = median_intervals({"a": float("inf")}, {"a": float("inf")}, resamples=10)
    assert np.isnan(ratio).all()
