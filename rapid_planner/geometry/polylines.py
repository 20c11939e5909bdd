"""Polylines: fixed-size resampling and vertex distances (numpy, float64; callers cast where a spec says so), and
projection / distance onto a polyline (torch, batched)."""
from __future__ import annotations

from typing import List, Sequence

import numpy as np
import torch


def vertex_headings(points: np.ndarray) -> np.ndarray:
    """[P] heading of each vertex towards the next one, the last repeating the one before (devkit
    `compute_linestring_heading`: the headings of a baseline's `discrete_path`)."""
    d = np.diff(np.asarray(points, dtype=np.float64)[:, :2], axis=0)
    angles = np.arctan2(d[:, 1], d[:, 0])
    return np.append(angles, angles[-1])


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


def point_segment_distance(pt: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Distance [...] from points [..., 2] to segments a → b [..., 2] (broadcast)."""
    ab = b - a
    t = ((pt - a) * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-12)
    closest = a + t.clamp(0, 1)[..., None] * ab
    return (pt - closest).norm(dim=-1)


def project_on_polyline(points: torch.Tensor, polyline: torch.Tensor) -> torch.Tensor:
    """Arc length [...] of the closest point on `polyline` [P, 2] to `points` [..., 2] (shapely `project`)."""
    a, b = polyline[:-1], polyline[1:]
    ab = b - a
    seg_len = ab.norm(dim=-1)
    start = torch.cat([torch.zeros_like(seg_len[:1]), torch.cumsum(seg_len, 0)[:-1]])
    rel = points[..., None, :] - a
    t = ((rel * ab).sum(-1) / (seg_len * seg_len).clamp_min(1e-12)).clamp(0, 1)
    dist = (rel - t[..., None] * ab).norm(dim=-1)
    best = dist.argmin(-1, keepdim=True)
    return (start + t * seg_len).gather(-1, best)[..., 0] if points.ndim > 1 else (start + t * seg_len)[best[0]]


def distance_to_polyline(points: torch.Tensor, polyline: torch.Tensor) -> torch.Tensor:
    """Distance [...] from `points` [..., 2] to the polyline [P, 2]."""
    if polyline.shape[0] == 1:
        return (points - polyline[0]).norm(dim=-1)
    return point_segment_distance(points[..., None, :], polyline[:-1], polyline[1:]).amin(-1)
