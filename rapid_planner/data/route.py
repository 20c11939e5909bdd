"""Route roadblock correction, as the official DiffusionPlanner features apply it at every planning step.

The scene's route (roadblock / roadblock-connector ids) can start behind or beside the ego, skip blocks, or loop.
DiffusionPlanner (after tuplan_garage's PDM) repairs it against the current ego pose before building route lanes:

1. find the block the ego is on: blocks whose polygon intersects the ±1 m square around the rear axle (roadblocks,
   then roadblock connectors, each in layer order; if none, the nearest of each layer); a block qualifies when one of
   its lanes has a baseline vertex within 3 m and π/4 of heading of the ego; on-route qualifiers are preferred, then
   other qualifiers, then the block with the smallest vertex distance;
2. if that block is off the route: breadth-first search backwards (depth 15) from the first route block to any
   candidate and prepend the path; failing that, search forwards (depth 30) from the ego block to one of the first
   three route blocks and replace the route head up to it with the path;
3. where consecutive route blocks are not linked, insert the blocks of a forward search (depth 30) between them;
4. cut the route before the first roadblock connector whose polygon overlaps (area > 1 m²) an earlier one (a loop).

The searches are reproduced exactly (no visited set, parents keyed by id and depth, the last pushed block as the end
when nothing is found), so the result equals the official function's. Ids of the input route that are neither a
roadblock nor a roadblock connector raise `NuPlanDataError` (the official code fails on them with an AttributeError).
"""
from __future__ import annotations

from collections import deque
from typing import Callable, Dict, Iterable, List, Optional, Sequence, Tuple, Union

import numpy as np
import shapely
from shapely import STRtree

from rapid_planner.data.errors import NuPlanDataError
from rapid_planner.data.nuplan_map import ROADBLOCK_CONNECTORS, ROADBLOCKS, VectorMap
from rapid_planner.geometry.angles import wrap_angle
from rapid_planner.geometry.polylines import vertex_headings

HEADING_ERROR_THRESH = np.pi / 4  # [rad] max heading error of a lane vertex to count as "ego is on this block"
DISPLACEMENT_ERROR_THRESH = 3.0  # [m] max distance of a lane vertex to count as "ego is on this block"
CANDIDATE_RADIUS = 1.0  # [m] half size of the square the ego block candidates must intersect
LOOP_AREA_THRESH = 1.0  # [m²] overlap of two roadblock-connector polygons that marks a route loop


def ego_block_candidates(vector_map: VectorMap, ego_pose: Sequence[float],
                         route_ids: Sequence[str]) -> Tuple[str, List[str]]:
    """Step 1: (most promising block id, candidate block ids) for the ego rear-axle pose (x, y, heading)."""
    x, y, heading = float(ego_pose[0]), float(ego_pose[1]), float(ego_pose[2])
    candidates = (vector_map.box_query(ROADBLOCKS, x, y, CANDIDATE_RADIUS)
                  + vector_map.box_query(ROADBLOCK_CONNECTORS, x, y, CANDIDATE_RADIUS))
    if not candidates:
        for layer in (ROADBLOCKS, ROADBLOCK_CONNECTORS):
            block_id, _ = vector_map.nearest(layer, x, y)
            if block_id is not None:
                candidates.append(block_id)
    route_set = set(route_ids)
    on_route, on_route_errors, others, other_errors, block_errors = [], [], [], [], []
    for block_id in candidates:
        best_displacement, is_connector = np.inf, vector_map.is_roadblock_connector(block_id)
        for lane_id in vector_map.block_interior(block_id):
            points = vector_map.baseline(lane_id, is_connector)
            distances = np.sqrt(((points - np.array([x, y])[None]) ** 2.0).sum(axis=-1))
            nearest = int(np.argmin(distances))
            heading_error = abs(float(wrap_angle(vertex_headings(points)[nearest] - heading)))
            displacement = float(distances[nearest])
            best_displacement = min(best_displacement, displacement)
            if heading_error < HEADING_ERROR_THRESH and displacement < DISPLACEMENT_ERROR_THRESH:
                if block_id in route_set:
                    on_route.append(block_id)
                    on_route_errors.append(displacement)
                else:
                    others.append(block_id)
                    other_errors.append(displacement)
        block_errors.append(best_displacement)
    if on_route:
        return on_route[int(np.argmin(on_route_errors))], on_route
    if others:
        return others[int(np.argmin(other_errors))], others
    if not candidates:
        raise NuPlanDataError(vector_map.path, "map has no roadblocks to locate the ego on")
    return candidates[int(np.argmin(block_errors))], candidates


def graph_search(start: str, neighbors: Callable[[str], Iterable[str]], is_target: Callable[[str, int], bool],
                 max_depth: int) -> Tuple[List[str], bool]:
    """The devkit's iterative breadth-first search (no visited set; parents keyed by node and depth; the last pushed
    node is the end when no target is reached): (path from `start` to the end, found). Depth 1 is `start`."""
    queue: deque = deque([start, None])
    parent: Dict[Tuple[str, int], Optional[str]] = {(start, 1): None}
    end_id, end_depth, depth, found = start, 1, 1, False
    while queue:
        current = queue.popleft()
        if depth > max_depth:
            break
        if current is None:
            depth += 1
            queue.append(None)
            if queue[0] is None:
                break
            continue
        if is_target(current, depth):
            end_id, end_depth, found = current, depth, True
            break
        for neighbor in neighbors(current):
            queue.append(neighbor)
            parent[(neighbor, depth + 1)] = current
            end_id, end_depth = neighbor, depth + 1
    path = [end_id]
    node, node_depth = end_id, end_depth
    while parent[(node, node_depth)] is not None:
        node = parent[(node, node_depth)]  # type: ignore[assignment]
        path.append(node)
        node_depth -= 1
    return path[::-1], found


def breadth_first_search(vector_map: VectorMap, start_id: str, targets: Union[str, Sequence[str]], max_depth: int,
                         forward: bool = True) -> Tuple[List[str], bool]:
    """BFS over the roadblock graph: (path of block ids in driving order when forward, found)."""
    targets = [targets] if isinstance(targets, str) else list(targets)
    path, found = graph_search(start_id, vector_map.block_outgoing if forward else vector_map.block_incoming,
                               lambda block_id, depth: block_id in targets, max_depth)
    return (path if forward else path[::-1]), found


def lane_roadblock(vector_map: VectorMap, lane_id: str) -> str:
    """The roadblock (lane group) of a lane, or the roadblock connector of a lane connector ("" when unknown)."""
    return vector_map.lane_roadblock.get(lane_id) or vector_map.connector_roadblock.get(lane_id, "")


def lane_outgoing(vector_map: VectorMap, lane_id: str) -> List[str]:
    """The lane connectors leaving a lane, or the lane a lane connector enters."""
    if lane_id in vector_map.lane_successors:
        return list(vector_map.lane_successors[lane_id])
    entry = vector_map.connector_entry.get(lane_id)
    return [entry] if entry else []


def lane_route_bfs(vector_map: VectorMap, start: str, candidates: Sequence[str], target_block: str,
                   target_depth: int) -> Tuple[List[str], bool]:
    """BFS over the lanes / connectors `candidates` from `start` to a lane of `target_block` at exactly
    `target_depth` (devkit `BreadthFirstSearch.search` of the IDM planner): (lane path, found)."""
    candidate_set = set(candidates)
    return graph_search(start, lambda lane: [n for n in lane_outgoing(vector_map, lane) if n in candidate_set],
                        lambda lane, depth: lane_roadblock(vector_map, lane) == target_block and depth == target_depth,
                        target_depth)


def remove_route_loops(vector_map: VectorMap, route_ids: List[str]) -> List[str]:
    """Step 4: cut the route before the first roadblock connector overlapping an earlier one by > 1 m²."""
    seen: List = []
    for index, block_id in enumerate(route_ids):
        if not vector_map.is_roadblock_connector(block_id):
            continue
        polygon = vector_map.block_polygon(block_id)
        if seen:
            tree = STRtree(seen)
            for row in tree.query(polygon):
                if shapely.intersection(seen[int(row)], polygon).area > LOOP_AREA_THRESH:
                    return route_ids[:index]
        seen.append(polygon)
    return route_ids


def correct_route(vector_map: VectorMap, ego_pose: Sequence[float], route_roadblock_ids: Sequence[str],
                  search_depth_backward: int = 15, search_depth_forward: int = 30) -> List[str]:
    """The corrected route (block ids in driving order) for the ego rear-axle pose (x, y, heading)."""
    route_ids = list(dict.fromkeys(route_roadblock_ids))
    unknown = [block for block in route_ids if not vector_map.has_roadblock(block)]
    if unknown:
        raise NuPlanDataError(vector_map.path, f"route roadblock id(s) {', '.join(unknown)} are neither roadblocks "
                                               "nor roadblock connectors of this map")
    if not route_ids:
        return []
    start_id, start_candidates = ego_block_candidates(vector_map, ego_pose, route_ids)

    # Fix 1: the ego starts off-route
    if start_id not in route_ids:
        path, found = breadth_first_search(vector_map, route_ids[0], start_candidates, search_depth_backward,
                                           forward=False)
        if found:
            route_ids[:0] = path[:-1]
        else:
            path, found = breadth_first_search(vector_map, start_id, route_ids[:3], search_depth_forward)
            if found:
                end_index = route_ids.index(path[-1])
                route_ids = path + route_ids[end_index + 1:]

    # Fix 2: link consecutive blocks that are not connected
    insertions: Dict[int, List[str]] = {}
    for i in range(len(route_ids) - 1):
        if route_ids[i] in vector_map.block_incoming(route_ids[i + 1]):
            continue
        path, found = breadth_first_search(vector_map, route_ids[i], route_ids[i + 1], search_depth_forward)
        if found and len(path) >= 3:
            insertions[i] = path[1:-1]
    offset = 1
    for i, path in insertions.items():
        route_ids[i + offset:i + offset] = path
        offset += len(path)

    # Fix 3: cut loops
    return remove_route_loops(vector_map, route_ids)


def route_at_pose(vector_map: VectorMap, ego_pose: Sequence[float], route_roadblock_ids: Sequence[str],
                  correct: bool = True, search_depth_backward: int = 15, search_depth_forward: int = 30
                  ) -> List[str]:
    """The route a planner sees at `ego_pose`: `correct_route` when `correct`, else the route as given."""
    if not correct:
        return list(route_roadblock_ids)
    return correct_route(vector_map, ego_pose, route_roadblock_ids, search_depth_backward, search_depth_forward)
