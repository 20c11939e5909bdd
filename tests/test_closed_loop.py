"""The closed-loop harness: planners, agents, the simulation loop, nuPlan's metrics, `rapid simulate`.

Runs on the official_features dataset (real nuPlan format, split `mini`), on a tiny generated dataset, and on a quiet
generated town (`quiet_root`) for the tests that need clean situations.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import shapely

from conftest import OFFICIAL_FEATURES, require_path
from rapid_planner.dynamics.vehicle import EgoStateIndex as S
from rapid_planner.dynamics.vehicle import VehicleParameters
from rapid_planner.geometry.angles import wrap_angle
from rapid_planner.geometry.boxes import box_polygons
from rapid_planner.geometry.frames import ego_to_global
from rapid_planner.geometry.path import Path
from rapid_planner.sim.agents import VEHICLE, IDMAgentsConfig, ObjectFrame
from rapid_planner.sim.idm import idm_euler_step
from rapid_planner.sim.log_replay_planner import LogReplayPlanner
from rapid_planner.sim.metrics import (
    closed_loop_score, comfort_bounds, compute_metrics, scenario_metrics)
from rapid_planner.sim.planner import Planner, PlannerInitialization
from rapid_planner.sim.runner import SimulationConfig, run_scenario
from rapid_planner.sim.simulate import DatasetSpec, PlannerSpec, simulate_scenarios, summarize, write_outputs
from rapid_planner.timing import plan_times

VEH = VehicleParameters()
SHORT = SimulationConfig(agents="log", duration_s=4.0)


@pytest.fixture(scope="module")
def dataset(official_mini):
    return official_mini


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


class ExpertPathPlanner(Planner):
    """Drives along the log ego's path (extended straight past its end) with its own speed profile: from the
    current speed towards `target_speed` (None: keep the first step's speed) at `accel` m/s², shifted sideways
    by `lateral_m` (left positive) once `shift_after_m` metres along the path, over `shift_over_m` metres."""

    requires_scenario = True

    def __init__(self, target_speed=None, accel=1.0, lateral_m=0.0, shift_after_m=0.0, shift_over_m=20.0):
        self.target_speed, self.accel = target_speed, accel
        self.lateral_m, self.shift_after_m, self.shift_over_m = lateral_m, shift_after_m, shift_over_m

    def initialize(self, initialization: PlannerInitialization) -> None:
        log = initialization.scenario_log
        poses = log.rear_axle[int(log.iteration_frames[0]):]
        end = poses[-1]
        tail = end[None, :2] + np.linspace(1.0, 300.0, 60)[:, None] * np.array([math.cos(end[2]), math.sin(end[2])])
        self.path = Path(np.concatenate([poses[:, :2], tail]))
        self.start, self.speed = None, None

    def _offset(self, s):
        u = np.clip((s - self.start - self.shift_after_m) / self.shift_over_m, 0.0, 1.0)
        return self.lateral_m * (3 * u ** 2 - 2 * u ** 3), self.lateral_m * 6 * u * (1 - u) / self.shift_over_m

    def compute_plan(self, scene):
        ego = scene.ego.current
        v = float(scene.ego.velocity[-1, 0])
        s0 = float(self.path.line.project(shapely.Point(ego[0], ego[1])))
        if self.start is None:
            self.start, self.speed = s0, v
        target = self.speed if self.target_speed is None else self.target_speed
        t = plan_times()
        speeds = v + np.clip(target - v, -self.accel * t, self.accel * t)
        s = s0 + np.cumsum(speeds * 0.1)
        poses = self.path.state_at(s)
        off, slope = self._offset(s)
        normal = np.stack([-np.sin(poses[:, 2]), np.cos(poses[:, 2])], -1)
        poses[:, :2] += off[:, None] * normal
        poses[:, 2] = wrap_angle(poses[:, 2] + np.arctan(slope))
        return poses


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

    result = run_scenario(dataset, tagged[1], HoldPlanner(), SimulationConfig(agents="idm", duration_s=8.0))
    assert result.agents == "idm"
    for state, frame in zip(result.ego_states, result.observations):
        vehicles = frame.select(frame.types == VEHICLE)
        if not len(vehicles):
            continue
        r = VEH.rear_axle_to_center
        center = np.array([[state[S.X] + r * math.cos(state[S.HEADING]), state[S.Y] + r * math.sin(state[S.HEADING]),
                            state[S.HEADING]]])
        ego = box_polygons(center, VEH.length, VEH.width)[0]
        boxes = box_polygons(vehicles.pose, vehicles.size[:, 1], vehicles.size[:, 0])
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
    # a folder that kept only results.parquet (committed without scenarios/) resumes from its rows: nothing reruns
    import shutil

    shutil.rmtree(tmp_path / "scenarios")
    restored = simulate_scenarios(spec, tokens, ExplodingFactory(), config, tmp_path, workers=1, progress=False)
    assert [r["status"] for r in restored] == ["ok", "failed"]
    assert restored[0]["score"] == again[0]["score"] and restored[0]["steps"] == 20
    assert "planner exploded" in restored[1]["error"]
    assert summarize(restored) == summarize(again)
    retried = simulate_scenarios(spec, tokens, PlannerSpec("log_replay"), config, tmp_path, workers=1,
                                 retry_failed=True, progress=False)
    assert [r["status"] for r in retried] == ["ok", "ok"]


def test_rapid_simulate_cli(tmp_path):
    from rapid_planner.cli import main

    data = require_path(OFFICIAL_FEATURES / "data")
    out = tmp_path / "run"
    args = ["simulate", "--data-root", str(data), "--maps-root", str(data / "maps"), "--split", "mini",
            "--planner", "idm", "--agents", "log", "--out", str(out), "--max-scenarios", "2", "--duration", "2",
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
def tiny(synthetic_tiny):
    from rapid_planner.data.scene_builder import NuPlanDataset

    return NuPlanDataset(synthetic_tiny, synthetic_tiny / "maps", "val")


def test_log_replay_scores_one_on_generated_data(tiny):
    scenarios = tiny.scenarios[::max(1, len(tiny.scenarios) // 4)][:4]
    for scenario in scenarios:
        result = run_scenario(tiny, scenario, LogReplayPlanner(), SimulationConfig(duration_s=8.0))
        metrics = scenario_metrics(result, tiny.map(result.map_name))
        assert all(getattr(metrics, k) == 1.0 for k in MULTIPLIERS), (scenario.token, metrics)
        assert metrics.score > 0.95


def test_reader_features_and_harness_run_on_every_town(synthetic_tiny):
    """One scenario of each town of the synthetic world (the held-out one included): the reader builds its scenes,
    the features build from them, and a log-replay run through the harness scores one."""
    from rapid_planner.data.scene_builder import NuPlanDataset
    from rapid_planner.data.synthetic.generate import ALL_SPLITS
    from rapid_planner.data.synthetic.layouts import TOWNS
    from rapid_planner.features.diffusion_planner_features import build_features

    seen = set()
    for split in ALL_SPLITS:
        data = NuPlanDataset(synthetic_tiny, synthetic_tiny / "maps", split)
        first = {}
        for scenario in data.scenarios:
            first.setdefault(scenario.map_name, scenario)
        for town, scenario in first.items():
            if town in seen:
                continue
            seen.add(town)
            scenes = data.build_scenes(scenario, [0, 10])
            assert len(scenes) == 2
            feats = build_features(scenes[0])
            assert all(np.all(np.isfinite(v)) for v in feats.values() if np.issubdtype(v.dtype, np.floating))
            assert np.any(feats["lanes"] != 0), town
            result = run_scenario(data, scenario, LogReplayPlanner(), SimulationConfig(duration_s=8.0))
            metrics = scenario_metrics(result, data.map(result.map_name))
            assert all(getattr(metrics, k) == 1.0 for k in MULTIPLIERS), (town, metrics)
    assert seen == set(TOWNS)


def test_teacher_planner_runs_closed_loop(dataset, tagged):
    from rapid_planner.models.diffusion_planner import DiffusionPlannerConfig
    from rapid_planner.sim.learned_planner import TeacherPlanner
    from rapid_planner.teacher import Teacher

    planner = TeacherPlanner(teacher=Teacher.untrained(DiffusionPlannerConfig.tiny(), seed=0))
    result = run_scenario(dataset, tagged[0], planner, SimulationConfig(duration_s=0.5))
    assert result.planner_name == "teacher" and result.plans.shape == (5, 80, 3)
    assert np.isfinite(result.plans).all()
    assert all(r["inference_ms"] > 0 and r["feature_ms"] > 0 for r in result.planner_reports)
    # the plan is expressed around the ego: its first pose is near the current position
    assert np.hypot(*(result.plans[:, 0, :2] - result.ego_states[:, :2]).T).max() < 50.0


# ------------------------------------------------------------------------------------------- each failure costs its metric
# These tests need clean situations: a free lane with nothing but road beside it, a slow start with a long way to
# go, a stopped lead with one car behind in the lane to the right. The generated towns line their roads with parked
# cars and corner objects and fill them with traffic, so the scenes come from a quiet town instead: one simulation of
# the grid town without parked cars, walkers, crossing pedestrians, cyclists or static objects, written as nuPlan logs
# by the generator's own writers. Each test picks its scene by the property it needs (`_pick`), and fails, naming the
# property, when the quiet town has none.
QUIET_LOCATION = "us-ma-boston"


@pytest.fixture(scope="module")
def quiet_root(tmp_path_factory):
    """Split "quiet": eight experts in light traffic, and two experts alone in the town; split "green": eight experts
    in light traffic under lights that stay green for one direction (followers that keep their speed)."""
    from rapid_planner.data.synthetic.db_writer import LogMeta, write_log_db
    from rapid_planner.data.synthetic.gpkg_writer import MAP_LOCATIONS, write_maps_root
    from rapid_planner.data.synthetic.layouts import TOWNS
    from rapid_planner.data.synthetic.town import Town
    from rapid_planner.data.synthetic.traffic import TownSimulation, TrafficConfig

    root = tmp_path_factory.mktemp("quiet_town")
    town = Town(TOWNS[QUIET_LOCATION])
    write_maps_root({QUIET_LOCATION: town}, root / "maps")
    quiet_traffic = dict(duration_s=45.0, parked=0, walkers=0, bicycle_p=0.0, crossing_interval_s=1e9)
    sims = [("quiet", TrafficConfig(num_egos=8, lane_gap_m=80.0, **quiet_traffic)),
            ("quiet", TrafficConfig(num_egos=2, lane_gap_m=1e6, entry_interval_s=1e9, **quiet_traffic)),
            ("green", TrafficConfig(num_egos=8, lane_gap_m=80.0, green_s=1e4, **quiet_traffic))]
    n = 0
    for k, (split, cfg) in enumerate(sims):
        folder = root / "nuplan-v1.1" / "splits" / split
        folder.mkdir(parents=True, exist_ok=True)
        sim = TownSimulation(town, cfg, np.random.default_rng(11 + k))
        sim.statics = sim.statics[:0]
        record = sim.run()
        for e in range(len(record.ego_vehicle)):
            meta = LogMeta(f"2021.07.01.08.{n:02d}.00_veh-11_00000_00900", QUIET_LOCATION, "boston",
                           MAP_LOCATIONS[QUIET_LOCATION][1], 1_625_126_400_000_000 + n * 600_000_000, "veh-11",
                           "2021-07-01")
            write_log_db(folder / f"{meta.name}.db", town, record, e, meta, np.random.default_rng(n))
            n += 1
    return root


def _quiet_split(root, split):
    from rapid_planner.data.scene_builder import NuPlanDataset, SceneBuilderConfig

    return NuPlanDataset(root, root / "maps", split, config=SceneBuilderConfig(future_horizon_s=8.0, future_samples=80))


@pytest.fixture(scope="module")
def quiet(quiet_root):
    return _quiet_split(quiet_root, "quiet")


@pytest.fixture(scope="module")
def green(quiet_root):
    return _quiet_split(quiet_root, "green")


def _ahead(scene, xy):
    """Longitudinal and lateral (left +) offsets of global points [N, 2] in the ego frame."""
    x, y, h = scene.ego.rear_axle[-1]
    rel = np.asarray(xy)[..., :2] - [x, y]
    return rel @ [math.cos(h), math.sin(h)], rel @ [-math.sin(h), math.cos(h)]


def _vehicles(scene):
    """(lon, lat, speed) of the vehicles observed now."""
    a = scene.agents
    now = a.valid[:, -1] & (a.types == 0)
    lon, lat = _ahead(scene, a.pose[now, -1])
    return lon, lat, np.hypot(*a.velocity[now, -1].T)


def _speed(scene):
    return float(np.hypot(*scene.ego.velocity[-1]))


def _ego_lane(scene):
    """The map lane (not connector) nearest the ego's rear axle, heading within 0.5 rad, or None."""
    x, y, h = scene.ego.rear_axle[-1]
    best = None
    for lane in scene.map.lanes:
        if lane.is_connector or len(lane.centerline) < 2:
            continue
        d = np.hypot(*(lane.centerline - [x, y]).T)
        i = min(int(d.argmin()), len(lane.centerline) - 2)
        dx, dy = lane.centerline[i + 1] - lane.centerline[i]
        if abs(math.remainder(math.atan2(dy, dx) - h, 2 * math.pi)) < 0.5 and (best is None or d.min() < best[0]):
            best = (d.min(), lane)
    return None if best is None else best[1]


def _free_ahead(scene, metres: float) -> bool:
    lon, lat, _ = _vehicles(scene)
    return not np.any((lon > 0) & (lon < metres) & (np.abs(lat) < 2.5))


def free_lane(scene) -> bool:
    """3-6 m/s in the rightmost lane, no vehicle 30 m ahead in the lane nor 80 m ahead on the right."""
    lon, lat, _ = _vehicles(scene)
    lane = _ego_lane(scene)
    return (3.0 < _speed(scene) < 6.0 and lane is not None and lane.right_neighbor is None and _free_ahead(scene, 30.0)
            and not np.any((lon > -5) & (lon < 80) & (lat < -1) & (lat > -10)))


def open_road(scene) -> bool:
    """3-8 m/s in a lane limited below 13.5 m/s, and no other vehicle within 150 m (a speeder passing junctions
    full of traffic would also lose its time to collision)."""
    lane = _ego_lane(scene)
    lon, lat, _ = _vehicles(scene)
    return (3.0 < _speed(scene) < 8.0 and lane is not None and (lane.speed_limit_mps or 99.0) < 13.5
            and not np.any(np.hypot(lon, lat) < 150.0))


def slow_start(scene) -> bool:
    """1-4 m/s at a steady speed (|a| < 0.3 m/s²: braking then starts without a jerk), and the expert then drives
    more than 6 v²/3 m in 8 s (braking at 1.5 m/s² covers v²/3)."""
    v = _speed(scene)
    gone = np.hypot(*(scene.ego_future.rear_axle[-1, :2] - scene.ego.rear_axle[-1, :2]))
    return 1.0 < v < 4.0 and abs(scene.ego.acceleration[-1, 0]) < 0.3 and gone > 6 * v ** 2 / 3


def _standing_lead(scene) -> bool:
    """At > 4 m/s, a car 15-40 m ahead in the ego lane that stands for the next 8 s."""
    a, fut = scene.agents, scene.agents_future
    now = a.valid[:, -1] & (a.types == 0)
    lon, lat = _ahead(scene, a.pose[:, -1])
    speed = np.hypot(*a.velocity[:, -1].T)
    still = np.all(~fut.valid | (np.hypot(*np.moveaxis(fut.velocity, -1, 0)) < 0.3), axis=1)
    return _speed(scene) > 4.0 and bool(np.any(now & (lon > 15) & (lon < 40) & (np.abs(lat) < 1.5) & (speed < 0.3)
                                              & still))


def stopped_lead(scene) -> bool:
    """A car standing 15-40 m ahead in the ego lane for the next 8 s (the ego at > 4 m/s reaches it)."""
    return _standing_lead(scene)


def follower_right(scene) -> bool:
    """Exactly one car 15-35 m behind in the lane to the right, faster than 10 m/s, that in the log keeps its lane
    and at least 90 % of its speed for the next 4 s; nothing else from 35 m behind to 40 m ahead in that lane, nor
    40 m ahead in the ego's."""
    a, fut = scene.agents, scene.agents_future
    lon, lat = _ahead(scene, a.pose[:, -1])
    v = np.hypot(*a.velocity[:, -1].T)
    now = a.valid[:, -1] & (a.types == 0)
    right = now & (lat > -5) & (lat < -2)
    behind = np.flatnonzero(right & (lon > -35) & (lon < -15) & (v > 10.0))
    if len(behind) != 1 or int((right & (lon > -35) & (lon < 40)).sum()) != 1 or not _free_ahead(scene, 40.0):
        return False
    i, n = int(behind[0]), 40
    if not fut.valid[i, :n].all():
        return False
    _, f_lat = _ahead(scene, fut.pose[i, :n])
    f_v = np.hypot(*fut.velocity[i, :n].T)
    return bool(np.all((f_lat > -5) & (f_lat < -2)) and f_v.min() > 0.9 * v[i])


def _pick(dataset, prop):
    """The first scenario (token order) whose first scene has the property."""
    for scenario in sorted(dataset.scenarios, key=lambda s: s.token):
        if prop(dataset.build_scene(scenario, 0)):
            return scenario
    raise AssertionError(f"the quiet town has no scene with the property {prop.__name__}: {prop.__doc__}")


METRICS = MULTIPLIERS + ("ego_progress_along_expert_route", "time_to_collision_within_bound",
                         "speed_limit_compliance", "ego_is_comfortable")


def _run(tiny, scenario, planner, duration_s: float, agents: str = "log"):
    result = run_scenario(tiny, scenario, planner, SimulationConfig(agents=agents, duration_s=duration_s))
    return result, scenario_metrics(result, tiny.map(result.map_name))


def _assert_only(metrics, reference, dropped):
    """The metrics in `dropped` fall below the reference run's; every other one equals the reference's (or 1)."""
    for key in METRICS:
        value, ref = getattr(metrics, key), getattr(reference, key)
        if key in dropped:
            assert value < ref - 0.02, (key, value, ref)
        else:
            assert value == pytest.approx(ref, abs=1e-3) or value == 1.0, (key, value, ref)


def test_gentle_braking_loses_only_progress(quiet):
    """Braking to a stop at 1.5 m/s² (within the comfort bounds) loses making progress, and with it ego progress
    (MP is a threshold on the EP ratio, so both must drop); collisions, drivable area, direction, TTC, speed limit
    and comfort keep their log-replay values."""
    scenario = _pick(quiet, slow_start)
    _, reference = _run(quiet, scenario, LogReplayPlanner(), 8.0)
    result, m = _run(quiet, scenario, ExpertPathPlanner(target_speed=0.0, accel=1.5), 8.0)
    assert result.ego_states[-1, S.VELOCITY_X] < 0.1
    _assert_only(m, reference, {"ego_is_making_progress", "ego_progress_along_expert_route"})
    assert m.ego_is_making_progress == 0.0 and m.score == 0.0


def test_driving_beside_the_road_loses_only_drivable_area(quiet):
    """Following the expert's path 6 m to the right of it, at the expert's start speed: off the road. Besides DAC,
    ego progress drops: progress is counted along the expert route's roadblocks, and off the road the ego is in none
    of them (the devkit's `ego_progress_along_expert_route`). Collisions, direction, TTC, speed limit and comfort
    keep their log-replay values; the ego still makes progress (ratio ≥ 0.2)."""
    scenario = _pick(quiet, free_lane)
    _, reference = _run(quiet, scenario, LogReplayPlanner(), 8.0)
    _, m = _run(quiet, scenario, ExpertPathPlanner(lateral_m=-6.0, shift_after_m=5.0, shift_over_m=25.0), 8.0)
    _assert_only(m, reference, {"drivable_area_compliance", "ego_progress_along_expert_route"})
    assert m.drivable_area_compliance == 0.0 and m.score == 0.0


def test_ramming_the_stopped_lead_loses_only_collisions_and_ttc(quiet):
    """Keeping its speed along the expert's path, the ego runs into the stopped car ahead: an at-fault vehicle
    collision; TTC drops with it (the devkit sets TTC to 0 at an at-fault collision). Drivable area, progress,
    direction, speed limit and comfort keep their log-replay values."""
    scenario = _pick(quiet, stopped_lead)
    _, reference = _run(quiet, scenario, LogReplayPlanner(), 8.0)
    assert reference.no_ego_at_fault_collisions == 1.0 and reference.time_to_collision_within_bound == 1.0
    _, m = _run(quiet, scenario, ExpertPathPlanner(), 8.0)
    _assert_only(m, reference, {"no_ego_at_fault_collisions", "time_to_collision_within_bound"})
    assert m.num_at_fault_collisions_vehicle >= 1 and m.score == 0.0


def test_speeding_loses_only_speed_limit_and_comfort(quiet):
    """Accelerating at 2.2 m/s² to 16 m/s in a lane limited below 13.5 m/s, alone on the road, breaks the speed
    limit; the reactive (IDM) agents are used so that nothing is rammed. Comfort drops too: the tracked
    acceleration passes nuPlan's 2.40 m/s² bound. Collisions, drivable area, progress, direction and TTC keep their
    log-replay values."""
    scenario = _pick(quiet, open_road)
    _, reference = _run(quiet, scenario, LogReplayPlanner(), 6.0, agents="idm")
    result, m = _run(quiet, scenario, ExpertPathPlanner(target_speed=16.0, accel=2.2), 6.0, agents="idm")
    limit = _ego_lane(quiet.build_scene(scenario, 0)).speed_limit_mps
    assert result.ego_states[:, S.VELOCITY_X].max() > limit + 0.5
    _assert_only(m, reference, {"speed_limit_compliance", "ego_is_comfortable"})
    assert not m.comfort["lon_acceleration"] and m.comfort["lat_acceleration"] and m.comfort["yaw_rate"]


def _track_speeds(result, track_id: str) -> np.ndarray:
    return np.array([float(np.hypot(*f.velocity[f.track_ids.index(track_id)])) for f in result.observations])


def test_reactive_agents_brake_for_an_ego_that_cuts_in(green):
    """The ego slows to 3 m/s while changing into the right lane, 22 m ahead of a car driving at 10.7 m/s there;
    the same speed profile without the lane change is the control. The IDM follower brakes harder and longer for
    the cut-in (at its 2 m/s² maximum) and does not hit the ego."""
    scenario = _pick(green, follower_right)
    runs = {}
    for name, lateral in (("stay", 0.0), ("cut_in", -3.5)):
        planner = ExpertPathPlanner(target_speed=3.0, accel=1.5, lateral_m=lateral, shift_over_m=12.0)
        runs[name] = _run(green, scenario, planner, 4.0, agents="idm")
    result, m = runs["cut_in"]
    first = result.observations[0]
    x, y, h = result.ego_states[0, [S.X, S.Y, S.HEADING]]
    rel = first.pose[:, :2] - [x, y]
    lon, lat = rel @ [math.cos(h), math.sin(h)], rel @ [-math.sin(h), math.cos(h)]
    behind = [i for i in range(len(first)) if first.types[i] == VEHICLE and -35 < lon[i] < -15 and -5 < lat[i] < -2]
    assert len(behind) == 1, "one car behind in the lane to the right"
    follower = first.track_ids[behind[0]]
    cut, stay = _track_speeds(result, follower), _track_speeds(runs["stay"][0], follower)
    assert cut[0] == pytest.approx(stay[0]) and cut[0] > 10.0
    assert cut[-1] < stay[-1] - 1.0  # it slowed down more for the cut-in
    assert np.all(cut <= stay + 1e-9)  # and never drove faster than without it
    assert np.diff(cut).min() == pytest.approx(-0.1 * IDMAgentsConfig().decel_max, abs=1e-6)  # full IDM braking
    assert m.num_collisions == 0 and m.no_ego_at_fault_collisions == 1.0
    # the ego really did move over: it ends well to the right of where it stayed
    x1, y1, h1 = runs["stay"][0].ego_states[-1, [S.X, S.Y, S.HEADING]]
    right = (result.ego_states[-1, S.X] - x1) * -math.sin(h1) + (result.ego_states[-1, S.Y] - y1) * math.cos(h1)
    assert right < -1.0
