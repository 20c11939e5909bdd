"""The closed-loop harness: planners, agents, the simulation loop, nuPlan's metrics, `rapid simulate`.

Runs on the official_features dataset (real nuPlan format, split `mini`) and on a tiny generated dataset.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from conftest import OFFICIAL_FEATURES, require_path
from rapid_planner.sim.agents import VEHICLE, ObjectFrame
from rapid_planner.sim.metrics import (
    closed_loop_score, comfort_bounds, compute_metrics, scenario_metrics)
from rapid_planner.sim.planner import (
    LogReplayPlanner, Planner, PlannerInitialization, ego_to_global, global_to_ego, idm_euler_step, plan_times)
from rapid_planner.sim.runner import SimulationConfig, run_scenario
from rapid_planner.sim.simulate import DatasetSpec, PlannerSpec, simulate_scenarios, summarize, write_outputs
from rapid_planner.sim.vehicle import EgoStateIndex as S
from rapid_planner.sim.vehicle import VehicleParameters

VEH = VehicleParameters()
SHORT = SimulationConfig(agents="log", duration_s=4.0)


@pytest.fixture(scope="module")
def dataset():
    from rapid_planner.data.scene_builder import NuPlanDataset

    data = require_path(OFFICIAL_FEATURES / "data")
    return NuPlanDataset(data, data / "maps", "mini")


@pytest.fixture(scope="module")
def tagged(dataset):
    return [s for s in dataset.scenarios if s.scenario_type != "unknown"]


@pytest.fixture(scope="module")
def replay(dataset, tagged):
    """A 4 s log-replay run of the first tagged scenario (expert-driven, no collision)."""
    return run_scenario(dataset, tagged[0], LogReplayPlanner(), SHORT)


# ------------------------------------------------------------------------------------------- test planners
class HoldPlanner(Planner):
    """Plans to stay where it is (brakes to a stop)."""

    def initialize(self, initialization: PlannerInitialization) -> None:
        pass

    def compute_plan(self, scene):
        return np.repeat(scene.ego.current[None], 80, 0)


class SidewaysPlanner(Planner):
    """Veers 30° to the right of its heading at 5 m/s: leaves the road."""

    def initialize(self, initialization: PlannerInitialization) -> None:
        pass

    def compute_plan(self, scene):
        s = 5.0 * plan_times()
        angle = -math.radians(30.0)
        local = np.stack([s * math.cos(angle), s * math.sin(angle), np.full(80, angle)], -1)
        return ego_to_global(local, scene.ego.current)


class FailingPlanner(LogReplayPlanner):
    """Raises on one scenario."""

    def __init__(self, bad_token: str) -> None:
        super().__init__()
        self.bad_token = bad_token

    def compute_plan(self, scene):
        if scene.scenario_token == self.bad_token:
            raise RuntimeError("planner exploded")
        return super().compute_plan(scene)


class FailingFactory:
    def __init__(self, bad_token: str) -> None:
        self.bad_token = bad_token

    def __call__(self):
        return FailingPlanner(self.bad_token)


class ExplodingFactory:
    def __call__(self):
        raise AssertionError("a finished scenario must not be simulated again")


MULTIPLIERS = ("no_ego_at_fault_collisions", "drivable_area_compliance", "ego_is_making_progress",
               "driving_direction_compliance")


# ------------------------------------------------------------------------------------------- loop and planners
def test_frames_round_trip():
    pose = np.array([3.0, -2.0, 0.7])
    local = np.array([[1.0, 2.0, 0.1], [-4.0, 0.5, -3.0]])
    back = global_to_ego(ego_to_global(local, pose), pose)
    np.testing.assert_allclose(back[:, :2], local[:, :2], atol=1e-12)
    np.testing.assert_allclose(np.cos(back[:, 2] - local[:, 2]), 1.0, atol=1e-12)


def test_log_replay_follows_the_log_and_scores_one(replay, dataset):
    assert replay.num_steps == 40  # 4 s at 0.1 s: 41 iterations, no sample for the last (as the devkit)
    deviation = np.hypot(*(replay.ego_states[:, :2] - replay.expert_rear_axle[:-1, :2]).T)
    assert deviation.max() < 0.1
    metrics = scenario_metrics(replay, dataset.map(replay.map_name))
    assert all(getattr(metrics, k) == 1.0 for k in MULTIPLIERS)
    assert metrics.score > 0.97
    assert metrics.ego_progress == pytest.approx(metrics.expert_progress, rel=0.05)


def test_scenes_follow_the_simulated_ego(dataset, tagged):
    seen = []
    run_scenario(dataset, tagged[0], HoldPlanner(), SimulationConfig(duration_s=2.0), on_step=seen.append)
    assert [r.iteration for r in seen] == list(range(20))
    last = seen[-1]
    np.testing.assert_allclose(last.scene.ego.rear_axle[-1], last.ego_state[[S.X, S.Y, S.HEADING]])
    assert len(last.scene.ego.timestamps_us) == 22 and np.all(np.diff(last.scene.ego.timestamps_us) > 0)
    assert last.plan.shape == (80, 3)
    speeds = np.array([r.ego_state[S.VELOCITY_X] for r in seen])
    assert speeds[-1] < speeds[0]  # the hold plan brakes


def test_braking_planner_fails_making_progress(dataset, tagged):
    moving = next(s for s in tagged if dataset.build_scene(s, 0).ego.velocity[-1, 0] > 3.0)
    result = run_scenario(dataset, moving, HoldPlanner(), SimulationConfig(duration_s=10.0))
    metrics = scenario_metrics(result, dataset.map(result.map_name))
    assert metrics.ego_is_making_progress == 0.0
    assert metrics.ego_progress_along_expert_route < 0.2
    assert metrics.no_ego_at_fault_collisions == 1.0
    assert metrics.drivable_area_compliance == 1.0
    assert metrics.driving_direction_compliance == 1.0
    assert metrics.score == 0.0


def test_offroad_planner_fails_drivable_area(dataset, tagged):
    result = run_scenario(dataset, tagged[0], SidewaysPlanner(), SimulationConfig(duration_s=6.0))
    metrics = scenario_metrics(result, dataset.map(result.map_name))
    assert metrics.drivable_area_compliance == 0.0
    assert metrics.ego_is_making_progress == 1.0


# ------------------------------------------------------------------------------------------- hand-made histories
def _with_object(replay, step: int, offset_m: float, speed: float, kind: int = VEHICLE, lateral_m: float = 0.0,
                 size=(2.0, 4.5)):
    """Observations of the replay with one extra box from `step` on, `offset_m` ahead of the ego centre."""
    frames = []
    for t, frame in enumerate(replay.observations):
        if t < step:
            frames.append(frame)
            continue
        x, y, h = replay.ego_states[t, [S.X, S.Y, S.HEADING]]
        c = VEH.rear_axle_to_center + offset_m
        pose = np.array([[x + c * math.cos(h) - lateral_m * math.sin(h),
                          y + c * math.sin(h) + lateral_m * math.cos(h), h]])
        extra = ObjectFrame(["intruder"], np.array([kind]), pose, np.array([size]),
                            np.array([[speed * math.cos(h), speed * math.sin(h)]]))
        frames.append(ObjectFrame.concat([frame, extra]))
    return frames


def _metrics(replay, dataset, frames, states=None):
    return compute_metrics(replay.ego_states if states is None else states, replay.timestamps_us, frames,
                           replay.expert_rear_axle, dataset.map(replay.map_name))


def test_collision_with_stopped_vehicle_is_at_fault(replay, dataset):
    assert replay.ego_states[20, S.VELOCITY_X] > 0.5
    m = _metrics(replay, dataset, _with_object(replay, 20, 3.0, 0.0))  # overlapping the ego's front, stopped
    assert m.num_at_fault_collisions_vehicle == 1 and m.no_ego_at_fault_collisions == 0.0
    assert m.first_at_fault_collision_step == 20
    assert m.time_to_collision_within_bound == 0.0  # TTC is 0 at an at-fault collision
    assert m.score == 0.0


def test_static_object_collision_halves_the_score(replay, dataset):
    m = _metrics(replay, dataset, _with_object(replay, 20, 2.5, 0.0, kind=4, size=(0.5, 0.5)))  # a barrier
    assert m.num_at_fault_collisions_object == 1
    assert m.no_ego_at_fault_collisions == pytest.approx(0.5)  # max(0, 1 - 1 / (1 + 1))


def test_rear_end_by_a_faster_vehicle_is_not_at_fault(replay, dataset):
    v = replay.ego_states[20, S.VELOCITY_X]
    m = _metrics(replay, dataset, _with_object(replay, 20, -4.5, v + 5.0))  # its front overlaps our rear
    assert m.num_collisions == 1
    assert m.no_ego_at_fault_collisions == 1.0


def test_time_to_collision_by_hand(replay, dataset):
    """A stopped vehicle ahead: the first projection step at which the boxes meet (devkit: 0.1 s steps to 3 s)."""
    t0 = 20
    v = float(np.hypot(*replay.ego_states[t0, [S.VELOCITY_X, S.VELOCITY_Y]]))
    gap = 0.6 * v  # between the ego's front and the box's rear, at t0
    offset = VEH.half_length + gap + 4.5 / 2
    frames = list(replay.observations)
    x, y, h = replay.ego_states[t0, [S.X, S.Y, S.HEADING]]
    c, lateral = VEH.rear_axle_to_center + offset, 0.05  # (exactly ahead, the devkit's arccos can give NaN)
    box = ObjectFrame(["still"], np.array([VEHICLE]), np.array([[x + c * math.cos(h) - lateral * math.sin(h),
                                                                 y + c * math.sin(h) + lateral * math.cos(h), h]]),
                      np.array([[2.0, 4.5]]), np.zeros((1, 2)))
    frames[t0] = ObjectFrame.concat([frames[t0], box])
    m = _metrics(replay, dataset, frames)
    expected = math.ceil(gap / (0.1 * v) - 1e-9) * 0.1
    assert m.min_time_to_collision == pytest.approx(expected, abs=1e-9)
    assert m.time_to_collision_within_bound == 0.0  # 0.6 s < 0.95 s


def test_speed_limit_by_hand(dataset, tagged):
    from rapid_planner.sim.metrics import MapQueries, driven_route, ego_centers

    replay = run_scenario(dataset, tagged[3], LogReplayPlanner(), SHORT)  # in a lane with a speed limit
    q = MapQueries(dataset.map(replay.map_name))
    route = driven_route(q, ego_centers(replay.ego_states[:, :3])[:, :2])
    limits = [q.speed_limit(objs[0]) if objs and objs[0][0] == "L" else None for objs in route]
    lane_steps = [t for t, lim in enumerate(limits) if lim]
    assert lane_steps, "the replay should drive in lanes with speed limits"
    states = replay.ego_states.copy()
    over = np.zeros(len(states))
    for t in lane_steps[:10]:
        states[t, S.VELOCITY_X] = limits[t] + 1.5
        over[t] = 1.5
    states[:, S.VELOCITY_Y] = 0.0
    for t in range(len(states)):  # keep every other step under its limit
        if over[t] == 0 and limits[t]:
            states[t, S.VELOCITY_X] = min(states[t, S.VELOCITY_X], limits[t] - 0.1)
    m = _metrics(replay, dataset, replay.observations, states)
    ts = replay.timestamps_us
    expected = 1.0 - over.sum() * np.mean(np.diff(ts)) * 1e-6 / (2.23 * (ts[-1] - ts[0]) * 1e-6)
    assert m.speed_limit_compliance == pytest.approx(expected, abs=1e-9)


def test_comfort_bounds_by_hand():
    t = np.arange(40) * 0.1
    ts = (t * 1e6).astype(np.int64)
    states = np.zeros((40, 11))
    states[:, S.X] = 5.0 * t
    states[:, S.VELOCITY_X] = 5.0
    assert all(comfort_bounds(states, ts).values())  # constant speed on a line
    harsh = states.copy()
    harsh[20:, S.ACCELERATION_X] = -6.0  # a hard brake: longitudinal acceleration and jerk out of bounds
    flags = comfort_bounds(harsh, ts)
    assert not flags["lon_acceleration"] and not flags["lon_jerk"] and flags["yaw_rate"]
    turning = states.copy()
    turning[:, S.HEADING] = 1.2 * t  # 1.2 rad/s > 0.95
    assert not comfort_bounds(turning, ts)["yaw_rate"]


def test_closed_loop_score_formula():
    metrics = dict(no_ego_at_fault_collisions=0.5, drivable_area_compliance=1.0, ego_is_making_progress=1.0,
                   driving_direction_compliance=0.5, ego_progress_along_expert_route=0.8,
                   time_to_collision_within_bound=1.0, speed_limit_compliance=0.9, ego_is_comfortable=0.0)
    expected = 0.5 * 0.5 * (5 * 0.8 + 5 * 1.0 + 4 * 0.9 + 2 * 0.0) / 16
    assert closed_loop_score(metrics) == pytest.approx(expected)


def test_metrics_reject_bad_input(replay, dataset):
    with pytest.raises(ValueError, match="must be"):
        compute_metrics(replay.ego_states[:-1], replay.timestamps_us, replay.observations, replay.expert_rear_axle,
                        dataset.map(replay.map_name))
    bad = replay.ego_states.copy()
    bad[3, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        _metrics(replay, dataset, replay.observations, bad)


# ------------------------------------------------------------------------------------------- IDM
def test_idm_follower_keeps_distance_to_a_stopped_leader():
    """A follower at 10 m/s, 40 m behind a stopped leader, stops short of it (devkit IDM parameters)."""
    gap, v = 40.0, 10.0
    gaps = []
    for _ in range(400):
        ds, v = idm_euler_step(np.float64(v), gap, 0.0, 0.0, 0.1, 10.0, 1.0, 1.5, 1.0, 2.0)
        gap -= float(ds)
        gaps.append(gap)
    assert min(gaps) > 0.5 and v < 0.05
    assert gaps[-1] < 3.0  # it closes up to about the minimum gap


def test_reactive_agents_do_not_run_into_a_stopped_ego(dataset, tagged):
    import shapely

    from rapid_planner.sim.planner import _box_polygons

    result = run_scenario(dataset, tagged[1], HoldPlanner(), SimulationConfig(agents="idm", duration_s=8.0))
    assert result.agents == "idm"
    for state, frame in zip(result.ego_states, result.observations):
        vehicles = frame.select(frame.types == VEHICLE)
        if not len(vehicles):
            continue
        r = VEH.rear_axle_to_center
        center = np.array([[state[S.X] + r * math.cos(state[S.HEADING]), state[S.Y] + r * math.sin(state[S.HEADING]),
                            state[S.HEADING]]])
        ego = _box_polygons(center, VEH.length, VEH.width)[0]
        boxes = _box_polygons(vehicles.pose, vehicles.size[:, 1], vehicles.size[:, 0])
        assert not shapely.intersects(ego, boxes).any()


# ------------------------------------------------------------------------------------------- rapid simulate
def test_simulate_is_resumable_and_records_failures(dataset, tagged, tmp_path):
    data = OFFICIAL_FEATURES / "data"
    spec = DatasetSpec(str(data), str(data / "maps"), "mini")
    tokens = [tagged[0].token, tagged[1].token]
    config = SimulationConfig(duration_s=2.0)
    records = simulate_scenarios(spec, tokens, FailingFactory(tokens[1]), config, tmp_path, workers=1,
                                 progress=False)
    assert [r["status"] for r in records] == ["ok", "failed"]
    assert "planner exploded" in records[1]["error"] and "Traceback" in records[1]["traceback"]
    assert records[0]["steps"] == 20
    again = simulate_scenarios(spec, tokens, ExplodingFactory(), config, tmp_path, workers=1, progress=False)
    assert [r["token"] for r in again] == tokens and [r["status"] for r in again] == ["ok", "failed"]
    text = write_outputs(again, tmp_path, "test")
    assert "CLS" in text and "planner exploded" in text
    import pandas as pd

    frame = pd.read_parquet(tmp_path / "results.parquet")
    assert len(frame) == 2 and set(frame["status"]) == {"ok", "failed"}
    assert summarize(again)["failed"] == 1
    retried = simulate_scenarios(spec, tokens, PlannerSpec("log_replay"), config, tmp_path, workers=1,
                                 retry_failed=True, progress=False)
    assert [r["status"] for r in retried] == ["ok", "ok"]


def test_rapid_simulate_cli(tmp_path):
    from rapid_planner.cli import main

    data = require_path(OFFICIAL_FEATURES / "data")
    out = tmp_path / "run"
    args = ["simulate", "--data-root", str(data), "--maps-root", str(data / "maps"), "--split", "mini",
            "--planner", "idm", "--agents", "log", "--out", str(out), "--limit", "2", "--duration", "2",
            "--workers", "2", "--scenario-types", "starting_right_turn", "on_intersection"]
    assert main(args) == 0
    records = [json.loads(p.read_text()) for p in (out / "scenarios").glob("*.json")]
    assert len(records) == 2 and all(r["status"] == "ok" for r in records)
    assert {r["scenario_type"] for r in records} == {"starting_right_turn", "on_intersection"}
    assert (out / "summary.md").exists() and (out / "summary.csv").exists()
    with pytest.raises(SystemExit, match="other settings"):
        main([a if a != "log" else "idm" for a in args])  # the same folder with reactive agents


# ------------------------------------------------------------------------------------------- generated data
@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from rapid_planner.data.scene_builder import NuPlanDataset
    from rapid_planner.data.synthetic.generate import GenerateConfig, generate

    root = tmp_path_factory.mktemp("tiny") / "data"
    generate(GenerateConfig.preset("tiny"), root, progress=False)
    return NuPlanDataset(root, root / "maps", "val")


def test_log_replay_scores_one_on_generated_data(tiny):
    scenarios = tiny.scenarios[::max(1, len(tiny.scenarios) // 4)][:4]
    for scenario in scenarios:
        result = run_scenario(tiny, scenario, LogReplayPlanner(), SimulationConfig(duration_s=8.0))
        metrics = scenario_metrics(result, tiny.map(result.map_name))
        assert all(getattr(metrics, k) == 1.0 for k in MULTIPLIERS), (scenario.token, metrics)
        assert metrics.score > 0.95


def test_teacher_planner_runs_closed_loop(dataset, tagged):
    from rapid_planner.models.diffusion_planner import DiffusionPlannerConfig
    from rapid_planner.sim.planner import TeacherPlanner
    from rapid_planner.teacher import Teacher

    planner = TeacherPlanner(teacher=Teacher.untrained(DiffusionPlannerConfig.tiny(), seed=0))
    result = run_scenario(dataset, tagged[0], planner, SimulationConfig(duration_s=0.5))
    assert result.planner_name == "teacher" and result.plans.shape == (5, 80, 3)
    assert np.isfinite(result.plans).all()
    assert all(r["inference_ms"] > 0 and r["feature_ms"] > 0 for r in result.planner_reports)
    # the plan is expressed around the ego: its first pose is near the current position
    assert np.hypot(*(result.plans[:, 0, :2] - result.ego_states[:, :2]).T).max() < 50.0
