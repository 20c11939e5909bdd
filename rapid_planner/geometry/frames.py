"""Ego ↔ global frame transforms (numpy, float64).

The ego frame of an anchor pose (x, y, heading) — the current rear axle — has its origin at the anchor and its x axis
along the anchor heading: `p_ego = Rᵀ(θ) (p − t)`, `p = R(θ) p_ego + t`; headings shift by θ and are wrapped.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from rapid_planner.geometry.angles import wrap_angle


def points_to_ego_frame(points: np.ndarray, anchor: np.ndarray) -> np.ndarray:
    """Global [..., 2] points → ego frame of `anchor` = (x, y, heading)."""
    c, s = np.cos(anchor[2]), np.sin(anchor[2])
    dx = points[..., 0] - anchor[0]
    dy = points[..., 1] - anchor[1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)


def vectors_to_ego_frame(vectors: np.ndarray, anchor_heading: float) -> np.ndarray:
    """Global free vectors [..., 2] (velocities) → ego frame: a rotation by −heading, no translation."""
    c, s = np.cos(anchor_heading), np.sin(anchor_heading)
    return np.stack([c * vectors[..., 0] + s * vectors[..., 1], c * vectors[..., 1] - s * vectors[..., 0]], axis=-1)


def global_to_ego(poses: np.ndarray, anchor: np.ndarray,
                       wrap: Callable[[np.ndarray], np.ndarray] = wrap_angle) -> np.ndarray:
    """Global poses [..., 3] (x, y, heading) → the ego frame of `anchor` [3], headings wrapped by `wrap`."""
    poses = np.asarray(poses, dtype=np.float64)
    anchor = np.asarray(anchor, dtype=np.float64)
    xy = points_to_ego_frame(poses[..., :2], anchor)
    return np.concatenate([xy, wrap(poses[..., 2:3] - anchor[2])], axis=-1)


def ego_to_global(poses: np.ndarray, anchor: np.ndarray,
                          wrap: Callable[[np.ndarray], np.ndarray] = wrap_angle) -> np.ndarray:
    """Poses [..., 3] in the ego frame of `anchor` [3] → global frame (inverse of `global_to_ego`)."""
    poses = np.asarray(poses, dtype=np.float64)
    anchor = np.asarray(anchor, dtype=np.float64)
    c, s = np.cos(anchor[2]), np.sin(anchor[2])
    x = anchor[0] + c * poses[..., 0] - s * poses[..., 1]
    y = anchor[1] + s * poses[..., 0] + c * poses[..., 1]
    return np.stack([x, y, wrap(anchor[2] + poses[..., 2])], axis=-1)


def global_to_ego_cos_sin(poses: np.ndarray, anchor: np.ndarray) -> np.ndarray:
    """Global poses [..., 3] → ego-frame x, y, cos, sin of the relative heading [..., 4] (DiffusionPlanner's pose
    encoding; the relative heading needs no wrap)."""
    xy = points_to_ego_frame(poses[..., :2], anchor)
    heading = poses[..., 2] - anchor[2]
    return np.concatenate([xy, np.cos(heading)[..., None], np.sin(heading)[..., None]], axis=-1)
