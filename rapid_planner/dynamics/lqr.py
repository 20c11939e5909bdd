"""Batched LQR trajectory tracker, as nuPlan's `LQRTracker` (tracker/lqr.py + tracker_utils.py), in torch.

Two decoupled one-step LQR problems per control step:
- longitudinal: state v, input a; hold `a` over the horizon N: v_N = v_0 + N·dt·a, track the reference velocity at
  the look-ahead time t + N·dt;
- lateral: state [lateral error, heading error, steering angle], input steering rate held over the horizon, with the
  linear time-varying small-angle dynamics e₁' = e₁ + v·dt·e₂, e₂' = e₂ + v·dt/L·δ − v·κ·dt, δ' = δ + dt·u; the
  N-step map x_N = A·x_0 + B·u + g is accumulated in closed form (cumulative sums) instead of N matrix products.
Below `stopping_velocity` (reference and current), a proportional stopping controller replaces both.

The reference velocity and curvature profiles are fitted once per trajectory by the devkit's two regularised
least-squares problems (`get_velocity_curvature_profiles_with_derivatives_from_poses`): displacements → initial
velocity + accelerations (jerk penalty), heading changes → initial curvature + curvature rates (curvature-rate penalty).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Dict, Tuple

import torch

from rapid_planner.dynamics.vehicle import VehicleParameters
from rapid_planner.geometry.angles import wrap_angle

INITIAL_CURVATURE_PENALTY = 1e-10  # devkit's small weight on the initial curvature (conditioning at zero speed)


@dataclass
class LQRConfig:
    """Tracker constants (nuPlan / PDM defaults)."""

    q_longitudinal: float = 10.0  # velocity-error weight
    r_longitudinal: float = 1.0  # acceleration weight
    q_lateral: Tuple[float, float, float] = (1.0, 10.0, 0.0)  # lateral error, heading error, steering angle weights
    r_lateral: float = 1.0  # steering-rate weight
    discretization_time: float = 0.1  # [s] step of the linearised dynamics and of the reference poses
    tracking_horizon: int = 10  # look-ahead steps N
    jerk_penalty: float = 1e-4  # regulariser of the velocity-profile fit
    curvature_rate_penalty: float = 1e-2  # regulariser of the curvature-profile fit
    stopping_proportional_gain: float = 0.5  # P gain of the stopping controller
    stopping_velocity: float = 0.2  # [m/s] below this (reference and current) the stopping controller acts
    vehicle: VehicleParameters = field(default_factory=VehicleParameters)  # geometry (wheel base)


@lru_cache(maxsize=32)
def _velocity_fit_operator(num_displacements: int, dt: float, jerk_penalty: float) -> torch.Tensor:
    """(AᵀA + λ RᵀR)⁻¹ of the velocity fit. Because cos² + sin² = 1, AᵀA does not depend on the headings."""
    m = num_displacements
    # Ã[k, 0] = dt, Ã[k, j] = dt² for 1 ≤ j ≤ k (the x and y rows of A collapse onto this after AᵀA)
    a = torch.tril(torch.full((m, m), dt * dt, dtype=torch.float64))
    a[:, 0] = dt
    gram = a.T @ a
    if m > 2:
        diff = torch.zeros(m - 2, m, dtype=torch.float64)  # jerk = differences of a_1..a_{m-1}
        idx = torch.arange(m - 2)
        diff[idx, idx + 1] = -1.0
        diff[idx, idx + 2] = 1.0
        gram = gram + jerk_penalty * diff.T @ diff
    return torch.linalg.pinv(gram)


def fit_velocity_curvature_profiles(
    poses: torch.Tensor, dt: float, jerk_penalty: float, curvature_rate_penalty: float
) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Joint velocity / curvature estimation from poses sampled every `dt` (devkit tracker_utils, batched).

    :param poses: [B, N, 3] x, y, heading.
    :return: velocity [B, N-1], acceleration [B, N-2], curvature [B, N-1], curvature rate [B, N-2].
    """
    if poses.shape[-2] < 3:
        raise ValueError(f"need at least 3 reference poses to fit velocity and curvature, got {poses.shape[-2]}")
    poses = poses.to(torch.float64)
    diffs = poses[:, 1:] - poses[:, :-1]
    heading_disp = wrap_angle(diffs[..., 2])
    heading = poses[:, :-1, 2]
    m = diffs.shape[1]
    # Aᵀy: column 0 → dt·Σ_k s_k, column j ≥ 1 → dt²·Σ_{k ≥ j} s_k, s_k = displacement k along heading k
    along = diffs[..., 0] * torch.cos(heading) + diffs[..., 1] * torch.sin(heading)
    tail = torch.flip(torch.cumsum(torch.flip(along, [-1]), -1), [-1])
    aty = torch.cat([dt * tail[:, :1], dt * dt * tail[:, 1:]], dim=-1)
    op = _velocity_fit_operator(m, float(dt), float(jerk_penalty)).to(poses.device)
    sol = aty @ op.T
    acceleration = sol[:, 1:]
    velocity = sol[:, :1] + torch.cat([torch.zeros_like(sol[:, :1]), torch.cumsum(acceleration * dt, -1)], -1)

    # curvature fit: A = diag(v) · L, L[i, 0] = dt, L[i, j] = dt² (1 ≤ j ≤ i); Q = λ I with Q[0, 0] = 1e-10
    low = torch.tril(torch.full((m, m), dt * dt, dtype=torch.float64, device=poses.device))
    low[:, 0] = dt
    a_mat = velocity[:, :, None] * low
    gram = a_mat.transpose(1, 2) @ a_mat
    reg = torch.full((m,), float(curvature_rate_penalty), dtype=torch.float64, device=poses.device)
    reg[0] = INITIAL_CURVATURE_PENALTY
    gram = gram + torch.diag(reg)
    rhs = (a_mat.transpose(1, 2) @ heading_disp[:, :, None])[..., 0]
    sol_k = torch.linalg.solve(gram, rhs)
    curvature_rate = sol_k[:, 1:]
    curvature = sol_k[:, :1] + torch.cat([torch.zeros_like(sol_k[:, :1]), torch.cumsum(curvature_rate * dt, -1)], -1)
    return velocity, acceleration, curvature, curvature_rate


class BatchLQRTracker:
    """LQR tracker for B reference trajectories at once (nuPlan `LQRTracker` semantics).

    `prepare(poses)` fits the reference profiles and precomputes everything that does not depend on the ego state
    (reference poses per step, look-ahead velocity, curvature window sums); `command(step, ...)` is then a few dozen
    element-wise operations, written against an array namespace (`torch` or `numpy`) so the sequential rollout can
    run on whichever has the lower per-operation overhead.
    """

    def __init__(self, config: LQRConfig = LQRConfig()):
        self.config = config
        if config.tracking_horizon < 2:
            raise ValueError("tracking_horizon must be > 1 (steering rate has no effect otherwise)")
        c = config
        d, n, wb = c.discretization_time, c.tracking_horizon, c.vehicle.wheel_base
        b_lon = n * d
        self._k_lon = -(b_lon * c.q_longitudinal) / (b_lon * c.q_longitudinal * b_lon + c.r_longitudinal)
        k = torch.arange(n, dtype=torch.float64)
        t2 = k * (k - 1) / 2  # Σ_{j<k} j
        u2 = (k - 1) * k * (2 * k - 1) / 6  # Σ_{j<k} j²
        s0, s1, s2 = float(n), float(k.sum()), float((k * k).sum())
        # Monomials m = [v, a·d, v², v·a·d, (a·d)²]; each horizon quantity below is m @ column (see module docstring):
        #   e1 gain on e2_0: d(v S0 + ad S1);  e1 gain on δ0: (d²/L)(v² S1 + v·ad (ΣT2 + S2) + ad² Σ kT2)
        #   e2 gain on δ0: (d/L)(v S0 + ad S1); b1: (d³/L)(v² ΣT2 + v·ad (ΣU2 + ΣkT2) + ad² ΣkU2); b2: (d²/L)(v S1 + ad S2)
        cols = torch.zeros(5, 5, dtype=torch.float64)
        cols[0, 0], cols[1, 0] = d * s0, d * s1
        cols[2, 1], cols[3, 1], cols[4, 1] = (d * d / wb) * s1, (d * d / wb) * (t2.sum() + s2), (d * d / wb) * (k * t2).sum()
        cols[0, 2], cols[1, 2] = (d / wb) * s0, (d / wb) * s1
        cols[2, 3], cols[3, 3], cols[4, 3] = (d ** 3 / wb) * t2.sum(), (d ** 3 / wb) * (u2.sum() + (k * t2).sum()), (
            d ** 3 / wb) * (k * u2).sum()
        cols[0, 4], cols[1, 4] = (d * d / wb) * s1, (d * d / wb) * s2
        self._gain_columns = cols
        # curvature-window weights: affine e1 term −d²(v² Σ_k C0_k + v·ad Σ_k (C1_k + k C0_k) + ad² Σ_k k C1_k) with
        # C0_k = Σ_{j<k} κ_j, C1_k = Σ_{j<k} j κ_j; affine e2 term −d(v Σκ + ad Σ kκ)
        after = (k[None, :] > k[:, None]).to(torch.float64)  # [j, k]: k > j
        w = torch.zeros(n, 5, 2, dtype=torch.float64)  # [curvature index j, monomial, (e1, e2)]
        w[:, 2, 0] = -d * d * after.sum(1)
        w[:, 3, 0] = -d * d * (k[:, None] * after + after * k[None, :]).sum(1)
        w[:, 4, 0] = -d * d * (k[:, None] * after * k[None, :]).sum(1)
        w[:, 0, 1] = -d
        w[:, 1, 1] = -d * k
        self._curvature_weights = w

    def reference_profiles(self, poses: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """Velocity and curvature profiles [B, N-1] of reference poses [B, N, 3] sampled every `discretization_time`."""
        c = self.config
        velocity, _, curvature, _ = fit_velocity_curvature_profiles(
            poses, c.discretization_time, c.jerk_penalty, c.curvature_rate_penalty)
        return velocity, curvature

    def prepare(self, poses: torch.Tensor, steps: int) -> Dict[str, torch.Tensor]:
        """State-independent per-step quantities for `steps` control steps on reference poses [B, N, 3].

        :return: tensors with a leading step axis [steps, B, ...]: reference x, y, heading, sin, cos, look-ahead
            velocity, stop-eligibility of the reference, and the curvature affine coefficients [steps, B, 5, 2].
        """
        c = self.config
        velocity, curvature = self.reference_profiles(poses)
        last = velocity.shape[1] - 1
        t = torch.arange(steps, device=poses.device)
        ref = poses[:, :steps].to(torch.float64).permute(1, 0, 2)  # [steps, B, 3]
        v_ref = velocity[:, torch.clamp(t + c.tracking_horizon, max=last)].T  # [steps, B]
        window = torch.clamp(t[:, None] + torch.arange(c.tracking_horizon, device=poses.device)[None], max=last)
        kappa = curvature[:, window].permute(1, 0, 2)  # [steps, B, N]
        affine = torch.einsum("sbj,jmo->sbmo", kappa, self._curvature_weights.to(poses.device))
        return {
            "x": ref[..., 0], "y": ref[..., 1], "heading": ref[..., 2],
            "sin": torch.sin(ref[..., 2]), "cos": torch.cos(ref[..., 2]),
            "v_ref": v_ref, "ref_stopped": v_ref <= c.stopping_velocity, "affine": affine,
            "gain_columns": self._gain_columns.to(poses.device),
        }

    def command(self, xp, ref: Dict, step: int, x, y, heading, velocity, steering) -> Tuple:
        """Acceleration and steering-rate commands [B] at control step `step` (arrays of namespace `xp`)."""
        c = self.config
        dx, dy = x - ref["x"][step], y - ref["y"][step]
        e1 = dy * ref["cos"][step] - dx * ref["sin"][step]
        e2 = wrap_angle(heading - ref["heading"][step])
        v_ref = ref["v_ref"][step]
        accel = self._k_lon * (velocity - v_ref)
        ad = accel * c.discretization_time
        mono = xp.stack([velocity, ad, velocity * velocity, velocity * ad, ad * ad], -1)  # [B, 5]
        gains = mono @ ref["gain_columns"]  # [B, 5]: e1←e2_0, e1←δ0, e2←δ0, b1, b2
        aff = (mono[:, :, None] * ref["affine"][step]).sum(1)  # [B, 2]
        e1_n = e1 + e2 * gains[:, 0] + steering * gains[:, 1] + aff[:, 0]
        e2_n = wrap_angle(e2 + steering * gains[:, 2] + aff[:, 1])
        b1, b2, b3 = gains[:, 3], gains[:, 4], c.tracking_horizon * c.discretization_time
        q1, q2, q3 = c.q_lateral
        steering_rate = -(q1 * b1 * e1_n + q2 * b2 * e2_n + (q3 * b3) * steering) / (
            q1 * b1 * b1 + q2 * b2 * b2 + (q3 * b3 * b3 + c.r_lateral))
        stop = ref["ref_stopped"][step] & (velocity <= c.stopping_velocity)
        accel = xp.where(stop, -c.stopping_proportional_gain * (velocity - v_ref), accel)
        steering_rate = xp.where(stop, 0.0 * steering_rate, steering_rate)
        return accel, steering_rate
