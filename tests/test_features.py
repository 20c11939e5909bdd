"""DiffusionPlanner feature conventions on hand-built scenes; expected values are worked out by hand in each test."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from rapid_planner.data.scene import (
    Agents,
    AgentType,
    EgoHistory,
    MapContext,
    MapLane,
    Scene,
    StaticObjects,
    StaticObjectType,
    TrafficLight,
)
from rapid_planner.features.diffusion_planner_features import (
    FEATURE_KEYS,
    FeatureConfig,
    build_features,
    build_features_batch,
    to_torch,
)
from rapid_planner.geometry.polylines import resample_polylines

T = 22  # nuPlan history buffer frames; features use the last 21


# ------------------------------------------------------------------------------------------------ scene builders
def make_ego(pose=(0.0, 0.0, 0.0)) -> EgoHistory:
    return EgoHistory(
        timestamps_us=np.arange(T, dtype=np.int64) * 100_000,
        rear_axle=np.tile(np.asarray(pose, float), (T, 1)),
        velocity=np.zeros((T, 2)),
        acceleration=np.zeros((T, 2)),
        angular_velocity=np.zeros(T),
        steering_angle=np.zeros(T),
    )


def make_agents(specs) -> Agents:
    """specs: list of dicts with keys pose (x, y, h), type, optional vel, size, valid [T] and per-frame poses."""
    n = len(specs)
    pose = np.zeros((n, T, 3))
    vel = np.zeros((n, T, 2))
    size = np.zeros((n, T, 2))
    valid = np.zeros((n, T), bool)
    for i, s in enumerate(specs):
        pose[i] = s["poses"] if "poses" in s else np.asarray(s["pose"], float)
        vel[i] = s.get("vel", (0.0, 0.0))
        size[i] = s.get("size", (2.0, 4.5))
        valid[i] = s.get("valid", np.ones(T, bool))
    return Agents([f"t{i}" for i in range(n)], np.array([s["type"] for s in specs], np.int64), pose, vel, size, valid)


def straight_lane(lane_id, start, end, *, width=3.5, n=11, connector=False, roadblock="rb", speed=None,
                  tl=TrafficLight.UNKNOWN, reverse_left=False, reverse_right=False) -> MapLane:
    """A straight lane from `start` to `end` with boundaries ±width/2 and a rectangular polygon."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    t = np.linspace(0.0, 1.0, n)[:, None]
    centre = start + t * (end - start)
    d = (end - start) / np.linalg.norm(end - start)
    normal = np.array([-d[1], d[0]])
    left = centre + normal * width / 2
    right = centre - normal * width / 2
    polygon = np.concatenate([left, right[::-1]])
    return MapLane(lane_id, connector, roadblock, centre, left[::-1] if reverse_left else left,
                   right[::-1] if reverse_right else right, speed, tl, polygon)


def make_scene(ego_pose=(0.0, 0.0, 0.0), agents=(), static=(), lanes=(), route=()) -> Scene:
    static = list(static)
    objs = StaticObjects([f"s{i}" for i in range(len(static))], np.array([s["type"] for s in static], np.int64),
                         np.array([s["pose"] for s in static], float).reshape(-1, 3),
                         np.array([s.get("size", (1.0, 2.0)) for s in static], float).reshape(-1, 2))
    return Scene(make_ego(ego_pose), make_agents(list(agents)) if agents else Agents.empty(T), objs,
                 MapContext(list(lanes)), list(route))


def agent_rows(features):
    """The occupied neighbour slots' current-frame rows."""
    cur = features["neighbor_agents_past"][:, -1]
    return cur[np.abs(cur[:, :8]).sum(-1) > 0]


# ------------------------------------------------------------------------------------------------ agents
def test_agent_frame_transform_heading_velocity_and_size():
    # Ego at (100, 50) facing +y. An agent 10 m ahead (global (100, 60)) heading π/2 + 0.3, moving globally (0, 5):
    # ego frame x = 10, y = 0, heading 0.3, velocity (5, 0); width 1.8, length 4.2 are copied as they are.
    scene = make_scene((100.0, 50.0, math.pi / 2),
                       agents=[dict(pose=(100.0, 60.0, math.pi / 2 + 0.3), vel=(0.0, 5.0), size=(1.8, 4.2),
                                    type=AgentType.VEHICLE)])
    row = build_features(scene)["neighbor_agents_past"][0, -1]
    np.testing.assert_allclose(row[:8], [10, 0, math.cos(0.3), math.sin(0.3), 5, 0, 1.8, 4.2], atol=1e-5)
    np.testing.assert_array_equal(row[8:], [1, 0, 0])
    # A point to the ego's left (global −x) has positive ego y.
    scene = make_scene((100.0, 50.0, math.pi / 2), agents=[dict(pose=(97.0, 50.0, 0.0), type=AgentType.VEHICLE)])
    np.testing.assert_allclose(build_features(scene)["neighbor_agents_past"][0, -1, :2], [0, 3], atol=1e-5)


def test_agents_present_now_sorted_by_distance_with_type_one_hot():
    gone = np.ones(T, bool)
    gone[-1] = False
    scene = make_scene(agents=[
        dict(pose=(30.0, 0.0, 0.0), type=AgentType.VEHICLE),
        dict(pose=(0.0, -10.0, 0.0), type=AgentType.PEDESTRIAN),
        dict(pose=(1.0, 0.0, 0.0), type=AgentType.VEHICLE, valid=gone),  # nearest, but not in the current frame
        dict(pose=(20.0, 0.0, 0.0), type=AgentType.BICYCLE),
        dict(pose=(150.0, 0.0, 0.0), type=AgentType.VEHICLE),  # no radius filter for agents
    ])
    f = build_features(scene)
    rows = agent_rows(f)
    np.testing.assert_allclose(rows[:, :2], [[0, -10], [20, 0], [30, 0], [150, 0]], atol=1e-5)
    np.testing.assert_array_equal(rows[:, 8:], [[0, 1, 0], [0, 0, 1], [1, 0, 0], [1, 0, 0]])
    assert np.all(f["neighbor_agents_past"][4:] == 0)


def test_pedestrian_bicycle_cap_when_vehicles_fill_the_slots():
    cfg = FeatureConfig(agent_num=5, max_ped_bike=2)
    peds = [dict(pose=(float(d), 0.0, 0.0), type=AgentType.PEDESTRIAN) for d in (1, 2, 3, 4)]
    cars = [dict(pose=(float(d), 0.0, 0.0), type=AgentType.VEHICLE) for d in (10, 20, 30, 40)]
    # 8 agents > 5 slots: 2 nearest pedestrians + all 4 vehicles = 6 chosen, no free slot → nearest 5 of them.
    rows = agent_rows(build_features(make_scene(agents=peds + cars), cfg))
    np.testing.assert_allclose(rows[:, 0], [1, 2, 10, 20, 30], atol=1e-5)
    # 2 vehicles + 6 pedestrians: 2 pedestrians + 2 vehicles = 4, one free slot → the third-nearest pedestrian.
    peds = [dict(pose=(float(d), 0.0, 0.0), type=AgentType.PEDESTRIAN) for d in (1, 2, 3, 4, 5, 6)]
    cars = [dict(pose=(float(d), 0.0, 0.0), type=AgentType.VEHICLE) for d in (50, 60)]
    rows = agent_rows(build_features(make_scene(agents=cars + peds), cfg))
    np.testing.assert_allclose(rows[:, 0], [1, 2, 3, 50, 60], atol=1e-5)
    # When everything fits there is no cap: 8 pedestrians in 10 slots.
    peds = [dict(pose=(float(d), 0.0, 0.0), type=AgentType.PEDESTRIAN) for d in range(1, 9)]
    rows = agent_rows(build_features(make_scene(agents=peds), FeatureConfig(agent_num=10, max_ped_bike=2)))
    assert len(rows) == 8


def test_history_gaps_take_the_nearest_later_state():
    poses = np.zeros((T, 3))
    poses[:, 0] = np.arange(T, dtype=float)  # frame k at x = k
    valid = np.zeros(T, bool)
    valid[6:] = True  # first seen at scene frame 6 …
    valid[11:14] = False  # … and missed at frames 11-13
    f = build_features(make_scene(agents=[dict(poses=poses, type=AgentType.VEHICLE, valid=valid)]))
    x = f["neighbor_agents_past"][0, :, 0]  # 21 frames = scene frames 1..21
    expected = np.arange(1, T, dtype=float)
    expected[:5] = 6.0  # scene frames 1-5 repeat the earliest state (frame 6), not zeros
    expected[10:13] = 14.0  # scene frames 11-13 take frame 14
    np.testing.assert_allclose(x, expected, atol=1e-5)
    assert np.all(f["neighbor_agents_past"][0, :, 8] == 1.0)  # the one-hot is on every frame


# ------------------------------------------------------------------------------------------------ static objects
def test_static_objects_nearest_first_with_category_one_hot():
    kinds = [StaticObjectType.GENERIC_OBJECT, StaticObjectType.CZONE_SIGN, StaticObjectType.TRAFFIC_CONE,
             StaticObjectType.BARRIER, StaticObjectType.TRAFFIC_CONE, StaticObjectType.BARRIER]
    dists = [7.0, 3.0, 1.0, 9.0, 200.0, 5.0]
    static = [dict(pose=(0.0, d, 0.25), size=(0.5, 0.6), type=k) for k, d in zip(kinds, dists)]
    out = build_features(make_scene((0.0, 0.0, 0.0), static=static))["static_objects"]
    # 6 objects, 5 slots: distances 1, 3, 5, 7, 9 (the one at 200 m is dropped).
    np.testing.assert_allclose(out[:, 1], [1, 3, 5, 7, 9], atol=1e-5)
    np.testing.assert_allclose(out[:, 2:6], [[math.cos(0.25), math.sin(0.25), 0.5, 0.6]] * 5, atol=1e-6)
    np.testing.assert_array_equal(out[:, 6:], [[0, 0, 1, 0], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1], [0, 1, 0, 0]])


# ------------------------------------------------------------------------------------------------ lanes
def lane_ids_in_features(f, lanes):
    """Identify occupied lane slots by their first centre point (unique per test lane)."""
    starts = {tuple(np.round(l.centerline[0], 3)): l.id for l in lanes}
    out = []
    for row in f["lanes"]:
        if np.abs(row).sum() == 0:
            break
        out.append(starts[tuple(np.round(row[0, :2].astype(float), 3))])
    return out


def test_lane_query_is_a_square_box_lanes_by_polygon_connectors_by_baseline():
    lanes = [
        # Corner of the box: (95, 95) is 134 m away (outside a 100 m circle) but inside the ±100 m square.
        straight_lane("corner", (95.0, 95.0), (99.0, 99.0), width=1.0),
        # Baseline at y = 101 is outside, but the 3.5 m wide polygon reaches y = 99.25.
        straight_lane("lane_poly", (-20.0, 101.0), (20.0, 101.0)),
        # Same geometry as a connector: matched by its baseline only → excluded.
        straight_lane("conn_poly", (-20.0, -101.0), (20.0, -101.0), connector=True),
        # A connector whose baseline crosses the box without a vertex inside it (2 points) → included.
        straight_lane("conn_cross", (-150.0, 50.0), (150.0, 50.0), n=2, connector=True),
        straight_lane("far", (300.0, 0.0), (320.0, 0.0)),
    ]
    f = build_features(make_scene(lanes=lanes))
    assert sorted(lane_ids_in_features(f, lanes)) == ["conn_cross", "corner", "lane_poly"]


def test_lanes_sorted_by_closest_baseline_point_and_capped():
    lanes = [
        straight_lane("mid8", (8.0, -10.0), (8.0, 10.0)),  # closest vertex 8 m (x = 8, y = 0)
        straight_lane("long5", (5.0, 0.0), (95.0, 0.0)),  # closest vertex 5 m, far on average
        straight_lane("near2", (0.0, 2.0), (-50.0, 2.0), connector=True),  # closest vertex 2 m
        straight_lane("near30", (0.0, 30.0), (-50.0, 30.0)),
    ]
    f = build_features(make_scene(lanes=lanes))
    assert lane_ids_in_features(f, lanes) == ["near2", "long5", "mid8", "near30"]
    f = build_features(make_scene(lanes=lanes), FeatureConfig(lane_num=2))
    assert f["lanes"].shape == (2, 20, 12)
    assert lane_ids_in_features(f, lanes) == ["near2", "long5"]


def test_lane_distance_ties_break_by_polygon_distance_then_lanes_before_connectors():
    # A lane ending at (0, 5) and a connector starting there: both have their closest vertex 5 m from the ego.
    conn = straight_lane("C", (0.0, 5.0), (20.0, 5.0), connector=True)
    lane = straight_lane("L", (-20.0, 5.0), (0.0, 5.0))
    # Equal polygon distances (3.25 m): map order, lanes before connectors, whatever the Scene's list order.
    f = build_features(make_scene(lanes=[conn, lane]))
    assert f["lanes"][0, 0, 0] == pytest.approx(-20.0) and f["lanes"][1, 0, 0] == pytest.approx(0.0)
    # A 12 m wide connector polygon contains the ego (distance 0 < 3.25): the connector comes first.
    wide = straight_lane("C", (0.0, 5.0), (20.0, 5.0), connector=True, width=12.0)
    f = build_features(make_scene(lanes=[lane, wide]))
    assert f["lanes"][0, 0, 0] == pytest.approx(0.0) and f["lanes"][1, 0, 0] == pytest.approx(-20.0)


def test_lane_resampling_offsets_and_frame():
    # Ego at (10, 20) heading π/2. A lane along global +y from (10, 25) to (10, 63) with unevenly spaced vertices:
    # in the ego frame it runs along +x from 5 to 43 at y = 0 → 20 points 2 m apart.
    centre = np.array([[10.0, 25.0], [10.0, 26.0], [10.0, 40.0], [10.0, 41.0], [10.0, 63.0]])
    left = centre + [-1.5, 0.0]  # global −x is the ego's left: ego y = +1.5
    right = (centre + [2.0, 0.0])[::-1]  # stored backwards; ego y = −2
    lane = MapLane("a", False, "rb", centre, left, right, 10.0, TrafficLight.UNKNOWN,
                   np.concatenate([left, right]))
    row = build_features(make_scene((10.0, 20.0, math.pi / 2), lanes=[lane]))["lanes"][0]
    np.testing.assert_allclose(row[:, 0], np.linspace(5.0, 43.0, 20), atol=1e-4)
    np.testing.assert_allclose(row[:, 1], 0.0, atol=1e-4)
    np.testing.assert_allclose(row[:-1, 2:4], [[2.0, 0.0]] * 19, atol=1e-4)  # next − this …
    np.testing.assert_array_equal(row[-1, 2:4], [0.0, 0.0])  # … and 0 at the last point
    np.testing.assert_allclose(row[:, 4:6], [[0.0, 1.5]] * 20, atol=1e-4)  # left − centre
    np.testing.assert_allclose(row[:, 6:8], [[0.0, -2.0]] * 20, atol=1e-4)  # right − centre, after the flip


def test_differences_are_taken_in_float32_after_the_cast():
    # Far from the origin the float64 difference and the difference of float32 points disagree; the official
    # computes the latter.
    lane = straight_lane("a", (3.3, 7.1), (91.7, 13.9), n=7)
    f = build_features(make_scene((0.123, -0.456, 0.7), lanes=[lane]))["lanes"][0]
    pts = f[:, :2]
    np.testing.assert_array_equal(f[:-1, 2:4], pts[1:] - pts[:-1])
    assert f.dtype == np.float32


def test_resample_matches_shapely_interpolate():
    shapely = pytest.importorskip("shapely")
    rng = np.random.default_rng(3)
    lines = [np.cumsum(rng.normal(size=(int(rng.integers(2, 15)), 2)), axis=0) + 500.0 for _ in range(30)]
    lines[4][2] = lines[4][1]  # a repeated vertex (zero-length segment)
    out = resample_polylines(lines, 20)
    for line, got in zip(lines, out):
        geom = shapely.LineString(line)
        want = np.array([geom.interpolate(d).coords[0] for d in np.linspace(0.0, geom.length, 20)])
        np.testing.assert_allclose(got, want, atol=1e-9)


def test_traffic_light_one_hot_green_red_only_on_connectors():
    lanes = [
        straight_lane("g", (0.0, 1.0), (10.0, 1.0), connector=True, tl=TrafficLight.GREEN),
        straight_lane("y", (0.0, 2.0), (10.0, 2.0), connector=True, tl=TrafficLight.YELLOW),
        straight_lane("r", (0.0, 3.0), (10.0, 3.0), connector=True, tl=TrafficLight.RED),
        straight_lane("u", (0.0, 4.0), (10.0, 4.0), connector=True, tl=TrafficLight.UNKNOWN),
        straight_lane("lane_g", (0.0, 5.0), (10.0, 5.0), connector=False, tl=TrafficLight.GREEN),
    ]
    f = build_features(make_scene(lanes=lanes))
    assert lane_ids_in_features(f, lanes) == ["g", "y", "r", "u", "lane_g"]
    tl = f["lanes"][:5, :, 8:]
    expected = np.array([[1, 0, 0, 0], [0, 0, 0, 1], [0, 0, 1, 0], [0, 0, 0, 1], [0, 0, 0, 1]], np.float32)
    np.testing.assert_array_equal(tl, np.repeat(expected[:, None], 20, axis=1))


def test_speed_limits_and_has_flags():
    lanes = [straight_lane("a", (0.0, 1.0), (10.0, 1.0), speed=13.4),
             straight_lane("b", (0.0, 2.0), (10.0, 2.0), speed=None),
             straight_lane("c", (0.0, 3.0), (10.0, 3.0), speed=6.0, roadblock="r2")]
    f = build_features(make_scene(lanes=lanes, route=["r2"]))
    np.testing.assert_allclose(f["lanes_speed_limit"][:4, 0], [13.4, 0.0, 6.0, 0.0], rtol=1e-6)
    np.testing.assert_array_equal(f["lanes_has_speed_limit"][:4, 0], [True, False, True, False])
    np.testing.assert_allclose(f["route_lanes_speed_limit"][:2, 0], [6.0, 0.0], rtol=1e-6)
    np.testing.assert_array_equal(f["route_lanes_has_speed_limit"][:2, 0], [True, False])
    assert f["lanes_has_speed_limit"].dtype == np.bool_ and f["lanes_speed_limit"].dtype == np.float32


def test_route_lanes_are_the_on_route_lanes_in_lane_order_with_pruning():
    lanes = [
        straight_lane("A1", (0.0, 1.0), (10.0, 1.0), roadblock="A"),
        straight_lane("B1", (0.0, 2.0), (10.0, 2.0), roadblock="B"),
        straight_lane("C1", (0.0, 3.0), (10.0, 3.0), roadblock="C"),
        straight_lane("A2", (0.0, 4.0), (10.0, 4.0), roadblock="A"),
        straight_lane("D1", (0.0, 5.0), (10.0, 5.0), roadblock="D"),
    ]
    # Route X (absent) → B → A → Y (absent) → D: the first present run is [B, A]; D comes after a gap → pruned.
    f = build_features(make_scene(lanes=lanes, route=["X", "B", "A", "Y", "D"]))
    lanes_f = f["lanes"]
    route_f = f["route_lanes"]
    # On-route lanes keep the lanes' (distance) order: A1 (slot 0), B1 (slot 1), A2 (slot 3).
    np.testing.assert_array_equal(route_f[:3], lanes_f[[0, 1, 3]])
    assert np.all(route_f[3:] == 0)
    # route_num caps the count.
    f = build_features(make_scene(lanes=lanes, route=["B", "A"]), FeatureConfig(route_num=2))
    np.testing.assert_array_equal(f["route_lanes"], f["lanes"][[0, 1]])


def test_empty_scene_gives_zeros_and_the_constant_ego_state():
    f = build_features(make_scene((123.0, 456.0, 1.0)))
    assert set(f) == set(FEATURE_KEYS)
    np.testing.assert_array_equal(f["ego_current_state"], [0, 0, 1, 0, 0, 0, 0, 0, 0, 0])
    for key in FEATURE_KEYS[1:]:
        assert not f[key].any(), key
    shapes = {k: v.shape for k, v in f.items()}
    assert shapes["neighbor_agents_past"] == (32, 21, 11) and shapes["lanes"] == (70, 20, 12)
    assert shapes["static_objects"] == (5, 10) and shapes["route_lanes"] == (25, 20, 12)


def test_non_finite_ego_pose_is_a_clear_error():
    scene = make_scene((np.nan, 0.0, 0.0))
    with pytest.raises(ValueError, match="ego pose"):
        build_features(scene)


# ------------------------------------------------------------------------------------------------ config, batching
def test_feature_config_from_official_args(tmp_path):
    args = {"agent_num": 16, "static_objects_num": 3, "lane_num": 40, "lane_len": 10, "route_num": 12,
            "time_len": 11, "hidden_dim": 192, "route_len": 10}
    path = tmp_path / "args.json"
    path.write_text(json.dumps(args))
    cfg = FeatureConfig.from_model_config(path)
    assert (cfg.agent_num, cfg.static_objects_num, cfg.lane_num, cfg.lane_len, cfg.route_num, cfg.time_len) == \
        (16, 3, 40, 10, 12, 11)
    assert FeatureConfig.from_model_config({}) == FeatureConfig()
    f = build_features(make_scene(agents=[dict(pose=(1.0, 0.0, 0.0), type=AgentType.VEHICLE)]), cfg)
    assert f["neighbor_agents_past"].shape == (16, 11, 11) and f["lanes"].shape == (40, 10, 12)
    with pytest.raises(ValueError, match="agent_num"):
        FeatureConfig.from_model_config({"agent_num": "many"})
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="bad.json"):
        FeatureConfig.from_model_config(bad)


def test_batch_stacks_and_to_torch_keeps_dtypes():
    torch = pytest.importorskip("torch")
    s1 = make_scene(agents=[dict(pose=(5.0, 0.0, 0.0), type=AgentType.VEHICLE)],
                    lanes=[straight_lane("a", (0.0, 1.0), (10.0, 1.0), speed=5.0)])
    s2 = make_scene((1.0, 1.0, 0.5))
    batch = build_features_batch([s1, s2])
    single = build_features(s1)
    for key in FEATURE_KEYS:
        assert batch[key].shape == (2,) + single[key].shape
        np.testing.assert_array_equal(batch[key][0], single[key])
    tensors = to_torch(batch, "cpu")
    assert tensors["lanes_has_speed_limit"].dtype == torch.bool
    assert tensors["lanes"].dtype == torch.float32
    assert torch.equal(tensors["lanes"][0], torch.from_numpy(single["lanes"]))
