"""interPlan's special scenarios in our harness (`sim/interplan_objects`, `sim/interplan_metrics`,
`sim/interplan_native`, `rapid interplan-native`), on the tiny synthetic dataset: the world holds what interPlan's
runner holds at each iteration, the metrics and the score follow interPlan's rules, and a suite run resumes.

Agreement with interPlan's own runner is measured in `test_interplan.py` (it needs interPlan and the devkit)."""
from __future__ import annotations

import dataclasses
import importlib.util
import json
import random

import numpy as np
import pytest
import yaml

from rapid_planner.data import interplan_suite as suite
from rapid_planner.data.scene_builder import NuPlanDataset
from rapid_planner.dynamics.vehicle import EgoStateIndex as S
from rapid_planner.sim import interplan_metrics as ipm
from rapid_planner.sim.agents import PEDESTRIAN, TRAFFIC_CONE, VEHICLE, log_frame, starting_segment
from rapid_planner.sim.interplan_native import (agreement, native_scenarios, read_filter, run_suite,
                                                write_outputs)
from rapid_planner.sim.interplan_objects import (ACTIVATION_M, CROSSING_ITERATIONS, SpecialObjects,
                                                 deleted_vehicle_order)
from rapid_planner.sim.planners import build_planner

SPLIT = "train"  # the tiny preset's split where every special type finds a lane
HAS_INTERPLAN = importlib.util.find_spec("nuplan") is not None and importlib.util.find_spec("interplan") is not None


@pytest.fixture(scope="module")
def native(synthetic_tiny, tmp_path_factory):
    """The tiny preset's suite of one scenario per special type, read back as our harness runs it."""
    config = tmp_path_factory.mktemp("interplan") / "config"
    written = suite.write_filter(synthetic_tiny, synthetic_tiny / "maps", SPLIT, config, name="special",
                                 categories=list(suite.SPECIAL), per_category=1)
    path = config / "scenario_filter" / "special.yaml"
    dataset = NuPlanDataset(synthetic_tiny, synthetic_tiny / "maps", SPLIT)
    scenarios, skipped = native_scenarios(dataset, read_filter(path))
    return dataset, {s.item.kind: s for s in scenarios}, skipped, path, written


def _world(dataset, scenario):
    builder = dataset.builder(scenario.item.ref)
    from rapid_planner.dynamics.tracking import ego_state_from_scene

    state = ego_state_from_scene(builder.build(0)).numpy()
    return builder, state, SpecialObjects(builder, state, scenario.item, scenario.activation)


def test_every_special_type_is_read_back_with_its_30_s_and_its_type(native):
    dataset, by_kind, skipped, _, _ = native
    assert sorted(by_kind) == sorted(suite.SPECIAL) and skipped == []
    for kind, scenario in by_kind.items():
        assert scenario.token.endswith("-s0") and scenario.item.ref.scenario_type == kind
        builder = dataset.builder(scenario.item.ref)
        assert builder.num_iterations == pytest.approx(301, abs=1)  # 30 s at 10 Hz


def test_the_deleted_vehicle_order_is_interplans_seeded_sample():
    token = "76356e3f5d34fe54"
    vehicles = [object() for _ in range(7)]
    random.seed(token)  # what interPlan's AgentsModifier does, then random.sample over the vehicles
    drawn = random.sample(vehicles, len(vehicles))
    assert [vehicles[i] for i in deleted_vehicle_order(token, 7)] == drawn
    assert deleted_vehicle_order(token, 7) != deleted_vehicle_order("0" + token[1:], 7)


def test_log_objects_are_gone_and_stopped_vehicles_take_the_deleted_vehicles_boxes(native):
    dataset, by_kind, _, _, _ = native
    for kind in ("avoid_crashed_cars", "nudge_around_parked_vehicle", "overtake_parked_vehicle"):
        builder, _, world = _world(dataset, by_kind[kind])
        frame = world.observation(0)
        assert set(frame.types.tolist()) == {VEHICLE}
        assert [tuple(p) for p in frame.pose] == [tuple(p) for p in by_kind[kind].item.stopped_vehicles]
        log0 = log_frame(builder, builder.rows[0])
        vehicles = np.nonzero(log0.types == VEHICLE)[0]
        order = deleted_vehicle_order(builder.scenario.token, len(vehicles))
        for k in range(len(frame)):
            expected = log0.size[vehicles[order[k]]] if k < len(order) else (world.vehicle.width, world.vehicle.length)
            np.testing.assert_allclose(frame.size[k], expected)
        assert np.all(frame.velocity == 0.0)


def test_cones_are_static_objects_of_every_scene(native):
    dataset, by_kind, _, _, _ = native
    scenario = by_kind["approaching_construction_zone"]
    _, _, world = _world(dataset, scenario)
    frame = world.observation(0)
    assert set(frame.types.tolist()) == {TRAFFIC_CONE} and len(frame) == len(scenario.item.cones)
    assert len(world.static_objects()) == len(scenario.item.cones)
    assert all(len(f) == 0 for f in world.past_frames(3))  # no vehicles: interPlan's history holds none


def test_a_jaywalker_appears_within_50_m_and_crosses_in_interplans_time(native):
    dataset, by_kind, _, _, _ = native
    scenario = by_kind["jaywalking_pedestrian"]
    builder, state, world = _world(dataset, scenario)
    x0, y0, x1, y1 = scenario.item.pedestrians[0]
    assert len(world.observation(0)) == 0  # the suite places it beyond ACTIVATION_M
    lane_id, progress = world._ego_lane_progress()
    assert lane_id is not None
    # drive the ego (teleported along the expert's log) until the pedestrian activates
    expert = builder.db.ego.rear_axle[builder.rows]
    activated = None
    for i in range(1, 200):
        moved = state.copy()
        moved[[S.X, S.Y, S.HEADING]] = expert[i - 1]
        world.step(i - 1, moved)
        frame = world.observation(i)
        if len(frame):
            activated = i
            break
    assert activated is not None and activated > 1
    assert frame.types.tolist() == [PEDESTRIAN]
    np.testing.assert_allclose(frame.pose[0, :2], (x0, y0))
    n = world.num_iterations
    later = activated + 40
    for i in range(activated + 1, later + 1):
        world.step(i - 1, moved)
        frame = world.observation(i)
    fraction = min(40 / min(activated + CROSSING_ITERATIONS, n), 1.0)
    np.testing.assert_allclose(frame.pose[0, :2], (x0 + fraction * (x1 - x0), y0 + fraction * (y1 - y0)))
    assert ACTIVATION_M == 50.0


def test_a_jaywalker_activated_at_the_first_iteration_walks_from_the_second(native):
    """interPlan reads an activation iteration of 0 as "not yet": it tests again at iteration 1 and walks from 1."""
    dataset, by_kind, _, _, _ = native
    scenario = by_kind["jaywalking_pedestrian"]
    builder, state, _ = _world(dataset, scenario)
    ego = state[[S.X, S.Y]]
    x0, y0, x1, y1 = scenario.item.pedestrians[0]
    shift = np.array([x0, y0]) - ego
    near = dataclasses.replace(scenario.item, pedestrians=((x0 - 0.5 * shift[0], y0 - 0.5 * shift[1],
                                                            x1 - 0.5 * shift[0], y1 - 0.5 * shift[1]),))
    world = SpecialObjects(builder, state, near)
    positions = []
    for i in range(0, 4):
        if i:
            world.step(i - 1, state)
        positions.append(world.observation(i).pose[0, :2].copy())
    np.testing.assert_allclose(positions[0], positions[1])  # present from 0, still at its start at 1
    assert world._activated == [1]
    step = np.array([x1 - x0, y1 - y0]) / min(1 + CROSSING_ITERATIONS, world.num_iterations)
    np.testing.assert_allclose(positions[3] - positions[1], 2 * step, atol=1e-9)
    walking = SpecialObjects(builder, state, near, activation=(5,))  # an entry's activation iteration: walks from 5
    later = [walking.observation(i).pose[0, :2] for i in (0, 5, 6)]
    np.testing.assert_allclose(later[0], later[1])
    assert np.hypot(*(later[2] - later[1])) > 0


def test_stopped_vehicles_stand_snapped_on_their_lane_before_iteration_0(native):
    dataset, by_kind, _, _, _ = native
    scenario = by_kind["nudge_around_parked_vehicle"]
    builder, _, world = _world(dataset, scenario)
    past = world.past_frames(4)
    assert len(past) == 4 and all(f.types.tolist() == [VEHICLE] for f in past)
    now = world.observation(0).pose[0]
    lane_id, _ = starting_segment(builder.map, now)
    assert lane_id is not None
    import shapely

    centerline = shapely.LineString(builder.map.lane(lane_id).centerline)
    assert centerline.distance(shapely.Point(*past[0].pose[0, :2])) < 1e-6
    assert np.hypot(*(past[0].pose[0, :2] - now[:2])) > 0.5  # the kerb-parked vehicle sits off the centreline


def test_the_score_follows_interplans_weights_and_multipliers():
    ones = {c: 1.0 for c in ipm.NUPLAN_COLUMNS}
    ones["lane_changes_to_goal"] = 1.0
    row = dict(ones, ego_progress_along_expert_route=0.994631, ego_sorts_jaywalking_pedestrian=1.0)
    assert ipm.scenario_score("jaywalking_pedestrian", row) == pytest.approx(0.998658, abs=1e-6)  # interPlan's row
    nudge = dict(ones, driving_direction_compliance=0.5, ego_sorts_stopped_vehicle=1.0)
    assert ipm.scenario_score("nudge_around_parked_vehicle", nudge) == pytest.approx(20.5 / 21)  # DDC in the mean
    lane_change = dict(ones, driving_direction_compliance=0.5)
    assert ipm.scenario_score("low_traffic_density", lane_change) == pytest.approx(0.5)  # DDC multiplies
    assert ipm.scenario_score("nudge_around_parked_vehicle", dict(nudge, ego_sorts_stopped_vehicle=0.0)) == 0.0
    with_none = dict(row, ego_sorts_stopped_vehicle=None)  # another type's column: left out
    assert ipm.scenario_score("jaywalking_pedestrian", with_none) == ipm.scenario_score("jaywalking_pedestrian", row)
    suite_rows = [{"scenario_type": "a", "score": 1.0}, {"scenario_type": "a", "score": 0.0},
                  {"scenario_type": "b", "score": 0.5}]
    assert ipm.suite_score(suite_rows) == {"a": 0.5, "b": 0.5, "final_score": pytest.approx(0.5)}


@pytest.mark.skipif(not HAS_INTERPLAN, reason="interPlan and nuplan-devkit are not installed")
def test_the_score_is_interplans_aggregator_on_random_rows():
    from pathlib import Path

    import interplan
    from interplan.planning.metrics.aggregator.interplan_weighted_average_metric_aggregator import \
        InterplanWeightedAverageMetricAggregator

    cfg_path = Path(interplan.__file__).parent / "planning" / "script" / "config" / "simulation" / \
        "metric_aggregator" / "benchmark_weighted_average.yaml"
    cfg = yaml.safe_load(cfg_path.read_text())["closed_loop_reactive_agents_weighted_average"]
    aggregator = InterplanWeightedAverageMetricAggregator(
        name="x", metric_weights=cfg["metric_weights"], file_name="x", aggregator_save_path=Path("."),
        multiple_metrics=cfg["multiple_metrics"], scenario_type_weights=cfg["scenario_type_weights"])
    rng = np.random.default_rng(0)
    kinds = list(ipm.SORTS_METRIC) + ["low_traffic_density", "high_traffic_density"]
    columns = {}
    for k in range(40):
        kind = kinds[k % len(kinds)]
        row = {c: float(rng.choice([0.0, 0.5, 1.0, rng.random()])) for c in ipm.NUPLAN_COLUMNS}
        row["lane_changes_to_goal"] = float(rng.random())
        for sorts in set(ipm.SORTS_METRIC.values()):
            row[sorts] = float(rng.integers(0, 2)) if ipm.SORTS_METRIC.get(kind) == sorts else None
        row["ego_jerk"] = None
        columns[f"s{k}"] = {"log_name": "l", "planner_name": "p", "aggregator_type": "weighted_average",
                            "scenario_type": kind, "num_scenarios": None, **row}
    expected = {name: dict(c) for name, c in columns.items()}
    aggregator._compute_scenario_score(columns)
    for name, c in columns.items():
        ours = ipm.scenario_score(c["scenario_type"], {k: v for k, v in expected[name].items()
                                                       if k not in ("log_name", "planner_name", "aggregator_type",
                                                                    "scenario_type", "num_scenarios")})
        assert ours == pytest.approx(c["score"], abs=1e-12), name


def test_ego_sorts_compares_the_progress_ratio_with_the_furthest_obstacle(native):
    dataset, by_kind, _, _, _ = native
    scenario = by_kind["avoid_crashed_cars"]
    builder = dataset.builder(scenario.item.ref)
    expert = builder.db.ego.rear_axle[builder.rows]
    import shapely

    from rapid_planner.sim.metrics import ego_centers

    path = shapely.LineString(ego_centers(expert)[:, :2])
    fraction = max(path.project(shapely.Point(*p[:2])) for p in scenario.item.stopped_vehicles) / path.length
    assert 0.0 < fraction < 1.0
    assert ipm.ego_sorts_obstacle(expert, fraction + 1e-6, scenario.item) == 1.0
    assert ipm.ego_sorts_obstacle(expert, fraction - 1e-3, scenario.item) == 0.0


def test_lane_changes_to_goal_is_1_on_the_experts_lanes_and_half_one_lane_off(native):
    dataset, by_kind, _, _, _ = native
    scenario = by_kind["avoid_crashed_cars"]  # a lane with a same-direction neighbour at the obstacle
    builder = dataset.builder(scenario.item.ref)
    expert = builder.db.ego.rear_axle[builder.rows]
    vector_map = builder.map
    assert ipm.lane_changes_to_goal(expert[:-1], expert, vector_map) == 1.0
    # the ego follows the expert onto the lane with a neighbour, moves over into the neighbour and stops there
    from rapid_planner.sim.metrics import MapQueries, driven_route, ego_centers

    route = driven_route(MapQueries(vector_map), ego_centers(expert)[:, :2])
    at = next(i for i, objs in enumerate(route) if i >= 10 and len(objs) == 1 and objs[0][0] == "L"
              and (vector_map.lane(objs[0][1]).left_neighbor or vector_map.lane(objs[0][1]).right_neighbor))
    lane = vector_map.lane(route[at][0][1])
    other = vector_map.lane(lane.left_neighbor or lane.right_neighbor)
    ego = expert[:-1].copy()
    d = np.hypot(other.centerline[:, 0] - expert[at, 0], other.centerline[:, 1] - expert[at, 1])
    k = min(int(np.argmin(d)) + 1, len(other.centerline) - 1)
    heading = np.arctan2(*(other.centerline[k] - other.centerline[k - 1])[::-1])
    ego[at:] = (*other.centerline[k], heading)
    assert ipm.lane_changes_to_goal(ego, expert, vector_map) == 0.5
    ego[:] = ego[at]  # on the neighbour from the start: one change needed at both ends, none made
    assert ipm.lane_changes_to_goal(ego, expert, vector_map) == 0.0


@pytest.mark.slow
def test_a_suite_run_scores_every_type_resumes_and_agrees_with_itself(native, tmp_path):
    dataset, by_kind, _, path, _ = native
    scenarios = [by_kind[k] for k in sorted(by_kind)]
    rows = run_suite(dataset, scenarios, lambda: build_planner("idm"), tmp_path, progress=False)
    assert [r["status"] for r in rows] == ["ok"] * len(scenarios)
    for row in rows:
        sorts = ipm.SORTS_METRIC[row["scenario_type"]]
        assert row[sorts] in (0.0, 1.0) and 0.0 <= row["score"] <= 1.0
    text = write_outputs(rows, tmp_path, "idm")
    assert "| all | 5 |" in text and (tmp_path / "aggregator.parquet").exists()
    # resumed: nothing is simulated again (a planner factory that fails would be called otherwise)
    again = run_suite(dataset, scenarios, lambda: (_ for _ in ()).throw(AssertionError("re-simulated")), tmp_path,
                      progress=False)
    assert again == json.loads(json.dumps(rows))
    import pandas as pd

    table = pd.read_parquet(tmp_path / "aggregator.parquet")
    same = agreement(table, table.assign(log_name="l"))
    assert same["multipliers_agree"] == 5 and same["score_delta"] == 0.0


def test_a_filter_without_the_entry_or_the_base_scenario_is_refused(native, tmp_path):
    dataset, _, _, path, _ = native
    content = read_filter(path)
    token = content["scenario_tokens"][0]
    base = token.split("-")[0]
    broken = json.loads(json.dumps(content))
    del broken["modifications"]["modification_details_dictionary"][base]["special_scenario"]["0"]
    with pytest.raises(ValueError, match=f"{token} has no special_scenario entry 0"):
        native_scenarios(dataset, broken)
    missing = json.loads(json.dumps(content))
    missing["scenario_tokens"] = ["00000000deadbeef-s0"]
    missing["modifications"]["modification_details_dictionary"]["00000000deadbeef"] = \
        missing["modifications"]["modification_details_dictionary"][base]
    with pytest.raises(Exception, match="00000000deadbeef"):
        native_scenarios(dataset, missing)
    with pytest.raises(ValueError, match="no scenario_tokens"):
        bad = tmp_path / "bad.yaml"
        bad.write_text("a: 1\n")
        read_filter(bad)
