"""A polyline path with arc length (the devkit's `InterpolatedPath` of a list of poses)."""
from __future__ import annotations

import numpy as np
import shapely

from rapid_planner.geometry.angles import wrap_angle


class Path:
    """A polyline with arc length (the devkit's `InterpolatedPath` of a list of poses; repeated points dropped)."""

    def __init__(self, points: np.ndarray) -> None:
        pts = np.asarray(points, dtype=np.float64)[:, :2]
        if len(pts) >= 2:
            keep = np.ones(len(pts), bool)
            keep[1:] = ~np.isclose(np.hypot(*np.diff(pts, axis=0).T), 0.0)
            pts = pts[keep]
        if len(pts) < 2:
            raise ValueError("a path needs at least two distinct points")
        self.points = pts
        seg = np.diff(pts, axis=0)
        self.progress = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
        heading = np.arctan2(seg[:, 1], seg[:, 0])
        self.heading = np.unwrap(np.concatenate([heading, heading[-1:]]))
        self.line = shapely.LineString(pts)

    @property
    def length(self) -> float:
        return float(self.progress[-1])

    def state_at(self, s) -> np.ndarray:
        """Poses [..., 3] at arc lengths `s` (clamped to the path)."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        out = np.stack([np.interp(s, self.progress, self.points[:, 0]), np.interp(s, self.progress, self.points[:, 1]),
                        np.interp(s, self.progress, self.heading)], -1)
        out[..., 2] = wrap_angle(out[..., 2])
        return out

    def trimmed_line(self, start: float, end: float):
        """The sub-line between arc lengths `start` and `end` (shapely), a point when they coincide."""
        start, end = max(0.0, min(start, self.length)), max(0.0, min(end, self.length))
        if end - start < 1e-9:
            return shapely.Point(*self.state_at(start)[:2])
        inside = (self.progress > start) & (self.progress < end)
        pts = np.concatenate([self.state_at(start)[None, :2], self.points[inside], self.state_at(end)[None, :2]])
        return shapely.LineString(pts)
