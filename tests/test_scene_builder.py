"""Scenes from the reader against the official_features cases (devkit values) and against plain-sqlite reads."""
from __future__ import annotations

import json
import sqlite3

import numpy as np
import pytest
import shapely

from conftest import OFFICIAL_FEATURES, require_path
from rapid_planner.data.errors import NuPlanDataError
from rapid_planner.data.scene import AgentType, TrafficLight
from rapid_planner.data.scene_builder import NuPlanDataset, SceneBuilderConfig, history_buffer_size

CATEGORY_AGENT = {"vehicle": AgentType.VEHICLE, "pedestrian": AgentType.PEDESTRIAN, "bicycle": AgentType.BICYCLE}


@pytest.fixture(scope="module")
def dataset(official_mini):
    return official_mini


@pytest.fixture(scope="module")
def cases():
    return json.loads(require_path(OFFICIAL_FEATURES / "official_features_manifest.json").read_text())["cases"]


def test_buffer_size_is_the_devkits():
    assert history_buffer_size(0.1) == 22


def test_scenes_equal_the_official_cases(dataset, cases):
    for case in cases:
        scene = dataset.build_scene(case["scenario_token"], case["iteration"])
        e = case["ego_state"]
        np.testing.assert_allclose(scene.ego.rear_axle[-1], [e["rear_axle_x"], e["rear_axle_y"],
                                                             e["rear_axle_heading"]], atol=1e-9, rtol=0)
        np.testing.assert_allclose(scene.ego.velocity[-1], [e["rear_axle_velocity_x"], e["rear_axle_velocity_y"]],
                                   atol=1e-12)
        np.testing.assert_allclose(scene.ego.acceleration[-1], [e["rear_axle_acceleration_x"],
                                                                e["rear_axle_acceleration_y"]], atol=1e-12)
        assert scene.timestamp_us == e["time_us"] == case["iteration_time_us"]
        assert scene.ego.timestamps_us.tolist() == case["history_buffer"]["ego_time_us"]
        assert scene.route_roadblock_ids_raw == case["route_roadblock_ids"]
        assert scene.route_roadblock_ids == case["route_roadblock_ids_corrected"]
        np.testing.assert_allclose(scene.mission_goal, case["mission_goal"], atol=1e-9, rtol=0)
        assert {k: v.name for k, v in scene.traffic_lights.items()} == {str(i): s for i, s in case["traffic_light_data"]}
        assert scene.token == case["lidar_pc_token"] and scene.scenario_type == case["scenario_type"]
        assert scene.map_name == case["map_name"] and scene.log_name == case["log_name"]
        for lane in scene.map.lanes:
            expected = scene.traffic_lights.get(lane.id, TrafficLight.UNKNOWN) if lane.is_connector else \
                TrafficLight.UNKNOWN
            assert lane.traffic_light == expected


def _boxes(path, token_hex):
    conn = sqlite3.connect(str(path))
    return conn.execute("SELECT lb.track_token, c.name, lb.x, lb.y, lb.yaw, lb.width, lb.length, lb.vx, lb.vy "
                        "FROM lidar_box lb JOIN track t ON t.token = lb.track_token "
                        "JOIN category c ON c.token = t.category_token WHERE lb.lidar_pc_token = ?",
                        (bytes.fromhex(token_hex),)).fetchall()


def test_agents_and_static_objects_equal_the_log(dataset, cases):
    case = cases[4]
    ref = dataset.scenario(case["scenario_token"])
    builder = dataset.builder(ref)
    scene = builder.build(case["iteration"])
    db = dataset.db(ref)
    frames = [int(np.searchsorted(db.timestamps_us, t)) for t in case["history_buffer"]["ego_time_us"]]
    assert db.timestamps_us[frames].tolist() == scene.ego.timestamps_us.tolist()
    agent_row = {track: i for i, track in enumerate(scene.agents.track_ids)}
    seen = set()
    for t, frame in enumerate(frames):
        for track, category, x, y, yaw, w, l, vx, vy in _boxes(db.path, db.frame_tokens[frame]):
            if category not in CATEGORY_AGENT:
                continue
            i = agent_row[bytes(track).hex()]
            seen.add(i)
            assert scene.agents.valid[i, t] and scene.agents.types[i] == CATEGORY_AGENT[category]
            np.testing.assert_array_equal(scene.agents.pose[i, t], [x, y, yaw])
            np.testing.assert_array_equal(scene.agents.velocity[i, t], [vx, vy])
            np.testing.assert_array_equal(scene.agents.size[i, t], [w, l])
    assert seen == set(range(len(scene.agents)))
    assert scene.agents.valid.sum() == sum(1 for f in frames for r in _boxes(db.path, db.frame_tokens[f])
                                           if r[1] in CATEGORY_AGENT)
    statics = [r for r in _boxes(db.path, scene.token) if r[1] not in CATEGORY_AGENT]
    assert sorted(scene.static_objects.track_ids) == sorted(bytes(r[0]).hex() for r in statics)
    assert len(scene.static_objects) > 0 and len(set(scene.static_objects.types.tolist())) > 1
    first_seen = [int(np.argmax(v)) for v in scene.agents.valid]
    assert first_seen == sorted(first_seen)  # agents ordered by first appearance


def test_batched_build_equals_one_by_one(dataset, cases):
    token = cases[9]["scenario_token"]
    iterations = [0, 7, 33, 150]
    batched = dataset.build_scenes(token, iterations)
    for iteration, scene in zip(iterations, batched):
        single = dataset.build_scene(token, iteration)
        assert scene.token == single.token and scene.iteration == iteration
        np.testing.assert_array_equal(scene.ego.rear_axle, single.ego.rear_axle)
        assert scene.agents.track_ids == single.agents.track_ids
        np.testing.assert_array_equal(scene.agents.pose, single.agents.pose)
        np.testing.assert_array_equal(scene.agents.valid, single.agents.valid)
        assert scene.static_objects.track_ids == single.static_objects.track_ids
        assert [lane.id for lane in scene.map.lanes] == [lane.id for lane in single.map.lanes]
        assert scene.route_roadblock_ids == single.route_roadblock_ids
        assert scene.traffic_lights == single.traffic_lights


def test_map_context_covers_the_feature_box(dataset, cases):
    scene = dataset.build_scene(cases[0]["scenario_token"], 0)
    x, y = scene.ego.current[:2]
    box = shapely.box(x - 100, y - 100, x + 100, y + 100)
    vmap = dataset.map(scene.map_name)
    ids = {lane.id for lane in scene.map.lanes}
    for layer in ("lanes_polygons", "lane_connectors"):
        table = vmap.layers[layer]
        assert {i for i, g in zip(table.ids, table.geometries) if g.intersects(box)} <= ids
    assert all(lane.polygon is not None and len(lane.polygon) >= 4 for lane in scene.map.lanes)
    assert set(scene.route_roadblock_ids) <= set(scene.map.roadblock_polygons)


def test_future_and_history_at_the_log_edges():
    data = require_path(OFFICIAL_FEATURES / "data")
    ds = NuPlanDataset(data, data / "maps", "mini", config=SceneBuilderConfig(future_horizon_s=8.0,
                                                                              future_samples=80))
    ref = ds.scenarios[0]
    builder = ds.builder(ref)
    scene = builder.build(5)
    steps = np.diff(np.concatenate([scene.ego.timestamps_us[-1:], scene.ego_future.timestamps_us]))
    assert len(scene.ego_future.timestamps_us) == 80 and np.all(steps == 100_000)
    assert scene.agents_future.track_ids == scene.agents.track_ids
    assert scene.agents_future.pose.shape == (len(scene.agents), 80, 3)
    still_there = scene.agents.valid[:, -1] & scene.agents_future.valid[:, 0]
    moved = np.linalg.norm(scene.agents_future.pose[still_there, 0, :2] - scene.agents.pose[still_there, -1, :2], axis=1)
    assert np.all(moved < 5.0)  # 0.1 s later each agent is near where it was


def test_bad_scenario_token_and_iteration(dataset, cases):
    with pytest.raises(NuPlanDataError, match="'0123456789abcdef' does not exist"):
        dataset.build_scene("0123456789abcdef", 0)
    with pytest.raises(NuPlanDataError, match="iteration 151 is outside") as info:
        dataset.build_scene(cases[0]["scenario_token"], 151)
    assert cases[0]["log_name"] in str(info.value)
