"""Seed statistics and the paired bootstrap of a difference between two methods on the same test examples.

:func:`mean_std` summarises one metric over a method's seeds (mean and sample standard deviation, ddof=1).
:func:`paired_bootstrap` compares two methods scored on the *same* examples: the per-example difference
``d_i = b_i - a_i`` (each side first averaged over its seeds, so seed noise shrinks before the comparison) is
resampled with replacement, ``num_resamples`` times, from a ``numpy.random.default_rng(seed)`` generator; the
95 % interval is the 2.5th and 97.5th percentiles of the resampled means (the percentile bootstrap). Pairing
removes the between-example variance both methods share (an easy scene is easy for both), which an unpaired
comparison of two means would count twice. Examples where either side is not finite (NaN: e.g. no PDM
score) are dropped from both sides before resampling.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def mean_std(values) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof=1) of the finite ``values``; std is NaN for one value and both
    are NaN for none."""
    v = np.asarray(list(values), dtype=np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return math.nan, math.nan
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else math.nan


@dataclass(frozen=True)
class PairedDifference:
    """``mean(b - a)`` over the paired examples with its percentile-bootstrap interval."""

    difference: float
    low: float
    high: float
    n: int  # examples with a finite value on both sides
    num_resamples: int
    confidence: float

    @property
    def significant(self) -> bool:
        """Whether the interval excludes 0."""
        return self.n > 0 and (self.low > 0 or self.high < 0)


def seed_average(per_seed) -> np.ndarray:
    """(seeds, examples) per-example values -> (examples,) mean over the seeds with a finite value (NaN where
    no seed has one)."""
    arr = np.atleast_2d(np.asarray(per_seed, dtype=np.float64))
    finite = np.isfinite(arr)
    counts = finite.sum(0)
    sums = np.where(finite, arr, 0.0).sum(0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)


def paired_bootstrap(a, b, num_resamples: int = 10_000, confidence: float = 0.95, seed: int = 0) -> PairedDifference:
    """The paired bootstrap of ``mean(b - a)``.

    Args:
        a, b: per-example values of the two methods on the same examples in the same order: (examples,), or
            (seeds, examples) to average each side over its seeds first (:func:`seed_average`).
        num_resamples: bootstrap resamples of the examples (with replacement).
        confidence: interval coverage (0.95: the 2.5th and 97.5th percentiles).
        seed: seed of the resampling generator (the same inputs always give the same interval).
    """
    a, b = seed_average(a), seed_average(b)
    if a.shape != b.shape:
        raise ValueError(f"a and b must cover the same examples, got {a.shape[0]} and {b.shape[0]}")
    if not 0 < confidence < 1 or num_resamples < 1:
        raise ValueError("confidence must be in (0, 1) and num_resamples >= 1")
    keep = np.isfinite(a) & np.isfinite(b)
    d = (b - a)[keep]
    if d.size == 0:
        return PairedDifference(math.nan, math.nan, math.nan, 0, num_resamples, confidence)
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, d.size, size=(num_resamples, d.size))].mean(1)
    tail = 100 * (1 - confidence) / 2
    low, high = np.percentile(means, [tail, 100 - tail])
    return PairedDifference(float(d.mean()), float(low), float(high), int(d.size), num_resamples, confidence)
