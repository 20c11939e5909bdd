"""How much of an expert future a cubic B-spline head of M control points keeps, and how much pose jitter it keeps.

    python results/student/spline_basis_probe.py runs/onetown-cache/val

2,000 ego futures (seed 0) of a feature cache, projected with `geometry.spline_basis.spline_projection` for several M:
position error (mean, 99th percentile, max), heading error, the expert's roughness after projection, and the share of
white noise's roughness that survives the projection.
"""
import sys

import numpy as np
import torch

from rapid_planner.diagnostics.diversity import roughness
from rapid_planner.geometry.spline_basis import spline_projection
from rapid_planner.training.feature_cache import FeatureCache

cache = FeatureCache(sys.argv[1])
index = torch.randperm(len(cache), generator=torch.Generator().manual_seed(0))[:2000]
future = cache.batch(index, keys=("future",))["future"][:, 0].double().numpy()  # [N, 80, 4] ego frame
noise = np.random.default_rng(0).normal(size=(200, future.shape[1], 2))
print(f"expert roughness {roughness(future[..., :2]):.3f} m/s²")
for control in (8, 12, 16, 20, 24, 32):
    P = spline_projection(future.shape[1], control)
    projected = np.einsum("fg,ngd->nfd", P, future)
    error = np.linalg.norm(projected[..., :2] - future[..., :2], axis=-1)
    heading = np.abs(np.angle(np.exp(1j * (np.arctan2(projected[..., 3], projected[..., 2])
                                            - np.arctan2(future[..., 3], future[..., 2])))))
    kept = roughness(np.einsum("fg,ngd->nfd", P, noise)) / roughness(noise)
    print(f"M={control}: position error mean {error.mean() * 1e3:.1f} mm, p99 {np.percentile(error, 99) * 1e3:.1f} mm, "
          f"max {error.max() * 1e2:.1f} cm; heading max {heading.max():.4f} rad; expert roughness "
          f"{roughness(projected[..., :2]):.3f} m/s²; white-noise roughness kept {100 * kept:.1f} %")
