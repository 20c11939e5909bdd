"""Pose trajectories resampled in time."""
from __future__ import annotations

import numpy as np

from rapid_planner.geometry.angles import wrap_angle


def interpolate_poses(times: np.ndarray, poses: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Linear interpolation of poses [T, 3] at `times` [T] to `query` [Q] (heading unwrapped, then re-wrapped);
    queries past the last time hold the last pose."""
    poses = np.asarray(poses, dtype=np.float64)
    heading = np.unwrap(poses[:, 2])
    out = np.stack([np.interp(query, times, poses[:, 0]), np.interp(query, times, poses[:, 1]),
                    np.interp(query, times, heading)], -1)
    out[:, 2] = wrap_angle(out[:, 2])
    return out
