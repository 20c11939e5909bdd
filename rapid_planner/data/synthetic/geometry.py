"""Polyline helpers for the synthetic town: resampling, offsets, headings, curvature, smooth curves."""
from __future__ import annotations

from math import comb

import numpy as np


def arc_length(points: np.ndarray) -> np.ndarray:
    """Cumulative arc length [P] of a polyline [P, 2] (starts at 0)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def resample(points: np.ndarray, step: float) -> np.ndarray:
    """Resample a polyline [P, 2] at (about) uniform arc-length spacing `step`, keeping both end points."""
    s = arc_length(points)
    n = max(2, int(np.ceil(s[-1] / step)) + 1)
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, points[:, 0]), np.interp(t, s, points[:, 1])], axis=1)


def headings(points: np.ndarray) -> np.ndarray:
    """Unwrapped tangent heading [P] (rad) of a polyline [P, 2] (central differences, one-sided at the ends)."""
    d = np.gradient(points, axis=0)
    return np.unwrap(np.arctan2(d[:, 1], d[:, 0]))


def curvature(points: np.ndarray) -> np.ndarray:
    """Signed curvature [P] (1/m, positive = turning left) of a polyline [P, 2]."""
    s = arc_length(points)
    if s[-1] <= 0:
        return np.zeros(len(points))
    return np.gradient(headings(points), s)


def offset(points: np.ndarray, distance: float) -> np.ndarray:
    """The polyline shifted `distance` metres to its left (negative: to its right)."""
    h = headings(points)
    normal = np.stack([-np.sin(h), np.cos(h)], axis=1)
    return points + distance * normal


def bezier(control: np.ndarray, num: int) -> np.ndarray:
    """Points [num, 2] of the Bezier curve with control points [n+1, 2] (Bernstein form)."""
    n = len(control) - 1
    t = np.linspace(0.0, 1.0, num)[:, None]
    basis = [comb(n, k) * t ** k * (1 - t) ** (n - k) for k in range(n + 1)]
    return sum(b * control[k] for k, b in enumerate(basis))


def smooth_connection(p0: np.ndarray, h0: float, p1: np.ndarray, h1: float, step: float = 0.5) -> np.ndarray:
    """A curvature-continuous curve from pose (p0, h0) to pose (p1, h1).

    Quintic Bezier whose first three and last three control points are collinear with the end tangents, so the
    curvature is zero at both ends (no yaw-acceleration spike where it joins a straight lane).
    """
    t0 = np.array([np.cos(h0), np.sin(h0)])
    t1 = np.array([np.cos(h1), np.sin(h1)])
    chord = float(np.linalg.norm(p1 - p0))
    if abs(np.sin(h1 - h0)) < 1e-6 and np.cos(h1 - h0) > 0:  # straight: a line
        return resample(np.stack([p0, p1]), step)
    a = 0.26 * chord
    ctrl = np.stack([p0, p0 + a * t0, p0 + 2 * a * t0, p1 - 2 * a * t1, p1 - a * t1, p1])
    return resample(bezier(ctrl, 400), step)


def smoothstep5(u: np.ndarray) -> np.ndarray:
    """Quintic smoothstep 10u³ − 15u⁴ + 6u⁵ on [0, 1] (zero first and second derivatives at both ends)."""
    u = np.clip(u, 0.0, 1.0)
    return u ** 3 * (10 - 15 * u + 6 * u ** 2)


def polygon_from_boundaries(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Closed polygon exterior [Q, 2] from a left and a right boundary in driving direction."""
    ring = np.concatenate([left, right[::-1]], axis=0)
    return np.concatenate([ring, ring[:1]], axis=0)


def frenet(points: np.ndarray, line: np.ndarray, line_s: np.ndarray) -> tuple:
    """(arc length, signed lateral offset (left positive), tangent heading), each [...], of points [..., 2] relative
    to a densely sampled polyline [P, 2] with arc length `line_s` [P]: the nearest vertex and its tangent, extended
    along the end tangents beyond the line's ends."""
    h = headings(line)
    k = np.argmin(((points[..., None, :] - line) ** 2).sum(-1), axis=-1)
    d = points - line[k]
    c, s = np.cos(h[k]), np.sin(h[k])
    return line_s[k] + d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c, h[k]
