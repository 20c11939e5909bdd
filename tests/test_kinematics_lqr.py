"""Batched kinematic bicycle + LQR tracker: first-order lags, tracking accuracy, batching, and devkit parity."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from rapid_planner.dynamics.kinematic_bicycle import BicycleConfig, propagate
from rapid_planner.dynamics.lqr import fit_velocity_curvature_profiles
from rapid_planner.dynamics.tracking import track_trajectories
from rapid_planner.dynamics.vehicle import EGO_STATE_DIM, VehicleParameters
from rapid_planner.dynamics.vehicle import EgoStateIndex as S

DT = 0.1


def _state(x=0.0, y=0.0, heading=0.0, v=0.0, accel=0.0, steering=0.0) -> torch.Tensor:
    s = torch.zeros(EGO_STATE_DIM, dtype=torch.float64)
    s[S.X], s[S.Y], s[S.HEADING], s[S.VELOCITY_X], s[S.ACCELERATION_X], s[S.STEERING_ANGLE] = (
        x, y, heading, v, accel, steering)
    s[S.ANGULAR_VELOCITY] = v * math.tan(steering) / VehicleParameters().wheel_base
    return s


def _straight(speed: float, n: int = 80) -> torch.Tensor:
    t = torch.arange(1, n + 1, dtype=torch.float64) * DT
    return torch.stack([speed * t, torch.zeros_like(t), torch.zeros_like(t)], -1)


def _arc(speed: float, radius: float, n: int = 80) -> torch.Tensor:
    """Left-turning circle through the origin with heading 0 at t = 0 (rear-axle poses)."""
    t = torch.arange(1, n + 1, dtype=torch.float64) * DT
    phi = speed * t / radius
    return torch.stack([radius * torch.sin(phi), radius * (1 - torch.cos(phi)), phi], -1)


def test_vehicle_parameters_are_the_pacifica():
    v = VehicleParameters()
    assert v.length == pytest.approx(5.176)
    assert v.width == pytest.approx(2.297)
    assert v.rear_axle_to_center == pytest.approx(1.461)


def test_acceleration_lag_is_first_order():
    """With a constant command the acceleration approaches it geometrically: e_{k+1} = e_k · τ/(dt + τ)."""
    cfg = BicycleConfig()
    states = _state(v=5.0)[None]
    cmd, errors = 2.0, []
    for _ in range(10):
        states = propagate(states, torch.tensor([cmd], dtype=torch.float64), torch.zeros(1, dtype=torch.float64), DT,
                           cfg)
        errors.append(cmd - float(states[0, S.ACCELERATION_X]))
    ratio = cfg.accel_time_constant / (DT + cfg.accel_time_constant)
    assert np.allclose(np.array(errors[1:]) / np.array(errors[:-1]), ratio)
    assert errors[0] == pytest.approx(cmd * ratio)


def test_steering_lag_is_first_order_and_clipped():
    """A steering-rate command moves the angle by dt/(dt+τ)·rate·dt; the angle never exceeds π/3."""
    cfg = BicycleConfig()
    states = _state(v=3.0)[None]
    rate = torch.tensor([0.5], dtype=torch.float64)
    nxt = propagate(states, torch.zeros(1, dtype=torch.float64), rate, DT, cfg)
    gain = DT / (DT + cfg.steering_angle_time_constant)
    assert float(nxt[0, S.STEERING_ANGLE]) == pytest.approx(gain * 0.5 * DT)
    assert float(nxt[0, S.STEERING_RATE]) == pytest.approx(gain * 0.5)
    for _ in range(200):
        states = propagate(states, torch.zeros(1, dtype=torch.float64), torch.tensor([5.0], dtype=torch.float64), DT,
                           cfg)
    assert float(states[0, S.STEERING_ANGLE]) == pytest.approx(math.pi / 3)


def test_velocity_profile_fit_recovers_constant_speed_and_curvature():
    poses = torch.cat([torch.zeros(1, 3, dtype=torch.float64), _arc(8.0, 40.0, 40)])[None]
    velocity, acceleration, curvature, _ = fit_velocity_curvature_profiles(poses, DT, 1e-4, 1e-2)
    # chord vs arc: v·sinc(Δφ/2) ≈ v within 1e-4 relative on a 40 m radius
    assert torch.allclose(velocity, torch.full_like(velocity, 8.0), atol=5e-3)
    assert acceleration.abs().max() < 0.05
    assert torch.allclose(curvature, torch.full_like(curvature, 1 / 40.0), atol=1e-3)


def test_tracks_straight_constant_speed_reference():
    states = track_trajectories(_state(v=10.0), _straight(10.0)[None], DT)
    assert states.shape == (1, 81, EGO_STATE_DIM)
    ref = _straight(10.0)
    assert (states[0, 1:, :2] - ref[:, :2]).norm(dim=-1).max() < 1e-6
    assert (states[0, :, S.VELOCITY_X] - 10.0).abs().max() < 1e-6


def test_tracks_a_curve_with_small_error():
    speed, radius = 8.0, 30.0
    v = VehicleParameters()
    steer = math.atan(v.wheel_base / radius)
    ref = _arc(speed, radius)
    states = track_trajectories(_state(v=speed, steering=steer), ref[None], DT)
    err = (states[0, 1:, :2] - ref[:, :2]).norm(dim=-1)
    # the devkit tracker leaves a small steady offset on a 2.1 m/s² curve (~0.24 m after 8 s); it does not diverge
    assert err.max() < 0.3, err.max()
    assert err[-10:].max() - err[-20:-10].max() < 0.02
    heading_err = torch.remainder(states[0, 1:, S.HEADING] - ref[:, 2] + math.pi, 2 * math.pi) - math.pi
    assert heading_err.abs().max() < 0.02


def test_recovers_from_a_lateral_offset_and_brakes_to_a_stop():
    # start 1 m left of a straight reference: the error decays
    ref = _straight(10.0)
    states = track_trajectories(_state(y=1.0, v=10.0), ref[None], DT)
    assert abs(float(states[0, -1, S.Y])) < 0.3
    assert abs(float(states[0, 40, S.Y])) < abs(float(states[0, 10, S.Y])) < 1.0
    # a reference standing still: the stopping controller holds the ego (no creeping, no steering)
    still = torch.zeros(1, 40, 3, dtype=torch.float64)
    held = track_trajectories(_state(v=0.1), still, DT)
    assert float(held[0, -1, S.VELOCITY_X]) < 0.1
    assert float(held[0, -1, S.STEERING_ANGLE]) == 0.0


def test_batched_equals_one_by_one_and_backends_agree():
    refs = torch.stack([_straight(10.0), _arc(8.0, 30.0), _arc(5.0, -20.0), _straight(2.0)])
    starts = torch.stack([_state(v=10.0), _state(v=8.0, y=0.3), _state(v=5.0, heading=-0.05), _state(v=3.0)])
    batched = track_trajectories(starts, refs, DT, horizon=40)
    torch_backend = track_trajectories(starts, refs, DT, horizon=40, backend="torch")
    assert torch.allclose(batched, torch_backend, atol=1e-10)
    for i in range(len(refs)):
        single = track_trajectories(starts[i], refs[i:i + 1], DT, horizon=40)
        assert torch.allclose(batched[i], single[0], atol=1e-10)


def test_bad_input_is_rejected_with_a_clear_error():
    with pytest.raises(ValueError, match="non-finite"):
        track_trajectories(_state(), torch.full((1, 10, 3), float("nan"), dtype=torch.float64), DT)
    with pytest.raises(ValueError, match=r"\[B, H, 3\]"):
        track_trajectories(_state(), torch.zeros(10, 3, dtype=torch.float64), DT)
    with pytest.raises(ValueError, match="horizon"):
        track_trajectories(_state(), torch.zeros(1, 10, 3, dtype=torch.float64), DT, horizon=11)


def _devkit_rollout(start: torch.Tensor, ref: torch.Tensor, steps: int) -> np.ndarray:
    """nuPlan's TwoStageController pieces (LQRTracker → KinematicBicycleModel) on one reference."""
    from nuplan.common.actor_state.ego_state import EgoState
    from nuplan.common.actor_state.state_representation import StateSE2, StateVector2D, TimePoint
    from nuplan.common.actor_state.vehicle_parameters import get_pacifica_parameters
    from nuplan.planning.simulation.controller.motion_model.kinematic_bicycle import KinematicBicycleModel
    from nuplan.planning.simulation.controller.tracker.lqr import LQRTracker
    from nuplan.planning.simulation.simulation_time_controller.simulation_iteration import SimulationIteration
    from nuplan.planning.simulation.trajectory.interpolated_trajectory import InterpolatedTrajectory

    vehicle = get_pacifica_parameters()
    tracker = LQRTracker(q_longitudinal=[10.0], r_longitudinal=[1.0], q_lateral=[1.0, 10.0, 0.0], r_lateral=[1.0],
                         discretization_time=0.1, tracking_horizon=10, jerk_penalty=1e-4,
                         curvature_rate_penalty=1e-2, stopping_proportional_gain=0.5, stopping_velocity=0.2,
                         vehicle=vehicle)
    model = KinematicBicycleModel(vehicle)
    s = start.numpy()
    t0 = 1_000_000

    def ego(x, y, h, vx=0.0, ax=0.0, steer=0.0, yaw_rate=0.0, t_us=t0):
        return EgoState.build_from_rear_axle(
            rear_axle_pose=StateSE2(x, y, h), rear_axle_velocity_2d=StateVector2D(vx, 0.0),
            rear_axle_acceleration_2d=StateVector2D(ax, 0.0), tire_steering_angle=steer,
            time_point=TimePoint(t_us), vehicle_parameters=vehicle, angular_vel=yaw_rate)

    current = ego(s[S.X], s[S.Y], s[S.HEADING], s[S.VELOCITY_X], s[S.ACCELERATION_X], s[S.STEERING_ANGLE],
                  s[S.ANGULAR_VELOCITY])
    poses = np.concatenate([s[None, :3], ref.numpy()])
    trajectory = InterpolatedTrajectory([ego(*p, t_us=t0 + i * 100_000) for i, p in enumerate(poses)])
    out = [[current.rear_axle.x, current.rear_axle.y, current.rear_axle.heading,
            current.dynamic_car_state.rear_axle_velocity_2d.x, current.tire_steering_angle]]
    for i in range(steps):
        it, nxt = SimulationIteration(TimePoint(t0 + i * 100_000), i), SimulationIteration(
            TimePoint(t0 + (i + 1) * 100_000), i + 1)
        command = tracker.track_trajectory(it, nxt, current, trajectory)
        current = model.propagate_state(current, command, nxt.time_point - it.time_point)
        out.append([current.rear_axle.x, current.rear_axle.y, current.rear_axle.heading,
                    current.dynamic_car_state.rear_axle_velocity_2d.x, current.tire_steering_angle])
    return np.array(out)


@pytest.mark.nuplan
def test_reproduces_the_devkit_two_stage_controller():
    pytest.importorskip("nuplan", reason="nuplan-devkit is not installed (optional; see the README's nuplan extra)")
    rng = np.random.default_rng(0)
    t = np.arange(1, 81) * DT
    wiggle = np.stack([9 * t + 0.3 * t ** 2, 1.5 * np.sin(0.5 * t), np.arctan(0.75 * np.cos(0.5 * t) / (9 + 0.6 * t))],
                      -1)
    cases = [
        (_state(v=10.0, y=0.4), _straight(10.0)),
        (_state(v=8.0, steering=0.1), _arc(8.0, 30.0)),
        (_state(v=6.0, heading=0.1, accel=0.5), torch.as_tensor(wiggle)),
        (_state(v=0.1), _straight(0.0) + torch.tensor([0.0, 0.0, 0.0], dtype=torch.float64)),
        (_state(v=4.0), _arc(4.0, -12.0) + torch.as_tensor(rng.normal(0, 0.02, (80, 3)))),
    ]
    starts = torch.stack([c[0] for c in cases])
    refs = torch.stack([c[1] for c in cases])
    ours = track_trajectories(starts, refs, DT, horizon=60)
    for i, (start, ref) in enumerate(cases):
        theirs = _devkit_rollout(start, ref, 60)
        mine = ours[i][:, [S.X, S.Y, S.HEADING, S.VELOCITY_X, S.STEERING_ANGLE]].numpy()
        assert np.abs(mine - theirs).max() < 1e-6, (i, np.abs(mine - theirs).max(axis=0))
