"""Scene-bootstrap standard errors of a diagnose's figures, alone and paired (issue 18).

A median within-state Spearman over ~100 scenes, or a ratio Σ gain / Σ gap, has no simple closed-form standard
error. The scene bootstrap (Efron & Tibshirani 1993, ch. 6) draws the scenes with replacement `draws` times and
reports the standard deviation of the figure over the draws. Paired: two pickers' figures on the same drawn scenes,
so the error of their difference leaves out what the scenes share. That is valid where both were measured on the
same candidate sets (`rapid diagnose critic` draws the same scenes and candidates for every critic given its seed).

    values = np.array([...])                      # [n] or [n, C]: one row per scene
    se = bootstrap_se(values, median_ignoring_nan)
    d = paired_difference(values_a, values_b, ratio_of_sums)   # {"difference", "se"}

A statistic maps the resampled values [draws, n] or [draws, n, C] to [draws], and the values themselves ([n] or
[n, C]) to the figure: it reduces the scene axis (the last one, or the one before the column axis). The draws are
seeded, so a report reproduces.
"""
from __future__ import annotations

import warnings
from typing import Callable, Dict

import numpy as np

BOOTSTRAP_DRAWS = 2000  # resamples of the scenes per standard error
BOOTSTRAP_SEED = 0  # seed of the resampling (the same scenes drawn for every figure of one report)

Statistic = Callable[[np.ndarray], np.ndarray]


def median_ignoring_nan(values: np.ndarray) -> np.ndarray:
    """Median over the scene axis (the last) of values [..., n] with NaN for the scenes a figure leaves out."""
    with warnings.catch_warnings():  # a draw with no counted scene gives NaN, as the figure itself would
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmedian(values, axis=-1)


def ratio_of_sums(values: np.ndarray) -> np.ndarray:
    """Σ numerator / Σ denominator over the scene axis of values [..., n, 2] (column 0 / column 1): the gap closed,
    Σ gain / Σ gap."""
    with np.errstate(all="ignore"):
        return values[..., 0].sum(-1) / values[..., 1].sum(-1)


def _draws(n: int, draws: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, n, size=(draws, n))


def bootstrap_se(values: np.ndarray, statistic: Statistic, draws: int = BOOTSTRAP_DRAWS,
                 seed: int = BOOTSTRAP_SEED) -> float:
    """The standard error of `statistic` over values [n, ...] (one row per scene) by the scene bootstrap; NaN with
    fewer than two scenes or where no draw gives a finite figure."""
    values = np.asarray(values, dtype=np.float64)
    if len(values) < 2:
        return float("nan")
    figure = statistic(values[_draws(len(values), draws, seed)])
    figure = figure[np.isfinite(figure)]
    return float(figure.std(ddof=1)) if len(figure) > 1 else float("nan")


def paired_difference(values_a: np.ndarray, values_b: np.ndarray, statistic: Statistic,
                      draws: int = BOOTSTRAP_DRAWS, seed: int = BOOTSTRAP_SEED) -> Dict[str, float]:
    """statistic(a) − statistic(b) of two pickers' values on the same scenes (row i of both is scene i) and its
    standard error by the paired scene bootstrap (the same drawn scenes for both)."""
    a, b = np.asarray(values_a, dtype=np.float64), np.asarray(values_b, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"paired_difference: the two pickers' values differ in shape ({a.shape} vs {b.shape}); "
                         f"pair them scene by scene first")
    out = {"difference": float(statistic(a) - statistic(b)), "se": float("nan"), "scenes": len(a)}
    if len(a) >= 2:
        idx = _draws(len(a), draws, seed)
        d = statistic(a[idx]) - statistic(b[idx])
        d = d[np.isfinite(d)]
        if len(d) > 1:
            out["se"] = float(d.std(ddof=1))
    return out


__all__ = ["bootstrap_se", "paired_difference", "median_ignoring_nan", "ratio_of_sums", "BOOTSTRAP_DRAWS",
           "BOOTSTRAP_SEED"]
