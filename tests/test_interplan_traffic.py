"""interPlan's lane-change scenarios in our harness (`sim/interplan_traffic`, `sim/interplan_route`), on the tiny
synthetic dataset: tokens are read as interPlan reads them, the spawned traffic is interPlan's seeded draw, the goal's
route needs the lane change, the modified IDM agents follow interPlan's behaviour rules, and a run ends at the goal.

Agreement with interPlan's own runner is measured in `test_interplan.py` (it needs interPlan and the devkit)."""
from __future__ import annotations

import dataclasses
import math
import random

import numpy as np
import pytest
import shapely

from rapid_planner.data import interplan_suite as suite
from rapid_planner.data.scene_builder import NuPlanDataset
from rapid_planner.dynamics.tracking import ego_state_from_scene
from rapid_planner.dynamics.vehicle import EgoStateIndex as S
from rapid_planner.dynamics.vehicle import VehicleParameters
from rapid_planner.sim.agents import VEHICLE, log_frame, starting_segment
from rapid_planner.sim.interplan_native import native_scenarios, read_filter, run_suite
from rapid_planner.sim.interplan_route import GoalCheck, expert_centers, goal_route
from rapid_planner.sim.interplan_traffic import (BEHAVIOURS, LaneChangeTraffic, ego_expanded, lane_change_spec,
                                                 spawn_traffic)
from rapid_planner.sim.metrics import ego_centers
from rapid_planner.sim.planners import build_planner
from rapid_planner.sim.runner import SimulationConfig, run_scenario

SPLIT = "test"  # the tiny preset's split with lane-change candidates


@pytest.fixture(scope="module")
def lane_change(synthetic_tiny, tmp_path_factory):
    """One lane-change scenario per density of the tiny preset's suite, read back as our harness runs them."""
    config = tmp_path_factory.mktemp("interplan") / "config"
    suite.write_filter(synthetic_tiny, synthetic_tiny / "maps", SPLIT, config, name="lane_change",
                       categories=list(suite.DENSITIES), per_category=1)
    path = config / "scenario_filter" / "lane_change.yaml"
    dataset = NuPlanDataset(synthetic_tiny, synthetic_tiny / "maps", SPLIT)
    content = read_filter(path)
    scenarios, skipped = native_scenarios(dataset, content)
    return dataset, scenarios, skipped, content


def _start(dataset, scenario):
    builder = dataset.builder(scenario.ref)
    return builder, ego_state_from_scene(builder.build(0)).numpy()


def test_every_lane_change_token_is_read_with_its_density_behaviour_and_goal(lane_change):
    _, scenarios, skipped, content = lane_change
    assert skipped == [] and len(scenarios) == 3
    details = content["modifications"]["modification_details_dictionary"]
    for scenario in scenarios:
        spec = scenario.spec
        base, mods = scenario.token.split("-")
        assert spec.base == base and scenario.item is None
        assert scenario.kind == {"l": "low_traffic_density", "m": "medium_traffic_density",
                                 "h": "high_traffic_density"}[mods[1]]
        assert spec.behaviour == BEHAVIOURS[mods[5]]
        side = {"l": "left", "r": "right"}[mods[3]]
        assert spec.goal_command == side
        assert spec.goal_xy == tuple(float(v) for v in details[base]["goal"][side].split(","))
        assert scenario.ref.extraction.duration_s == 30.0


def test_a_token_interplan_would_refuse_is_refused_with_its_name(lane_change):
    _, scenarios, _, content = lane_change
    details = content["modifications"]["modification_details_dictionary"]
    base = scenarios[0].spec.base
    with pytest.raises(ValueError, match=f"{base}-dlgloz: observation 'z'"):
        lane_change_spec(f"{base}-dlgloz", details)
    with pytest.raises(ValueError, match=r"modifications \['x'\] are not supported"):
        lane_change_spec(f"{base}-dlx1", details)
    no_goal = {base: {**details[base], "goal": {"left": None, "right": None, "straight": None}}}
    with pytest.raises(ValueError, match="no goal location for 'left'"):
        lane_change_spec(f"{base}-dlglom", no_goal)
    assert lane_change_spec(f"{base}-s0", details) is None  # a special token is not a lane-change one


def test_the_spawned_traffic_is_interplans_seeded_draw(lane_change):
    dataset, scenarios, _, _ = lane_change
    vehicle = VehicleParameters()
    for scenario in scenarios:
        builder, state = _start(dataset, scenario)
        frame0 = log_frame(builder, builder.rows[0])
        log_vehicles = frame0.select(frame0.types == VEHICLE)
        vm = builder.map
        first = spawn_traffic(vm, scenario.spec, state, log_vehicles)
        again = spawn_traffic(vm, scenario.spec, state, log_vehicles)
        assert first.frame.track_ids == again.frame.track_ids and np.array_equal(first.frame.pose, again.frame.pose)
        assert len(first.frame) > 0
        # boxes: the log's vehicles in interPlan's deletion order (`random.sample` after `random.seed(token)`; a
        # placement dropped for its overlap still uses one up), then the ego's footprint
        order = random.Random(scenario.spec.base).sample(range(len(log_vehicles)), len(log_vehicles))
        used = [log_vehicles.track_ids.index(t) for t in first.frame.track_ids if t in log_vehicles.track_ids]
        assert used == [j for j in order if j in used]
        for k, track in enumerate(first.frame.track_ids):
            if track in log_vehicles.track_ids:
                assert np.array_equal(first.frame.size[k], log_vehicles.size[log_vehicles.track_ids.index(track)])
            else:
                assert np.allclose(first.frame.size[k], [vehicle.width, vehicle.length])
        # interPlan's velocity rule: the ego's log velocity vector, or zero
        ego_velocity = state[[S.VELOCITY_X, S.VELOCITY_Y]]
        for v in first.frame.velocity:
            assert np.allclose(v, ego_velocity) or np.allclose(v, 0.0)
        # every vehicle stands on a baseline of a lane of the ego's roadblock or of its extensions
        for pose in first.frame.pose:
            nearest = min(shapely.LineString(vm.lane(k).centerline).distance(shapely.Point(*pose[:2]))
                          for k in vm.radius_query("lanes_polygons", float(pose[0]), float(pose[1]), 5.0)
                          + vm.radius_query("lane_connectors", float(pose[0]), float(pose[1]), 5.0))
            assert nearest < 1e-6
        # the density's spacing: a denser draw on the same scenario places at least as many vehicles
        counts = {d: len(spawn_traffic(vm, dataclasses.replace(scenario.spec, density=d), state,
                                       log_vehicles).frame) for d in "lmh"}
        assert counts["h"] >= counts["m"] >= counts["l"] and counts["h"] > counts["l"], counts


def test_the_goal_route_starts_on_the_neighbour_lane_and_ends_at_the_goal(lane_change):
    dataset, scenarios, _, _ = lane_change
    vehicle = VehicleParameters()
    for scenario in scenarios:
        builder, state = _start(dataset, scenario)
        vm = builder.map
        center = ego_centers(state[None, :3], vehicle)[0]
        route = goal_route(vm, center, scenario.spec.goal_xy, scenario.token)
        segment, _ = starting_segment(vm, center, (vehicle.length, vehicle.width))  # where interPlan starts the ego
        first = vm.lane(route.lanes[0])
        assert first.roadblock_id == vm.lane(segment).roadblock_id and route.lanes[0] != segment  # a lane change
        if not vm.lane(segment).is_connector:
            assert route.lanes[0] == getattr(vm.lane(segment), f"{scenario.spec.goal_command}_neighbor")
        assert route.roadblock_ids[0] == first.roadblock_id and len(route.roadblock_ids) >= 2
        last = shapely.LineString(vm.lane(route.lanes[-1]).centerline)
        assert last.distance(shapely.Point(*route.mission_goal[:2])) < 1e-6
        assert np.hypot(*(route.mission_goal[:2] - np.array(scenario.spec.goal_xy))) < 2.0
        # the expert runs along the plan from the ego's projection onto the neighbour lane
        start = shapely.LineString(first.centerline).interpolate(
            shapely.LineString(first.centerline).project(shapely.Point(*center[:2])))
        assert np.hypot(route.expert_path[0, 0] - start.x, route.expert_path[0, 1] - start.y) < 2e-4
        centers = expert_centers(route.expert_path, 301, center)
        assert np.array_equal(centers[0], center)
        assert np.array_equal(centers[150], route.expert_path[int(len(route.expert_path) / 301 * 150)])


def test_goal_check_is_interplans_projection_rule():
    path = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [20.0, 0.0, 0.0]])
    check = GoalCheck(path, (15.0, 3.0))
    assert not check.reached((14.85, -1.0)) and check.reached((14.95, 2.0)) and check.reached((30.0, 0.0))


def test_cautious_agents_yield_to_an_ego_cutting_in_and_assertive_ones_do_not(lane_change):
    dataset, scenarios, _, _ = lane_change
    found = False
    for scenario in scenarios:
        builder, state = _start(dataset, scenario)
        vm = builder.map
        for behaviour in ("CAUTIOUS", "ASSERTIVE", "MIXED"):
            world = LaneChangeTraffic(builder, state, dataclasses.replace(scenario.spec, behaviour=behaviour))
            agents = world.agents
            for i in range(len(agents.track_ids)):
                lane = vm.lane(agents.routes[i][0])
                neighbour = lane.left_neighbor or lane.right_neighbor
                if lane.is_connector or neighbour is None:
                    continue
                pose = agents._pose(i)
                base = shapely.LineString(vm.lane(neighbour).centerline)
                along = base.project(shapely.Point(*pose[:2])) + 8.0
                if along > base.length - 1.0:
                    continue
                p = base.interpolate(along)
                toward = math.atan2(pose[1] - p.y, pose[0] - p.x)
                heading = pose[2] + 0.5 * math.copysign(1.0, math.sin(toward - pose[2]))  # turning into its lane
                r = world.vehicle.rear_axle_to_center
                ego = np.zeros(11)
                ego[S.X], ego[S.Y], ego[S.HEADING] = p.x - r * math.cos(heading), p.y - r * math.sin(heading), heading
                ego[S.VELOCITY_X] = 6.0
                agents.extra_ego_obstacles(ego)
                corridor = shapely.LineString(agents.paths[i].to_go(agents.progress[i])[0]).buffer(
                    agents.width[i] / 2, cap_style="flat")
                if not shapely.intersects(ego_expanded(ego), corridor):
                    continue
                if behaviour == "CAUTIOUS":
                    assert agents.ignored_ego_obstacles(i, pose, corridor.bounds, lambda: corridor) == ()  # it yields
                    behind = ego.copy()
                    q = base.interpolate(max(0.0, along - 20.0))
                    behind[S.X], behind[S.Y] = q.x - r * math.cos(pose[2]), q.y - r * math.sin(pose[2])
                    behind[S.HEADING] = pose[2]
                    agents.extra_ego_obstacles(behind)
                    wide = corridor.buffer(30.0)  # the rule, not the geometry, decides here
                    # an ego behind it is ignored
                    assert agents.ignored_ego_obstacles(i, pose, wide.bounds, lambda: wide) == (0,)
                elif behaviour == "ASSERTIVE":
                    assert agents.ignored_ego_obstacles(i, pose, corridor.bounds, lambda: corridor) == (0,)
                else:
                    flips = {agents.ignored_ego_obstacles(i, pose, corridor.bounds, lambda: corridor)
                             for _ in range(40)}
                    assert flips == {(), (0,)}  # a coin flip each time
                found = True
                break
    assert found, "no agent with a neighbour lane in the tiny suite"


def test_the_run_ends_after_the_iteration_the_goal_is_reached(lane_change):
    dataset, scenarios, _, _ = lane_change
    scenario = scenarios[0]

    class Early(LaneChangeTraffic):
        calls = 0

        def goal_reached(self, ego_state):
            Early.calls += 1
            return Early.calls > 5

    def world(builder, state):
        return Early(builder, state, scenario.spec)

    result = run_scenario(dataset, scenario.ref, build_planner("idm"), SimulationConfig(agents="log", duration_s=None),
                          world=world)
    assert result.num_steps == 6 and len(result.plans) == 6 and len(result.timestamps_us) == 6
    assert len(result.observations) == 6 and len(result.expert_rear_axle) == 301  # the expert keeps every iteration


def test_a_lane_change_suite_runs_natively_and_resumes(lane_change, tmp_path):
    dataset, scenarios, _, _ = lane_change
    rows = run_suite(dataset, scenarios, lambda: build_planner("idm"), tmp_path, progress=False)
    assert [r["status"] for r in rows] == ["ok"] * 3, rows
    for row, scenario in zip(rows, scenarios):
        assert row["scenario_type"] == scenario.kind
        assert 0.0 <= row["score"] <= 1.0 and row["lane_changes_to_goal"] is not None
        assert row["steps"] <= 300
    again = run_suite(dataset, scenarios, lambda: pytest.fail("a finished scenario ran again"), tmp_path,
                      progress=False)
    assert again == rows
