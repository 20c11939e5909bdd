"""Batched 2-D geometry for the scorer, in torch: oriented boxes as corner tensors, separating-axis overlap tests,
distances, polyline projection, and a point-in-polygon index (constrained-Delaunay triangles in a hash grid).

Corner order everywhere: front-left, rear-left, rear-right, front-right (PDM's `BBCoordsIndex`), so corners 0 and 3
are the front bumper.
"""
from __future__ import annotations

from typing import List, Optional, Sequence

import numpy as np
import shapely
import torch

FRONT_LEFT, REAR_LEFT, REAR_RIGHT, FRONT_RIGHT = 0, 1, 2, 3
_CORNER_SIGNS = ((1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0))  # (along length, along width)
BOUNDARY_TOLERANCE = 1e-4  # [m] points this close outside a triangle count as inside (float32 rounding, shared edges)


def box_corners(center: torch.Tensor, heading: torch.Tensor, length, width) -> torch.Tensor:
    """Corners [..., 4, 2] of oriented boxes; `length` / `width` broadcast against `heading`."""
    cos, sin = torch.cos(heading), torch.sin(heading)
    hl = torch.as_tensor(length, dtype=center.dtype, device=center.device) / 2
    hw = torch.as_tensor(width, dtype=center.dtype, device=center.device) / 2
    signs = torch.tensor(_CORNER_SIGNS, dtype=center.dtype, device=center.device)  # [4, 2]
    dl = signs[:, 0] * hl[..., None]  # [..., 4]
    dw = signs[:, 1] * hw[..., None]
    x = center[..., None, 0] + dl * cos[..., None] - dw * sin[..., None]
    y = center[..., None, 1] + dl * sin[..., None] + dw * cos[..., None]
    return torch.stack([x, y], -1)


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


def _point_segment_distance(pt: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    ab = b - a
    t = ((pt - a) * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-12)
    closest = a + t.clamp(0, 1)[..., None] * ab
    return (pt - closest).norm(dim=-1)


def box_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Euclidean distance between rectangles a, b [..., 4, 2] (0 when they overlap)."""
    a_edges0, a_edges1 = a, a.roll(-1, dims=-2)
    b_edges0, b_edges1 = b, b.roll(-1, dims=-2)
    d_ab = _point_segment_distance(a[..., :, None, :], b_edges0[..., None, :, :], b_edges1[..., None, :, :])
    d_ba = _point_segment_distance(b[..., :, None, :], a_edges0[..., None, :, :], a_edges1[..., None, :, :])
    dist = torch.minimum(d_ab.flatten(-2).amin(-1), d_ba.flatten(-2).amin(-1))
    return torch.where(boxes_overlap(a, b), torch.zeros_like(dist), dist)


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
    return _point_segment_distance(points[..., None, :], polyline[:-1], polyline[1:]).amin(-1)


def point_box_distance(points: torch.Tensor, center: torch.Tensor, heading: torch.Tensor, length, width):
    """Distance from points [..., 2] to oriented boxes (broadcast), 0 inside."""
    rel = points - center
    cos, sin = torch.cos(heading), torch.sin(heading)
    u = (rel[..., 0] * cos + rel[..., 1] * sin).abs() - torch.as_tensor(length) / 2
    v = (-rel[..., 0] * sin + rel[..., 1] * cos).abs() - torch.as_tensor(width) / 2
    return torch.hypot(u.clamp_min(0), v.clamp_min(0))


class PolygonIndex:
    """Point-in-polygon for many points against a fixed set of (possibly non-convex) polygons.

    Each polygon is split into constrained-Delaunay triangles once; triangles are bucketed in a uniform hash grid.
    A query looks up its cell, tests the few triangles listed there against their edges' unit normals (signed
    distances; within `BOUNDARY_TOLERANCE` outside counts as inside) and returns per-polygon membership — all tensor
    operations, on the device of the index. Coordinates should be local (tens of metres): the test runs in float32.
    """

    def __init__(self, polygons: Sequence[np.ndarray], cell_size: float = 2.0,
                 device: Optional[torch.device] = None, dtype: torch.dtype = torch.float32):
        self.num_polygons = len(polygons)
        self.cell_size = float(cell_size)
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        tris: List[np.ndarray] = []
        owners: List[np.ndarray] = []
        for idx, ring in enumerate(polygons):
            ring = np.asarray(ring, dtype=np.float64)
            if ring.ndim != 2 or ring.shape[0] < 3 or not np.isfinite(ring).all():
                continue
            poly = shapely.make_valid(shapely.Polygon(ring))
            parts = [p for p in shapely.get_parts(poly) if isinstance(p, shapely.Polygon) and p.area > 0]
            for part in parts:
                tri = shapely.get_parts(shapely.constrained_delaunay_triangles(part))
                if len(tri) == 0:
                    continue
                coords = shapely.get_coordinates(tri).reshape(len(tri), 4, 2)[:, :3]
                tris.append(coords)
                owners.append(np.full(len(tri), idx, np.int64))
        if tris:
            tri_arr = np.concatenate(tris)
            owner_arr = np.concatenate(owners)
        else:
            tri_arr = np.zeros((0, 3, 2))
            owner_arr = np.zeros(0, np.int64)
        # make every triangle counter-clockwise
        cross = ((tri_arr[:, 1, 0] - tri_arr[:, 0, 0]) * (tri_arr[:, 2, 1] - tri_arr[:, 0, 1])
                 - (tri_arr[:, 1, 1] - tri_arr[:, 0, 1]) * (tri_arr[:, 2, 0] - tri_arr[:, 0, 0]))
        tri_arr[cross < 0] = tri_arr[cross < 0][:, ::-1]
        lo = np.floor(tri_arr.min(1) / self.cell_size).astype(np.int64)
        hi = np.floor(tri_arr.max(1) / self.cell_size).astype(np.int64)
        span = hi - lo + 1
        count = span[:, 0] * span[:, 1]
        tri_id = np.repeat(np.arange(len(tri_arr)), count)
        offset = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
        cx = lo[tri_id, 0] + offset // span[tri_id, 1]
        cy = lo[tri_id, 1] + offset % span[tri_id, 1]
        keys = self._key(cx, cy)
        order = np.argsort(keys, kind="stable")
        keys, tri_id = keys[order], tri_id[order]
        uniq, start, cnt = np.unique(keys, return_index=True, return_counts=True)
        self.max_per_cell = int(cnt.max()) if len(cnt) else 0
        to = dict(device=self.device)
        a, b = tri_arr, np.roll(tri_arr, -1, axis=1)  # counter-clockwise edges a → b
        normal = np.stack([-(b[..., 1] - a[..., 1]), b[..., 0] - a[..., 0]], -1)  # left normal
        normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-12)  # side = signed distance [m]
        offset_c = -(normal * a).sum(-1)
        self._edges = torch.as_tensor(np.concatenate([normal, offset_c[..., None]], -1), dtype=dtype, **to)
        self._owner = torch.as_tensor(owner_arr, **to)
        self._cell_keys = torch.as_tensor(uniq, **to)
        self._cell_start = torch.as_tensor(start, **to)
        self._cell_count = torch.as_tensor(cnt, **to)
        self._cell_tris = torch.as_tensor(tri_id, **to)

    @staticmethod
    def _key(cx, cy):
        return (cx + (1 << 30)) * (1 << 31) + (cy + (1 << 30))

    def contains(self, points: torch.Tensor) -> torch.Tensor:
        """Membership [..., num_polygons] (bool) of points [..., 2] (same frame as the polygons)."""
        shape = points.shape[:-1]
        pts = points.reshape(-1, 2).to(self._edges.dtype)
        out = torch.zeros(pts.shape[0], self.num_polygons + 1, dtype=torch.bool, device=pts.device)
        if self.max_per_cell > 0 and pts.shape[0] > 0:
            cell = torch.floor(pts / self.cell_size).to(torch.int64)
            keys = self._key(cell[:, 0], cell[:, 1])
            pos = torch.searchsorted(self._cell_keys, keys).clamp(max=len(self._cell_keys) - 1)
            count = torch.where(self._cell_keys[pos] == keys, self._cell_count[pos], 0)
            # ragged (point, triangle) pairs: only the triangles actually listed in each point's cell
            slot = torch.arange(self.max_per_cell, device=pts.device)
            point_idx, slot_idx = torch.nonzero(slot[None] < count[:, None], as_tuple=True)
            tri_idx = self._cell_tris[self._cell_start[pos[point_idx]] + slot_idx]
            edges = self._edges[tri_idx]  # [Q, 3, 3]: n_x, n_y, c with n·p + c ≥ 0 inside
            p = pts[point_idx]
            side = edges[..., 0] * p[:, None, 0] + edges[..., 1] * p[:, None, 1] + edges[..., 2]
            inside = (side >= -BOUNDARY_TOLERANCE).all(-1)
            flat = torch.where(inside, point_idx * (self.num_polygons + 1) + self._owner[tri_idx],
                               point_idx * (self.num_polygons + 1) + self.num_polygons)
            out.view(-1)[flat] = True
        return out[:, :-1].reshape(*shape, self.num_polygons)
