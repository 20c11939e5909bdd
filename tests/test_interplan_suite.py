"""`rapid interplan-suite`: interPlan's scenario filter format written from the tiny synthetic dataset, lane-change
categories (goals on a neighbour lane of a later roadblock); the special categories are `test_interplan_special.py`."""
from __future__ import annotations

import re

import numpy as np
import pytest
import shapely
import yaml

from rapid_planner.data import interplan_suite as suite
from rapid_planner.data.scene_builder import NuPlanDataset
from rapid_planner.data.scenarios import ScenarioFilter

TOKEN = re.compile(r"^[0-9a-f]{16}-d[lmh]g[lr]o[cam]$")


@pytest.fixture(scope="module")
def written(synthetic_tiny, tmp_path_factory):
    out = tmp_path_factory.mktemp("interplan")
    result = suite.write_filter(synthetic_tiny, synthetic_tiny / "maps", "test", out, per_category=3,
                                categories=list(suite.DENSITIES))
    return synthetic_tiny, result, yaml.safe_load(open(result["path"]))


def test_the_filter_is_in_interplans_format(written):
    _, result, content = written
    assert content["_target_"] == suite.FILTER_TARGET
    tokens = content["scenario_tokens"]
    assert tokens and all(TOKEN.match(t) for t in tokens), tokens
    for category, letter in suite.DENSITIES.items():  # the density letter names the category
        assert all(t.split("-")[1][1] == letter for t in result["tokens"][category])
    details = content["modifications"]["modification_details_dictionary"]
    assert set(details) == {t.split("-")[0] for t in tokens}
    for t in tokens:
        base, mod = t.split("-")
        side = {"l": "left", "r": "right"}[mod[3]]
        goal = details[base]["goal"]
        assert goal[side] is not None and [k for k, v in goal.items() if v is not None] == [side]
        x, y = (float(v) for v in goal[side].split(","))
        assert np.isfinite([x, y]).all()


def test_every_goal_is_a_lane_change_into_a_later_roadblock(written):
    root, result, content = written
    dataset = NuPlanDataset(root, root / "maps", "test", ScenarioFilter(timestamp_threshold_s=15.0))
    details = content["modifications"]["modification_details_dictionary"]
    for base, d in details.items():
        scene = dataset.builder(base, (0,)).build(0)
        side, xy = next((k, v) for k, v in d["goal"].items() if v is not None)
        point = shapely.Point(*(float(v) for v in xy.split(",")))
        ego_lane = suite._ego_lane(scene)
        holding = [l for l in scene.map.lanes if not l.is_connector and l.polygon is not None
                   and shapely.Polygon(l.polygon).buffer(0.1).contains(point)]
        assert holding, base  # the goal lies on a lane
        assert all(l.roadblock_id != ego_lane.roadblock_id for l in holding), base  # in a later roadblock
        neighbour = ego_lane.left_neighbor if side == "left" else ego_lane.right_neighbor
        assert neighbour is not None, base
        lanes = {l.id: l for l in scene.map.lanes}
        assert lanes[neighbour].predecessors, base
        own = suite._reachable(lanes, ego_lane.id, depth=4)
        assert not any(l.id in own for l in holding), base  # the ego's own lane does not lead there


def test_unknown_categories_are_refused_before_anything_is_written(synthetic_tiny, tmp_path):
    with pytest.raises(ValueError, match="unknown interPlan categories"):
        suite.write_filter(synthetic_tiny, synthetic_tiny / "maps", "test", tmp_path, categories=["fast_lane"])
    with pytest.raises(ValueError, match="unknown interPlan categories"):
        suite.suite([], ["fast_lane"], 10)
    assert not (tmp_path / "scenario_filter").exists()


def test_scenarios_spread_over_logs_before_a_log_gives_a_second(written):
    _, result, _ = written
    candidates = [suite.LaneChangeGoal(ref=type("R", (), {"log_name": log, "timestamp_us": t, "token": f"{log}{t}"})(),
                                       side="left", goal_xy=(0.0, 0.0))
                  for log, t in (("b", 2), ("a", 1), ("a", 3), ("b", 1), ("c", 5))]
    picked = suite.spread_over_logs(candidates, 4)
    assert [(c.ref.log_name, c.ref.timestamp_us) for c in picked] == [("a", 1), ("b", 1), ("c", 5), ("a", 3)]
