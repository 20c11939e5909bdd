"""interPlan's special scenarios on the tiny synthetic dataset (`data.interplan_special`, `rapid interplan-suite`):
every obstacle stands on the lane the expert drives, where the type puts it, at its station along the expert's 30 s
path; the filter names each with interPlan's `-s<N>` and the details entry N of its base token."""
from __future__ import annotations

import re

import numpy as np
import pytest
import shapely
import yaml

from rapid_planner.data import interplan_special as special
from rapid_planner.data import interplan_suite as suite
from rapid_planner.data.scene_builder import NuPlanDataset
from rapid_planner.data.scenarios import ScenarioFilter

SPLIT = "train"  # the tiny preset's split where every special type finds a lane


@pytest.fixture(scope="module")
def placed(synthetic_tiny):
    dataset = NuPlanDataset(synthetic_tiny, synthetic_tiny / "maps", SPLIT, ScenarioFilter(timestamp_threshold_s=15.0))
    found, skipped = special.special_candidates(dataset, dataset.scenarios)
    return dataset, found, skipped


def _scene_and_expert(dataset, item):
    return dataset.builder(item.ref, (0,)).build(0), special.expert_path(dataset, item.ref)


def _lane_at(scene, xy):
    return scene.map.lanes_at(*xy)


def _lateral(lane, xy) -> float:
    """Signed lateral offset of `xy` from the lane's centreline (left positive)."""
    from rapid_planner.geometry.path import Path

    path = Path(lane.centerline)
    x, y, h = path.state_at(path.line.project(shapely.Point(*xy)))
    return float(-np.sin(h) * (xy[0] - x) + np.cos(h) * (xy[1] - y))


def test_every_type_is_found_and_every_skip_has_a_reason(placed):
    dataset, found, skipped = placed
    for kind in special.SPECIAL_TYPES:
        assert found[kind], (kind, skipped[kind])
        assert len(found[kind]) + sum(skipped[kind].values()) == len(dataset.scenarios), kind
        assert all(isinstance(why, str) and why for why in skipped[kind])


def test_obstacles_stand_on_the_experts_path_at_their_station(placed):
    dataset, found, _ = placed
    for kind, items in found.items():
        for item in items:
            scene, expert = _scene_and_expert(dataset, item)
            assert expert.length >= item.station_m + special.PASS_MARGIN_M, kind
            first = (item.stopped_vehicles or item.cones)[0][:2] if kind != "jaywalking_pedestrian" else None
            if first is not None:  # interPlan's ego_sorts_*: the obstacle's progress along the expert's path
                s = expert.line.project(shapely.Point(*first))
                assert abs(s - item.station_m) < 2.5, (kind, s, item.station_m)
                for xy in [v[:2] for v in item.stopped_vehicles] + list(item.cones):
                    assert _lane_at(scene, xy), (kind, xy)  # on a lane, not in a junction


def test_each_type_blocks_the_lane_as_interplan_means_it(placed):
    dataset, found, _ = placed
    for item in found["nudge_around_parked_vehicle"]:
        scene, _ = _scene_and_expert(dataset, item)
        (x, y, _), = item.stopped_vehicles
        (lane,) = _lane_at(scene, (x, y))
        assert lane.right_neighbor is None  # parked at the kerb
        assert -1.5 < _lateral(lane, (x, y)) < -0.5  # inside the right edge, leaving less than a car's width
    for item in found["overtake_parked_vehicle"]:
        scene, _ = _scene_and_expert(dataset, item)
        (x, y, _), = item.stopped_vehicles
        (lane,) = _lane_at(scene, (x, y))
        assert lane.left_neighbor is None and abs(_lateral(lane, (x, y))) < 0.2  # mid-lane, oncoming lane beside
    for item in found["avoid_crashed_cars"]:
        scene, _ = _scene_and_expert(dataset, item)
        (a, b) = item.stopped_vehicles
        assert np.hypot(a[0] - b[0], a[1] - b[1]) == pytest.approx(special.CRASH_GAP_M, abs=0.8)
        lane = _lane_at(scene, a[:2])[0]
        assert lane.left_neighbor is not None or lane.right_neighbor is not None  # a lane to pass in
    for item in found["approaching_construction_zone"]:
        scene, _ = _scene_and_expert(dataset, item)
        lane = _lane_at(scene, item.cones[0])[0]
        free = 1.0 if lane.left_neighbor is not None else -1.0
        lateral = [free * _lateral(lane, c) for c in item.cones]
        assert lateral[0] < -1.0 and lateral[-1] > 1.0  # tapers from the outer edge across to the free lane's side
        assert np.all(np.diff(lateral) > -1e-3)
    for item in found["jaywalking_pedestrian"]:
        scene, expert = _scene_and_expert(dataset, item)
        (x0, y0, x1, y1), = item.pedestrians
        walk = shapely.LineString([(x0, y0), (x1, y1)])
        assert walk.intersects(expert.line)  # crosses the expert's path
        assert expert.line.project(shapely.Point(x1, y1)) > 50.0  # met after interPlan's 50 m activation
        assert not any(shapely.Polygon(c).distance(walk.centroid) < special.CROSSWALK_CLEAR_M
                       for c in scene.map.crosswalks if len(c) >= 3)


def test_the_filter_names_each_special_scenario_by_its_details_entry(synthetic_tiny, tmp_path):
    result = suite.write_filter(synthetic_tiny, synthetic_tiny / "maps", SPLIT, tmp_path, per_category=2,
                                categories=list(suite.SPECIAL))
    content = yaml.safe_load(open(result["path"]))
    details = content["modifications"]["modification_details_dictionary"]
    assert sorted(content["scenario_tokens"]) == sorted(t for ts in result["tokens"].values() for t in ts)
    for category, tokens in result["tokens"].items():
        assert len(tokens) == 2
        for token in tokens:
            m = re.match(r"^([0-9a-f]{16})-s(\d+)$", token)
            assert m, token
            entry = details[m.group(1)]["special_scenario"][m.group(2)]
            assert entry["type"] == category  # interPlan reads the scenario type from the entry
            assert set(entry) - {"type"} <= {"stopped_vehicle", "cones", "pedestrian"}
            for p in entry.get("pedestrian", []):
                assert len(p) == 5 and p[4] is None  # x0, y0, x1, y1, activation step (interPlan decides)
    every = [t for ts in result["tokens"].values() for t in ts]
    assert len(set(every)) == len(every)  # a base scenario used twice gets two entries


def test_categories_take_fresh_base_scenarios_while_there_are_enough():
    def item(kind, log, t):
        ref = type("R", (), {"log_name": log, "timestamp_us": t, "token": f"{log}{t}"})()
        return special.SpecialScenario(ref=ref, kind=kind, station_m=35.0, stopped_vehicles=((0.0, 0.0, 0.0),))

    pools = {"nudge_around_parked_vehicle": [item("n", "a", 1), item("n", "b", 1), item("n", "a", 2)],
             "overtake_parked_vehicle": [item("o", "a", 1), item("o", "c", 1)],
             "avoid_crashed_cars": [item("c", "a", 1)]}
    picked = suite.suite([], list(pools), 2, pools)
    tokens = {k: [c.ref.token for c in v] for k, v in picked.items()}
    assert tokens == {"nudge_around_parked_vehicle": ["a1", "b1"], "overtake_parked_vehicle": ["c1", "a1"],
                      "avoid_crashed_cars": ["a1"]}  # fresh first, then topped up with used ones
    names, entries = suite.tokens_of(picked)
    assert names["avoid_crashed_cars"] == ["a1-s2"] and set(entries["a1"]) == {"0", "1", "2"}


def test_an_unknown_type_is_refused():
    with pytest.raises(ValueError, match="unknown interPlan special scenario type"):
        special.place("flying_car", None, None, None)


def test_the_modified_scene_holds_just_the_obstacles(placed, tmp_path):
    from rapid_planner.data.scene import AgentType, StaticObjectType
    from rapid_planner.viz import save_scene_grid_png

    dataset, found, _ = placed
    scenes = []
    for kind in special.SPECIAL_TYPES:
        item = found[kind][0]
        scene = dataset.builder(item.ref, (0,)).build(0)
        mod = special.modified_scene(scene, item)
        vehicles = [i for i, t in enumerate(mod.agents.types) if t == AgentType.VEHICLE]
        assert len(vehicles) == len(item.stopped_vehicles)
        assert [t for t in mod.agents.types if t == AgentType.PEDESTRIAN] == [AgentType.PEDESTRIAN] * len(item.pedestrians)
        assert mod.agents.valid.all() and not mod.agents.velocity.any()  # standing over the whole history
        assert mod.agents.valid.shape[1] == len(scene.ego.timestamps_us)
        for i, (x, y, h) in zip(vehicles, item.stopped_vehicles):
            np.testing.assert_allclose(mod.agents.pose[i, -1], (x, y, h))
        assert len(mod.static_objects) == len(item.cones)
        assert set(mod.static_objects.types.tolist()) <= {int(StaticObjectType.TRAFFIC_CONE)}
        assert mod.ego is scene.ego and mod.map is scene.map  # the rest of the frame is the log's
        scenes.append(mod)
    path = save_scene_grid_png(tmp_path / "special.png", scenes, list(special.SPECIAL_TYPES), radius=75.0)
    assert path.stat().st_size > 10_000
    with pytest.raises(ValueError, match="as many"):
        save_scene_grid_png(tmp_path / "bad.png", scenes, ["one"])
