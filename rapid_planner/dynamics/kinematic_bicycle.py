"""Batched kinematic bicycle model (rear-axle reference) with first-order actuator lags, as nuPlan's
`KinematicBicycleModel`: the commanded acceleration and steering angle pass through low-pass filters
(time constants 0.2 s and 0.05 s), then pose, speed and steering are Euler-integrated over one step.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Tuple

import torch

from rapid_planner.dynamics.vehicle import EgoStateIndex as S
from rapid_planner.dynamics.vehicle import VehicleParameters
from rapid_planner.geometry.angles import wrap_angle


@dataclass
class BicycleConfig:
    """Motion-model constants (nuPlan defaults)."""

    max_steering_angle: float = math.pi / 3  # [rad] steering angle clip
    accel_time_constant: float = 0.2  # [s] first-order lag of the acceleration command
    steering_angle_time_constant: float = 0.05  # [s] first-order lag of the steering angle
    vehicle: VehicleParameters = field(default_factory=VehicleParameters)  # geometry (wheel base)


def step(xp, x, y, heading, velocity, accel, steering, yaw_rate, accel_cmd, steering_rate_cmd, dt: float,
         config: BicycleConfig) -> Tuple:
    """One step on state components [B] of array namespace `xp` (`torch` or `numpy`).

    :return: next (x, y, heading, velocity, acceleration, steering angle, steering rate, yaw rate, yaw acceleration).
    """
    wheel_base = config.vehicle.wheel_base
    # first-order lags: x ← x + dt / (dt + τ) · (x_ideal − x)
    accel_filtered = accel + (dt / (dt + config.accel_time_constant)) * (accel_cmd - accel)
    steering_rate = (dt / (dt + config.steering_angle_time_constant)) * steering_rate_cmd  # (δ_filtered − δ) / dt
    # Euler integration with the state before the step (velocity, heading, steering)
    speed_dt = velocity * dt
    next_x = x + speed_dt * xp.cos(heading)
    next_y = y + speed_dt * xp.sin(heading)
    next_heading = wrap_angle(heading + speed_dt * xp.tan(steering) / wheel_base)
    next_velocity = velocity + accel_filtered * dt
    next_steering = xp.clip(steering + steering_rate * dt, -config.max_steering_angle, config.max_steering_angle)
    next_yaw_rate = next_velocity * xp.tan(next_steering) / wheel_base
    yaw_accel = (next_yaw_rate - yaw_rate) / dt
    return next_x, next_y, next_heading, next_velocity, accel_filtered, next_steering, steering_rate, next_yaw_rate, \
        yaw_accel


def propagate(
    states: torch.Tensor, accel_cmd: torch.Tensor, steering_rate_cmd: torch.Tensor, dt: float, config: BicycleConfig
) -> torch.Tensor:
    """One step of the lagged kinematic bicycle on [B, 11] states (`EgoStateIndex` layout).

    :param accel_cmd: [B] ideal longitudinal acceleration (m/s²) from the tracker.
    :param steering_rate_cmd: [B] ideal steering rate (rad/s) from the tracker.
    :param dt: [s] step length.
    :return: [B, 11] the states after `dt`.
    """
    out = step(torch, states[:, S.X], states[:, S.Y], states[:, S.HEADING], states[:, S.VELOCITY_X],
               states[:, S.ACCELERATION_X], states[:, S.STEERING_ANGLE], states[:, S.ANGULAR_VELOCITY], accel_cmd,
               steering_rate_cmd, dt, config)
    return stack_state(torch, out)


def stack_state(xp, components: Tuple) -> "torch.Tensor":
    """[..., 11] state from `step`'s output components (lateral velocity and acceleration are 0)."""
    x, y, heading, velocity, accel, steering, steering_rate, yaw_rate, yaw_accel = components
    zeros = 0.0 * velocity
    return xp.stack([x, y, heading, velocity, zeros, accel, zeros, steering, steering_rate, yaw_rate, yaw_accel], -1)
