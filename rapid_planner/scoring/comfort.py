"""nuPlan's comfort checks over ego-state trajectories, batched (torch): Savitzky–Golay accelerations, jerks, yaw
rate and yaw acceleration of the devkit's state extractors, each within its bound. One function for the PDM scorer
(K candidates, PDM's windows) and the closed-loop metric `ego_is_comfortable` (one history, the devkit's windows).
"""
from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import torch
from scipy.signal import savgol_filter

from rapid_planner.dynamics.vehicle import EgoStateIndex as S
from rapid_planner.dynamics.vehicle import VehicleParameters
from rapid_planner.scoring.config import ComfortBounds

COMFORT_CHECKS = ("lon_acceleration", "lat_acceleration", "jerk", "lon_jerk", "yaw_acceleration", "yaw_rate")


@lru_cache(maxsize=64)
def _savgol_operator(n: int, window: int, poly: int, deriv: int, delta: float) -> torch.Tensor:
    """The Savitzky–Golay filter (scipy, mode 'interp') as a linear map [n, n]: filtered = op @ signal."""
    window = min(window, n)
    return torch.as_tensor(savgol_filter(np.eye(n), window, poly, deriv=deriv, delta=delta, axis=0))


def _sg(signal: torch.Tensor, window: int, poly: int, deriv: int = 0, delta: float = 1.0) -> torch.Tensor:
    op = _savgol_operator(signal.shape[-1], window, poly, deriv, float(delta)).to(signal.device)
    return torch.round(signal @ op.T, decimals=8)


def comfort_within_bounds(states: torch.Tensor, bounds: ComfortBounds, dt: float,
                          vehicle: VehicleParameters = VehicleParameters()) -> torch.Tensor:
    """The six nuPlan comfort checks [K, 6] (`COMFORT_CHECKS` order) over ego states [K, T, 11] sampled every `dt`,
    with the Savitzky–Golay windows of `bounds` (accelerations optionally shifted to the box centre)."""
    n = states.shape[1]
    if n < 4:
        raise ValueError(f"comfort needs at least 4 states, got {n}")
    ax, ay = states[..., S.ACCELERATION_X], states[..., S.ACCELERATION_Y]
    if bounds.accel_at_center:  # devkit get_acceleration_shifted with displacement (r, 0)
        r = vehicle.rear_axle_to_center
        ax = ax + r * states[..., S.ANGULAR_VELOCITY] ** 2 + r * states[..., S.ANGULAR_ACCELERATION]
    lon_acc = _sg(ax, bounds.accel_window or n, 2)
    lat_acc = _sg(ay, bounds.accel_window or n, 2)
    magnitude = _sg(torch.hypot(states[..., S.ACCELERATION_X], states[..., S.ACCELERATION_Y]), 8, 2)
    jerk = _sg(magnitude, bounds.jerk_window or n, 2, 1, dt)
    lon_jerk = _sg(_sg(ax, 8, 2), bounds.lon_jerk_window or n, 2, 1, dt)
    yaw = states[..., S.HEADING]
    unwrapped = yaw.clone()
    unwrapped[:, 1:] = yaw[:, 1:] - 2 * math.pi * torch.cumsum(torch.round(torch.diff(yaw, dim=-1) / (2 * math.pi)), -1)
    yaw_accel = _sg(unwrapped, 5, 3, 2, dt)
    yaw_rate = _sg(unwrapped, 5, 2, 1, dt)

    def within(x, lo, hi):
        return ((x > lo) & (x < hi)).all(-1)

    return torch.stack([
        within(lon_acc, bounds.min_lon_accel, bounds.max_lon_accel),
        within(lat_acc, -bounds.max_abs_lat_accel, bounds.max_abs_lat_accel),
        within(jerk, -bounds.max_abs_mag_jerk, bounds.max_abs_mag_jerk),
        within(lon_jerk, -bounds.max_abs_lon_jerk, bounds.max_abs_lon_jerk),
        within(yaw_accel, -bounds.max_abs_yaw_accel, bounds.max_abs_yaw_accel),
        within(yaw_rate, -bounds.max_abs_yaw_rate, bounds.max_abs_yaw_rate),
    ], -1)
