"""The cubic B-spline projection of plans: a projection, exact on cubic polynomials, blind to most pose jitter."""
from __future__ import annotations

import numpy as np
import pytest

from rapid_planner.diagnostics.diversity import roughness
from rapid_planner.geometry.spline_basis import bspline_basis, spline_projection


@pytest.mark.parametrize("control", [4, 8, 16, 40])
def test_projection_is_symmetric_idempotent_and_keeps_cubics(control):
    P = spline_projection(80, control)
    assert np.abs(P @ P - P).max() < 1e-10 and np.abs(P - P.T).max() < 1e-10
    f = np.arange(1, 81, dtype=np.float64)
    for poly in (np.ones(80), f, f ** 2, 0.01 * f ** 3 - f ** 2 + 3.0):
        np.testing.assert_allclose(P @ poly, poly, atol=1e-8 * max(1.0, np.abs(poly).max()))


def test_basis_is_a_partition_of_unity_and_full_rank():
    B = bspline_basis(80, 16)
    assert B.shape == (80, 16) and (B >= 0).all()
    np.testing.assert_allclose(B.sum(1), 1.0, atol=1e-12)
    assert np.linalg.matrix_rank(B) == 16


def test_projection_commutes_with_an_affine_normaliser():
    rng = np.random.default_rng(0)
    plan = np.cumsum(rng.normal(size=(80, 4)), 0)
    P = spline_projection(80, 16)
    mean, std = np.array([10.0, -2.0, 0.5, 0.0]), np.array([20.0, 5.0, 1.0, 2.0])
    np.testing.assert_allclose(P @ ((plan - mean) / std), (P @ plan - mean) / std, atol=1e-9)


def test_projection_removes_pose_jitter_and_keeps_a_smooth_manoeuvre():
    t = np.arange(1, 81) * 0.1
    smooth = np.stack([8.0 * t + 0.4 * t ** 2 - 0.02 * t ** 3, 3.5 / (1.0 + np.exp(-2.0 * (t - 4.0)))], -1)  # a lane change
    jitter = np.random.default_rng(1).normal(scale=0.05, size=smooth.shape)
    P = spline_projection(80, 16)
    assert np.abs(P @ smooth - smooth).max() < 0.01  # metres
    assert roughness(P @ (smooth + jitter)) < 0.1 * roughness(smooth + jitter)


def test_bad_sizes_are_refused():
    with pytest.raises(ValueError, match="control points"):
        bspline_basis(80, 3)
    with pytest.raises(ValueError, match="control points"):
        bspline_basis(10, 11)
