"""With nuplan-devkit installed: the reader equals the devkit's NuPlanScenario, and the adapter's Scene (from a devkit
log-playback Simulation's PlannerInput / PlannerInitialization) equals the reader's Scene, on official_features data.
"""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from conftest import OFFICIAL_FEATURES, require_path

pytest.importorskip("nuplan", reason="nuplan-devkit is not installed (run in the devkit venv for the parity tests)")
pytestmark = pytest.mark.nuplan

from rapid_planner.data.scene_builder import NuPlanDataset  # noqa: E402
from rapid_planner.data.scenarios import DEVKIT_MAPPED_TYPES  # noqa: E402
from rapid_planner.nuplan.scene_adapter import SceneAdapter  # noqa: E402

TOL = 1e-6
ITERATIONS = (0, 20, 60)


@pytest.fixture(scope="module")
def roots(tmp_path_factory):
    data = require_path(OFFICIAL_FEATURES / "data")
    maps = tmp_path_factory.mktemp("maps") / "maps"
    shutil.copytree(data / "maps", maps)  # the devkit writes `.maplocks/` into the maps root
    for path in maps.rglob("*"):
        path.chmod(0o755 if path.is_dir() else 0o644)
    return data, maps


@pytest.fixture(scope="module")
def dataset(roots):
    data, maps = roots
    return NuPlanDataset(data, maps, "mini")


@pytest.fixture(scope="module")
def tokens(dataset):
    tagged = [s.token for s in dataset.scenarios if s.scenario_type != "unknown"]
    unknown = [s.token for s in dataset.scenarios if s.scenario_type == "unknown"]
    return tagged[:3] + unknown[::300][:2]


@pytest.fixture(scope="module")
def devkit_scenarios(roots, dataset, tokens):
    from nuplan.planning.scenario_builder.nuplan_db.nuplan_scenario_builder import NuPlanScenarioBuilder
    from nuplan.planning.scenario_builder.nuplan_db.nuplan_scenario_utils import ScenarioMapping
    from nuplan.planning.scenario_builder.scenario_filter import ScenarioFilter
    from nuplan.planning.utils.multithreading.worker_sequential import Sequential

    data, maps = roots
    mapping = ScenarioMapping({name: (15.0, -3.0) for name in DEVKIT_MAPPED_TYPES}, 0.5)
    builder = NuPlanScenarioBuilder(str(data), str(maps), str(data), [str(p) for p in dataset.log_files],
                                    "nuplan-maps-v1.0", scenario_mapping=mapping)
    flt = ScenarioFilter(None, list(tokens), None, None, None, None, None, None, False, True, False)
    scenarios = {s.token: s for s in builder.get_scenarios(flt, Sequential())}
    assert set(scenarios) == set(tokens)
    return scenarios


def test_devkit_lists_the_same_scenarios(roots, dataset):
    from nuplan.planning.scenario_builder.nuplan_db.nuplan_scenario_builder import NuPlanScenarioBuilder
    from nuplan.planning.scenario_builder.nuplan_db.nuplan_scenario_utils import ScenarioMapping
    from nuplan.planning.scenario_builder.scenario_filter import ScenarioFilter
    from nuplan.planning.utils.multithreading.worker_sequential import Sequential

    data, maps = roots
    builder = NuPlanScenarioBuilder(str(data), str(maps), str(data), [str(p) for p in dataset.log_files],
                                    "nuplan-maps-v1.0", scenario_mapping=ScenarioMapping({}, 0.5))
    flt = ScenarioFilter(None, None, None, None, None, None, None, None, False, True, False)
    theirs = [(s.token, s.scenario_type, s.log_name) for s in builder.get_scenarios(flt, Sequential())]
    assert theirs == [(s.token, s.scenario_type, s.log_name) for s in dataset.scenarios]


def test_reader_equals_devkit_scenario(dataset, devkit_scenarios):
    for token, theirs in devkit_scenarios.items():
        ours = dataset.builder(token)
        assert ours.num_iterations == theirs.get_number_of_iterations()
        assert ours.route_raw == theirs.get_route_roadblock_ids()
        goal = theirs.get_mission_goal()
        np.testing.assert_allclose(ours.goal, [goal.x, goal.y, goal.heading], atol=TOL, rtol=0)
        for i in (0, ours.num_iterations // 2, ours.num_iterations - 1):
            scene = ours.build(i)
            state = theirs.get_ego_state_at_iteration(i)
            np.testing.assert_allclose(scene.ego.rear_axle[-1], [state.rear_axle.x, state.rear_axle.y,
                                                                 state.rear_axle.heading], atol=TOL, rtol=0)
            car = state.dynamic_car_state
            np.testing.assert_allclose(scene.ego.velocity[-1], [car.rear_axle_velocity_2d.x,
                                                                car.rear_axle_velocity_2d.y], atol=TOL)
            np.testing.assert_allclose(scene.ego.acceleration[-1], [car.rear_axle_acceleration_2d.x,
                                                                    car.rear_axle_acceleration_2d.y], atol=TOL)
            assert scene.timestamp_us == state.time_point.time_us
            lights = {str(d.lane_connector_id): int(d.status.value) for d in
                      theirs.get_traffic_light_status_at_iteration(i)}
            assert {k: int(v) for k, v in scene.traffic_lights.items()} == lights
            objects = theirs.get_tracked_objects_at_iteration(i).tracked_objects.tracked_objects
            agents = {o.metadata.track_token: o for o in objects if o.tracked_object_type.value <= 2}
            current = scene.agents.valid[:, -1]
            assert sorted(np.array(scene.agents.track_ids)[current].tolist()) == sorted(agents)
            for row in np.flatnonzero(current):
                obj = agents[scene.agents.track_ids[row]]
                np.testing.assert_allclose(scene.agents.pose[row, -1], [obj.center.x, obj.center.y,
                                                                        obj.center.heading], atol=TOL)
                np.testing.assert_allclose(scene.agents.velocity[row, -1], [obj.velocity.x, obj.velocity.y],
                                           atol=TOL)
                assert scene.agents.types[row] == obj.tracked_object_type.value
            statics = [o.metadata.track_token for o in objects if o.tracked_object_type.value > 2]
            assert scene.static_objects.track_ids == statics


def _adapter_scenes(scenario, iterations):
    """{iteration: adapter Scene} along a devkit log-playback simulation (the history buffer is mutated in place
    by every step, so each planner input is converted when it is current)."""
    from nuplan.planning.simulation.callback.multi_callback import MultiCallback
    from nuplan.planning.simulation.controller.log_playback import LogPlaybackController
    from nuplan.planning.simulation.observation.tracks_observation import TracksObservation
    from nuplan.planning.simulation.simulation import Simulation
    from nuplan.planning.simulation.simulation_setup import SimulationSetup
    from nuplan.planning.simulation.simulation_time_controller.step_simulation_time_controller import (
        StepSimulationTimeController,
    )
    from nuplan.planning.simulation.trajectory.interpolated_trajectory import InterpolatedTrajectory

    setup = SimulationSetup(StepSimulationTimeController(scenario), TracksObservation(scenario),
                            LogPlaybackController(scenario), scenario)
    simulation = Simulation(setup, MultiCallback([]), simulation_history_buffer_duration=2.0)
    adapter = SceneAdapter(simulation.initialize())
    scenes = {}
    for step in range(max(iterations) + 1):
        planner_input = simulation.get_planner_input()
        assert planner_input.iteration.index == step
        if step in iterations:
            scenes[step] = adapter.build(planner_input)
        state = planner_input.history.current_state[0]
        simulation.propagate(InterpolatedTrajectory([state, scenario.get_ego_state_at_iteration(step + 1)]))
    return scenes


def _assert_scene_equal(ours, theirs):
    for name in ("timestamps_us", "rear_axle", "velocity", "acceleration", "angular_velocity", "steering_angle"):
        np.testing.assert_allclose(getattr(theirs.ego, name), getattr(ours.ego, name), atol=TOL, rtol=0, err_msg=name)
    assert theirs.agents.track_ids == ours.agents.track_ids
    np.testing.assert_array_equal(theirs.agents.types, ours.agents.types)
    np.testing.assert_array_equal(theirs.agents.valid, ours.agents.valid)
    for name in ("pose", "velocity", "size"):
        np.testing.assert_allclose(getattr(theirs.agents, name), getattr(ours.agents, name), atol=TOL, rtol=0)
    assert theirs.static_objects.track_ids == ours.static_objects.track_ids
    np.testing.assert_array_equal(theirs.static_objects.types, ours.static_objects.types)
    np.testing.assert_allclose(theirs.static_objects.pose, ours.static_objects.pose, atol=TOL)
    np.testing.assert_allclose(theirs.static_objects.size, ours.static_objects.size, atol=TOL)
    assert theirs.route_roadblock_ids == ours.route_roadblock_ids
    assert theirs.route_roadblock_ids_raw == ours.route_roadblock_ids_raw
    np.testing.assert_allclose(theirs.mission_goal, ours.mission_goal, atol=TOL)
    assert theirs.traffic_lights == ours.traffic_lights
    assert [lane.id for lane in theirs.map.lanes] == [lane.id for lane in ours.map.lanes]
    for a, b in zip(theirs.map.lanes, ours.map.lanes):
        assert (a.is_connector, a.roadblock_id, a.speed_limit_mps, a.traffic_light, a.successors, a.predecessors,
                a.left_neighbor, a.right_neighbor) == (b.is_connector, b.roadblock_id, b.speed_limit_mps,
                                                       b.traffic_light, b.successors, b.predecessors,
                                                       b.left_neighbor, b.right_neighbor), a.id
        for name in ("centerline", "left_boundary", "right_boundary", "polygon"):
            np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=TOL, rtol=0, err_msg=f"{a.id} {name}")
    for name in ("car_parks", "crosswalks", "intersections", "stop_lines"):
        assert len(getattr(theirs.map, name)) == len(getattr(ours.map, name)), name
        for a, b in zip(getattr(theirs.map, name), getattr(ours.map, name)):
            np.testing.assert_allclose(a, b, atol=TOL)
    assert theirs.map.roadblock_polygons.keys() == ours.map.roadblock_polygons.keys()


def test_adapter_scene_equals_reader_scene(dataset, devkit_scenarios):
    for token, scenario in list(devkit_scenarios.items())[:3]:
        scenes = _adapter_scenes(scenario, ITERATIONS)
        builder = dataset.builder(token, ITERATIONS)
        for iteration in ITERATIONS:
            _assert_scene_equal(builder.build(iteration), scenes[iteration])


def test_adapter_features_equal_reader_features(dataset, devkit_scenarios):
    """The DiffusionPlanner tensors built through the devkit adapter equal the reader path's (≤ 1e-5),
    on every scenario and iteration checked, and for both fixture model sizes."""
    from rapid_planner.features.diffusion_planner_features import FeatureConfig, build_features
    from rapid_planner.models.diffusion_planner.config import DiffusionPlannerConfig

    configs = [FeatureConfig(), FeatureConfig.from_model_config(DiffusionPlannerConfig.tiny())]
    compared = 0
    for token, scenario in devkit_scenarios.items():
        scenes = _adapter_scenes(scenario, ITERATIONS)
        builder = dataset.builder(token, ITERATIONS)
        for iteration in ITERATIONS:
            reader_scene = builder.build(iteration)
            for cfg in configs:
                ours, theirs = build_features(reader_scene, cfg), build_features(scenes[iteration], cfg)
                assert ours.keys() == theirs.keys()
                for key in ours:
                    assert ours[key].dtype == theirs[key].dtype, key
                    if ours[key].dtype == bool:
                        np.testing.assert_array_equal(theirs[key], ours[key], err_msg=f"{token} {iteration} {key}")
                    else:
                        np.testing.assert_allclose(theirs[key], ours[key], atol=1e-5, rtol=0,
                                                   err_msg=f"{token} {iteration} {key}")
                # the scenes are not trivially empty: some lanes and agents are encoded
                assert np.abs(ours["lanes"]).sum() > 0
                compared += 1
    assert compared == len(devkit_scenarios) * len(ITERATIONS) * len(configs)


def test_adapter_map_queries_raise_no_runtime_warning(devkit_scenarios):
    """The devkit's own `baseline_path` lookup warns ("invalid value encountered in cast": a float id column with NaN
    cast to int); the adapter reads baselines once per map instead, so building Scenes raises no RuntimeWarning.
    A fresh map API (the devkit caches maps and their objects) makes every lane new to both checks."""
    import warnings

    from nuplan.common.maps.maps_datatypes import SemanticMapLayer
    from nuplan.common.maps.nuplan_map.map_factory import get_maps_api

    scenario = next(iter(devkit_scenarios.values()))
    get_maps_api.cache_clear()
    try:
        fresh = scenario.map_api
        connector = fresh.get_proximal_map_objects(scenario.initial_ego_state.center.point, 60.0,
                                                   [SemanticMapLayer.LANE_CONNECTOR])[SemanticMapLayer.LANE_CONNECTOR]
        with warnings.catch_warnings(record=True) as caught:  # the devkit's lookup warns: the check can fail
            warnings.simplefilter("always", RuntimeWarning)
            connector[0].baseline_path
        assert any(issubclass(w.category, RuntimeWarning) for w in caught)
        get_maps_api.cache_clear()
        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)
            scenes = _adapter_scenes(scenario, (0, 20))
        assert all(len(scene.map.lanes) > 0 for scene in scenes.values())
    finally:
        get_maps_api.cache_clear()
