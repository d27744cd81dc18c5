"""Aggregates of final returns over seeds, as rliable computes them (Agarwal et al., "Deep
RL at the Edge of the Statistical Precipice", NeurIPS 2021), in NumPy.

- `mean_ci`: the mean and its 95% percentile bootstrap interval over runs (rliable's
  `get_interval_estimates` with its default `percentile` method; for one task the
  stratified bootstrap is the plain one);
- `iqm`: the interquartile mean, the 25% trimmed mean of `scipy.stats.trim_mean`
  (rliable's `aggregate_iqm`);
- `score_distribution`: the fraction of runs scoring above each threshold, over runs x
  envs (rliable's `score_distributions`, its performance profile).

tests/test_table.py checks each against rliable itself where it is installed (the `stats`
extra). The bootstrap draws from a fixed generator, so the table's intervals are the same
numbers each time it is rebuilt.
"""

from __future__ import annotations

import numpy as np

BOOTSTRAP_REPS = 50_000  # rliable's default
CONFIDENCE = 0.95


def sample_std(scores) -> float:
    """The std over seeds with Bessel's correction (ddof 1); 0 for one seed."""
    scores = np.asarray(scores, np.float64)
    return float(scores.std(ddof=1)) if scores.size > 1 else 0.0


def mean_ci(scores, reps: int = BOOTSTRAP_REPS, confidence: float = CONFIDENCE, seed: int = 0):
    """(mean, low, high): the mean of `scores` [runs] and the percentile bootstrap
    interval of it, from `reps` resamples of the runs with replacement."""
    scores = np.asarray(scores, np.float64)
    rng = np.random.default_rng(seed)
    means = scores[rng.integers(0, scores.size, size=(reps, scores.size))].mean(axis=1)
    tail = 100 * (1 - confidence) / 2
    low, high = np.percentile(means, [tail, 100 - tail])
    return float(scores.mean()), float(low), float(high)


def iqm(scores) -> float:
    """The interquartile mean: the mean of the scores left after the lowest and highest
    floor(n / 4) are cut (scipy's `trim_mean(scores, 0.25)`)."""
    scores = np.sort(np.asarray(scores, np.float64).ravel())
    cut = int(0.25 * scores.size)
    return float(scores[cut : scores.size - cut].mean())


def normalized(score, low: float, high: float):
    """A score on the scale where `low` (a random policy) is 0 and `high` (the paper's
    best entry) is 1."""
    return (np.asarray(score, np.float64) - low) / (high - low)


def score_distribution(scores, thresholds) -> np.ndarray:
    """[thresholds] the fraction of `scores` (runs x envs, normalised) above each."""
    scores = np.asarray(scores, np.float64)
    return np.array([np.mean(scores > tau) for tau in thresholds])
