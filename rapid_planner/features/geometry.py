"""Planar geometry for feature building: global → ego-frame transforms and fixed-size polyline resampling.

All functions are vectorised numpy and work in float64; callers cast to float32 where the feature spec says so.
The ego frame has its origin at the anchor pose (the current rear axle) and its x axis along the anchor heading:
`p_ego = Rᵀ(θ) (p − t)`.
"""
from __future__ import annotations

from typing import List, Sequence

import numpy as np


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


def concat_polylines(polylines: Sequence[np.ndarray]) -> tuple:
    """Flatten variable-length polylines: (points [ΣP, 2] float64, start offsets [L], point counts [L])."""
    counts = np.fromiter((len(p) for p in polylines), dtype=np.int64, count=len(polylines))
    starts = np.zeros(len(polylines), dtype=np.int64)
    if len(polylines) > 1:
        np.cumsum(counts[:-1], out=starts[1:])
    points = np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in polylines]) if polylines \
        else np.zeros((0, 2))
    return points, starts, counts


def resample_polylines(polylines: Sequence[np.ndarray], num_points: int) -> np.ndarray:
    """Resample each polyline to `num_points` points equally spaced in arc length, endpoints included.

    Same semantics as shapely's `LineString.interpolate(d)` at `d = linspace(0, length, num_points)`: the point at
    arc length d lies on the first segment whose cumulative end length exceeds d (`p0 + f (p1 − p0)`), and
    `d = length` gives the last vertex. A zero-length polyline gives its first point repeated.
    Returns [L, num_points, 2] float64.
    """
    num = len(polylines)
    if num == 0:
        return np.zeros((0, num_points, 2))
    points, starts, counts = concat_polylines(polylines)
    if np.any(counts < 1):
        raise ValueError("resample_polylines: a polyline has no points")
    last = starts + counts - 1
    # Segment i runs from point i to point i + 1; the slot of each polyline's last point holds a gap of 1 m so that
    # one global cumulative sum keeps the polylines apart and sorted (one searchsorted for all of them).
    seg = np.empty(len(points))
    delta = points[1:] - points[:-1]
    seg[:-1] = np.sqrt(delta[:, 0] * delta[:, 0] + delta[:, 1] * delta[:, 1])
    seg[last] = 1.0
    cum = np.cumsum(seg)
    base = np.zeros(num)
    base[1:] = cum[last[:-1]]
    length = cum[last] - 1.0 - base
    length[counts == 1] = 0.0
    dist = np.zeros((num, num_points))
    positive = length > 0
    if positive.any():  # row-wise np.linspace (bit-identical to one linspace per polyline)
        dist[positive] = np.linspace(0.0, length[positive], num_points, axis=-1)
    seg_idx = np.searchsorted(cum, dist + base[:, None], side="right")  # first segment with end length > d
    seg_idx = np.minimum(seg_idx, last[:, None])
    at_end = seg_idx == last[:, None]  # d reached the polyline's length → its last vertex
    seg_len = np.where(at_end, 1.0, seg[seg_idx])
    start_len = cum[seg_idx] - seg_len - base[:, None]  # arc length at the segment start
    frac = np.clip((dist - start_len) / seg_len, 0.0, 1.0)[..., None]
    p0 = points[seg_idx]
    p1 = points[np.minimum(seg_idx + 1, len(points) - 1)]
    out = p0 + frac * (p1 - p0)
    out[at_end] = p0[at_end]
    return out


def polyline_min_distances(polylines: List[np.ndarray], point: np.ndarray) -> np.ndarray:
    """Minimum Euclidean distance from `point` [2] to the vertices of each polyline → [L]."""
    if not polylines:
        return np.zeros(0)
    points, starts, _ = concat_polylines(polylines)
    d = np.linalg.norm(points - point[None, :2], axis=-1)
    return np.minimum.reduceat(d, starts)
