"""Structured perturbations of an ego-frame plan: lateral offsets, speed scalings, a stop and a late brake.

    plans, names = structured_perturbations(plan)      # plan [F, 3] ego frame (x, y, heading; t = dt … F·dt)
    plans.shape == (len(PERTURBATIONS), F, 3)

They give the critic's training set and its diagnostics actions that differ from a real plan in one interpretable way
(issue 18: a state seen with many scored actions), each a plan a planner could output:
- `lateral±d`: every pose shifted by d metres along its own left normal, ramped in with a smoothstep over
  `LATERAL_RAMP_S` (the plan starts at the ego);
- `speed×c`: the same path driven with the arc length of every pose scaled by c (beyond the plan's end the path
  continues straight along its last heading);
- `stop`: the same path with a constant deceleration of `STOP_DECEL` from the plan's initial speed to standstill;
- `late-brake`: the plan as it is until `LATE_BRAKE_S`, then a hard constant deceleration (`LATE_BRAKE_DECEL`) to
  standstill.
The plan's first pose is at t = dt from the ego's current pose (the origin of the ego frame).
"""
from __future__ import annotations

from typing import List, Tuple

import numpy as np

from rapid_planner.geometry.angles import wrap_angle

LATERAL_OFFSETS_M = (-1.5, -0.5, 0.5, 1.5)  # [m] left-positive lateral shifts
SPEED_SCALES = (0.5, 0.8, 1.2)  # arc-length multipliers
STOP_DECEL = 3.0  # [m/s²] deceleration of "stop" (comfortable: within nuPlan's −4.05 bound)
LATE_BRAKE_S = 2.0  # [s] when "late-brake" starts braking
LATE_BRAKE_DECEL = 6.0  # [m/s²] deceleration of "late-brake" (beyond the comfort bound)
LATERAL_RAMP_S = 3.0  # [s] the lateral offset is reached after this long
PERTURBATIONS = (*(f"lateral{d:+g}" for d in LATERAL_OFFSETS_M), *(f"speed×{c:g}" for c in SPEED_SCALES),
                 "stop", "late-brake")


def arc_lengths(plan: np.ndarray) -> np.ndarray:
    """Cumulative distance [F] along the plan's poses, from the ego's current position (the origin)."""
    xy = np.concatenate([np.zeros((1, 2)), np.asarray(plan, dtype=np.float64)[:, :2]])
    return np.cumsum(np.hypot(*np.diff(xy, axis=0).T))


def retime(plan: np.ndarray, s: np.ndarray) -> np.ndarray:
    """The poses [F, 3] at arc lengths `s` [F] along the plan's own poses (from the origin, heading 0; positions and
    unwrapped headings interpolated linearly; straight on along the last heading past the plan's end).

    A plan that does not move (shorter than 1 cm) has no path: the poses then go straight ahead along heading 0."""
    plan = np.asarray(plan, dtype=np.float64)
    s = np.maximum(np.asarray(s, dtype=np.float64), 0.0)
    progress = np.concatenate([[0.0], arc_lengths(plan)])
    poses = np.concatenate([np.zeros((1, 3)), plan])
    poses[:, 2] = np.unwrap(poses[:, 2])
    keep = np.concatenate([[True], np.diff(progress) > 1e-6])  # np.interp needs increasing progress
    progress, poses = progress[keep], poses[keep]
    out = np.stack([np.interp(s, progress, poses[:, i]) for i in range(3)], -1)
    beyond = np.maximum(s - progress[-1], 0.0)
    tail = poses[-1, 2]
    out[:, 0] += beyond * np.cos(tail)
    out[:, 1] += beyond * np.sin(tail)
    out[:, 2] = wrap_angle(out[:, 2])
    return out


def lateral_offset(plan: np.ndarray, offset_m: float, dt: float = 0.1) -> np.ndarray:
    """Every pose moved `offset_m` along its left normal, ramped in over `LATERAL_RAMP_S` (smoothstep); the headings
    follow the shifted path."""
    plan = np.asarray(plan, dtype=np.float64)
    t = dt * np.arange(1, len(plan) + 1)
    u = np.clip(t / LATERAL_RAMP_S, 0.0, 1.0)
    w = offset_m * u * u * (3.0 - 2.0 * u)
    out = plan.copy()
    out[:, 0] -= w * np.sin(plan[:, 2])
    out[:, 1] += w * np.cos(plan[:, 2])
    step = np.diff(np.concatenate([np.zeros((1, 2)), out[:, :2]]), axis=0)
    moving = np.hypot(*step.T) > 1e-3
    out[moving, 2] = wrap_angle(np.arctan2(step[moving, 1], step[moving, 0]))
    return out


def speed_scaled(plan: np.ndarray, scale: float) -> np.ndarray:
    """The plan's path with every pose's arc length multiplied by `scale`."""
    return retime(plan, scale * arc_lengths(plan))


def braked(plan: np.ndarray, start_s: float, decel: float, dt: float = 0.1) -> np.ndarray:
    """The plan until `start_s`, then a constant deceleration `decel` to standstill along its path."""
    s = arc_lengths(plan)
    t = dt * np.arange(1, len(s) + 1)
    k0 = int(round(start_s / dt))  # poses before the brake (0: brake from the current pose)
    s0 = s[k0 - 1] if k0 > 0 else 0.0
    prev = s[k0 - 2] if k0 > 1 else 0.0
    v0 = max((s0 - prev) / dt, 0.0) if k0 > 0 else s[0] / dt
    tau = np.maximum(t - k0 * dt, 0.0)
    stop_t = v0 / decel
    travelled = np.where(tau < stop_t, v0 * tau - 0.5 * decel * tau ** 2, 0.5 * v0 * stop_t)
    new = np.where(t <= k0 * dt, s, s0 + travelled)
    return retime(plan, new)


def structured_perturbations(plan: np.ndarray, dt: float = 0.1) -> Tuple[np.ndarray, List[str]]:
    """All `PERTURBATIONS` of one ego-frame plan [F, 3] -> ([P, F, 3], names)."""
    plans = [lateral_offset(plan, d, dt) for d in LATERAL_OFFSETS_M]
    plans += [speed_scaled(plan, c) for c in SPEED_SCALES]
    plans += [braked(plan, 0.0, STOP_DECEL, dt), braked(plan, LATE_BRAKE_S, LATE_BRAKE_DECEL, dt)]
    return np.stack(plans), list(PERTURBATIONS)


__all__ = ["PERTURBATIONS", "structured_perturbations", "lateral_offset", "speed_scaled", "braked", "retime",
           "arc_lengths"]
