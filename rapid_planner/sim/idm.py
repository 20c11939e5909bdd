"""The intelligent driver model (IDM) of the devkit's IDM planner and IDM agents, vectorised over agents."""
from __future__ import annotations

from typing import Tuple

import numpy as np


def idm_acceleration(v: np.ndarray, gap: np.ndarray, v_lead: np.ndarray, length_rear: np.ndarray,
                     target_velocity, min_gap, headway, accel_max, decel_max) -> np.ndarray:
    """IDM acceleration (devkit `IDMPolicy.idm_model`, exponent 4), unclipped; broadcasts over agents.

    s* = s0 + v·T + v·(v − v_lead) / (2·√(a·b)),  s = max(gap − l_r, s0),  dv/dt = a·(1 − (v/v0)⁴ − (s*/s)²).
    """
    s_star = min_gap + v * headway + v * (v - v_lead) / (2.0 * np.sqrt(accel_max * decel_max))
    s_alpha = np.maximum(gap - length_rear, min_gap)
    return accel_max * (1.0 - (v / target_velocity) ** 4 - (s_star / s_alpha) ** 2)


def idm_euler_step(v: np.ndarray, gap, v_lead, length_rear, dt: float, target_velocity, min_gap, headway,
                   accel_max, decel_max) -> Tuple[np.ndarray, np.ndarray]:
    """One forward-Euler IDM step from progress 0: (progress made, new velocity ≥ 0) (devkit
    `solve_forward_euler_idm_policy` followed by the agents' / planner's `max(v, 0)`)."""
    acc = idm_acceleration(v, gap, v_lead, length_rear, target_velocity, min_gap, headway, accel_max, decel_max)
    acc = np.clip(acc, -decel_max, accel_max)
    return dt * v, np.maximum(v + dt * acc, 0.0)
