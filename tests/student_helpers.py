"""Helpers of the student / distillation / deployment tests: a tiny teacher, random scenes, stand-in critics and an
analytic two-mode teacher (the exact posterior-mean denoiser of a two-Gaussian mixture of ego futures)."""
from __future__ import annotations

from typing import Dict, Optional

import torch
import torch.nn as nn
from torch import Tensor

from rapid_planner.benchmarks.teacher import synthetic_inputs
from rapid_planner.models.diffusion_planner.config import DiffusionPlannerConfig
from rapid_planner.teacher import Teacher


def tiny_config(future_len: int = 80) -> DiffusionPlannerConfig:
    """The fixture's tiny teacher; `future_len` shorter than 80 makes toy problems train in seconds."""
    config = DiffusionPlannerConfig.tiny()
    config.future_len = future_len
    return config


def perturbed_teacher(seed: int = 0, scale: float = 0.05) -> Teacher:
    """A tiny untrained teacher whose zero-initialised DiT layers are perturbed (so that F_θ is not identically 0)."""
    teacher = Teacher.untrained(tiny_config(), seed=seed)
    g = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for p in teacher.model.dit.parameters():
            p.add_(scale * torch.randn(p.shape, generator=g))
    return teacher


def raw_batch(batch: int = 3, seed: int = 0, config: Optional[DiffusionPlannerConfig] = None) -> Dict[str, Tensor]:
    """Random raw features with every slot occupied plus a raw ego future [B, 80, 3] (x, y, heading)."""
    config = config or tiny_config()
    raw = synthetic_inputs(config, batch=batch, seed=seed)
    g = torch.Generator().manual_seed(seed + 100)
    steps = torch.arange(1, config.future_len + 1, dtype=torch.float32)
    speed = 5.0 + 5.0 * torch.rand(batch, 1, generator=g)
    raw["ego_future"] = torch.stack([speed * 0.1 * steps, 0.02 * steps * torch.randn(batch, 1, generator=g),
                                     0.01 * steps * torch.randn(batch, 1, generator=g)], dim=-1)
    return raw


class LinearCritic(nn.Module):
    """Stand-in critic: Q̄(s, a) = <w, a> (+ 0 · s), so that ∇_a Q̄ = w everywhere."""

    def __init__(self, w: Tensor):
        super().__init__()
        self.register_buffer("w", w)

    def q(self, s: Tensor, a: Tensor) -> Tensor:
        return (a * self.w).flatten(-2).sum(-1) + 0.0 * s.sum(-1, keepdim=True)

    def state_input(self, encoded, ego_dynamics=None, raw=None) -> Tensor:
        from rapid_planner.models.critic import critic_state

        return critic_state(encoded)


class TwoModeTeacher(Teacher):
    """A tiny teacher (real encoder) whose denoiser is the exact posterior mean of ego futures a0 ~ ½ N(+m, s²I) +
    ½ N(-m, s²I) in the normalised space (neighbour slots: data 0). `m` is a fixed normalised trajectory."""

    def __init__(self, mode: Tensor, spread: float = 0.05, seed: int = 0):
        base = Teacher.untrained(tiny_config(mode.shape[0]), seed=seed)
        super().__init__(base.model, base.observation_normalizer, base.state_normalizer)
        self.mode = mode  # [F, 4]
        self.spread = spread
        from rapid_planner.diffusion.schedule import DEFAULT_SCHEDULE

        self.vp = DEFAULT_SCHEDULE

    def posterior_mean(self, x: Tensor, t: Tensor) -> Tensor:
        """E[a0 | x_t] for x [B, F, 4] at t [B]."""
        a = self.vp.alpha(t).to(x.dtype)[:, None, None]
        s = self.vp.sigma(t).to(x.dtype)[:, None, None]
        v = a ** 2 * self.spread ** 2 + s ** 2
        means = torch.stack([self.mode, -self.mode]).to(x)  # [2, F, 4]
        d2 = ((x[:, None] - a[:, None] * means[None]) ** 2).flatten(2).sum(-1)  # [B, 2]
        w = torch.softmax(-d2 / (2 * v[:, :, 0]), dim=-1)  # [B, 2]
        cond = means[None] + (a[:, None] * self.spread ** 2 / v[:, None]) * (x[:, None] - a[:, None] * means[None])
        return (w[:, :, None, None] * cond).sum(1)

    def denoise(self, x, t, encoded, inputs):
        shape = x.shape
        b, p = shape[:2]
        x = x.reshape(b, p, -1, 4)
        t = torch.as_tensor(t, dtype=x.dtype, device=x.device).expand(b)
        out = torch.zeros_like(x)
        out[:, :, 0] = x[:, :, 0]
        out[:, 0, 1:] = self.posterior_mean(x[:, 0, 1:], t)  # neighbours: data exactly 0, so E[a0 | x] = 0
        return out.reshape(shape)

    def samples(self, n: int, generator: torch.Generator) -> Tensor:
        """n normalised ego futures from the mixture [n, F, 4]."""
        sign = torch.where(torch.rand(n, generator=generator) < 0.5, -1.0, 1.0)[:, None, None]
        return sign * self.mode + self.spread * torch.randn((n,) + tuple(self.mode.shape), generator=generator)


def two_mode_pattern(future_len: int = 80) -> Tensor:
    """A normalised trajectory pattern m [F, 4]: the two modes ±m are mirror manoeuvres."""
    k = torch.linspace(0.0, 1.0, future_len)
    return torch.stack([0.6 * k, 0.5 * k ** 2 + 0.1, 0.3 * torch.ones_like(k), 0.4 * k], dim=-1)


def sparse_raw_batch(batch: int = 3, seed: int = 0, config: Optional[DiffusionPlannerConfig] = None,
                     lanes: int = 2, neighbors: int = 1) -> Dict[str, Tensor]:
    """`raw_batch` with only a few occupied slots (the encoder skips padded ones: cheap training batches)."""
    raw = raw_batch(batch, seed, config)
    raw["neighbor_agents_past"][:, neighbors:] = 0.0
    raw["static_objects"][:] = 0.0
    for key in ("lanes", "lanes_speed_limit", "lanes_has_speed_limit"):
        raw[key][:, lanes:] = 0
    for key in ("route_lanes", "route_lanes_speed_limit", "route_lanes_has_speed_limit"):
        raw[key][:, 1:] = 0
    return raw
