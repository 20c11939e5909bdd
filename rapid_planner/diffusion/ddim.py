"""The deterministic DDIM step for an x0-parameterised denoiser (Song et al. 2021, Eq. (12) with η = 0).

    ε̂ = (x_t - α_t x̂0) / σ_t                       (the implied noise, method.md "Teacher noise process")
    x_{t'} = α_{t'} x̂0 + σ_{t'} ε̂                   (method.md Stage 3, the teacher step of consistency distillation)

It equals first-order DPM-Solver++ (DPM-Solver++ Eq. (5) with k = 1). t and t' are scalars or one time per sample
([B]); with the true x0 (equivalently the true noise) the step lands exactly on x_{t'} = α_{t'} x0 + σ_{t'} ε.
"""
from __future__ import annotations

from torch import Tensor

from rapid_planner.diffusion.schedule import TimeLike, VPSchedule, append_dims, as_time


def _coef(values: Tensor, x: Tensor) -> Tensor:
    return append_dims(values, x.ndim).to(device=x.device, dtype=x.dtype)


def eps_from_x0(x_t: Tensor, x0: Tensor, t: TimeLike, schedule: VPSchedule) -> Tensor:
    """The noise implied by an x0 prediction: ε̂ = (x_t - α_t x0) / σ_t."""
    t = as_time(t, x_t)
    return (x_t - _coef(schedule.alpha(t), x_t) * x0) / _coef(schedule.sigma(t), x_t)


def x0_from_eps(x_t: Tensor, eps: Tensor, t: TimeLike, schedule: VPSchedule) -> Tensor:
    """The clean sample implied by a noise prediction: x̂0 = (x_t - σ_t ε̂) / α_t."""
    t = as_time(t, x_t)
    return (x_t - _coef(schedule.sigma(t), x_t) * eps) / _coef(schedule.alpha(t), x_t)


def ddim_step(x_t: Tensor, x0_pred: Tensor, t: TimeLike, t_next: TimeLike, schedule: VPSchedule) -> Tensor:
    """One DDIM (η = 0) step from t to t_next given the x0 prediction at (x_t, t): α_{t'} x̂0 + σ_{t'} ε̂."""
    t_next = as_time(t_next, x_t)
    eps = eps_from_x0(x_t, x0_pred, t, schedule)
    return _coef(schedule.alpha(t_next), x_t) * x0_pred + _coef(schedule.sigma(t_next), x_t) * eps
