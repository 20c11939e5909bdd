"""The two-stage controller unrolled: LQR tracker → lagged kinematic bicycle, for B reference trajectories at once.

This is nuPlan's `TwoStageController(LQRTracker, KinematicBicycleModel)` applied step by step to a fixed reference
(PDM's `PDMSimulator`), and with `horizon=1` it is one closed-loop ego update. Shared by the PDM scorer (K candidates)
and the closed-loop harness (batched over scenarios).
"""
from __future__ import annotations

from typing import Optional, Union

import numpy as np
import torch

from rapid_planner.dynamics.kinematic_bicycle import BicycleConfig, stack_state, step
from rapid_planner.dynamics.lqr import BatchLQRTracker, LQRConfig
from rapid_planner.dynamics.vehicle import EGO_STATE_DIM
from rapid_planner.dynamics.vehicle import EgoStateIndex as S

ArrayLike = Union[np.ndarray, torch.Tensor]


def ego_state_from_scene(scene, device: Optional[Union[str, torch.device]] = None) -> torch.Tensor:
    """The current ego state [11] (float64) of a `Scene` (rear axle, body-frame velocity / acceleration)."""
    ego = scene.ego
    state = torch.zeros(EGO_STATE_DIM, dtype=torch.float64)
    state[S.X], state[S.Y], state[S.HEADING] = (float(v) for v in ego.rear_axle[-1])
    state[S.VELOCITY_X], state[S.VELOCITY_Y] = (float(v) for v in ego.velocity[-1])
    state[S.ACCELERATION_X], state[S.ACCELERATION_Y] = (float(v) for v in ego.acceleration[-1])
    state[S.STEERING_ANGLE] = float(ego.steering_angle[-1])
    state[S.ANGULAR_VELOCITY] = float(ego.angular_velocity[-1])
    if not torch.isfinite(state).all():
        raise ValueError(f"scene {scene.token!r}: the current ego state has non-finite values: {state.tolist()}")
    return state.to(device) if device is not None else state


def track_trajectories(
    ego_state: ArrayLike,
    trajectories: ArrayLike,
    dt: float = 0.1,
    horizon: Optional[int] = None,
    *,
    includes_current: bool = False,
    tracker: Optional[LQRConfig] = None,
    bicycle: Optional[BicycleConfig] = None,
    backend: str = "auto",
) -> torch.Tensor:
    """Simulate B reference trajectories with the LQR tracker + kinematic bicycle.

    :param ego_state: [11] or [B, 11] initial ego state(s) (`EgoStateIndex` layout, rear axle, global frame).
    :param trajectories: [B, H, 3] rear-axle reference poses (x, y, heading) every `dt`; the first one is at t = dt
        unless `includes_current`, in which case index 0 is the reference at t = 0. Without it the current ego pose is
        prepended (what a planner's `InterpolatedTrajectory` starting at the current state gives the devkit).
    :param dt: [s] sampling of the reference and of the simulation.
    :param horizon: steps to simulate (default: the whole reference, H).
    :param backend: "auto" (numpy loop on CPU, torch on CUDA), "numpy" or "torch"; results agree to float64 rounding.
    :return: [B, horizon + 1, 11] float64 states; index 0 is the initial state.
    """
    tracker_cfg = tracker or LQRConfig(discretization_time=dt)
    bicycle_cfg = bicycle or BicycleConfig(vehicle=tracker_cfg.vehicle)
    if abs(tracker_cfg.discretization_time - dt) > 1e-12:
        raise ValueError(f"tracker discretization_time {tracker_cfg.discretization_time} != dt {dt}")
    traj = torch.as_tensor(trajectories, dtype=torch.float64)
    if traj.ndim != 3 or traj.shape[-1] != 3:
        raise ValueError(f"trajectories must be [B, H, 3], got {tuple(traj.shape)}")
    if not torch.isfinite(traj).all():
        raise ValueError("trajectories contain non-finite values")
    state = torch.as_tensor(ego_state, dtype=torch.float64, device=traj.device)
    if state.ndim == 1:
        state = state.expand(traj.shape[0], -1)
    if state.shape != (traj.shape[0], EGO_STATE_DIM):
        raise ValueError(f"ego_state must be [{EGO_STATE_DIM}] or [B, {EGO_STATE_DIM}], got {tuple(state.shape)}")
    poses = traj if includes_current else torch.cat([state[:, None, :3], traj], dim=1)
    max_steps = poses.shape[1] - 1
    horizon = max_steps if horizon is None else int(horizon)
    if not 0 <= horizon <= max_steps:
        raise ValueError(f"horizon {horizon} outside [0, {max_steps}] for a reference of {poses.shape[1]} poses")

    lqr = BatchLQRTracker(tracker_cfg)
    ref = lqr.prepare(poses, horizon)
    # The rollout is sequential: ~60 element-wise operations per step on [B] arrays. On the CPU numpy's per-operation
    # overhead is ~3x lower than torch's, so the loop runs there (same code, `xp` namespace); on CUDA it stays in torch.
    use_numpy = backend == "numpy" or (backend == "auto" and state.device.type == "cpu")
    if backend not in ("auto", "numpy", "torch"):
        raise ValueError(f"backend must be 'auto', 'numpy' or 'torch', got {backend!r}")
    xp = np if use_numpy else torch
    if use_numpy:
        ref = {key: value.cpu().numpy() for key, value in ref.items()}
        s0 = state.cpu().numpy()
    else:
        s0 = state
    x, y, heading, velocity = s0[:, S.X], s0[:, S.Y], s0[:, S.HEADING], s0[:, S.VELOCITY_X]
    accel, steering, yaw_rate = s0[:, S.ACCELERATION_X], s0[:, S.STEERING_ANGLE], s0[:, S.ANGULAR_VELOCITY]
    steps = []
    for t in range(horizon):
        accel_cmd, steering_rate_cmd = lqr.command(xp, ref, t, x, y, heading, velocity, steering)
        out = step(xp, x, y, heading, velocity, accel, steering, yaw_rate, accel_cmd, steering_rate_cmd, dt, bicycle_cfg)
        x, y, heading, velocity, accel, steering, _, yaw_rate, _ = out
        steps.append(out)
    if not steps:
        return state[:, None].clone()
    future = stack_state(xp, tuple(xp.stack(list(c), 1) for c in zip(*steps)))  # [B, horizon, 11]
    future = torch.as_tensor(future, dtype=torch.float64, device=state.device) if use_numpy else future
    return torch.cat([state[:, None], future], dim=1)
