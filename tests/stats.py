"""Goodness-of-fit helpers of the sampling tests (replay, PER)."""

import numpy as np
from scipy.stats import chi2


def chi_square_critical(df: int, alpha: float = 1e-3) -> float:
    """Upper ``alpha`` quantile of the chi-square distribution with ``df``
    degrees of freedom."""
    return float(chi2.ppf(1.0 - alpha, df))


def chi_square(counts, expected) -> float:
    """Pearson's statistic, computed by hand."""
    counts, expected = np.asarray(counts), np.asarray(expected)
    return float(((counts - expected) ** 2 / expected).sum())
