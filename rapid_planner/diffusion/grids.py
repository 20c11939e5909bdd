"""Time grids for samplers and for consistency distillation: N + 1 strictly decreasing times from t_start to t_end.

Spacings (the `skip_type`s of DPM-Solver, and RAPiD's Stage-3 grid):
- "logSNR":    uniform in λ_t = ½ logSNR(t) (equivalently uniform in logSNR), DiffusionPlanner's sampling grid and
               RAPiD's default distillation grid ("spaced uniformly in log-SNR", supplementary "Full Formulation");
- "uniform":   uniform in t (the linear-grid ablation);
- "quadratic": uniform in sqrt(t) (DDIM's grid for low-resolution data).

The grid is computed in float64 and its endpoints are exactly t_start and t_end.
"""
from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

from rapid_planner.diffusion.schedule import VPSchedule

SPACINGS = ("logSNR", "uniform", "quadratic")


def time_grid(
    schedule: VPSchedule,
    num_steps: int,
    t_start: float = 1.0,
    t_end: float = 1e-3,
    spacing: str = "logSNR",
    *,
    device: Optional[torch.device | str] = None,
    dtype: torch.dtype = torch.float64,
) -> Tensor:
    """Times [num_steps + 1], ts[0] = t_start > ts[1] > ... > ts[num_steps] = t_end, with the given spacing."""
    num_steps = int(num_steps)
    if num_steps < 1:
        raise ValueError(f"time_grid needs num_steps >= 1, got {num_steps}")
    t_start, t_end = float(t_start), float(t_end)
    if not (0.0 < t_end < t_start <= schedule.T):
        raise ValueError(f"time_grid needs 0 < t_end < t_start <= T={schedule.T}, got t_start={t_start}, t_end={t_end}")
    f64 = dict(dtype=torch.float64, device=device)
    if spacing == "logSNR":
        lam = schedule.lambda_(torch.tensor([t_start, t_end], **f64))
        ts = schedule.t_from_lambda(torch.linspace(0.0, 1.0, num_steps + 1, **f64) * (lam[1] - lam[0]) + lam[0])
    elif spacing == "uniform":
        ts = torch.linspace(t_start, t_end, num_steps + 1, **f64)
    elif spacing == "quadratic":
        ts = torch.linspace(t_start**0.5, t_end**0.5, num_steps + 1, **f64) ** 2
    else:
        raise ValueError(f"unknown time-grid spacing {spacing!r}; expected one of {SPACINGS}")
    ts[0], ts[-1] = t_start, t_end
    return ts.to(dtype)
