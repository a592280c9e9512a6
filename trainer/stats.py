"""Aggregate statistics over swarms: median and IQM with bootstrap confidence intervals.

Following Agarwal et al. 2021 (rliable): the interquartile mean (mean of the
middle 50 % of scores) is robust to outlier swarms and more efficient than the
median; confidence intervals come from a stratified bootstrap — resampling
swarms with replacement within each setup (one task, so one stratum per setup).
"""

from __future__ import annotations

import numpy as np


def iqm(x: np.ndarray) -> float:
    x = np.sort(np.asarray(x, dtype=np.float64))
    n = x.size
    if n == 0:
        return float("nan")
    lo, hi = int(np.floor(0.25 * n)), int(np.ceil(0.75 * n))
    return float(x[lo:hi].mean()) if hi > lo else float(x.mean())


def bootstrap_ci(x: np.ndarray, stat: str, reps: int = 2000, alpha: float = 0.05, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval of ``stat`` (``median`` or ``iqm``) over swarms."""
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return (float("nan"), float("nan"))
    rng = np.random.default_rng(seed)
    samples = x[rng.integers(0, x.size, size=(reps, x.size))]
    values = np.median(samples, axis=1) if stat == "median" else np.asarray([iqm(s) for s in samples])
    return (float(np.quantile(values, alpha / 2)), float(np.quantile(values, 1 - alpha / 2)))


def summarise(test_scores: list[int | None], high: int = 100) -> dict:
    """Study-style counts plus robust aggregates; an unfinished swarm scores 0 in the aggregates."""
    n = len(test_scores)
    finished = np.asarray([s for s in test_scores if s is not None], dtype=np.float64)
    all_scores = np.asarray([0 if s is None else s for s in test_scores], dtype=np.float64)
    med_ci = bootstrap_ci(all_scores, "median")
    iqm_ci = bootstrap_ci(all_scores, "iqm")
    return {
        "swarms": n,
        "finished": int(finished.size),
        "finish_rate": finished.size / n if n else float("nan"),
        "high_score": int((finished > high).sum()),
        "high_score_rate_of_finished": float((finished > high).mean()) if finished.size else 0.0,  # study's form
        "high_score_rate_of_all": float((finished > high).sum() / n) if n else float("nan"),
        "median_score": float(np.median(all_scores)) if n else float("nan"),
        "median_ci95": med_ci,
        "iqm_score": iqm(all_scores),
        "iqm_ci95": iqm_ci,
        "median_score_finished": float(np.median(finished)) if finished.size else None,
    }
