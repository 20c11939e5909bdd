"""A smooth basis for planned trajectories: clamped uniform cubic B-splines over the planning horizon.

A plan of F poses sampled every dt is projected on the span of M B-spline functions by the least-squares projection

    P = B (Bᵀ B)⁻¹ Bᵀ,   B[f, m] = b_m(f),  f = 1..F,

with uniform knots clamped at 0 (the current pose) and F, in units of the pose interval (so P does not depend on it). The B-splines sum to one (partition of unity), so constants lie in the span and
P commutes with any per-coordinate affine map (the trajectory normaliser): projecting normalised plans and projecting
metres give the same plans. A plan whose acceleration varies slowly against the knot spacing F / (M - 3) poses passes
almost unchanged, and white noise keeps about M / F of its energy and much less of its second difference
(`results/student/README.md` measures both on expert futures).
"""
from __future__ import annotations

import numpy as np
from scipy.interpolate import BSpline

CUBIC = 3


def bspline_basis(num_poses: int, num_control: int, degree: int = CUBIC) -> np.ndarray:
    """B [num_poses, num_control]: the clamped uniform B-splines of `degree` on [0, num_poses] at the poses 1, 2, …,
    num_poses."""
    if not degree + 1 <= num_control <= num_poses:
        raise ValueError(f"a degree-{degree} spline basis needs {degree + 1} <= control points <= poses "
                         f"({num_poses}), got {num_control}")
    end = float(num_poses)
    inner = np.linspace(0.0, end, num_control - degree + 1)
    knots = np.concatenate([np.zeros(degree), inner, np.full(degree, end)])
    times = np.arange(1, num_poses + 1, dtype=np.float64)
    return BSpline.design_matrix(times, knots, degree, extrapolate=False).toarray()


def spline_projection(num_poses: int, num_control: int, degree: int = CUBIC) -> np.ndarray:
    """P [num_poses, num_poses] = B B⁺: the least-squares projection of a plan (per coordinate, along time) on the
    spline span; symmetric and idempotent."""
    basis = bspline_basis(num_poses, num_control, degree)
    return basis @ np.linalg.pinv(basis)
