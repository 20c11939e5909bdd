"""The route, mission goal and expert of an interPlan goal scenario (interPlan `mh0797/interPlan`, commit a85024a).

A lane-change token `<base>-d<density>g<l|r|s>o<behaviour>` carries a goal command, and the filter's
`modification_details_dictionary[<base>]["goal"][<command>]` the goal's location ("x, y"). interPlan's
`NuPlanModifiedScenario` then replaces three things of the base scenario, which this module computes on our map:

- **Route plan** (`_infer_route_plan_from_goal_location`): the goal lane is the lane containing the location (else the
  lane connectors containing it, else the nearest lane). A lane-level breadth-first search (`BreadthFirstSearch` of
  `breadth_first_search_lane_goal.py`) runs from every lane of the ego's starting roadblock over the lanes of every
  roadblock and roadblock connector whose geometry meets the 600 m square around the ego. The first start lane that
  reaches the goal lane itself wins; otherwise the last one that reaches the goal's roadblock (a lane change there).
  The route's roadblock ids are the plan's roadblocks in order, each once.
- **Mission goal**: the pose on the plan's last lane nearest to the goal location.
- **Expert** (`modified_expert_trajectory`, `get_ego_state_at_iteration`): the plan's baselines end to end as
  centre poses; the first one starts where a 0.1 mm circle around the ego's projection onto it cuts it. At iteration
  i > 0 the expert is vertex `int(P / N · i)` of those P poses (N iterations); at iteration 0 it is the log's ego.
  Every metric that reads the expert reads this (nuPlan's progress along the expert route included).

**The end of a simulation** (`InterplanSimulation.goal_reached`, every interPlan scenario): the run stops after the
iteration at which the ego's centre, projected onto the modified expert trajectory, lies beyond the mission goal's
projection less 0.1 m (`GoalCheck`). Without a goal modification that trajectory is built the same way from the lanes
the log's expert drove (the first object of each entry of its simplified route), and the mission goal is the
expert's last pose.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import shapely
import shapely.ops

from rapid_planner.data.nuplan_map import LANE_CONNECTORS, LANES, ROADBLOCK_CONNECTORS, ROADBLOCKS, VectorMap
from rapid_planner.dynamics.vehicle import VehicleParameters
from rapid_planner.geometry.polylines import vertex_headings
from rapid_planner.sim.agents import nearest_pose_on, segments_containing, starting_segment
from rapid_planner.sim.metrics import MapQueries, driven_route, ego_centers, simplified_route

PROXIMAL_RADIUS_M = 300.0  # [m] half side of the square whose roadblocks the search may use (interPlan's)
CUT_RADIUS_M = 1e-4  # [m] radius of the circle that cuts the first baseline at the ego (interPlan's buffer)
GOAL_MARGIN_M = 0.1  # [m] the run ends this far before the mission goal's projection (interPlan's)


@dataclass(frozen=True)
class GoalRoute:
    """What a goal modification gives a scenario."""

    lanes: Tuple[str, ...]  # the route plan: lane / lane-connector ids from the ego's roadblock to the goal lane
    roadblock_ids: Tuple[str, ...]  # the plan's roadblocks (and roadblock connectors), in order, each once
    mission_goal: np.ndarray  # [3] pose on the last lane's baseline nearest to the goal location
    expert_path: np.ndarray  # [P, 3] centre poses along the plan (the modified expert trajectory)


def route_objects(vm: VectorMap, x: float, y: float) -> List[str]:
    """devkit `get_current_route_objects`: the lane containing the point, else the lane connectors containing it."""
    return segments_containing(vm, x, y, LANES)[:1] or segments_containing(vm, x, y, LANE_CONNECTORS)


def _lane_index(vm: VectorMap, lane_id: str) -> Optional[int]:
    """A lane's `lane_index` (0 = leftmost); None for a lane connector."""
    table = vm.layers[LANES]
    if lane_id not in table.index:
        return None
    return int(table.column("lane_index")[table.index[lane_id]])


def lane_search(vm: VectorMap, start: str, target: str, candidates: set, max_depth: int) \
        -> Tuple[List[str], bool, bool]:
    """interPlan's `BreadthFirstSearch(start, candidates).search(target, max_depth)`: (path of lane ids, found,
    found only by a lane change in the target's roadblock). Unsuccessful, the path ends at the last edge queued."""
    queue: deque = deque([start, None])
    parent: Dict[Tuple[str, int], Optional[str]] = {(start, 1): None}
    end, end_depth, depth = start, 1, 1
    found = lane_change = False
    closest = 10000
    target_block = vm.lane(target).roadblock_id
    target_index = _lane_index(vm, target)
    while queue:
        edge = queue.popleft()
        if depth > max_depth:
            break
        if edge is None:
            depth += 1
            queue.append(None)
            if queue[0] is None:
                break
            continue
        if edge == target:
            end, end_depth, found, lane_change = edge, depth, True, False
            break
        if vm.lane(edge).roadblock_id == target_block and target_index is not None:
            distance = abs(target_index - (_lane_index(vm, edge) or 0))
            if distance < closest:
                closest = distance
                parent[(target, depth)] = parent[(edge, depth)]
                end, end_depth, found, lane_change = target, depth, True, True
        for nxt in vm.lane(edge).successors:
            if nxt in candidates:
                queue.append(nxt)
                parent[(nxt, depth + 1)] = edge
                end, end_depth = nxt, depth + 1
    path = [end]
    while parent[(end, end_depth)] is not None:
        end = parent[(end, end_depth)]
        end_depth -= 1
        path.append(end)
    return path[::-1], found, lane_change


def goal_lane(vm: VectorMap, goal_xy: Sequence[float]) -> str:
    """The lane of a goal location: the route object containing it, else the nearest lane."""
    found = route_objects(vm, float(goal_xy[0]), float(goal_xy[1]))
    if len(found) > 1:
        raise ValueError(f"goal {tuple(goal_xy)} lies in {len(found)} lane connectors; interPlan needs one lane")
    if found:
        return found[0]
    nearest, _ = vm.nearest(LANES, float(goal_xy[0]), float(goal_xy[1]))
    return nearest


def goal_route(vm: VectorMap, ego_center: np.ndarray, goal_xy: Sequence[float], token: str = "",
               vehicle: VehicleParameters = VehicleParameters()) -> GoalRoute:
    """The route plan, mission goal and expert path of a goal at `goal_xy` for an ego whose box centre pose at
    iteration 0 is `ego_center` [3] (module docstring). A ValueError names the scenario when interPlan's asserts
    would fail (goal too far, no path)."""
    ego_center = np.asarray(ego_center, np.float64)
    segment, _ = starting_segment(vm, ego_center, (vehicle.length, vehicle.width))
    if segment is None:
        raise ValueError(f"scenario {token}: the ego starts on no lane or lane connector")
    start_block = vm.lane(segment).roadblock_id
    target = goal_lane(vm, goal_xy)
    x, y = float(ego_center[0]), float(ego_center[1])
    blocks = vm.box_query(ROADBLOCKS, x, y, PROXIMAL_RADIUS_M) + vm.box_query(ROADBLOCK_CONNECTORS, x, y,
                                                                              PROXIMAL_RADIUS_M)
    candidates = {lane for block in blocks for lane in vm.block_interior(block)}
    if target not in candidates:
        raise ValueError(f"scenario {token}: goal {tuple(goal_xy)} is too far away (lane {target})")
    plan: Optional[List[str]] = None
    found = False
    for start in vm.block_interior(start_block):
        path, found, lane_change = lane_search(vm, start, target, candidates, len(blocks))
        if found and not lane_change:
            plan = path
            break
        if found:
            plan = path
    else:
        plan = plan or path
    if not found:
        raise ValueError(f"scenario {token}: no path to the goal {tuple(goal_xy)}")
    roadblocks = tuple(dict.fromkeys(vm.lane(lane).roadblock_id for lane in plan))
    last = vm.lane(plan[-1]).centerline
    mission_goal, _ = nearest_pose_on(last, np.asarray(goal_xy, np.float64))
    return GoalRoute(tuple(plan), roadblocks, mission_goal, expert_path(vm, plan, ego_center))


def expert_path(vm: VectorMap, plan: Sequence[str], ego_center: np.ndarray) -> np.ndarray:
    """[P, 3] interPlan's modified expert trajectory: the plan's baselines as poses, the first cut at the ego."""
    pieces = []
    for k, lane in enumerate(plan):
        line = np.asarray(vm.lane(lane).centerline, np.float64)
        if k == 0:
            on, _ = nearest_pose_on(line, ego_center)
            cut = shapely.Point(float(on[0]), float(on[1])).buffer(CUT_RADIUS_M)
            rest = shapely.ops.split(shapely.LineString(line), cut).geoms[-1]
            line = np.asarray(rest.coords, np.float64)[:, :2]
        pieces.append(np.column_stack([line, vertex_headings(line)]))
    return np.concatenate(pieces)


def expert_centers(path: np.ndarray, num_iterations: int, initial_center: np.ndarray) -> np.ndarray:
    """[N, 3] the expert's centre pose at each iteration: the log's at 0, vertex `int(P / N · i)` of `path` after."""
    index = (len(path) / num_iterations * np.arange(num_iterations)).astype(np.int64)
    out = np.asarray(path, np.float64)[index].copy()
    out[0] = initial_center
    return out


def expert_lane_sequence(vm: VectorMap, expert_rear_axle: np.ndarray, queries: Optional[MapQueries] = None,
                         vehicle: VehicleParameters = VehicleParameters()) -> List[str]:
    """interPlan's `expert_route_lane_sequence` without a goal: the first lane / connector of each entry of the
    simplified route the log's expert drove (`expert_rear_axle` [N, 3], every iteration)."""
    queries = queries or MapQueries(vm)
    route = driven_route(queries, ego_centers(np.asarray(expert_rear_axle, np.float64), vehicle)[:, :2])
    return [objs[0][1] for objs in simplified_route(route)]


class GoalCheck:
    """interPlan's `goal_reached`: the ego's centre projected onto the modified expert trajectory lies beyond the
    mission goal's projection less `GOAL_MARGIN_M`."""

    def __init__(self, path: np.ndarray, goal_xy: Sequence[float]) -> None:
        self.line = shapely.LineString(np.asarray(path, np.float64)[:, :2])
        self.goal_along = float(self.line.project(shapely.Point(float(goal_xy[0]), float(goal_xy[1]))))

    def reached(self, ego_center: Sequence[float]) -> bool:
        along = float(self.line.project(shapely.Point(float(ego_center[0]), float(ego_center[1]))))
        return along > self.goal_along - GOAL_MARGIN_M


__all__ = ["GoalRoute", "GoalCheck", "expert_lane_sequence", "route_objects", "goal_route", "goal_lane", "lane_search",
           "expert_path", "expert_centers"]
