"""Point-in-polygon for many points against a fixed set of polygons, in torch (constrained-Delaunay triangles in a
hash grid)."""
from __future__ import annotations

import functools
from typing import List, Optional, Sequence, Tuple

import numpy as np
import shapely
import torch

BOUNDARY_TOLERANCE = 1e-4  # [m] points this close outside a triangle count as inside (float32 rounding, shared edges)
TRIANGULATION_CACHE_SIZE = 16384  # polygons whose triangles are kept per process (map polygons recur every step)


@functools.lru_cache(maxsize=TRIANGULATION_CACHE_SIZE)
def _triangles(ring_bytes: bytes, n: int) -> Tuple[np.ndarray, np.ndarray]:
    """(triangles [T, 3, 2] relative to the ring's first vertex, that vertex [2]) of the polygon ring [n, 2] float64
    given as bytes: its valid parts split into constrained-Delaunay triangles. Triangulated relative to its own first
    vertex, so that a ring in UTM coordinates loses no precision; cached, so that a map polygon met at every planning
    step is triangulated once (arrays read-only)."""
    ring = np.frombuffer(ring_bytes, dtype=np.float64).reshape(n, 2)
    base = ring[0].copy()
    poly = shapely.make_valid(shapely.Polygon(ring - base))
    parts = [p for p in shapely.get_parts(poly) if isinstance(p, shapely.Polygon) and p.area > 0]
    tris = [shapely.get_coordinates(t).reshape(len(t), 4, 2)[:, :3]
            for t in (shapely.get_parts(shapely.constrained_delaunay_triangles(part)) for part in parts) if len(t)]
    out = np.concatenate(tris) if tris else np.zeros((0, 3, 2))
    out.setflags(write=False)
    base.setflags(write=False)
    return out, base


def clear_triangulation_cache() -> None:
    """Forget every cached triangulation (`_triangles`): the next index triangulates its polygons anew, as at a
    process's first planning step."""
    _triangles.cache_clear()


class PolygonIndex:
    """Point-in-polygon for many points against a fixed set of (possibly non-convex) polygons.

    Each polygon is split into constrained-Delaunay triangles once (per process: `_triangles` caches them, so a map
    polygon given again, in the same global coordinates, is not triangulated again); the triangles, moved into the
    index's frame (`origin` subtracted), are bucketed in a uniform hash grid.
    A query looks up its cell, tests the few triangles listed there against their edges' unit normals (signed
    distances; within `BOUNDARY_TOLERANCE` outside counts as inside) and returns per-polygon membership — all tensor
    operations, on the device of the index. Queries are in the index's frame, which should be local (tens of metres
    around `origin`): the test runs in float32.

    :param polygons: rings [n, 2] (n ≥ 3; others, and rings with non-finite values, are skipped but keep their index).
    :param origin: [2] subtracted from the polygons' coordinates (e.g. global map rings and the ego's position).
    """

    def __init__(self, polygons: Sequence[np.ndarray], cell_size: float = 2.0,
                 device: Optional[torch.device] = None, dtype: torch.dtype = torch.float32,
                 origin: Optional[np.ndarray] = None):
        self.num_polygons = len(polygons)
        self.cell_size = float(cell_size)
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        tris: List[np.ndarray] = []
        owners: List[np.ndarray] = []
        shift = np.zeros(2) if origin is None else np.asarray(origin, dtype=np.float64).reshape(2)
        for idx, ring in enumerate(polygons):
            ring = np.ascontiguousarray(ring, dtype=np.float64)
            if ring.ndim != 2 or ring.shape[0] < 3 or ring.shape[1] != 2 or not np.isfinite(ring).all():
                continue
            tri, base = _triangles(ring.tobytes(), ring.shape[0])
            if len(tri) == 0:
                continue
            tris.append(tri + (base - shift))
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
