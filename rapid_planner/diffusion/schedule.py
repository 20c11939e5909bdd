"""The teacher's noise process: the variance-preserving SDE with a linear β schedule (method.md, "Teacher noise process").

q(x_t | x_0) = N(α_t x_0, σ_t² I) with

    log α_t = -¼ t² (β1 - β0) - ½ t β0,      σ_t = sqrt(1 - α_t²)                         (VP-SDE, Song et al. 2021)
    λ_t = log α_t - log σ_t                   (half log-SNR, DPM-Solver Eq. (3.2))
    logSNR(t) = 2 log α_t - 2 log σ_t = 2 λ_t (RAPiD supplementary, the grid of Stage 3)

Every function takes a tensor (any shape, broadcasting) or a Python number (then computed in float64) and returns a
tensor of the same dtype and device; nothing converts through the host. σ and λ are computed through `expm1` so that
they stay accurate at small t (1 - exp(·) loses digits there).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Union

import torch
from torch import Tensor

TimeLike = Union[Tensor, float]


def as_time(t: TimeLike, like: Tensor | None = None) -> Tensor:
    """A time as a tensor: tensors pass through; numbers become float64 (on `like`'s device when given)."""
    if isinstance(t, Tensor):
        return t
    return torch.tensor(float(t), dtype=torch.float64, device=None if like is None else like.device)


def append_dims(v: Tensor, ndim: int) -> Tensor:
    """Append trailing singleton dims so that a per-sample value v [B] (or a scalar) broadcasts against [B, ...]."""
    if v.ndim > ndim:
        raise ValueError(f"value with {v.ndim} dims cannot broadcast against a tensor with {ndim} dims")
    return v.reshape(v.shape + (1,) * (ndim - v.ndim)) if v.ndim > 0 else v


@dataclass(frozen=True)
class VPSchedule:
    """Linear-β variance-preserving schedule; defaults are DiffusionPlanner's (β 0.1 → 20 on t ∈ [0, 1])."""

    beta_0: float = 0.1  # β(0), the noise rate at t = 0
    beta_1: float = 20.0  # β(T), the noise rate at t = T
    T: float = 1.0  # the end of the forward process (the solver starts here)

    def __post_init__(self) -> None:
        if not (0.0 <= self.beta_0 < self.beta_1) or self.T <= 0:
            raise ValueError(f"VPSchedule needs 0 <= beta_0 < beta_1 and T > 0, got {self}")

    # --- forward marginals -------------------------------------------------------------------------------------
    def log_alpha(self, t: TimeLike) -> Tensor:
        """log α_t = -¼ t² (β1 - β0) - ½ t β0 (the integral of -½ β(s) ds from 0 to t)."""
        t = as_time(t)
        return -0.25 * t * t * (self.beta_1 - self.beta_0) - 0.5 * t * self.beta_0

    def alpha(self, t: TimeLike) -> Tensor:
        """α_t, the signal scale of q(x_t | x_0)."""
        return torch.exp(self.log_alpha(t))

    def log_sigma(self, t: TimeLike) -> Tensor:
        """log σ_t = ½ log(1 - α_t²), via expm1 for accuracy at small t."""
        return 0.5 * torch.log(-torch.expm1(2.0 * self.log_alpha(t)))

    def sigma(self, t: TimeLike) -> Tensor:
        """σ_t = sqrt(1 - α_t²), the noise scale of q(x_t | x_0)."""
        return torch.sqrt(-torch.expm1(2.0 * self.log_alpha(t)))

    def lambda_(self, t: TimeLike) -> Tensor:
        """λ_t = log α_t - log σ_t, the half log-SNR that DPM-Solver steps in (DPM-Solver Eq. (3.2))."""
        log_a = self.log_alpha(t)
        return log_a - 0.5 * torch.log(-torch.expm1(2.0 * log_a))

    def log_snr(self, t: TimeLike) -> Tensor:
        """logSNR(t) = 2 log α_t - 2 log σ_t = 2 λ_t (the spacing of RAPiD's Stage-3 grid); decreasing in t."""
        return 2.0 * self.lambda_(t)

    def add_noise(self, x0: Tensor, noise: Tensor, t: TimeLike) -> Tensor:
        """x_t = α_t x0 + σ_t ε, with t a scalar or one time per sample ([B])."""
        t = as_time(t, x0)
        a = append_dims(self.alpha(t), x0.ndim).to(x0.dtype)
        s = append_dims(self.sigma(t), x0.ndim).to(x0.dtype)
        return a * x0 + s * noise

    # --- inverses ----------------------------------------------------------------------------------------------
    def t_from_log_alpha(self, log_alpha: Tensor) -> Tensor:
        """The t with log α_t = log_alpha: the positive root of ½ d t² + β0 t - L = 0, L = -2 log α, d = β1 - β0.

        Written as t = 2L / (sqrt(β0² + 2 d L) + β0), which has no cancellation (method.md's sCM time map
        τ = (-b + sqrt(b² - 4 a log α)) / (2a), a = ¼ d, b = ½ β0, is the same root).
        """
        big_l = -2.0 * log_alpha
        d = self.beta_1 - self.beta_0
        return 2.0 * big_l / (torch.sqrt(self.beta_0**2 + 2.0 * d * big_l) + self.beta_0)

    def t_from_lambda(self, lam: TimeLike) -> Tensor:
        """Inverse of λ_t: from e^{-2λ} = σ²/α² = α^{-2} - 1 follows -2 log α = softplus(-2λ) = log(1 + e^{-2λ})."""
        lam = as_time(lam)
        return self.t_from_log_alpha(-0.5 * torch.nn.functional.softplus(-2.0 * lam))

    def t_from_log_snr(self, log_snr: TimeLike) -> Tensor:
        """Inverse of logSNR(t) = 2 λ_t."""
        return self.t_from_lambda(0.5 * as_time(log_snr))

    def __repr__(self) -> str:  # short, for logs and checkpoint metadata
        return f"VPSchedule(beta_0={self.beta_0}, beta_1={self.beta_1}, T={self.T})"


DEFAULT_SCHEDULE = VPSchedule()
"""DiffusionPlanner's schedule (β0 = 0.1, β1 = 20, T = 1)."""

