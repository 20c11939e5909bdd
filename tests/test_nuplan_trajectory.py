"""`nuplan.trajectory`: a plan's devkit EgoStates equal `transform_predictions_to_states`'s, computed with arrays."""
from __future__ import annotations

from collections import deque

import numpy as np
import pytest

from rapid_planner.nuplan.trajectory import absolute_poses, interp_linear, plan_kinematics, savgol_matrix

F, STEP = 80, 0.1


def _history(n=21, dt=0.1, speed=5.0, yaw_rate=0.0, t0=100.0):
    t = t0 + dt * np.arange(n)
    h = 0.3 + yaw_rate * (t - t0)
    x = np.cumsum(np.r_[0.0, speed * dt * np.cos(h[:-1])]) + 10.0
    y = np.cumsum(np.r_[0.0, speed * dt * np.sin(h[:-1])]) - 4.0
    return np.stack([x, y, h], 1), t


def test_constant_speed_straight_plan_has_that_speed_and_no_acceleration():
    poses, times = _history(speed=6.0)
    plan = np.stack([6.0 * STEP * np.arange(1, F + 1), np.zeros(F), np.zeros(F)], 1)
    t, glob, v, a = plan_kinematics(plan, poses, times, F * STEP, STEP)
    assert np.allclose(t, times[-1] + STEP * np.arange(1, F + 1))
    assert np.allclose(glob[:, 2], poses[-1, 2]) and np.allclose(glob[-1, :2], poses[-1, :2] + 48.0 * np.array(
        [np.cos(0.3), np.sin(0.3)]))
    assert np.allclose(v, [6.0, 0.0], atol=1e-9) and np.allclose(a, 0.0, atol=1e-8)


def test_pieces_have_their_known_answers():
    x = np.array([0.0, 1.0, 3.0])
    y = np.array([[0.0, 1.0], [2.0, 1.0], [6.0, 0.0]])
    assert np.allclose(interp_linear(np.array([-1.0, 0.5, 2.0, 4.0]), x, y),
                       [[-2.0, 1.0], [1.0, 1.0], [4.0, 0.5], [8.0, -0.5]])  # extrapolated beyond both ends
    assert np.allclose(savgol_matrix(9, 1) @ (3.0 * np.arange(9.0)), 3.0)  # d/dx of 3x
    assert np.allclose(savgol_matrix(9, 2) @ np.arange(9.0) ** 2, 2.0)  # d²/dx² of x²
    out = absolute_poses(np.array([[1.0, 0.0, np.pi / 2]]), (2.0, 3.0, np.pi))
    assert np.allclose(out, [[1.0, 3.0, -np.pi / 2]])  # heading wrapped as atan2 gives it
    with pytest.raises(ValueError, match="at least 2"):
        plan_kinematics(np.zeros((F, 3)), np.zeros((1, 3)), np.zeros(1), F * STEP, STEP)


@pytest.mark.nuplan
@pytest.mark.parametrize("history", ["uniform", "turning", "short"])
def test_ego_states_equal_the_devkits(history):
    pytest.importorskip("nuplan", reason="nuplan-devkit is not installed (the devkit's conversion is the reference)")
    from nuplan.common.actor_state.ego_state import EgoState
    from nuplan.common.actor_state.state_representation import StateSE2, StateVector2D, TimePoint
    from nuplan.common.actor_state.vehicle_parameters import get_pacifica_parameters
    from nuplan.planning.simulation.planner.ml_planner.transform_utils import transform_predictions_to_states

    from rapid_planner.nuplan.trajectory import plan_to_ego_states

    kwargs = {"uniform": {}, "turning": {"yaw_rate": 0.25, "speed": 9.0}, "short": {"n": 3}}[history]
    poses, times = _history(**kwargs)
    vp = get_pacifica_parameters()
    ego = deque(EgoState.build_from_rear_axle(StateSE2(*p), StateVector2D(4.0, 0.1), StateVector2D(0.2, 0.0), 0.0,
                                              TimePoint(int(t * 1e6)), vp) for p, t in zip(poses, times))
    rng = np.random.default_rng(3)
    s = np.arange(1, F + 1) * STEP
    plan = np.stack([7.0 * s + 0.4 * s ** 2 + rng.normal(0, 0.05, F), 0.2 * s ** 2 + rng.normal(0, 0.05, F),
                     0.15 * s + rng.normal(0, 0.01, F)], 1)
    ref = transform_predictions_to_states(plan, ego, F * STEP, STEP)
    got = plan_to_ego_states(plan, ego, F * STEP, STEP)
    assert len(got) == len(ref) == F + 1 and got[0] is ego[-1]
    for a, b in zip(got[1:], ref[1:]):
        assert a.time_point.time_us == b.time_point.time_us
        assert np.allclose(a.rear_axle.serialize(), b.rear_axle.serialize(), rtol=0, atol=1e-9)
        va, vb = a.dynamic_car_state.rear_axle_velocity_2d, b.dynamic_car_state.rear_axle_velocity_2d
        aa, ab = a.dynamic_car_state.rear_axle_acceleration_2d, b.dynamic_car_state.rear_axle_acceleration_2d
        assert np.allclose([va.x, va.y, aa.x, aa.y], [vb.x, vb.y, ab.x, ab.y], rtol=0, atol=1e-8)
        assert a.tire_steering_angle == b.tire_steering_angle and a.is_in_auto_mode == b.is_in_auto_mode
