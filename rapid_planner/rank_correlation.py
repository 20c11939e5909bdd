"""Spearman's rank correlation, the one measure of ranking quality the critic's training, its diagnostics and the
precision benchmark share (ties take their average rank, as bfloat16 critic values often tie)."""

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
