"""Ego ↔ global frame transforms of poses (x, y, heading)."""
from __future__ import annotations

import math

import numpy as np


def wrap_angle(angle):
    """Angles wrapped to [-π, π)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def ego_to_global(plan_ego: np.ndarray, ego_pose: np.ndarray) -> np.ndarray:
    """Poses [..., 3] (x, y, heading) in the frame of `ego_pose` [3] → global frame."""
    plan = np.asarray(plan_ego, dtype=np.float64)
    x0, y0, h0 = (float(v) for v in np.asarray(ego_pose, dtype=np.float64)[:3])
    c, s = math.cos(h0), math.sin(h0)
    out = np.empty(plan.shape[:-1] + (3,), dtype=np.float64)
    out[..., 0] = x0 + c * plan[..., 0] - s * plan[..., 1]
    out[..., 1] = y0 + s * plan[..., 0] + c * plan[..., 1]
    out[..., 2] = wrap_angle(h0 + plan[..., 2])
    return out
