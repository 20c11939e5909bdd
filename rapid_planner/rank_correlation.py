"""Spearman's rank correlation, the one measure of ranking quality the critic's training, its diagnostics and the
precision benchmark share (ties take their average rank, as bfloat16 critic values often tie), and the ROC AUC of a
score against a binary verdict (the critic's sub-score heads)."""

from __future__ import annotations

from typing import Union

import numpy as np
import torch

ArrayLike = Union[np.ndarray, torch.Tensor]


def _as_float64(x: ArrayLike) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().double().cpu().numpy()
    return np.asarray(x, np.float64).reshape(-1)


def spearman(a: ArrayLike, b: ArrayLike) -> float:
    """Spearman's ρ of two score vectors (numpy arrays or tensors of one length); nan when fewer than two values or
    either side is constant (no ranking to compare)."""
    from scipy.stats import spearmanr

    a, b = _as_float64(a), _as_float64(b)
    if a.shape != b.shape:
        raise ValueError(f"spearman: the two score vectors differ in length ({a.size} vs {b.size})")
    if a.size < 2 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return float("nan")
    return float(spearmanr(a, b).statistic)


def roc_auc(score: ArrayLike, positive: ArrayLike) -> float:
    """Area under the ROC curve of `score` for the boolean `positive` (the Mann-Whitney U over n₊·n₋, ties counted
    half); nan when either class is empty."""
    from scipy.stats import rankdata

    x, y = _as_float64(score), _as_float64(positive) > 0.5
    if x.shape != y.shape:
        raise ValueError(f"roc_auc: scores and verdicts differ in length ({x.size} vs {y.size})")
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = rankdata(x)
    return float((ranks[y].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))
