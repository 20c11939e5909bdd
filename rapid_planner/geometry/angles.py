"""Angle wrap: headings and heading differences to one turn around zero."""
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
