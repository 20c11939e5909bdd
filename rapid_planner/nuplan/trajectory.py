"""A planned ego path (ego frame) → the devkit's `EgoState`s, as `transform_predictions_to_states` builds them, vectorised.

The devkit's ML planners hand their plan to the simulator through
`nuplan.planning.simulation.planner.ml_planner.transform_utils.transform_predictions_to_states`; per step it builds
81 `StateSE2`s and 3×3 matrices in Python, resamples with `scipy.interpolate.interp1d` and differentiates with two
`savgol_filter` calls whose edge fits run a least-squares solve each, which costs more than the adapter. `plan_kinematics`
computes the same numbers with arrays:
- absolute rear-axle poses: the plan composed with the current rear-axle pose (x, y rotated and shifted; heading
  atan2 of the composed rotation, as the devkit's matrix product gives it);
- past + current + planned poses on the history's time step (linear interpolation with linear extrapolation,
  `interp1d`'s formula), velocity and acceleration of x, y by the Savitzky–Golay filter the devkit uses
  (`approximate_derivatives`: window 5, order 2, step = the mean time step) — applied as a matrix, the filter of the
  identity (`scipy.signal.savgol_filter(eye(N))`), computed once per length: the filter is linear in the samples;
- projected onto each planned heading (the devkit's (longitudinal, lateral) convention) and interpolated back to the
  plan's times.
`plan_to_ego_states` then builds the `EgoState`s (rear axle, tire angle 0, auto mode), the current state first. The
numbers equal the devkit's to float64 round-off (`tests/test_nuplan_trajectory.py`).

`plan_kinematics` needs numpy and scipy only; `plan_to_ego_states` imports the devkit when called.
"""
from __future__ import annotations

from functools import lru_cache
from typing import Any, List, Sequence, Tuple

import numpy as np
import scipy.signal

SAVGOL_WINDOW = 5  # the devkit's approximate_derivatives: window length
SAVGOL_ORDER = 2  # ... and polynomial order


@lru_cache(maxsize=64)
def savgol_matrix(n: int, deriv: int) -> np.ndarray:
    """[n, n] M with M @ y = savgol_filter(y, min(5, n), 2, deriv, delta=1, axis=0) for any y of n samples."""
    window = min(SAVGOL_WINDOW, n)
    if SAVGOL_ORDER >= window:
        raise ValueError(f"{SAVGOL_ORDER} < {window} does not hold: {n} samples are too few to differentiate")
    m = scipy.signal.savgol_filter(np.eye(n), window, SAVGOL_ORDER, deriv=deriv, delta=1.0, axis=0)
    m.flags.writeable = False
    return m


def interp_linear(x_new: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """`interp1d(x, y, axis=0, fill_value="extrapolate")(x_new)`: linear, extrapolated from the end segments."""
    i = np.clip(np.searchsorted(x, x_new), 1, len(x) - 1)
    lo, hi = i - 1, i
    slope = (y[hi] - y[lo]) / (x[hi] - x[lo])[:, None]
    return slope * (x_new - x[lo])[:, None] + y[lo]


def absolute_poses(plan: np.ndarray, origin: Sequence[float]) -> np.ndarray:
    """Ego-frame poses [F, 3] composed with the origin pose (x, y, heading) -> global poses [F, 3]."""
    x0, y0, h0 = (float(v) for v in origin)
    c0, s0 = np.cos(h0), np.sin(h0)
    c, s = np.cos(plan[:, 2]), np.sin(plan[:, 2])
    x = c0 * plan[:, 0] - s0 * plan[:, 1] + x0
    y = s0 * plan[:, 0] + c0 * plan[:, 1] + y0
    return np.stack([x, y, np.arctan2(s0 * c + c0 * s, c0 * c - s0 * s)], axis=1)


def plan_kinematics(plan: np.ndarray, history_poses: np.ndarray, history_times: np.ndarray, horizon_s: float,
                    step_s: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(times [F], global rear-axle poses [F, 3], velocity [F, 2], acceleration [F, 2]) of a plan.

    plan: [F, 3] ego-frame rear-axle poses at step_s, 2·step_s, …; history_poses [H, 3] / history_times [H] (s): the
    ego's rear-axle poses of the history buffer, the current one last. Velocity and acceleration are (longitudinal,
    lateral) as the devkit's `transform_predictions_to_states` gives them.
    """
    plan = np.asarray(plan, np.float64)
    history_poses = np.asarray(history_poses, np.float64)
    history_times = np.asarray(history_times, np.float64)
    h = len(history_times)
    if h < 2:
        raise ValueError(f"the ego history needs at least 2 states, got {h}")
    now = float(history_times[-1])
    times = np.arange(0.0, horizon_s, step_s) + step_s + now
    if len(times) != len(plan):
        raise ValueError(f"a plan of {len(plan)} poses for {len(times)} steps of {step_s} s in {horizon_s} s")
    poses = absolute_poses(plan, history_poses[-1])
    dt = now - float(history_times[-2])
    grid = np.arange(now, times[-1] + 1e-6, dt)
    resampled = interp_linear(grid, np.concatenate([[now], times]), np.concatenate([history_poses[-1:], poses]))
    all_times = np.concatenate([history_times, grid[1:]])
    all_xy = np.concatenate([history_poses[:, :2], resampled[1:, :2]])
    gaps = np.diff(all_times)
    if not (gaps > 0).all():
        raise RuntimeError("dx is not monotonically increasing!")
    delta = gaps.mean()
    n = len(all_times)
    heading = resampled[1:, 2:3]
    cos, sin = np.cos(heading), np.sin(heading)
    out = []
    for deriv in (1, 2):
        d = (savgol_matrix(n, deriv) @ all_xy)[h:] / delta ** deriv
        lon = d[:, :1] * cos + d[:, 1:2] * sin
        lat = d[:, :1] * sin - d[:, 1:2] * cos
        out.append(interp_linear(times, grid[1:], np.concatenate([lon, lat], axis=1)))
    return times, poses, out[0], out[1]


def plan_to_ego_states(plan: np.ndarray, ego_history: Sequence[Any], horizon_s: float, step_s: float) -> List[Any]:
    """The devkit `EgoState`s of a plan (ego frame, rear axle), the current ego state first (what
    `transform_predictions_to_states(plan, ego_history, horizon_s, step_s)` returns)."""
    from nuplan.common.actor_state.ego_state import EgoState
    from nuplan.common.actor_state.state_representation import StateSE2, StateVector2D, TimePoint

    current = ego_history[-1]
    history_poses = np.array([[s.rear_axle.x, s.rear_axle.y, s.rear_axle.heading] for s in ego_history])
    history_times = np.array([s.time_point.time_s for s in ego_history])
    times, poses, velocity, acceleration = plan_kinematics(plan, history_poses, history_times, horizon_s, step_s)
    vehicle = current.car_footprint.vehicle_parameters
    states = [current]
    for t, p, v, a in zip(times.tolist(), poses.tolist(), velocity.tolist(), acceleration.tolist()):
        states.append(EgoState.build_from_rear_axle(
            rear_axle_pose=StateSE2(*p), rear_axle_velocity_2d=StateVector2D(*v),
            rear_axle_acceleration_2d=StateVector2D(*a), tire_steering_angle=0.0, time_point=TimePoint(int(t * 1e6)),
            vehicle_parameters=vehicle, is_in_auto_mode=True))
    return states
