"""`Scene` → the nine raw DiffusionPlanner input tensors, with the official feature conventions (commit 5659e49).

Ego frame: origin at the current rear axle, x along its heading. Every tensor is raw (not normalised) and has no
batch dimension; `build_features_batch` stacks scenes and `to_torch` moves a dict to a device.

| key | shape | dtype | rows |
|---|---|---|---|
| ego_current_state | [10] | float32 | constant [0, 0, 1, 0, 0 …] at inference |
| neighbor_agents_past | [agent_num, time_len, 11] | float32 | x, y, cos, sin, vx, vy, width, length, one-hot(vehicle, pedestrian, bicycle) |
| static_objects | [static_objects_num, 10] | float32 | x, y, cos, sin, width, length, one-hot(czone sign, barrier, cone, generic) |
| lanes | [lane_num, lane_len, 12] | float32 | x, y, next − this (0 last), left − centre, right − centre, one-hot(green, yellow, red, unknown) |
| lanes_speed_limit, lanes_has_speed_limit | [lane_num, 1] | float32, bool | m/s (0 if none), has one |
| route_lanes (+ speed limit, has) | [route_num, lane_len, 12] | as lanes | on-route lanes among `lanes`, in `lanes` order |

Conventions (facts of the official code, which exact equality needs):
- agents: those of types vehicle/pedestrian/bicycle present in the current frame; a missing frame takes the agent's
  nearest *later* observed state (so frames before the first observation repeat the earliest state); no radius filter;
  sorted by current distance; when more than `agent_num`, pedestrians+bicycles are capped at `max_ped_bike` unless
  vehicles leave slots free; static objects sorted by distance, no radius filter;
- lanes: lanes whose polygon and connectors whose baseline intersect the ±radius square box around the ego; ordered
  by the closest baseline vertex (ties: distance to the polygon, then map order, lanes before connectors); the first
  `lane_num` are resampled to `lane_len` points in float64 (global frame), moved to the ego frame, cast to float32, and
  only then differenced; a boundary is reversed when its last point is nearer the first centre point than its first;
- traffic lights: only green and red are encoded, yellow and lanes that are not connectors are unknown;
- route: the route roadblocks (already corrected by the reader) are pruned to the connected run present among the
  selected lanes' roadblocks; `route_lanes` are the selected lanes on it, in the same (distance) order as `lanes`.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Dict, List, Mapping, Sequence, Union

import numpy as np
import shapely
import torch

from rapid_planner.data.scene import AgentType, MapLane, Scene, TrafficLight
from rapid_planner.geometry.frames import global_to_ego_cos_sin, points_to_ego_frame, vectors_to_ego_frame
from rapid_planner.geometry.polylines import concat_polylines, polyline_min_distances, resample_polylines

FEATURE_KEYS = (
    "ego_current_state",
    "neighbor_agents_past",
    "static_objects",
    "lanes",
    "lanes_speed_limit",
    "lanes_has_speed_limit",
    "route_lanes",
    "route_lanes_speed_limit",
    "route_lanes_has_speed_limit",
)

AGENT_STATE_DIM = 11  # x, y, cos, sin, vx, vy, width, length + 3 one-hot
STATIC_STATE_DIM = 10  # x, y, cos, sin, width, length + 4 one-hot
LANE_STATE_DIM = 12  # x, y, dx, dy, left dx, dy, right dx, dy + 4 one-hot
EGO_CURRENT_STATE = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], dtype=np.float32)


@dataclass(frozen=True)
class FeatureConfig:
    """Sizes of the DiffusionPlanner inputs (defaults: the released model)."""

    agent_num: int = 32  # neighbour slots (nearest agents)
    static_objects_num: int = 5  # static-object slots (nearest objects)
    lane_num: int = 70  # lane slots (nearest lanes / connectors)
    lane_len: int = 20  # points per lane (and per route lane)
    route_num: int = 25  # route-lane slots
    time_len: int = 21  # agent history frames (2 s at 10 Hz + now)
    max_ped_bike: int = 10  # pedestrian + bicycle cap when vehicles fill the slots
    map_radius_m: float = 100.0  # half side of the square lane query box around the ego (m)

    @classmethod
    def from_model_config(cls, cfg: Union[Mapping[str, Any], Any, str, Path]) -> "FeatureConfig":
        """From the official `args.json` (a path, a dict, or an object with those attributes).

        Reads `agent_num`, `static_objects_num`, `lane_num`, `lane_len`, `route_num`, `time_len`; absent fields keep
        their defaults. The pedestrian cap and the radius are fixed in the official code.
        """
        if isinstance(cfg, (str, Path)):
            cfg = read_model_config_file(cfg)
        get = cfg.get if isinstance(cfg, Mapping) else (lambda k, d=None: getattr(cfg, k, d))
        values = {}
        for f in fields(cls):
            v = get(f.name, None)
            if v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or v <= 0:
                raise ValueError(f"model config field {f.name!r} must be a positive number, got {v!r}")
            values[f.name] = type(f.default)(v)
        return cls(**values)


def read_model_config_file(path: Union[str, Path]) -> Dict[str, Any]:
    """The JSON object of a model config file (an official `args.json`); `ValueError` naming the file otherwise."""
    path = Path(path)
    try:
        cfg = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: cannot read the model config ({err})") from err
    if not isinstance(cfg, dict):
        raise ValueError(f"{path}: the model config is not a JSON object")
    return cfg


def empty_features(cfg: FeatureConfig = FeatureConfig()) -> Dict[str, np.ndarray]:
    """All-zero feature dict (ego_current_state keeps its constant)."""
    return {
        "ego_current_state": EGO_CURRENT_STATE.copy(),
        "neighbor_agents_past": np.zeros((cfg.agent_num, cfg.time_len, AGENT_STATE_DIM), np.float32),
        "static_objects": np.zeros((cfg.static_objects_num, STATIC_STATE_DIM), np.float32),
        "lanes": np.zeros((cfg.lane_num, cfg.lane_len, LANE_STATE_DIM), np.float32),
        "lanes_speed_limit": np.zeros((cfg.lane_num, 1), np.float32),
        "lanes_has_speed_limit": np.zeros((cfg.lane_num, 1), bool),
        "route_lanes": np.zeros((cfg.route_num, cfg.lane_len, LANE_STATE_DIM), np.float32),
        "route_lanes_speed_limit": np.zeros((cfg.route_num, 1), np.float32),
        "route_lanes_has_speed_limit": np.zeros((cfg.route_num, 1), bool),
    }


def build_features(scene: Scene, cfg: FeatureConfig = FeatureConfig()) -> Dict[str, np.ndarray]:
    """The nine raw DiffusionPlanner input tensors of one planning step (no batch dimension)."""
    anchor = np.asarray(scene.ego.current, dtype=np.float64)
    if anchor.shape != (3,) or not np.all(np.isfinite(anchor)):
        raise ValueError(f"scene {scene.token or scene.log_name!r}: current ego pose is not finite: {anchor}")
    out = empty_features(cfg)
    out["neighbor_agents_past"] = _agent_features(scene, anchor, cfg)
    out["static_objects"] = _static_object_features(scene, anchor, cfg)
    out.update(_map_features(scene, anchor, cfg))
    return out


def build_features_batch(scenes: Sequence[Scene], cfg: FeatureConfig = FeatureConfig()) -> Dict[str, np.ndarray]:
    """`build_features` for each scene, stacked along a leading batch dimension."""
    per_scene = [build_features(s, cfg) for s in scenes]
    if not per_scene:
        return {k: v[None][:0] for k, v in empty_features(cfg).items()}
    return {k: np.stack([f[k] for f in per_scene]) for k in FEATURE_KEYS}


def to_torch(features: Mapping[str, np.ndarray], device: Any = "cpu") -> Dict[str, "Any"]:
    """numpy feature dict → torch tensors on `device` (bool stays bool, everything else float32)."""
    result = {}
    for k, v in features.items():
        arr = np.ascontiguousarray(v)
        t = torch.from_numpy(arr) if arr.dtype == np.bool_ else torch.from_numpy(arr.astype(np.float32, copy=False))
        result[k] = t.to(device)
    return result


# ---------------------------------------------------------------------------------------------------------------
# Agents and static objects
# ---------------------------------------------------------------------------------------------------------------
def _agent_features(scene: Scene, anchor: np.ndarray, cfg: FeatureConfig) -> np.ndarray:
    """[agent_num, time_len, 11]: present agents, gap-filled backwards, nearest first, ped/bike capped."""
    out = np.zeros((cfg.agent_num, cfg.time_len, AGENT_STATE_DIM), np.float32)
    agents = scene.agents
    if len(agents) == 0:
        return out
    valid = np.asarray(agents.valid, dtype=bool)
    types = np.asarray(agents.types, dtype=np.int64)
    num_frames = valid.shape[1]
    present = np.flatnonzero(valid[:, -1] & np.isin(types, (AgentType.VEHICLE, AgentType.PEDESTRIAN, AgentType.BICYCLE)))
    if len(present) == 0:
        return out
    # The devkit lists the current frame's agents grouped by type (vehicles, pedestrians, bicycles); keep that order
    # so that distance ties resolve as in the official code.
    present = present[np.argsort(types[present], kind="stable")]
    types = types[present]

    # Last time_len frames; frames before the scene's history count as unobserved.
    take = min(num_frames, cfg.time_len)
    frames = np.arange(num_frames - take, num_frames)
    vmask = np.zeros((len(present), cfg.time_len), bool)
    vmask[:, cfg.time_len - take:] = valid[present][:, frames]
    # Nearest observed frame at or after each frame (the current frame is always observed).
    t_idx = np.where(vmask, np.arange(cfg.time_len), cfg.time_len)
    fill = np.minimum.accumulate(t_idx[:, ::-1], axis=1)[:, ::-1]
    src = frames[fill - (cfg.time_len - take)]  # [A, time_len] scene frame index
    rows = present[:, None]
    pose = np.asarray(agents.pose, dtype=np.float64)[rows, src]
    vel = np.asarray(agents.velocity, dtype=np.float64)[rows, src]
    size = np.asarray(agents.size, dtype=np.float64)[rows, src]
    if not (np.all(np.isfinite(pose)) and np.all(np.isfinite(vel)) and np.all(np.isfinite(size))):
        bad = [agents.track_ids[i] for i in present[~(np.isfinite(pose).all((1, 2)) & np.isfinite(vel).all((1, 2))
                                                        & np.isfinite(size).all((1, 2)))]]
        raise ValueError(f"scene {scene.token or scene.log_name!r}: non-finite state of observed agents {bad[:5]}")

    state = np.empty(pose.shape[:2] + (8,), np.float64)
    state[..., 0:4] = global_to_ego_cos_sin(pose, anchor)
    state[..., 4:6] = vectors_to_ego_frame(vel, anchor[2])
    state[..., 6:8] = size

    selected = select_agents(np.linalg.norm(state[:, -1, 0:2], axis=-1), types, cfg.agent_num, cfg.max_ped_bike)
    n = len(selected)
    out[:n, :, :8] = state[selected]
    out[np.arange(n), :, 8 + types[selected]] = 1.0
    return out


def select_agents(distance: np.ndarray, types: np.ndarray, num_slots: int, max_ped_bike: int) -> np.ndarray:
    """Indices of the agents that get a slot, nearest first.

    All agents when they fit; otherwise the nearest `max_ped_bike` pedestrians/bicycles plus every vehicle, topped up
    with further pedestrians/bicycles while slots are free, then the nearest `num_slots` of that selection.
    """
    order = np.argsort(distance)
    if len(order) <= num_slots:
        return order
    is_vru = types[order] != AgentType.VEHICLE
    vru, vehicles = order[is_vru], order[~is_vru]
    chosen = np.concatenate([vru[:max_ped_bike], vehicles])
    free = num_slots - len(chosen)
    if free > 0:
        chosen = np.concatenate([chosen, vru[max_ped_bike:max_ped_bike + free]])
    return chosen[np.argsort(distance[chosen], kind="stable")][:num_slots]


def _static_object_features(scene: Scene, anchor: np.ndarray, cfg: FeatureConfig) -> np.ndarray:
    """[static_objects_num, 10]: nearest static objects with their category one-hot."""
    out = np.zeros((cfg.static_objects_num, STATIC_STATE_DIM), np.float32)
    objs = scene.static_objects
    if len(objs) == 0:
        return out
    types = np.asarray(objs.types, dtype=np.int64)
    order = np.argsort(types, kind="stable")  # the devkit lists them grouped by category
    pose = np.asarray(objs.pose, dtype=np.float64)[order]
    size = np.asarray(objs.size, dtype=np.float64)[order]
    types = types[order]
    if not (np.all(np.isfinite(pose)) and np.all(np.isfinite(size))):
        raise ValueError(f"scene {scene.token or scene.log_name!r}: non-finite static object pose or size")
    state = np.concatenate([global_to_ego_cos_sin(pose, anchor), size], axis=-1)
    chosen = np.argsort(np.linalg.norm(state[:, 0:2], axis=-1))[: cfg.static_objects_num]
    n = len(chosen)
    out[:n, :6] = state[chosen]
    category = np.where((types[chosen] >= 0) & (types[chosen] <= 3), types[chosen], 3)  # unknown → generic
    out[np.arange(n), 6 + category] = 1.0
    return out


# ---------------------------------------------------------------------------------------------------------------
# Map
# ---------------------------------------------------------------------------------------------------------------
_TL_ONE_HOT = np.eye(4, dtype=np.float32)  # rows: green, yellow, red, unknown


def _lane_query_geometry(lane: MapLane) -> np.ndarray:
    """What the lane query tests against the box: a lane's polygon, a connector's baseline."""
    if lane.is_connector:
        return np.asarray(lane.centerline, dtype=np.float64)
    if lane.polygon is not None and len(lane.polygon) >= 3:
        return np.asarray(lane.polygon, dtype=np.float64)
    # No polygon: the ring left boundary → reversed right boundary approximates it.
    return np.concatenate([np.asarray(lane.left_boundary, np.float64), np.asarray(lane.right_boundary, np.float64)[::-1]])


def lanes_in_box(lanes: Sequence[MapLane], center: np.ndarray, half_side: float) -> np.ndarray:
    """Mask of lanes whose query geometry intersects the axis-aligned square `center ± half_side` (closed)."""
    if not lanes:
        return np.zeros(0, bool)
    geoms = [_lane_query_geometry(l) for l in lanes]
    points, starts, _ = concat_polylines(geoms)
    lo = center[:2] - half_side
    hi = center[:2] + half_side
    pmin = np.minimum.reduceat(points, starts, axis=0)
    pmax = np.maximum.reduceat(points, starts, axis=0)
    overlap = np.all((pmax >= lo) & (pmin <= hi), axis=1)
    inside = np.all((points >= lo) & (points <= hi), axis=1)
    any_inside = np.logical_or.reduceat(inside, starts)
    result = overlap & any_inside
    # Bounding boxes overlap but no vertex lies in the box: an edge may still cross it (or the box lies in a polygon).
    unsure = np.flatnonzero(overlap & ~any_inside)
    if len(unsure):
        box = shapely.box(lo[0], lo[1], hi[0], hi[1])
        shapes = [shapely.linestrings(geoms[i]) if lanes[i].is_connector else shapely.polygons(geoms[i]) for i in unsure]
        result[unsure] = shapely.intersects(np.array(shapes, dtype=object), box)
    return result


def _polygon_distances(lanes: Sequence[MapLane], point: np.ndarray) -> np.ndarray:
    """Distance from `point` to each lane polygon (0 inside); boundary ring when a lane has no polygon."""
    shapes = []
    for lane in lanes:
        ring = lane.polygon if lane.polygon is not None and len(lane.polygon) >= 3 else np.concatenate(
            [np.asarray(lane.left_boundary, np.float64), np.asarray(lane.right_boundary, np.float64)[::-1]])
        shapes.append(shapely.polygons(np.asarray(ring, np.float64)))
    return shapely.distance(np.array(shapes, dtype=object), shapely.points(point[0], point[1]))


def select_lanes(lanes: Sequence[MapLane], anchor: np.ndarray, cfg: FeatureConfig) -> List[MapLane]:
    """Lanes of the query box, nearest first (closest baseline vertex; ties: polygon distance, map order)."""
    # Map order of the devkit query: the lane layer, then the connector layer.
    ordered = [l for l in lanes if not l.is_connector] + [l for l in lanes if l.is_connector]
    mask = lanes_in_box(ordered, anchor, cfg.map_radius_m)
    candidates = [l for l, m in zip(ordered, mask) if m]
    if not candidates:
        return []
    for lane in candidates:
        if len(lane.centerline) < 2:
            raise ValueError(f"lane {lane.id}: baseline has {len(lane.centerline)} point(s), needs at least 2")
    dist = polyline_min_distances([np.asarray(l.centerline) for l in candidates], anchor)
    tie_break = np.zeros(len(candidates))
    _, inverse, counts = np.unique(dist, return_inverse=True, return_counts=True)
    tied = np.flatnonzero(counts[inverse] > 1)
    if len(tied):
        tie_break[tied] = _polygon_distances([candidates[i] for i in tied], anchor)
    order = np.lexsort((np.arange(len(candidates)), tie_break, dist))[: cfg.lane_num]
    return [candidates[i] for i in order]


def prune_route(route_roadblock_ids: Sequence[str], present_roadblock_ids: set) -> List[str]:
    """The first connected run of route roadblocks that are present (stops at the first gap after the run starts)."""
    pruned: List[str] = []
    for rb in route_roadblock_ids:
        if rb in present_roadblock_ids:
            pruned.append(rb)
        elif pruned:
            break
    return pruned


def _map_features(scene: Scene, anchor: np.ndarray, cfg: FeatureConfig) -> Dict[str, np.ndarray]:
    out = {}
    lanes_out = np.zeros((cfg.lane_num, cfg.lane_len, LANE_STATE_DIM), np.float32)
    speed = np.zeros((cfg.lane_num, 1), np.float32)
    has_speed = np.zeros((cfg.lane_num, 1), bool)
    selected = select_lanes(scene.map.lanes, anchor, cfg)
    n = len(selected)
    if n:
        polylines = [np.asarray(l.centerline) for l in selected]
        polylines += [np.asarray(l.left_boundary) for l in selected]
        polylines += [np.asarray(l.right_boundary) for l in selected]
        for lane in selected:
            if len(lane.left_boundary) < 1 or len(lane.right_boundary) < 1:
                raise ValueError(f"lane {lane.id}: missing boundary points")
        resampled = resample_polylines(polylines, cfg.lane_len)  # float64, global frame
        local = points_to_ego_frame(resampled, anchor).astype(np.float32)  # cast BEFORE differences
        centre, left, right = local[:n], local[n:2 * n], local[2 * n:]
        # Orient each boundary so that its first point is the one nearer the first centre point.
        for bound in (left, right):
            flip = np.linalg.norm(bound[:, -1] - centre[:, 0], axis=-1) < np.linalg.norm(bound[:, 0] - centre[:, 0], axis=-1)
            bound[flip] = bound[flip, ::-1]
        lanes_out[:n, :, 0:2] = centre
        lanes_out[:n, :-1, 2:4] = centre[:, 1:] - centre[:, :-1]
        lanes_out[:n, :, 4:6] = left - centre
        lanes_out[:n, :, 6:8] = right - centre
        tl = np.array([_traffic_light_index(l) for l in selected], dtype=np.int64)
        lanes_out[:n, :, 8:12] = _TL_ONE_HOT[tl][:, None, :]
        limits = np.array([np.nan if l.speed_limit_mps is None else float(l.speed_limit_mps) for l in selected])
        known = np.isfinite(limits)
        speed[:n, 0] = np.where(known, limits, 0.0)
        has_speed[:n, 0] = known
    out["lanes"] = lanes_out
    out["lanes_speed_limit"] = speed
    out["lanes_has_speed_limit"] = has_speed

    route = np.zeros((cfg.route_num, cfg.lane_len, LANE_STATE_DIM), np.float32)
    route_speed = np.zeros((cfg.route_num, 1), np.float32)
    route_has = np.zeros((cfg.route_num, 1), bool)
    if n:
        lane_roadblocks = [str(l.roadblock_id) for l in selected]
        pruned = set(prune_route([str(r) for r in scene.route_roadblock_ids], set(lane_roadblocks)))
        on_route = np.flatnonzero([rb in pruned for rb in lane_roadblocks])[: cfg.route_num]
        m = len(on_route)
        route[:m] = lanes_out[on_route]
        route_speed[:m] = speed[on_route]
        route_has[:m] = has_speed[on_route]
    out["route_lanes"] = route
    out["route_lanes_speed_limit"] = route_speed
    out["route_lanes_has_speed_limit"] = route_has
    return out


def _traffic_light_index(lane: MapLane) -> int:
    """One-hot slot: green 0 or red 2 for connectors; yellow, unknown and plain lanes → unknown 3."""
    if lane.is_connector and lane.traffic_light in (TrafficLight.GREEN, TrafficLight.RED):
        return int(lane.traffic_light)
    return int(TrafficLight.UNKNOWN)
