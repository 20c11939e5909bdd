"""How different the K plans a sampler draws for one scene are, and whether the difference is worth choosing from.

All functions take the K plans of ONE scene as ego-frame poses `plans` [K, F, 3] (x forward, y left, heading; 0.1 s
apart, the first at t = dt), as `PolicyStep` returns them; none needs the network.

- `cross_sample_spread`: the RMS distance of the K positions to their mean, averaged over the F poses (metres).
- `oracle_gain`: best minus mean of the K candidates' scores (the PDM score: what best-of-K can buy at most).
- `roughness`: mean |second difference| of the positions over dt² (m/s², the ego's start pose included): white
  noise per pose shows here long before it shows in a position error.
- manoeuvre labels per plan, and `disagreement`, the fraction of the K(K-1)/2 pairs of plans with different labels:
  `path_labels` (which way: lane, turn, lane change, independent of speed), `stop_labels` (ends the horizon stopped:
  yields or goes), `junction_labels` (enters an intersection it was not in: stops before it or passes).
"""
from __future__ import annotations

from typing import Dict, Sequence

import numpy as np
import shapely

PATH_STEP_M = 1.0  # arc-length resampling of each plan's path (m)
SAME_PATH_M = 1.75  # two paths whose common stretch never parts by more than this (half a lane) are one manoeuvre
MIN_PATH_M = 5.0  # plans shorter than this (both nearly standing) are the same path
STOPPED_MPS = 0.5  # a plan whose last second averages below this speed ends stopped
LABELS = ("path", "stop", "junction")


def cross_sample_spread(plans: np.ndarray) -> float:
    """mean_f sqrt(mean_k ||p_kf - mean_k p_kf||²) over positions [K, F, 2+] (metres; 0 when all plans agree)."""
    xy = np.asarray(plans, dtype=np.float64)[..., :2]
    dev = xy - xy.mean(axis=0, keepdims=True)
    return float(np.sqrt((dev ** 2).sum(-1).mean(0)).mean())


def roughness(plans: np.ndarray, dt: float = 0.1, start: np.ndarray = None) -> float:
    """mean_k mean_f ||p_{k,f+1} - 2 p_{k,f} + p_{k,f-1}|| / dt² of positions [K, F, 2+] (m/s²), each plan preceded by
    `start` (default the ego-frame origin, where every plan starts)."""
    xy = np.asarray(plans, dtype=np.float64)[..., :2]
    if xy.ndim == 2:
        xy = xy[None]
    origin = np.zeros(2) if start is None else np.asarray(start, dtype=np.float64)[:2]
    xy = np.concatenate([np.broadcast_to(origin, (xy.shape[0], 1, 2)), xy], axis=1)
    second = xy[:, 2:] - 2.0 * xy[:, 1:-1] + xy[:, :-2]
    return float(np.linalg.norm(second, axis=-1).mean() / dt ** 2)


def mean_displacement(a: np.ndarray, b: np.ndarray) -> float:
    """mean_k mean_f ||a_kf - b_kf|| of two plan sets [K, F, 2+] drawn from the same noise (metres)."""
    return float(np.linalg.norm(np.asarray(a)[..., :2] - np.asarray(b)[..., :2], axis=-1).mean())


def oracle_gain(scores: np.ndarray) -> float:
    """max_k s_k - mean_k s_k of one scene's K scores."""
    s = np.asarray(scores, dtype=np.float64)
    return float(s.max() - s.mean())


def disagreement(labels: Sequence) -> float:
    """Fraction of the K(K-1)/2 unordered pairs of plans whose labels differ (0: all agree; K = 1 gives 0)."""
    _, counts = np.unique(np.asarray(labels), return_counts=True, axis=0)
    k = counts.sum()
    if k < 2:
        return 0.0
    return float(1.0 - (counts * (counts - 1)).sum() / (k * (k - 1)))


def _resample_path(xy: np.ndarray) -> np.ndarray:
    """Points every PATH_STEP_M metres along the polyline (0, 0) → xy[0] → … → xy[-1] (the ego starts at the origin)."""
    pts = np.concatenate([np.zeros((1, 2)), xy])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    q = np.arange(0.0, s[-1] + 1e-9, PATH_STEP_M)
    return np.stack([np.interp(q, s, pts[:, 0]), np.interp(q, s, pts[:, 1])], axis=1)


def path_labels(plans: np.ndarray) -> np.ndarray:
    """[K] int: plans grouped by the way they go, whatever their speed.

    Plans k and j take the same path when, over the arc length both cover, their points never part by more than
    SAME_PATH_M (or both cover less than MIN_PATH_M). Greedy: each plan joins the first earlier group whose first
    member it shares a path with, else opens a group.
    """
    paths = [_resample_path(np.asarray(p, dtype=np.float64)[:, :2]) for p in plans]
    heads: list = []
    labels = np.zeros(len(paths), dtype=int)
    for k, pk in enumerate(paths):
        for g, h in enumerate(heads):
            ph = paths[h]
            n = min(len(pk), len(ph))
            if (n - 1) * PATH_STEP_M < MIN_PATH_M or np.linalg.norm(pk[:n] - ph[:n], axis=1).max() <= SAME_PATH_M:
                labels[k] = g
                break
        else:
            labels[k] = len(heads)
            heads.append(k)
    return labels


def stop_labels(plans: np.ndarray, dt: float = 0.1) -> np.ndarray:
    """[K] bool: the plan's speed averaged over its last second is below STOPPED_MPS."""
    xy = np.asarray(plans, dtype=np.float64)[..., :2]
    n = max(1, int(round(1.0 / dt)))
    return np.linalg.norm(xy[:, -1] - xy[:, -1 - n], axis=-1) / (n * dt) < STOPPED_MPS


def junction_labels(global_plans: np.ndarray, intersections: Sequence[np.ndarray], start_xy: np.ndarray) -> np.ndarray:
    """[K] bool: the plan (global frame [K, F, 2+]) enters an intersection polygon the ego is not in at the start."""
    polys = [shapely.Polygon(p) for p in intersections if len(p) >= 3]
    polys = [p for p in polys if not p.contains(shapely.Point(*start_xy[:2]))]
    if not polys:
        return np.zeros(len(global_plans), dtype=bool)
    area = shapely.unary_union(polys)
    shapely.prepare(area)
    xy = np.asarray(global_plans, dtype=np.float64)[..., :2]
    inside = shapely.contains_xy(area, xy[..., 0].ravel(), xy[..., 1].ravel()).reshape(xy.shape[:2])
    return inside.any(axis=1)


def manoeuvre_disagreement(plans: np.ndarray, global_plans: np.ndarray, intersections: Sequence[np.ndarray],
                           start_xy: np.ndarray) -> Dict[str, float]:
    """Disagreement of each manoeuvre label, and of all three together ("any")."""
    labels = {"path": path_labels(plans), "stop": stop_labels(plans),
              "junction": junction_labels(global_plans, intersections, start_xy)}
    out = {name: disagreement(v) for name, v in labels.items()}
    out["any"] = disagreement(np.stack([labels[n].astype(int) for n in LABELS], axis=1))
    return out
