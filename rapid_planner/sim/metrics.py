"""nuPlan's closed-loop metrics of one simulated scenario, and the closed-loop score (CLS), without the devkit.

    CLS = NC · DAC · MP · DDC · (5·EP + 5·TTC + 4·SLC + 2·C) / 16

(the devkit's `closed_loop_{reactive,nonreactive}_agents_weighted_average` aggregator over the metrics of
`simulation_closed_loop_*_agents.yaml`; metrics without a score — lane change, jerk, accelerations, yaw — carry no
weight). Semantics and thresholds follow nuplan-devkit v1.2.2 `planning/metrics/` (same history: the ego states of
iterations 0 … N−2 with that iteration's observation; the expert's poses of all N iterations):

- lane assignment (`route_extractor`): the lanes / lane connectors holding the ego centre at each step, carried over
  from the previous step when it still holds the point (or its single predecessor's successor does), and the same for
  each corner of the ego box; "in common or connected lanes" when the four corners share one, or rear and front
  corners lie in consecutive lanes;
- NC (`no_ego_at_fault_collisions`): the first overlap with each track is a collision; at fault when the track is
  stopped (objects always are; agents ≤ 0.05 m/s) or the ego's front bumper hits it, or a lateral hit while the ego is
  not in common / connected lanes, never when the ego is stopped (≤ 0.05 m/s) or is hit from behind (> 150°);
  score ∏ max(0, 1 − n / (thr + 1)) over VRUs (thr 0), vehicles (0), objects (1);
- DAC: 0 if a corner outside every lane, connector and drivable area is ≥ 0.3 m from them (the centre's lanes first);
- DDC: the worst progress against the lane direction over 1 s windows: < 2 m → 1, < 6 m → 0.5, else 0;
- EP / MP: progress along the expert's roadblock route; ratio min(1, max(ego, 2) / max(expert, 2)), 0 below −2 m;
  MP = ratio ≥ 0.2;
- TTC: constant-velocity projection every 0.1 s up to 3 s of the ego centre box and of the tracks ahead (< 30°, or
  not behind (≤ 150°) when the ego is between lanes or in an intersection) whose elongated boxes meet the ego's;
  0 at at-fault collisions; none when the ego is stopped (≤ 5e-3 m/s); score = every TTC > 0.95 s;
- SLC: 1 − Σ overspeed · dt / (2.23 · duration) over the steps in a lane with a speed limit (connectors: the highest
  limit of their neighbouring lanes);
- C: Savitzky–Golay accelerations (window 8) at the box centre, jerks (window 15 on those), yaw rate / acceleration
  (window 5) within |jerk| < 8.37, |lat| < 4.89, lon ∈ (−4.05, 2.40), |yaw acc| < 1.93, |lon jerk| < 4.13,
  |yaw rate| < 0.95.

Vectorised: point-in-polygon memberships of every ego centre and corner come from one bulk STRtree query per layer,
collisions and TTC projections are batched separating-axis tests (`rapid_planner.geometry.boxes`); only the
sequential lane-assignment bookkeeping loops over the ~150 steps.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Dict, List, Optional, Sequence, Set, Tuple

import numpy as np
import shapely
import torch

from rapid_planner.data.nuplan_map import (
    DRIVABLE_AREA_LAYERS, INTERSECTIONS, LANE_CONNECTOR_POLYGONS, LANES, ROADBLOCK_CONNECTORS,
    ROADBLOCKS, VectorMap)
from rapid_planner.dynamics.vehicle import EgoStateIndex as S
from rapid_planner.dynamics.vehicle import VehicleParameters
from rapid_planner.geometry.boxes import FRONT_LEFT, FRONT_RIGHT, box_corners, boxes_overlap, segment_overlaps_box
from rapid_planner.scoring.comfort import COMFORT_CHECKS, comfort_within_bounds
from rapid_planner.scoring.config import ComfortBounds, nuplan_comfort
from rapid_planner.sim.agents import BICYCLE, VEHICLE, VRU_TYPES, ObjectFrame

Key = Tuple[str, str]  # ("L", lane id) or ("C", lane-connector id)
MULTIPLIER_METRICS = ("no_ego_at_fault_collisions", "drivable_area_compliance", "ego_is_making_progress",
                      "driving_direction_compliance")
WEIGHTED_METRICS = {"ego_progress_along_expert_route": 5.0, "time_to_collision_within_bound": 5.0,
                    "speed_limit_compliance": 4.0, "ego_is_comfortable": 2.0}


@dataclass
class MetricsConfig:
    """Thresholds of nuPlan's closed-loop metrics (devkit `simulation_metric` configs)."""

    max_violation_threshold_vru: int = 0  # at-fault collisions allowed with pedestrians / bicycles
    max_violation_threshold_vehicle: int = 0  # … with vehicles
    max_violation_threshold_object: int = 1  # … with static objects
    collision_stopped_speed: float = 5e-2  # [m/s] ego / track at most this fast counts as stopped (collisions)
    drivable_area_max_violation: float = 0.3  # [m] tolerated distance of a corner outside the drivable area
    driving_direction_compliance_threshold: float = 2.0  # [m] oncoming progress below → 1
    driving_direction_violation_threshold: float = 6.0  # [m] oncoming progress below → 0.5, else 0
    driving_direction_horizon_s: float = 1.0  # [s] window of the oncoming progress
    score_progress_threshold: float = 2.0  # [m] progress floor of the ego / expert ratio
    min_progress_ratio: float = 0.2  # making progress: ratio at least this
    ttc_time_step: float = 0.1  # [s] TTC projection step
    ttc_horizon: float = 3.0  # [s] TTC projection horizon
    least_min_ttc: float = 0.95  # [s] TTC must stay above this
    ttc_stopped_speed: float = 5e-3  # [m/s] no TTC while the ego is this slow
    max_overspeed_value_threshold: float = 2.23  # [m/s] overspeed normaliser
    comfort: ComfortBounds = field(default_factory=nuplan_comfort)  # ego_is_comfortable bounds and SG windows
    ahead_angle_deg: float = 30.0  # is_agent_ahead tolerance
    behind_angle_deg: float = 150.0  # is_agent_behind tolerance


@dataclass
class ScenarioMetrics:
    """Per-scenario metric scores (the aggregator's columns) and the statistics behind them."""

    no_ego_at_fault_collisions: float  # NC
    drivable_area_compliance: float  # DAC
    ego_is_making_progress: float  # MP
    driving_direction_compliance: float  # DDC
    ego_progress_along_expert_route: float  # EP (ratio)
    time_to_collision_within_bound: float  # TTC
    speed_limit_compliance: float  # SLC
    ego_is_comfortable: float  # C
    score: float  # CLS of the scenario
    num_at_fault_collisions_vru: int = 0  # at-fault collisions with pedestrians / bicycles
    num_at_fault_collisions_vehicle: int = 0  # … with vehicles
    num_at_fault_collisions_object: int = 0  # … with static objects
    num_collisions: int = 0  # all collisions (at fault or not)
    first_at_fault_collision_step: int = -1  # history index of the first at-fault collision (−1: none)
    min_time_to_collision: float = float("inf")  # [s]
    ego_progress: float = 0.0  # [m] along the expert route
    expert_progress: float = 0.0  # [m]
    max_oncoming_progress: float = 0.0  # [m] worst progress against the lane direction over the window
    comfort: Dict[str, bool] = field(default_factory=dict)  # each comfort bound

    def as_dict(self) -> Dict[str, float]:
        out = asdict(self)
        comfort = out.pop("comfort")
        out.update({f"comfort_{k}": float(v) for k, v in comfort.items()})
        return out


def closed_loop_score(metrics: Dict[str, float]) -> float:
    """CLS of one scenario from its metric scores: Π multipliers × Σ wᵢ mᵢ / Σ wᵢ."""
    multiplier = float(np.prod([metrics[k] for k in MULTIPLIER_METRICS]))
    weighted = sum(w * metrics[k] for k, w in WEIGHTED_METRICS.items()) / sum(WEIGHTED_METRICS.values())
    return multiplier * weighted


# ------------------------------------------------------------------------------------------------ map queries
class MapQueries:
    """Lane / connector / roadblock / drivable-area lookups of a `VectorMap` in the devkit's terms, cached."""

    def __init__(self, vector_map: VectorMap) -> None:
        self.map = vector_map
        self.lanes = vector_map.layers[LANES]
        self.connector_polys = vector_map.layers[LANE_CONNECTOR_POLYGONS]
        conn_ids = vector_map.layers[LANE_CONNECTOR_POLYGONS].column("lane_connector_fid")
        self.connector_poly_ids = [str(int(v)) if v == v and v is not None else "" for v in conn_ids]
        drivable = [g for name in DRIVABLE_AREA_LAYERS for g in vector_map.layers[name].geometries]
        self.drivable = np.array(drivable, dtype=object)
        self.drivable_tree = shapely.STRtree(self.drivable) if len(self.drivable) else None
        self.intersections = vector_map.layers[INTERSECTIONS]
        self._baseline: Dict[Key, object] = {}

    # membership of many points -------------------------------------------------------------------------------
    def memberships(self, points: np.ndarray) -> Tuple[List[List[str]], List[List[str]]]:
        """For points [P, 2]: the lanes and the lane connectors whose polygon contains each (layer order)."""
        pts = shapely.points(points)
        lanes: List[List[str]] = [[] for _ in range(len(points))]
        conns: List[List[str]] = [[] for _ in range(len(points))]
        if len(self.lanes):
            p_i, g_i = self.lanes.tree.query(pts, predicate="within")
            for p, g in sorted(zip(p_i.tolist(), g_i.tolist())):
                lanes[p].append(self.lanes.ids[g])
        if len(self.connector_polys):
            p_i, g_i = self.connector_polys.tree.query(pts, predicate="within")
            for p, g in sorted(zip(p_i.tolist(), g_i.tolist())):
                conns[p].append(self.connector_poly_ids[g])
        return lanes, conns

    def in_layer(self, layer, points: np.ndarray) -> np.ndarray:
        """[P] bool, the point lies inside some polygon of `layer` (a `Layer` or the drivable area when None)."""
        pts = shapely.points(points)
        out = np.zeros(len(points), bool)
        tree = self.drivable_tree if layer is None else (layer.tree if len(layer) else None)
        if tree is not None and len(points):
            p_i, _ = tree.query(pts, predicate="within")
            out[p_i] = True
        return out

    def distance_to_drivable(self, point: np.ndarray) -> Optional[float]:
        if not len(self.drivable):
            return None
        return float(shapely.distance(self.drivable, shapely.Point(float(point[0]), float(point[1]))).min())

    # objects --------------------------------------------------------------------------------------------------
    def polygon(self, key: Key):
        kind, oid = key
        if kind == "L":
            return self.lanes.geometries[self.lanes.index[oid]]
        return self.connector_polys.geometries[self.map.connector_polygon_row[oid]]

    def outgoing(self, key: Key) -> List[Key]:
        return self._links(key, self.map.lane_successors, self.map.connector_entry)

    def incoming(self, key: Key) -> List[Key]:
        return self._links(key, self.map.lane_predecessors, self.map.connector_exit)

    @staticmethod
    def _links(key: Key, lane_links, connector_end) -> List[Key]:
        """A lane's connectors (`lane_links`), or a connector's lane at the end `connector_end`."""
        kind, oid = key
        if kind == "L":
            return [("C", c) for c in lane_links.get(oid, [])]
        lane = connector_end.get(oid)
        return [("L", lane)] if lane else []

    def baseline(self, key: Key):
        if key not in self._baseline:
            self._baseline[key] = shapely.LineString(self.map.baseline(key[1], key[0] == "C"))
        return self._baseline[key]

    def speed_limit(self, key: Key) -> Optional[float]:
        return self.map.lane(key[1]).speed_limit_mps

    def roadblock(self, key: Key) -> Tuple[str, object]:
        """(roadblock id, its polygon) of a lane (lane group) or connector (lane-group connector)."""
        if key[0] == "L":
            block = self.map.lane_roadblock[key[1]]
            layer = self.map.layers[ROADBLOCKS]
        else:
            block = self.map.connector_roadblock[key[1]]
            layer = self.map.layers[ROADBLOCK_CONNECTORS]
        return block, (layer.geometries[layer.index[block]] if block in layer.index else None)


class _PointSets:
    """Lane / connector membership of a sequence of points, and the devkit's `get_current_route_objects`."""

    def __init__(self, queries: MapQueries, points: np.ndarray) -> None:
        self.q, self.points = queries, points
        lanes, conns = queries.memberships(points) if len(points) else ([], [])
        self.sets: List[Set[Key]] = [{("L", i) for i in ln} | {("C", c) for c in cn} for ln, cn in zip(lanes, conns)]
        self.lanes, self.conns = lanes, conns

    def contains(self, index: int, key: Key) -> bool:
        return key in self.sets[index]

    def current(self, index: int) -> List[Key]:
        """The lane holding the point, else every connector holding it (devkit `get_current_route_objects`)."""
        if self.lanes[index]:
            return [("L", self.lanes[index][0])]
        return [("C", c) for c in self.conns[index]]

    def with_candidates(self, index: int, candidates: List[Key]) -> List[Key]:
        found = [c for c in candidates if self.contains(index, c)]
        if not found and len(candidates) == 1:
            found = [o for o in self.q.outgoing(candidates[0]) if self.contains(index, o)]
        return found


def driven_route(queries: MapQueries, points: np.ndarray) -> List[List[Key]]:
    """Lanes / connectors of each pose along a trajectory (devkit `get_route`)."""
    sets = _PointSets(queries, points)
    in_intersection = queries.in_layer(queries.intersections, points)
    route: List[List[Key]] = []
    current: List[Key] = []
    for i in range(len(points)):
        if current:
            current = sets.with_candidates(i, current)
        if not current:
            current = sets.current(i)
            if (i > 1 and route[-1] and route[-1][0][0] == "C"
                    and ((current and current[0][0] == "C") or (not current and in_intersection[i]))):
                point = shapely.Point(float(points[i, 0]), float(points[i, 1]))
                near = [o for o in route[-1] if queries.polygon(o).distance(point) < 5.0]
                if near:
                    current = near
        route.append(current)
    return _remove_extra_lane_connectors(queries, route)


def _remove_extra_lane_connectors(queries: MapQueries, route: List[List[Key]]) -> List[List[Key]]:
    reversed_route = route[::-1]
    for ind, current in enumerate(list(reversed_route)):
        if ind == 0 or len(current) <= 1:
            continue
        nxt = reversed_route[ind - 1]
        if len(current) > len(nxt):
            ids = set(current)
            if all(o in ids for o in nxt):
                reversed_route[ind] = nxt
        if len(current) <= 1:
            continue
        if reversed_route[ind - 1] and reversed_route[ind - 1][0][0] == "L":
            incoming = set(queries.incoming(reversed_route[ind - 1][0]))
            keep = [o for o in current if o in incoming]
            if keep:
                reversed_route[ind] = keep
    return reversed_route[::-1]


def corners_route(queries: MapQueries, corners: np.ndarray) -> List[List[List[Key]]]:
    """Lanes / connectors of each corner [T, 4, 2] (FL, RL, RR, FR) per step (devkit `extract_corners_route`)."""
    t_num = corners.shape[0]
    sets = _PointSets(queries, corners.reshape(-1, 2))
    out: List[List[List[Key]]] = []
    candidates: List[Key] = []
    for t in range(t_num):
        per_corner: List[List[Key]] = []
        next_candidates: List[Key] = []
        for c in range(4):
            k = 4 * t + c
            objs: List[Key] = sets.with_candidates(k, candidates) if candidates else []
            if not objs:
                objs = sets.current(k)
                if t == 1:
                    candidates = candidates + [o for o in objs if o not in candidates]
            next_candidates += [o for o in objs if o not in next_candidates]
            per_corner.append(objs)
        out.append(per_corner)
        candidates = next_candidates
    return out


def common_or_connected(queries: MapQueries, corners: List[List[Key]]) -> Optional[Set[Key]]:
    """Common or connecting lanes of the four corners; set() when all are off lanes, None when they disagree."""
    empty = [len(c) == 0 for c in corners]
    if all(empty):
        return set()
    if any(empty):
        return None
    ids = [set(c) for c in corners]
    common = set.intersection(*ids)
    if common:
        return common
    fl, rl, rr, fr = ids
    rr_out = {o for obj in corners[2] for o in queries.outgoing(obj)}
    rl_out = {o for obj in corners[1] for o in queries.outgoing(obj)}
    rr_or_out, rl_or_out = rr | rr_out, rl | rl_out
    rear = (rl & rr_or_out) | (rr & rl_or_out)
    if rear:
        fl_in = fl | {o for obj in corners[0] for o in queries.incoming(obj)}
        fr_in = fr | {o for obj in corners[3] for o in queries.incoming(obj)}
        connected = (fl_in & rr_or_out) & (fr_in & rl_or_out)
        if connected:
            return connected
    return None


# ------------------------------------------------------------------------------------------------ ego geometry
def ego_centers(rear_axle: np.ndarray, vehicle: VehicleParameters = VehicleParameters()) -> np.ndarray:
    """Box-centre poses [T, 3] of rear-axle poses [T, 3]."""
    r = vehicle.rear_axle_to_center
    out = np.array(rear_axle, dtype=np.float64, copy=True)
    out[:, 0] += r * np.cos(rear_axle[:, 2])
    out[:, 1] += r * np.sin(rear_axle[:, 2])
    return out


def _corners(center: np.ndarray, length, width) -> np.ndarray:
    return box_corners(torch.as_tensor(center[..., :2]), torch.as_tensor(center[..., 2]), length, width).numpy()


def _relative_angle(origin: np.ndarray, heading: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Angle between a heading and the direction to a target (devkit `get_agent_relative_angle`; NaN at 0 m)."""
    vec = target - origin
    with np.errstate(invalid="ignore", divide="ignore"):
        unit = vec / np.linalg.norm(vec, axis=-1, keepdims=True)
        return np.arccos(np.cos(heading) * unit[..., 0] + np.sin(heading) * unit[..., 1])


# ------------------------------------------------------------------------------------------------ metrics
@dataclass
class _Collisions:
    at_fault_steps: Set[int]  # history indices with an at-fault collision
    collided_at: Dict[int, List[str]]  # step → tracks first hit then
    counts: Dict[str, int]  # at-fault collisions per group
    num_all: int
    first_step: int


def _collisions(ego_center: np.ndarray, speed: np.ndarray, rear_axle: np.ndarray, frames: Sequence[ObjectFrame],
                in_lanes: np.ndarray, cfg: MetricsConfig, vehicle: VehicleParameters) -> _Collisions:
    """First overlaps per track and their at-fault classification (devkit `find_new_collisions`)."""
    steps, objs = [], []
    for t, f in enumerate(frames):
        if len(f):
            d = np.hypot(f.pose[:, 0] - ego_center[t, 0], f.pose[:, 1] - ego_center[t, 1])
            reach = 0.5 * np.hypot(vehicle.length, vehicle.width) + 0.5 * np.hypot(f.size[:, 0], f.size[:, 1])
            near = np.nonzero(d <= reach + 1e-6)[0]
            steps += [t] * len(near)
            objs += near.tolist()
    steps_a, objs_a = np.array(steps, dtype=np.int64), np.array(objs, dtype=np.int64)
    result = _Collisions(set(), {}, {"vru": 0, "vehicle": 0, "object": 0}, 0, -1)
    if not len(steps_a):
        return result
    pose = np.stack([frames[t].pose[m] for t, m in zip(steps, objs)])
    size = np.stack([frames[t].size[m] for t, m in zip(steps, objs)])
    ego_box = torch.as_tensor(_corners(ego_center[steps_a], vehicle.length, vehicle.width))
    obj_box = torch.as_tensor(_corners(pose, size[:, 1], size[:, 0]))
    hit = boxes_overlap(ego_box, obj_box).numpy()
    front = segment_overlaps_box(ego_box[:, FRONT_LEFT], ego_box[:, FRONT_RIGHT], obj_box).numpy()
    collided: Set[str] = set()
    for k in np.nonzero(hit)[0]:  # time order
        t, m = int(steps_a[k]), int(objs_a[k])
        f = frames[t]
        token = f.track_ids[m]
        if token in collided:
            continue
        collided.add(token)
        result.collided_at.setdefault(t, []).append(token)
        result.num_all += 1
        kind = int(f.types[m])
        is_agent = kind <= BICYCLE
        if speed[t] <= cfg.collision_stopped_speed:
            continue  # stopped ego
        track_stopped = (not is_agent) or float(np.hypot(*f.velocity[m])) <= cfg.collision_stopped_speed
        behind = _relative_angle(rear_axle[t, :2], rear_axle[t, 2], f.pose[m, :2]) > math.radians(
            cfg.behind_angle_deg)
        if track_stopped:
            at_fault = True
        elif behind:
            at_fault = False
        elif front[k]:
            at_fault = True
        else:
            at_fault = not in_lanes[t]
        if at_fault:
            result.at_fault_steps.add(t)
            group = "vru" if kind in VRU_TYPES else ("vehicle" if kind == VEHICLE else "object")
            result.counts[group] += 1
            result.first_step = t if result.first_step < 0 else min(result.first_step, t)
    return result


def _time_to_collision(ego_center: np.ndarray, speed: np.ndarray, rear_axle: np.ndarray,
                       frames: Sequence[ObjectFrame], in_lanes: np.ndarray, in_intersection: np.ndarray,
                       collisions: _Collisions, cfg: MetricsConfig, vehicle: VehicleParameters) -> np.ndarray:
    """Minimal TTC per step (inf without a projected collision) (devkit `compute_time_to_collision`)."""
    t_num = len(frames)
    ttc = np.full(t_num, np.inf)
    times = np.arange(cfg.ttc_time_step, cfg.ttc_horizon, cfg.ttc_time_step)
    n_steps = cfg.ttc_horizon / cfg.ttc_time_step
    collided: Set[str] = set()
    pair_t, pair_pose, pair_size, pair_speed = [], [], [], []
    for t, f in enumerate(frames):
        collided |= set(collisions.collided_at.get(t, []))
        if t in collisions.at_fault_steps:
            ttc[t] = 0.0
            continue
        if not len(f) or speed[t] <= cfg.ttc_stopped_speed:
            continue
        keep = np.array([tok not in collided for tok in f.track_ids])
        angle = _relative_angle(rear_axle[t, :2], rear_axle[t, 2], f.pose[:, :2])
        ahead = angle < math.radians(cfg.ahead_angle_deg)
        not_behind = ~(angle > math.radians(cfg.behind_angle_deg))
        lateral_ok = (not in_lanes[t]) or bool(in_intersection[t])
        sel = np.nonzero(keep & (ahead | (lateral_ok & not_behind)))[0]
        if not len(sel):
            continue
        obj_speed = np.where(f.is_agent[sel], np.hypot(f.velocity[sel, 0], f.velocity[sel, 1]), 0.0)
        pair_t += [t] * len(sel)
        pair_pose.append(f.pose[sel])
        pair_size.append(f.size[sel])
        pair_speed.append(obj_speed)
    if not pair_t:
        return ttc
    t_a = np.array(pair_t)
    pose, size, obj_speed = np.concatenate(pair_pose), np.concatenate(pair_size), np.concatenate(pair_speed)
    ego_d = np.stack([np.cos(ego_center[t_a, 2]), np.sin(ego_center[t_a, 2])], -1) * (speed[t_a] * cfg.ttc_time_step)[:, None]
    obj_d = np.stack([np.cos(pose[:, 2]), np.sin(pose[:, 2])], -1) * (obj_speed * cfg.ttc_time_step)[:, None]
    # relevance: elongated boxes (covering the whole projection) overlap
    ego_el = ego_center[t_a].copy()
    ego_el[:, :2] += n_steps / 2 * ego_d
    obj_el = pose.copy()
    obj_el[:, :2] += n_steps / 2 * obj_d
    ego_el_len = vehicle.length + np.hypot(*(ego_d * n_steps).T)
    obj_el_len = size[:, 1] + np.hypot(*(obj_d * n_steps).T)
    relevant = boxes_overlap(torch.as_tensor(_corners(ego_el, ego_el_len, vehicle.width)),
                             torch.as_tensor(_corners(obj_el, obj_el_len, size[:, 0]))).numpy()
    idx = np.nonzero(relevant)[0]
    if not len(idx):
        return ttc
    k = np.arange(1, len(times) + 1, dtype=np.float64)
    ego_proj = np.repeat(ego_center[t_a[idx]][:, None], len(k), 1)
    ego_proj[..., :2] += k[None, :, None] * ego_d[idx][:, None]
    obj_proj = np.repeat(pose[idx][:, None], len(k), 1)
    obj_proj[..., :2] += k[None, :, None] * obj_d[idx][:, None]
    hit = boxes_overlap(torch.as_tensor(_corners(ego_proj, vehicle.length, vehicle.width)),
                        torch.as_tensor(_corners(obj_proj, size[idx, 1, None], size[idx, 0, None]))).numpy()
    first = np.where(hit.any(1), hit.argmax(1), len(k))
    for pair, f_k in zip(idx[first < len(k)], first[first < len(k)]):
        ttc[t_a[pair]] = min(ttc[t_a[pair]], float(times[f_k]))
    return ttc


def _drivable_area(queries: MapQueries, corners: np.ndarray, corner_route: List[List[List[Key]]],
                   center_route: List[List[Key]], cfg: MetricsConfig) -> bool:
    """DAC: True unless some corner off every lane and drivable area is ≥ the threshold away from them."""
    flat = corners.reshape(-1, 2)
    in_drivable = queries.in_layer(None, flat).reshape(corners.shape[0], 4)
    for t in range(corners.shape[0]):
        for c in range(4):
            if corner_route[t][c] or in_drivable[t, c]:
                continue
            point = shapely.Point(float(corners[t, c, 0]), float(corners[t, c, 1]))
            if center_route[t]:
                if min(queries.polygon(o).distance(point) for o in center_route[t]) < cfg.drivable_area_max_violation:
                    continue
            distance = queries.distance_to_drivable(corners[t, c])
            if distance is None or distance >= cfg.drivable_area_max_violation:
                return False
    return True


def _driving_direction(queries: MapQueries, centers: np.ndarray, route: List[List[Key]], timestamps: np.ndarray,
                       cfg: MetricsConfig) -> float:
    """Worst progress against the lane direction over the window (devkit `DrivingDirectionComplianceStatistics`)."""
    progress: List[float] = []
    prev_id: Optional[Key] = route[0][0] if route and route[0] else None
    prev_distance: Optional[float] = None
    for pose, objs in zip(centers, route):
        if not objs:
            progress.append(0.0)
            continue
        if prev_id is not None and objs[0] == prev_id:
            distance = float(queries.baseline(objs[0]).project(shapely.Point(float(pose[0]), float(pose[1]))))
            progress.append(distance - prev_distance if prev_distance is not None and distance else 0.0)
            prev_distance = distance
        else:
            prev_distance = None
            progress.append(0.0)
            prev_id = objs[0]
    n = int(cfg.driving_direction_horizon_s * 1e6 / np.mean(np.diff(timestamps))) if len(timestamps) > 1 else 0
    csum = np.concatenate([[0.0], np.cumsum(progress)])
    idx = np.arange(len(progress))
    window = csum[idx + 1] - csum[np.maximum(0, idx - n)]
    return float(abs(window.min())) if len(window) else 0.0


def simplified_route(route: List[List[Key]]) -> List[List[Key]]:
    """devkit `get_route_simplified`: empty entries dropped, consecutive entries sharing an object id merged (the
    devkit compares ids alone, so a lane and a lane connector with the same id count as shared)."""
    simplified: List[List[Key]] = []
    first = next((i for i, objs in enumerate(route) if objs), None)
    if first is None:
        return []
    simplified.append(route[first])
    for objs in route[first + 1:]:
        if objs and not ({o[1] for o in simplified[-1]} & {o[1] for o in objs}):
            simplified.append(objs)
    return simplified


def _roadblock_route(queries: MapQueries, expert_route: List[List[Key]]) -> List[Tuple[object, object]]:
    """(roadblock polygon, baseline) per roadblock change of the simplified expert route."""
    pairs, prev = [], None
    for objs in simplified_route(expert_route):
        block, polygon = queries.roadblock(objs[0])
        if block != prev:
            prev = block
            pairs.append((polygon, queries.baseline(objs[0])))
    return pairs


def _route_progress(pairs: List[Tuple[object, object]], points: np.ndarray) -> float:
    """Total progress along the roadblock route (devkit `PerFrameProgressAlongRouteComputer`)."""
    def project(line, p) -> float:
        return float(line.project(shapely.Point(float(p[0]), float(p[1]))))

    def first_point(line):
        return np.array(line.coords[0])

    def last_point(line):
        return np.array(line.coords[-1])

    cur = 0
    total = 0.0
    prev_distance = project(pairs[0][1], points[0])
    for p in points[1:]:
        pt = shapely.Point(float(p[0]), float(p[1]))
        polygon, line = pairs[cur]
        if polygon is not None and polygon.contains(pt):
            distance = project(line, p)
            total += distance - prev_distance
            prev_distance = distance
            continue
        nxt, skipped, skipped_progress = cur + 1, None, 0.0
        while nxt < len(pairs):
            if pairs[nxt][0] is not None and pairs[nxt][0].contains(pt):
                in_prev = pairs[cur][1].length - prev_distance
                prev_last = last_point(pairs[cur][1])
                cur = nxt
                distance = project(pairs[cur][1], p)
                total += in_prev + distance - project(pairs[cur][1], prev_last) + skipped_progress
                prev_distance = distance
                break
            if nxt + 1 >= len(pairs):
                break
            prev_last = last_point(pairs[skipped][1] if skipped is not None else pairs[cur][1])
            skipped = nxt
            skipped_start = project(pairs[skipped][1], prev_last)
            nxt += 1
            skipped_progress += project(pairs[skipped][1], first_point(pairs[nxt][1])) - skipped_start
    return total


def _speed_limit(queries: MapQueries, route: List[List[Key]], speed: np.ndarray, timestamps: np.ndarray,
                 cfg: MetricsConfig) -> float:
    """SLC (devkit `SpeedLimitComplianceStatistics`)."""
    over = np.zeros(len(route))
    for t, objs in enumerate(route):
        if not objs:
            continue
        if objs[0][0] == "L":
            limits = [queries.speed_limit(objs[0])]
        else:
            limits = [queries.speed_limit(e) for o in objs for e in queries.outgoing(o) + queries.incoming(o)]
        if limits and all(limits):
            over[t] = max(0.0, speed[t] - max(limits))
    if not (over > 0).any():
        return 1.0
    dt = np.mean(np.diff(timestamps)) * 1e-6
    duration = (timestamps[-1] - timestamps[0]) * 1e-6
    if duration <= 0:
        return 1.0
    loss = over.sum() * dt / (max(cfg.max_overspeed_value_threshold, 1e-3) * duration)
    return float(max(0.0, 1.0 - loss))


def comfort_bounds(ego_states: np.ndarray, timestamps: np.ndarray, cfg: MetricsConfig = MetricsConfig(),
                   vehicle: VehicleParameters = VehicleParameters()) -> Dict[str, bool]:
    """The six comfort checks of the devkit's state extractors over ego states [T, 11] (rear axle)."""
    n = len(ego_states)
    if n < 4:
        raise ValueError(f"comfort needs at least 4 ego states, got {n}")
    dt = float(np.mean(np.diff(timestamps))) * 1e-6
    checks = comfort_within_bounds(torch.as_tensor(ego_states, dtype=torch.float64)[None], cfg.comfort, dt, vehicle)
    return {name: bool(ok) for name, ok in sorted(zip(COMFORT_CHECKS, checks[0].tolist()))}


def compute_metrics(ego_states: np.ndarray, timestamps_us: np.ndarray, observations: Sequence[ObjectFrame],
                    expert_rear_axle: np.ndarray, vector_map: VectorMap, config: Optional[MetricsConfig] = None,
                    vehicle: VehicleParameters = VehicleParameters(),
                    queries: Optional[MapQueries] = None) -> ScenarioMetrics:
    """nuPlan's closed-loop metrics of one simulated history.

    :param ego_states: [T, 11] ego states of the history (EgoStateIndex layout, rear axle).
    :param timestamps_us: [T] their timestamps.
    :param observations: [T] the boxes observed at each step.
    :param expert_rear_axle: [N, 3] the expert's rear-axle poses over the scenario.
    """
    cfg = config or MetricsConfig()
    ego_states = np.asarray(ego_states, dtype=np.float64)
    if ego_states.ndim != 2 or ego_states.shape[1] != len(S) or len(ego_states) != len(observations) \
            or len(ego_states) != len(timestamps_us):
        raise ValueError(f"ego_states {ego_states.shape}, timestamps {len(timestamps_us)} and observations "
                         f"{len(observations)} must be [T, 11], [T], [T]")
    if not np.isfinite(ego_states).all():
        raise ValueError("ego_states contain non-finite values")
    q = queries or MapQueries(vector_map)
    timestamps = np.asarray(timestamps_us, dtype=np.int64)
    rear = ego_states[:, [S.X, S.Y, S.HEADING]]
    centers = ego_centers(rear, vehicle)
    corners = _corners(centers, vehicle.length, vehicle.width)  # [T, 4, 2] FL, RL, RR, FR
    speed = np.hypot(ego_states[:, S.VELOCITY_X], ego_states[:, S.VELOCITY_Y])

    route = driven_route(q, centers[:, :2])
    corner_route = corners_route(q, corners)
    in_lanes = np.array([bool(common_or_connected(q, c)) for c in corner_route])
    in_intersection = q.in_layer(q.intersections, rear[:, :2])

    collisions = _collisions(centers, speed, rear, observations, in_lanes, cfg, vehicle)
    nc = 1.0
    if collisions.at_fault_steps:
        nc = ((max(0.0, 1 - collisions.counts["vru"] / (cfg.max_violation_threshold_vru + 1)))
              * max(0.0, 1 - collisions.counts["vehicle"] / (cfg.max_violation_threshold_vehicle + 1))
              * max(0.0, 1 - collisions.counts["object"] / (cfg.max_violation_threshold_object + 1)))
    ttc = _time_to_collision(centers, speed, rear, observations, in_lanes, in_intersection, collisions, cfg, vehicle)
    ttc_score = float(np.all(ttc > cfg.least_min_ttc))
    dac = float(_drivable_area(q, corners, corner_route, route, cfg))
    oncoming = _driving_direction(q, centers, route, timestamps, cfg)
    ddc = 1.0 if oncoming < cfg.driving_direction_compliance_threshold else (
        0.5 if oncoming < cfg.driving_direction_violation_threshold else 0.0)

    expert_centers = ego_centers(np.asarray(expert_rear_axle, dtype=np.float64), vehicle)
    pairs = _roadblock_route(q, driven_route(q, expert_centers[:, :2]))
    if not pairs:
        ratio, ego_progress, expert_progress = 1.0, 0.0, 0.0
    else:
        ego_progress = _route_progress(pairs, centers)
        expert_progress = _route_progress(pairs, expert_centers)
        thr = cfg.score_progress_threshold
        ratio = 0.0 if ego_progress < -thr else min(1.0, max(ego_progress, thr) / max(expert_progress, thr))
    mp = float(ratio >= cfg.min_progress_ratio)
    slc = _speed_limit(q, route, speed, timestamps, cfg)
    comfort = comfort_bounds(ego_states, timestamps, cfg, vehicle)
    c = float(all(comfort.values()))
    scores = dict(no_ego_at_fault_collisions=nc, drivable_area_compliance=dac, ego_is_making_progress=mp,
                  driving_direction_compliance=ddc, ego_progress_along_expert_route=float(ratio),
                  time_to_collision_within_bound=ttc_score, speed_limit_compliance=slc, ego_is_comfortable=c)
    return ScenarioMetrics(
        **scores, score=closed_loop_score(scores), num_at_fault_collisions_vru=collisions.counts["vru"],
        num_at_fault_collisions_vehicle=collisions.counts["vehicle"],
        num_at_fault_collisions_object=collisions.counts["object"], num_collisions=collisions.num_all,
        first_at_fault_collision_step=collisions.first_step, min_time_to_collision=float(ttc.min()),
        ego_progress=float(ego_progress), expert_progress=float(expert_progress), max_oncoming_progress=oncoming,
        comfort=comfort)


def scenario_metrics(result, vector_map: VectorMap, config: Optional[MetricsConfig] = None) -> ScenarioMetrics:
    """`compute_metrics` of a `ScenarioResult` (rapid_planner.sim.runner)."""
    return compute_metrics(result.ego_states, result.timestamps_us, result.observations, result.expert_rear_axle,
                           vector_map, config)
