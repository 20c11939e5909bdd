"""Oriented boxes: corners (numpy or torch), shapely polygons, and batched separating-axis overlap and distance tests
(torch).

Corner order everywhere: front-left, rear-left, rear-right, front-right (PDM's `BBCoordsIndex`), so corners 0 and 3
are the front bumper.
"""
from __future__ import annotations

import numpy as np
import shapely
import torch

from rapid_planner.geometry.polylines import point_segment_distance

FRONT_LEFT, REAR_LEFT, REAR_RIGHT, FRONT_RIGHT = 0, 1, 2, 3
_CORNER_SIGNS = ((1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0))  # (along length, along width)


def box_corners(center, heading, length, width):
    """Corners [..., 4, 2] of oriented boxes with centres [..., 2] and headings [...]; `length` / `width` broadcast
    against `heading`. Torch tensors in, a tensor out (the centre's dtype and device); numpy arrays in, numpy out."""
    if isinstance(center, torch.Tensor):
        def as_array(v):
            return torch.as_tensor(v, dtype=center.dtype, device=center.device)
        cos, sin = torch.cos(heading), torch.sin(heading)
        stack = torch.stack
    else:
        def as_array(v):
            return np.asarray(v, dtype=np.float64)
        center, heading = np.asarray(center), np.asarray(heading)
        cos, sin = np.cos(heading), np.sin(heading)
        stack = np.stack
    hl = as_array(length) / 2
    hw = as_array(width) / 2
    signs = as_array(_CORNER_SIGNS)  # [4, 2]
    dl = signs[:, 0] * hl[..., None]  # [..., 4]
    dw = signs[:, 1] * hw[..., None]
    x = center[..., None, 0] + dl * cos[..., None] - dw * sin[..., None]
    y = center[..., None, 1] + dl * sin[..., None] + dw * cos[..., None]
    return stack([x, y], -1)


def box_polygons(pose: np.ndarray, length, width) -> np.ndarray:
    """shapely polygons [M] of oriented boxes (centre poses [M, 3] or [3], length / width [M] or scalar)."""
    pose = np.atleast_2d(pose)
    return shapely.polygons(box_corners(pose[:, :2], pose[:, 2], length, width))


def _box_axes(corners: torch.Tensor) -> torch.Tensor:
    """The two edge directions [..., 2, 2] of rectangles given by corners."""
    return torch.stack([corners[..., FRONT_LEFT, :] - corners[..., REAR_LEFT, :],
                        corners[..., FRONT_LEFT, :] - corners[..., FRONT_RIGHT, :]], -2)


def _separated(axes: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """True where some axis [..., A, 2] separates point sets a [..., Na, 2] and b [..., Nb, 2] (strictly)."""
    pa = torch.einsum("...ad,...nd->...an", axes, a)
    pb = torch.einsum("...ad,...nd->...an", axes, b)
    gap = (pa.amin(-1) > pb.amax(-1)) | (pb.amin(-1) > pa.amax(-1))
    return gap.any(-1)


def boxes_overlap(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Separating-axis test of rectangles a, b [..., 4, 2] (touching counts as overlap, like shapely `intersects`)."""
    axes = torch.cat([_box_axes(a), _box_axes(b)], -2)
    return ~_separated(axes, a, b)


def segment_overlaps_box(p: torch.Tensor, q: torch.Tensor, box: torch.Tensor) -> torch.Tensor:
    """Whether segments p→q [..., 2] intersect rectangles [..., 4, 2]."""
    d = q - p
    normal = torch.stack([-d[..., 1], d[..., 0]], -1)
    axes = torch.cat([normal[..., None, :], _box_axes(box)], -2)
    return ~_separated(axes, torch.stack([p, q], -2), box)


def box_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Euclidean distance between rectangles a, b [..., 4, 2] (0 when they overlap)."""
    a_edges0, a_edges1 = a, a.roll(-1, dims=-2)
    b_edges0, b_edges1 = b, b.roll(-1, dims=-2)
    d_ab = point_segment_distance(a[..., :, None, :], b_edges0[..., None, :, :], b_edges1[..., None, :, :])
    d_ba = point_segment_distance(b[..., :, None, :], a_edges0[..., None, :, :], a_edges1[..., None, :, :])
    dist = torch.minimum(d_ab.flatten(-2).amin(-1), d_ba.flatten(-2).amin(-1))
    return torch.where(boxes_overlap(a, b), torch.zeros_like(dist), dist)


def point_box_distance(points: torch.Tensor, center: torch.Tensor, heading: torch.Tensor, length, width):
    """Distance from points [..., 2] to oriented boxes (broadcast), 0 inside."""
    dx = points[..., 0] - center[..., 0]  # per coordinate: no broadcast [..., 2] intermediate
    dy = points[..., 1] - center[..., 1]
    cos, sin = torch.cos(heading), torch.sin(heading)
    u = (dx * cos + dy * sin).abs() - torch.as_tensor(length) / 2
    v = (-dx * sin + dy * cos).abs() - torch.as_tensor(width) / 2
    return torch.hypot(u.clamp_min(0), v.clamp_min(0))


def points_to_boxes_distance(points: torch.Tensor, boxes: torch.Tensor, squared: bool = False) -> torch.Tensor:
    """Distance from every point to every box of its group, 0 inside: points [G, M, 2], boxes [G, N, 5] (x, y,
    heading, length, width) -> [G, M, N]; the values of `point_box_distance` (their squares with `squared`, for a
    caller that takes a minimum first).

    Both box-frame coordinates of all M points against all N boxes come from one batched product: the point's
    projections on the boxes' axes, minus the centre's (p·d − c·d, p·n − c·n), so the work per pair is a few
    elementwise passes instead of a frame transform."""
    cos, sin = torch.cos(boxes[..., 2]), torch.sin(boxes[..., 2])
    axes = torch.cat([torch.stack([cos, sin], 1), torch.stack([-sin, cos], 1)], 2)  # [G, 2, 2N]: d_i, then n_i
    x, y = boxes[..., 0], boxes[..., 1]
    offset = torch.cat([x * cos + y * sin, y * cos - x * sin], -1)  # [G, 2N] c·d_i, c·n_i
    half = 0.5 * torch.cat([boxes[..., 3], boxes[..., 4]], -1)  # [G, 2N]
    excess = (torch.baddbmm(-offset[:, None], points, axes).abs() - half[:, None]).clamp_min(0.0)  # [G, M, 2N]
    u, v = excess.chunk(2, -1)
    d2 = u * u + v * v
    return d2 if squared else sqrt_zero_safe(d2)


def sqrt_zero_safe(x: torch.Tensor) -> torch.Tensor:
    """sqrt(x) for x >= 0, with gradient 0 (not NaN) where x = 0: a distance that is 0 inside a box stays
    differentiable elsewhere."""
    positive = x > 0
    return torch.where(positive, torch.where(positive, x, torch.ones_like(x)).sqrt(), torch.zeros_like(x))
