"""DiffusionPlanner's sampling procedure (the official `Decoder.forward` at inference; diffusion-planner.md,
"Diffusion and sampling"):

    x_T = [current states, 0.5 · ε]  along the time axis, ε ~ N(0, I)   → [B, P, (F+1)·4]
    DPM-Solver++(2M), 10 steps, log-SNR spacing t = 1 → 1e-3, denoise-to-zero at the end      (11 denoiser calls)
    after every step the current-state slot x[:, :, 0] is reset to the observed current states

The reset is also applied to the denoise-to-zero output, so the returned x0 carries the current states in slot 0.
(The official code also resets once before the first step; x_T is built with the current states, so that is a no-op.)
"""
from __future__ import annotations

from typing import Callable, Optional

import torch
from torch import Tensor

from rapid_planner.diffusion.grids import time_grid
from rapid_planner.diffusion.samplers import Callback, sample_dpmpp_multistep
from rapid_planner.diffusion.schedule import DEFAULT_SCHEDULE, VPSchedule


def official_logsnr_grid(schedule: VPSchedule, steps: int, t_start: float, t_end: float, device=None) -> Tensor:
    """The official solver's log-SNR grid: uniform in λ between λ(t_start) and λ(t_end) as the official code computes
    them, in float32 and through 1 - exp(·) (not expm1). That puts λ(1e-3) about 1e-4 low and moves the interior times
    by up to 1.2e-5 from an exact log-SNR grid; reproducing it makes our denoiser calls at the official times (≤ 1e-7).
    The end points are exactly t_start and t_end, as the official denoise-to-zero call uses t_end itself."""
    if steps < 1 or not (0.0 < t_end < t_start <= schedule.T):
        raise ValueError(f"need steps >= 1 and 0 < t_end < t_start <= T, got {steps}, {t_start}, {t_end}")
    ends = torch.tensor([t_start, t_end], dtype=torch.float32, device=device)
    log_a = schedule.log_alpha(ends)
    lam_ends = (log_a - 0.5 * torch.log(1.0 - torch.exp(2.0 * log_a))).to(torch.float64)
    lam = torch.linspace(0.0, 1.0, steps + 1, dtype=torch.float64, device=device) * (lam_ends[1] - lam_ends[0])
    ts = schedule.t_from_lambda(lam + lam_ends[0])
    ts[0], ts[-1] = t_start, t_end
    return ts


NOISE_SCALE = 0.5
"""The official x_T scales the unit Gaussian by 0.5 (the future part; the current-state slot is not noised)."""


def teacher_x_T(current_states: Tensor, noise: Tensor) -> Tensor:
    """x_T = cat(current_states, 0.5 · noise) along the time axis, flattened: [B,P,4] + [B,P,F,4] → [B,P,(F+1)·4]."""
    if current_states.ndim != 3 or current_states.shape[-1] != 4:
        raise ValueError(f"current_states must be [B, P, 4], got {tuple(current_states.shape)}")
    if noise.ndim != 4 or noise.shape[:2] != current_states.shape[:2] or noise.shape[-1] != 4:
        raise ValueError(f"noise must be [B, P, F, 4] with B, P of current_states {tuple(current_states.shape)}, "
                         f"got {tuple(noise.shape)}")
    b, p = current_states.shape[:2]
    x = torch.cat([current_states[:, :, None].to(noise.dtype), NOISE_SCALE * noise], dim=2)
    return x.reshape(b, p, -1)


def current_state_reset(current_states: Tensor) -> Callable[[Tensor], Tensor]:
    """The post-step projection x[:, :, 0] ← current states, for x flattened as [B, P, (F+1)·4] (out of place)."""
    b, p, _ = current_states.shape

    def reset(x: Tensor) -> Tensor:
        steps = x.reshape(b, p, -1, 4)
        return torch.cat([current_states[:, :, None].to(x.dtype), steps[:, :, 1:]], dim=2).reshape(b, p, -1)

    return reset


def sample_teacher_x0(
    denoiser: Callable[[Tensor, Tensor], Tensor],
    current_states: Tensor,
    noise: Tensor,
    *,
    steps: int = 10,
    order: int = 2,
    t_end: float = 1e-3,
    spacing: str = "logSNR",
    schedule: Optional[VPSchedule] = None,
    callback: Callback = None,
) -> Tensor:
    """The official teacher sampling; returns x0 [B, P, F+1, 4] (normalised; slot 0 = current_states).

    `denoiser(x [B,P,(F+1)·4], t [B]) -> x0 prediction` (same shape); `current_states` [B, P, 4] normalised;
    `noise` [B, P, F, 4] unit Gaussian. `callback` receives one dict per denoiser call ("t" = that call's time),
    `steps + 1` calls in all.
    """
    schedule = DEFAULT_SCHEDULE if schedule is None else schedule
    x_t = teacher_x_T(current_states, noise)
    if spacing == "logSNR":
        ts = official_logsnr_grid(schedule, steps, schedule.T, t_end, device=x_t.device)
    else:
        ts = time_grid(schedule, steps, schedule.T, t_end, spacing, device=x_t.device)
    x0 = sample_dpmpp_multistep(denoiser, x_t, ts, schedule, order=order, denoise_to_zero=True,
                                post_step=current_state_reset(current_states), callback=callback)
    b, p = current_states.shape[:2]
    return x0.reshape(b, p, -1, 4)
