"""Paired bootstrap confidence intervals for a ratio of means.

The controllers of an evaluation run on the same operator draws (common random numbers),
so draw i gives a pair (x_i, y_i): the compared controller's metric and the baseline's.
The ratio of means mean(x) / mean(y) is resampled over whole pairs (Efron's percentile
bootstrap), which keeps the correlation between x_i and y_i that the common draws create
and makes the interval much narrower than resampling each controller on its own.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Ratio(NamedTuple):
    point: float  # mean(x) / mean(y) over the finite pairs
    ci_low: float  # percentile bootstrap bounds at the given level
    ci_high: float
    n: int  # pairs used (both values finite)


def paired_ratio(x, y, *, resamples: int = 2000, level: float = 0.95, seed: int = 0) -> Ratio:
    """The ratio of means of paired samples with its bootstrap interval.

    Pairs with a non-finite value in either sample are left out (and `n` says how many
    remain). With fewer than two pairs, or a zero baseline mean, the bounds are nan.
    """
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    keep = np.isfinite(x) & np.isfinite(y)
    x, y = x[keep], y[keep]
    n = int(x.size)
    if n == 0 or np.mean(y) == 0:
        return Ratio(float("nan"), float("nan"), float("nan"), n)
    point = float(np.mean(x) / np.mean(y))
    if n < 2:
        return Ratio(point, float("nan"), float("nan"), n)
    rng = np.random.default_rng(seed)
    index = rng.integers(0, n, size=(resamples, n))
    denominators = y[index].mean(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratios = x[index].mean(axis=1) / denominators
    ratios = ratios[np.isfinite(ratios)]
    tail = (1 - level) / 2
    low, high = np.quantile(ratios, [tail, 1 - tail])
    return Ratio(point, float(low), float(high), n)
