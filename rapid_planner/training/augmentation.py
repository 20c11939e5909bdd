"""DiffusionPlanner's state-perturbation augmentation, batched in torch (any device).

With some probability per sample (official: 0.5, and never below 2 m/s), the current ego state is perturbed by uniform
noise — position (lateral ±0.75 m), heading (±0.35 rad), speed (±1 m/s), lateral speed (±0.5), accelerations
(±0.2, ±0.1) — and the first 2 s of the expert future are refit so that the ego rejoins it smoothly from the perturbed
state: per axis, a quintic polynomial p(t) = Σ c_k t^k over t ∈ [0, 2.1 s] with

    p(0) = p0,  p'(0) = v0 (cos θ0, sin θ0),  p''(0) = a0 (cos θ0, sin θ0) + v0 ω0 (-sin θ0, cos θ0),
    p(T), p'(T), p''(T) from the expert future at step 21 (T = 2.1 s, finite differences of steps 19-21),

where θ0 points from the perturbed position to the expert position at 1.1 s, v0 = |(vx, vy)|, a0 = |(ax, ay)| and
ω0 the yaw rate. Steps 1-20 take the polynomial's positions and the heading of each step's chord. Then the whole
sample (neighbours, static objects, lanes, route lanes, every future) moves into the perturbed ego frame, so that the
perturbed ego is again at the origin heading along +x, as the planner sees it at inference. Padded (all-zero) rows and
unobserved future steps stay exactly zero.

The batch is a `FeatureCache` batch (raw features, `ego_dynamics`, `future`, `future_valid`); nothing is modified in
place. Facts from the official `utils/data_augmentation.py`; the official `augment_prob` p perturbs when a uniform draw
is >= p (probability 1 - p), here `probability` is the chance to perturb (the same at 0.5).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, Mapping, Optional, Tuple

import torch
from torch import Tensor

from rapid_planner.dynamics.vehicle import pacifica
from rapid_planner.geometry.angles import wrap_angle, xycs_from_xyh, xyh_from_xycs

# noise order: x, y, heading, vx, vy, ax, ay, steering, yaw rate
_NOISE_LOW = (0.0, -0.75, -0.35, -1.0, -0.5, -0.2, -0.1, 0.0, 0.0)
_NOISE_HIGH = (0.0, 0.75, 0.35, 1.0, 0.5, 0.2, 0.1, 0.0, 0.0)


@dataclass(frozen=True)
class StatePerturbationConfig:
    """The official augmentation's settings."""

    probability: float = 0.5  # chance that a sample is perturbed
    noise_low: Tuple[float, ...] = _NOISE_LOW  # uniform noise lower bounds (x, y, heading, vx, vy, ax, ay, steer, yaw rate)
    noise_high: Tuple[float, ...] = _NOISE_HIGH  # uniform noise upper bounds, same order
    min_speed: float = 2.0  # [m/s] samples with |vx| below this are never perturbed
    refine_steps: int = 20  # future steps refit by the polynomial (2 s at 10 Hz)
    dt: float = 0.1  # [s] trajectory step
    max_yaw_rate: float = 0.85  # [rad/s] the perturbed yaw rate is clipped to this
    stopped_speed: float = 0.2  # [m/s] below this the perturbed steering and yaw rate are 0
    max_steering: float = 2.0 / 3.0 * math.pi  # [rad] steering clip
    wheel_base: float = pacifica().wheel_base  # [m] for steering = atan(yaw rate * wheel base / |v|)


def _rotate(v: Tensor, c: Tensor, s: Tensor) -> Tensor:
    """Free vectors [B, ..., 2] into a frame rotated by heading (cos c, sin s) per sample [B]."""
    shape = (-1,) + (1,) * (v.dim() - 2)
    c, s = c.reshape(shape), s.reshape(shape)
    x, y = v[..., 0], v[..., 1]
    return torch.stack([c * x + s * y, c * y - s * x], dim=-1)


def _to_frame(x: Tensor, origin: Tensor, c: Tensor, s: Tensor, point_slices, vector_slices,
              keep: Optional[Tensor] = None) -> Tensor:
    """Rows of x [B, ..., D] into the frame at origin [B, 2] with heading (c, s): `point_slices` are positions,
    `vector_slices` free vectors. Rows that were all zero (or where `keep` is False) stay zero."""
    out = x.clone()
    shape = (-1,) + (1,) * (x.dim() - 2) + (2,)
    for sl in point_slices:
        out[..., sl] = _rotate(x[..., sl] - origin.reshape(shape), c, s)
    for sl in vector_slices:
        out[..., sl] = _rotate(x[..., sl], c, s)
    if keep is None:
        keep = (x != 0).any(dim=-1)
    return out * keep.unsqueeze(-1).to(out.dtype)


def _quintic_basis(cfg: StatePerturbationConfig, dtype, device) -> Tuple[Tensor, Tensor]:
    """(inverse of the 6x6 boundary-condition matrix at t = 0 and T, powers [N, 6] of t = dt … N dt)."""
    T = (cfg.refine_steps + 1) * cfg.dt
    m = torch.tensor([
        [1, 0, 0, 0, 0, 0],
        [0, 1, 0, 0, 0, 0],
        [0, 0, 2, 0, 0, 0],
        [1, T, T ** 2, T ** 3, T ** 4, T ** 5],
        [0, 1, 2 * T, 3 * T ** 2, 4 * T ** 3, 5 * T ** 4],
        [0, 0, 2, 6 * T, 12 * T ** 2, 20 * T ** 3],
    ], dtype=torch.float64)
    t = torch.arange(1, cfg.refine_steps + 1, dtype=torch.float64) * cfg.dt
    powers = t[:, None] ** torch.arange(6, dtype=torch.float64)[None, :]
    return torch.linalg.inv(m).to(dtype=dtype, device=device), powers.to(dtype=dtype, device=device)


def refit_ego_future(ego_future: Tensor, state: Tensor, cfg: StatePerturbationConfig) -> Tensor:
    """The quintic refit of the first `refine_steps` steps (module docstring).

    :param ego_future: [B, F, 3] x, y, heading of the expert future (current ego frame).
    :param state: [B, 9] perturbed x, y, heading, vx, vy, ax, ay, steering, yaw rate.
    :return: [B, F, 3] with steps 1 … refine_steps replaced.
    """
    n = cfg.refine_steps
    inv, powers = _quintic_basis(cfg, ego_future.dtype, ego_future.device)
    x0, y0 = state[:, 0], state[:, 1]
    mid = ego_future[:, n // 2]
    theta0 = torch.atan2(mid[:, 1] - y0, mid[:, 0] - x0)
    v0 = torch.linalg.vector_norm(state[:, 3:5], dim=-1)
    a0 = torch.linalg.vector_norm(state[:, 5:7], dim=-1)
    w0 = state[:, 8]
    end, prev, prev2 = ego_future[:, n], ego_future[:, n - 1], ego_future[:, n - 2]
    thetaT = end[:, 2]
    vT = torch.linalg.vector_norm(end[:, :2] - prev[:, :2], dim=-1) / cfg.dt
    aT = torch.linalg.vector_norm(end[:, :2] - 2 * prev[:, :2] + prev2[:, :2], dim=-1) / cfg.dt ** 2
    wT = wrap_angle(end[:, 2] - prev[:, 2]) / cfg.dt
    c0, s0, cT, sT = torch.cos(theta0), torch.sin(theta0), torch.cos(thetaT), torch.sin(thetaT)
    bx = torch.stack([x0, v0 * c0, a0 * c0 - v0 * s0 * w0, end[:, 0], vT * cT, aT * cT - vT * sT * wT], dim=-1)
    by = torch.stack([y0, v0 * s0, a0 * s0 + v0 * c0 * w0, end[:, 1], vT * sT, aT * sT + vT * cT * wT], dim=-1)
    px = (bx @ inv.T) @ powers.T  # [B, n]
    py = (by @ inv.T) @ powers.T
    dx = torch.diff(torch.cat([x0[:, None], px], dim=1), dim=1)
    dy = torch.diff(torch.cat([y0[:, None], py], dim=1), dim=1)
    refit = torch.stack([px, py, torch.atan2(dy, dx)], dim=-1)
    return torch.cat([refit, ego_future[:, n:]], dim=1)


def perturbed_states(ego_dynamics: Tensor, cfg: StatePerturbationConfig,
                     generator: Optional[torch.Generator] = None) -> Tuple[Tensor, Tensor]:
    """(which samples to perturb [B] bool, perturbed state [B, 9]: x, y, heading, vx, vy, ax, ay, steer, yaw rate).

    Random draws: one uniform per sample for the decision, then nine per sample for the noise (torch RNG, or
    `generator`, on the batch's device).
    """
    B, device, dtype = ego_dynamics.shape[0], ego_dynamics.device, ego_dynamics.dtype
    flag = torch.rand(B, device=device, generator=generator) < cfg.probability
    flag &= ego_dynamics[:, 0].abs() >= cfg.min_speed
    low = torch.tensor(cfg.noise_low, dtype=dtype, device=device)
    high = torch.tensor(cfg.noise_high, dtype=dtype, device=device)
    noise = low + (high - low) * torch.rand(B, len(cfg.noise_low), device=device, generator=generator, dtype=dtype)
    state = torch.cat([torch.zeros(B, 3, dtype=dtype, device=device), ego_dynamics], dim=-1) + noise
    speed = state[:, 3].clamp(min=0.0)
    yaw_rate = state[:, 8].clamp(-cfg.max_yaw_rate, cfg.max_yaw_rate)
    moving = speed.abs() >= cfg.stopped_speed
    steering = torch.atan(yaw_rate * cfg.wheel_base / speed.abs().clamp(min=cfg.stopped_speed))
    steering = torch.where(moving, steering.clamp(-cfg.max_steering, cfg.max_steering), torch.zeros_like(steering))
    yaw_rate = torch.where(moving, yaw_rate, torch.zeros_like(yaw_rate))
    state = torch.cat([state[:, :3], speed[:, None], state[:, 4:7], steering[:, None], yaw_rate[:, None]], dim=-1)
    return flag, state


def perturb_state(batch: Mapping[str, Tensor], cfg: StatePerturbationConfig = StatePerturbationConfig(),
                  generator: Optional[torch.Generator] = None) -> Dict[str, Tensor]:
    """The augmentation on a batch (module docstring); returns a new dict with the same keys, plus `augmented` [B]
    (which samples were perturbed) and `perturbation` [B, 9] (their perturbed state in the old ego frame, 0 for
    the others: x, y, heading, vx, vy, ax, ay, steering, yaw rate)."""
    out = dict(batch)
    flag, state = perturbed_states(batch["ego_dynamics"], cfg, generator)
    fut = batch["future"]
    valid = batch["future_valid"]
    ego = fut[:, 0]
    refit = xycs_from_xyh(refit_ego_future(xyh_from_xycs(ego), state, cfg))
    fut = torch.cat([torch.where(flag[:, None, None], refit, ego)[:, None], fut[:, 1:]], dim=1)

    # move everything into the perturbed ego frame (identity for samples that are not perturbed)
    zero = torch.zeros_like(state[:, 0])
    origin = torch.where(flag[:, None], state[:, :2], torch.zeros_like(state[:, :2]))
    heading = torch.where(flag, state[:, 2], zero)
    c, s = torch.cos(heading), torch.sin(heading)
    pos, cs = slice(0, 2), slice(2, 4)
    out["future"] = _to_frame(fut, origin, c, s, [pos], [cs], keep=valid)
    out["neighbor_agents_past"] = _to_frame(batch["neighbor_agents_past"], origin, c, s, [pos], [cs, slice(4, 6)])
    out["static_objects"] = _to_frame(batch["static_objects"], origin, c, s, [pos], [cs])
    lane_vectors = [slice(2, 4), slice(4, 6), slice(6, 8)]
    out["lanes"] = _to_frame(batch["lanes"], origin, c, s, [pos], lane_vectors)
    out["route_lanes"] = _to_frame(batch["route_lanes"], origin, c, s, [pos], lane_vectors)
    dyn = batch["ego_dynamics"]
    new_dyn = torch.cat([state[:, 3:5], state[:, 5:7], state[:, 7:9]], dim=-1)
    new_dyn = torch.cat([_rotate(new_dyn[:, 0:2], c, s), _rotate(new_dyn[:, 2:4], c, s), new_dyn[:, 4:]], dim=-1)
    out["ego_dynamics"] = torch.where(flag[:, None], new_dyn, dyn)
    out["augmented"] = flag
    out["perturbation"] = torch.where(flag[:, None], state, torch.zeros_like(state))
    return out


__all__ = ["StatePerturbationConfig", "perturb_state", "perturbed_states", "refit_ego_future"]
