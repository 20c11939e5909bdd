"""Angle wrap (headings and heading differences to one turn around zero) and the two pose encodings of a heading
(ψ, or cos ψ and sin ψ)."""
from __future__ import annotations

import math

import numpy as np


def wrap_angle(angle):
    """`angle` wrapped to [-π, π) by a floored modulo (nuPlan's `principal_value`).

    Works on floats, numpy arrays and torch tensors alike (`%` is a floored modulo in all three), and returns the
    same kind.
    """
    return (angle + math.pi) % (2 * math.pi) - math.pi


def wrap_angle_atan2(angle: np.ndarray) -> np.ndarray:
    """`angle` wrapped to [-π, π] as atan2(sin, cos) (numpy): exact near 0, where the modulo form keeps only the
    precision of π. The replay buffer's frame transforms use it."""
    return np.arctan2(np.sin(angle), np.cos(angle))


def xyh_from_xycs(poses):
    """Poses [..., 4] (x, y, cos ψ, sin ψ) -> [..., 3] (x, y, ψ = atan2(sin, cos)); torch tensors."""
    import torch  # here, not at the top: the command line's parser imports this module and must not load torch

    return torch.cat([poses[..., :2], torch.atan2(poses[..., 3], poses[..., 2]).unsqueeze(-1)], dim=-1)


def xycs_from_xyh(poses):
    """Poses [..., 3] (x, y, ψ) -> [..., 4] (x, y, cos ψ, sin ψ); torch tensors."""
    import torch

    return torch.cat([poses[..., :2], torch.cos(poses[..., 2:3]), torch.sin(poses[..., 2:3])], dim=-1)
