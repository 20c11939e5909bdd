"""interPlan's scenario metrics and score, on our `ScenarioResult` (interPlan `mh0797/interPlan`, commit a85024a).

interPlan's runner scores each scenario with nuPlan's metrics (ours: `sim/metrics.py`) and two of its own, then
aggregates them with its weighted average (`InterplanWeightedAverageMetricAggregator`,
`benchmark_weighted_average.yaml`):

- `ego_sorts_<obstacle>` (special scenarios; 0 / 1): ego's progress ratio along the expert route
  (`ego_progress_along_expert_route`) ≥ the furthest obstacle's projection on the expert's centre path over the
  whole scenario, divided by that path's length. The obstacles are the stopped vehicles, the cones, or the end
  points of the jaywalkers' walks.
- `lane_changes_to_goal` (every scenario): lane changes still needed at the end to reach the expert's last lane in
  the last roadblock both drove, against those needed at the start. The score is 1 if none are needed at either end,
  0.5 if none were needed at the start but some are at the end, and otherwise 1 − end / start (at least 0).
  A start count the lane search cannot find scores 0.2607, interPlan's constant.
- **Scenario score** (`scenario_score`): Π multiplier metrics × the weighted mean of every other metric column the
  scenario has (weights below, default 1). The multipliers are NC, DAC, MP and DDC for most types. The four obstacle
  types have NC, DAC, MP and their `ego_sorts_*`, so DDC counts in the mean there. The jaywalker type has NC, DAC,
  MP, DDC and `ego_sorts_jaywalking_pedestrian`.
- **Suite score** (`suite_score`): the mean over scenario types of each type's mean score, weighted by its number of
  scenarios (all type weights are 1), × 100 in interPlan's tables.
"""
from __future__ import annotations

from typing import Dict, List, Mapping, Optional, Sequence

import numpy as np
import shapely

from rapid_planner.data.interplan_special import SpecialScenario
from rapid_planner.data.nuplan_map import VectorMap
from rapid_planner.sim.metrics import Key, MapQueries, ScenarioMetrics, driven_route, ego_centers, simplified_route

# the score columns of a scenario row in interPlan's aggregator (nuPlan's names), with their weights in the mean
METRIC_WEIGHTS = {"ego_progress_along_expert_route": 5.0, "time_to_collision_within_bound": 5.0,
                  "lane_changes_to_goal": 4.0, "speed_limit_compliance": 4.0, "ego_is_comfortable": 2.0}
DEFAULT_WEIGHT = 1.0  # any other score column
NUPLAN_COLUMNS = ("no_ego_at_fault_collisions", "drivable_area_compliance", "ego_is_making_progress",
                  "driving_direction_compliance", "ego_progress_along_expert_route", "time_to_collision_within_bound",
                  "speed_limit_compliance", "ego_is_comfortable")  # the nuPlan metrics interPlan's rows carry a score of
_BASE_MULTIPLIERS = ("no_ego_at_fault_collisions", "drivable_area_compliance", "ego_is_making_progress")
SORTS_METRIC = {"approaching_construction_zone": "ego_sorts_construction_zone",
                "avoid_crashed_cars": "ego_sorts_stopped_vehicle",
                "nudge_around_parked_vehicle": "ego_sorts_stopped_vehicle",
                "overtake_parked_vehicle": "ego_sorts_stopped_vehicle",
                "jaywalking_pedestrian": "ego_sorts_jaywalking_pedestrian"}  # interPlan's metric per special type
UNKNOWN_START_SCORE = 0.2607  # interPlan's lane_changes_to_goal score when the start count is not found


def multiplier_metrics(scenario_type: str) -> tuple:
    """The metrics interPlan multiplies for a scenario type (`multiple_metrics` of its aggregator)."""
    if scenario_type == "jaywalking_pedestrian":
        return _BASE_MULTIPLIERS + ("driving_direction_compliance", SORTS_METRIC[scenario_type])
    if scenario_type in SORTS_METRIC:
        return _BASE_MULTIPLIERS + (SORTS_METRIC[scenario_type],)
    return _BASE_MULTIPLIERS + ("driving_direction_compliance",)


def scenario_score(scenario_type: str, columns: Mapping[str, Optional[float]]) -> float:
    """interPlan's score of one scenario from its metric columns (None columns are left out)."""
    multipliers = multiplier_metrics(scenario_type)
    factor, total, weights = 1.0, 0.0, 0.0
    for name, value in columns.items():
        if value is None:
            continue
        if name in multipliers:
            factor *= float(value)
        else:
            weight = METRIC_WEIGHTS.get(name, DEFAULT_WEIGHT)
            total += weight * float(value)
            weights += weight
    return factor * (total / weights if weights else 0.0)


def suite_score(rows: Sequence[Mapping[str, object]]) -> Dict[str, float]:
    """{scenario type: mean score, …, "final_score": the scenario-weighted mean over types} of scored rows (each with
    `scenario_type` and `score`), as interPlan's aggregator computes them."""
    by_type: Dict[str, List[float]] = {}
    for row in rows:
        by_type.setdefault(str(row["scenario_type"]), []).append(float(row["score"]))
    out = {t: float(np.mean(v)) for t, v in sorted(by_type.items())}
    n = sum(len(v) for v in by_type.values())
    out["final_score"] = float(sum(out[t] * len(v) for t, v in by_type.items()) / n) if n else float("nan")
    return out


# ------------------------------------------------------------------------------------------------ ego_sorts_*
def obstacle_points(item: SpecialScenario) -> np.ndarray:
    """[K, 2] the points `ego_sorts_*` projects: stopped vehicles, cones, or the jaywalkers' walk ends."""
    if item.kind == "jaywalking_pedestrian":
        return np.array([(p[2], p[3]) for p in item.pedestrians], np.float64).reshape(-1, 2)
    if item.kind == "approaching_construction_zone":
        return np.array(item.cones, np.float64).reshape(-1, 2)
    return np.array([(p[0], p[1]) for p in item.stopped_vehicles], np.float64).reshape(-1, 2)


def ego_sorts_obstacle(expert_rear_axle: np.ndarray, progress_ratio: float, item: SpecialScenario) -> float:
    """1.0 if the ego's progress ratio reaches the furthest obstacle's fraction of the expert's centre path."""
    path = shapely.LineString(ego_centers(np.asarray(expert_rear_axle, np.float64))[:, :2])
    points = obstacle_points(item)
    if not len(points):
        raise ValueError(f"special scenario {item.ref.token} ({item.kind}) has no obstacle")
    furthest = max(float(path.project(shapely.Point(*p))) for p in points) / path.length
    return float(progress_ratio >= furthest)


# ------------------------------------------------------------------------------------------------ lane_changes_to_goal
class _Lanes:
    """The lane graph queries of interPlan's `get_adjacent_lanes` / `get_number_of_lane_changes_to_goal`."""

    def __init__(self, vector_map: VectorMap, queries: MapQueries) -> None:
        self.map, self.queries = vector_map, queries

    def block(self, key: Key) -> str:
        return self.queries.roadblock(key)[0]

    def _neighbor(self, key: Key, side: str) -> Optional[Key]:
        if key[0] != "L":
            return None
        lane = self.map.lane(key[1])
        other = lane.left_neighbor if side == "left" else lane.right_neighbor
        return ("L", other) if other else None

    def _candidates(self, key: Key, side: str) -> List[Key]:
        found: List[Key] = []
        adjacent = self._neighbor(key, side)
        if adjacent is not None:
            found.append(adjacent)
        incoming = self.queries.incoming(key)
        previous = incoming + [n for n in (self._neighbor(k, side) for k in incoming) if n is not None]
        found += [o for p in previous for o in self.queries.outgoing(p)]
        return sorted({c for c in found if c[1] != key[1]})

    def adjacent(self, key: Key) -> tuple:
        """(left, right) neighbours: direct neighbours, or successors of the predecessors' neighbours, that end
        within 0.1 m of this lane's boundary."""
        lane = self.map.lane(key[1])
        out = []
        for side in ("left", "right"):
            candidates = self._candidates(key, side)
            if not candidates:
                out.append(None)
                continue
            end = lane.left_boundary[-1] if side == "left" else lane.right_boundary[-1]
            gaps = []
            for c in candidates:
                other = self.map.lane(c[1])
                p = other.right_boundary[-1] if side == "left" else other.left_boundary[-1]
                gaps.append(float(np.hypot(*(p - end))))
            out.append(None if min(gaps) > 0.1 else candidates[int(np.argmin(gaps))])
        return tuple(out)

    def changes_to(self, current: Key, goal: Key) -> Optional[int]:
        """Lane changes from `current` to `goal` within `current`'s roadblock (None: not reachable that way)."""
        if current[1] == goal[1]:
            return 0
        interior = self.map.block_interior(self.block(current))
        if goal[1] not in interior:
            return None
        seen = {goal[1]}
        queue = [(goal, 0)]
        while queue:
            lane, changes = queue.pop(0)
            seen.add(lane[1])
            for adj in self.adjacent(lane):
                if adj is not None and adj[1] == current[1]:
                    return changes + 1
                if adj is not None and adj[1] not in seen and adj[1] not in [q[0][1] for q in queue]:
                    queue.append((adj, changes + 1))
        return None


def lane_changes_to_goal(ego_rear_axle: np.ndarray, expert_rear_axle: np.ndarray, vector_map: VectorMap,
                         queries: Optional[MapQueries] = None) -> Optional[float]:
    """interPlan's `lane_changes_to_goal` score (module docstring) of a scenario without a goal modification: the
    expert is the log's ego over the history's iterations. None where interPlan's metric would fail (ego never on the
    expert's roadblocks, an empty route)."""
    queries = queries or MapQueries(vector_map)
    lanes = _Lanes(vector_map, queries)
    n = len(ego_rear_axle)
    expert_route = driven_route(queries, ego_centers(np.asarray(expert_rear_axle[:n], np.float64))[:, :2])
    ego_route = driven_route(queries, ego_centers(np.asarray(ego_rear_axle, np.float64))[:, :2])
    expert_simple = [objs[0] for objs in simplified_route(expert_route)]
    if not expert_simple or len(expert_route) < 2 or not expert_route[0] or not expert_route[1] or not ego_route[0]:
        return None
    expert_ids = {k[1] for k in expert_simple}
    ego_simple = [k for objs in simplified_route(ego_route) for k in objs if len(objs) == 1 or k[1] in expert_ids]
    if not ego_simple or ego_simple[0] != expert_simple[0]:
        ego_simple.insert(0, expert_simple[0])
    expert_blocks = [lanes.block(k) for k in expert_simple]
    ego_blocks = [lanes.block(k) for k in ego_simple]
    if ego_blocks[-1] != expert_blocks[-1]:
        last_expert = last_ego = None
        for i in range(len(expert_blocks) - 1, -1, -1):
            if expert_blocks[i] in ego_blocks:
                last_expert = expert_simple[i]
                j = max(j for j, b in enumerate(ego_blocks) if b == expert_blocks[i])
                last_ego = ego_simple[j]
                break
        if last_expert is None:
            return None
    else:
        last_expert, last_ego = expert_simple[-1], ego_simple[-1]
    offset = 1 if lanes.block(expert_route[0][0]) == lanes.block(expert_route[1][0]) else 0
    start = lanes.changes_to(ego_route[0][0], expert_route[offset][0]) if len(expert_simple) > 1 else 0
    end = lanes.changes_to(last_expert, last_ego)
    if start == 0:
        return 1.0 if end == 0 else 0.5
    if not start:
        return UNKNOWN_START_SCORE
    if end is None:
        return None
    return max(0.0, 1.0 - end / start)


# ------------------------------------------------------------------------------------------------ one scenario
def interplan_columns(result, metrics: ScenarioMetrics, vector_map: VectorMap, scenario_type: str,
                      item: Optional[SpecialScenario] = None,
                      queries: Optional[MapQueries] = None) -> Dict[str, Optional[float]]:
    """The score columns of interPlan's aggregator row for one simulated scenario, and its `score`."""
    columns: Dict[str, Optional[float]] = {name: float(getattr(metrics, name)) for name in NUPLAN_COLUMNS}
    columns["lane_changes_to_goal"] = lane_changes_to_goal(result.ego_states[:, :3], result.expert_rear_axle,
                                                           vector_map, queries)
    if scenario_type in SORTS_METRIC:
        if item is None:
            raise ValueError(f"a {scenario_type} scenario needs its SpecialScenario for {SORTS_METRIC[scenario_type]}")
        columns[SORTS_METRIC[scenario_type]] = ego_sorts_obstacle(result.expert_rear_axle,
                                                                  metrics.ego_progress_along_expert_route, item)
    columns["score"] = scenario_score(scenario_type, columns)
    return columns


__all__ = ["METRIC_WEIGHTS", "SORTS_METRIC", "multiplier_metrics", "scenario_score", "suite_score",
           "ego_sorts_obstacle", "lane_changes_to_goal", "interplan_columns", "obstacle_points"]
