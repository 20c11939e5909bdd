"""The ego's own dynamics at the current frame, which DiffusionPlanner's inputs leave out.

At inference the official `ego_current_state` is the constant [0, 0, 1, 0, 0, …] and the encoder reads only its pose,
so nothing the teacher's encoder sees carries the ego's speed. The official training data computes the ego's state as
`calculate_additional_ego_states` does; `ego_dynamics` is that computation on a `Scene`:

    [vx, vy, ax, ay, steering, yaw rate]   (rear axle, body frame; m/s, m/s², rad, rad/s)

yaw rate from the last two poses, steering = atan(yaw rate · wheel base / |vx|), both 0 below 0.2 m/s and clipped as
the official code clips them. The feature cache stores it as the teacher's training state, and the critic may read it
beside the encoder summary (`models.critic`, `CriticConfig.ego_dynamics`).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from rapid_planner.data.scene import Scene
from rapid_planner.dynamics.vehicle import pacifica

EGO_DYNAMICS_DIM = 6  # vx, vy, ax, ay, steering angle, yaw rate

# The official `calculate_additional_ego_states` thresholds.
STOPPED_SPEED = 0.2  # [m/s] below this, steering and yaw rate are 0
MAX_STEERING = 2.0 / 3.0 * np.pi  # [rad]
MAX_YAW_RATE = 0.95  # [rad/s]


def ego_dynamics(scene: Scene) -> np.ndarray:
    """[6] float32: vx, vy, ax, ay, steering, yaw rate of the scene's current frame (module docstring)."""
    ego = scene.ego
    vx, vy = (float(v) for v in ego.velocity[-1])
    ax, ay = (float(a) for a in ego.acceleration[-1])
    steering = yaw_rate = 0.0
    if len(ego.timestamps_us) >= 2 and abs(vx) >= STOPPED_SPEED:
        dt = (int(ego.timestamps_us[-1]) - int(ego.timestamps_us[-2])) * 1e-6
        dh = float(ego.rear_axle[-1, 2] - ego.rear_axle[-2, 2])
        dh = (dh + np.pi) % (2.0 * np.pi) - np.pi
        yaw_rate = dh / dt if dt > 0 else 0.0
        steering = float(np.clip(np.arctan(yaw_rate * pacifica().wheel_base / abs(vx)), -MAX_STEERING, MAX_STEERING))
        yaw_rate = float(np.clip(yaw_rate, -MAX_YAW_RATE, MAX_YAW_RATE))
    return np.array([vx, vy, ax, ay, steering, yaw_rate], dtype=np.float32)


def ego_dynamics_batch(scenes: Sequence[Scene]) -> np.ndarray:
    """[B, 6] float32: `ego_dynamics` of each scene."""
    if not scenes:
        return np.zeros((0, EGO_DYNAMICS_DIM), np.float32)
    return np.stack([ego_dynamics(s) for s in scenes])


__all__ = ["EGO_DYNAMICS_DIM", "ego_dynamics", "ego_dynamics_batch"]
