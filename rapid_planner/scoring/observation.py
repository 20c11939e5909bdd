"""What the PDM scorer sees of a `Scene`, built once per planning step and shared by all candidates.

- Objects: agents forecast at constant velocity along their heading, once per velocity ratio (0.8 and 1.0; every
  forecast polygon occupies), or, with `forecast="log"` (hindsight, ours), moved as the log moved them; static
  objects fixed; forecasts are held for `observation_resolution_steps` (PDM's
  0.2 s occupancy maps). Objects beyond `map_radius` or past the per-type caps are dropped.
- Red lights: red lane connectors on the route, as blocking polygons.
- Drivable area: lane / connector polygons (on-route only for Diffusion-ES) and car parks; on-route flags.
- Route centerline: from the on-route lane under the rear axle with the lowest heading error, following successors
  through the route roadblocks (longest reach, depth 30); the nearby part of length max(4·v_lim, 25 m) for progress.
- Speed limit of the current lane (a connector takes the max over itself, its predecessors and successors; 100 m/s
  when none has one), and the lead agent (nearest agent ahead in the corridor along the centerline).
Everything is expressed in a local frame centred at the ego rear axle (`origin`) to keep float precision.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence

import numpy as np
import shapely
import torch

from rapid_planner.data.scene import MapLane, Scene, TrafficLight
from rapid_planner.dynamics.vehicle import VehicleParameters
from rapid_planner.geometry.angles import wrap_angle
from rapid_planner.geometry.boxes import box_corners, box_distance, boxes_overlap, point_box_distance
from rapid_planner.geometry.polygon_index import PolygonIndex
from rapid_planner.geometry.polylines import project_on_polyline
from rapid_planner.scoring.config import ScorerConfig

CONNECTOR_FALLBACK_SPEED_LIMIT = 100.0  # [m/s] Diffusion-ES' value for a connector with no speed limit around it
ROUTE_SEARCH_DEPTH = 30  # lanes followed at most when building the route centerline


@dataclass
class Observation:
    """Forecast objects and map context in the local frame (all tensors on `device`)."""

    origin: np.ndarray  # [2] global position of the local frame's origin (ego rear axle)
    device: torch.device  # where the tensors live
    object_ids: List[str]  # [O] track tokens of the kept objects
    object_is_agent: torch.Tensor  # [O] bool, vehicle / pedestrian / bicycle (NC score 0) vs static object (0.5)
    object_is_stopped: torch.Tensor  # [O] bool, speed ≤ stopped threshold (static objects are stopped)
    object_heading: torch.Tensor  # [O] box heading
    object_collided: torch.Tensor  # [O] bool, overlaps the ego at t = 0 (ignored afterwards)
    poly_object: torch.Tensor  # [M] object index of each forecast polygon
    poly_is_nominal: torch.Tensor  # [M] bool, the polygon of the last velocity ratio (1.0)
    poly_radius: torch.Tensor  # [M] half diagonal (broad phase)
    poly_corners: torch.Tensor  # [S, M, 4, 2] polygon corners per forecast sample
    poly_centers: torch.Tensor  # [S, M, 2] polygon centres per forecast sample
    resolution_steps: int  # forecast sample s covers steps s·res … s·res + res − 1
    drivable: PolygonIndex  # drivable-area polygons
    drivable_on_route: torch.Tensor  # [D] bool, polygon is an on-route lane / connector
    red_lights: PolygonIndex  # red on-route connectors
    red_light_ids: List[str]  # [R] connector ids
    red_light_collided: torch.Tensor  # [R] bool, ego already in it at t = 0 (ignored)
    intersections: PolygonIndex  # intersection polygons (TTC: ego in an intersection)
    route_lane_points: torch.Tensor  # [L, P, 2] on-route lane centerlines (subsampled, padded with the last point)
    route_lane_heading: torch.Tensor  # [L, P] their headings (from point differences)
    route_lane_valid: torch.Tensor  # [L, P] bool, real (not padding) points
    centerline: Optional[torch.Tensor]  # [C, 2] route centerline, None without route lanes
    nearby_centerline: Optional[torch.Tensor]  # [C', 2] from the ego projection, max(4·v_lim, 25 m) long
    speed_limit: Optional[float]  # [m/s] of the current lane, None when unknown
    lead_object: Optional[int]  # object index of the lead agent, None when there is none

    def sample_index(self, step: torch.Tensor) -> torch.Tensor:
        """Forecast sample of simulation step(s)."""
        return torch.clamp(step // self.resolution_steps, max=self.poly_corners.shape[0] - 1)


def lane_polygon(lane: MapLane) -> np.ndarray:
    """A lane's polygon exterior, or left boundary + reversed right boundary when the map gives none."""
    if lane.polygon is not None and len(lane.polygon) >= 3:
        return np.asarray(lane.polygon, dtype=np.float64)
    return np.concatenate([np.asarray(lane.left_boundary), np.asarray(lane.right_boundary)[::-1]]).astype(np.float64)


def _headings(points: np.ndarray) -> np.ndarray:
    """Headings of a polyline from point differences (the first repeated)."""
    if len(points) < 2:
        return np.zeros(len(points))
    d = np.diff(points, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([h[:1], h])


def _arc_length(points: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def _project(points: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """Arc length of the closest polyline point to each point [N, 2]."""
    a, b = polyline[:-1], polyline[1:]
    ab = b - a
    seg2 = np.maximum((ab * ab).sum(-1), 1e-12)
    rel = points[:, None] - a[None]
    t = np.clip((rel * ab).sum(-1) / seg2, 0, 1)
    dist = np.linalg.norm(rel - t[..., None] * ab, axis=-1)
    best = dist.argmin(1)
    s = _arc_length(polyline)
    return s[best] + t[np.arange(len(points)), best] * np.sqrt(seg2[best])


def _substring(polyline: np.ndarray, start: float, length: float, spacing: float = 0.5) -> np.ndarray:
    s = _arc_length(polyline)
    end = min(start + length, s[-1])
    start = min(start, end)
    n = max(int(math.ceil((end - start) / spacing)) + 1, 2)
    q = np.linspace(start, end, n)
    return np.stack([np.interp(q, s, polyline[:, 0]), np.interp(q, s, polyline[:, 1])], -1)


def _starting_lane(lanes: Sequence[MapLane], polys: Sequence[np.ndarray], pose: np.ndarray) -> Optional[MapLane]:
    """On-route lane under the rear axle with the lowest heading error (else the closest one)."""
    best, best_key = None, None
    point = shapely.Point(pose[0], pose[1])
    for lane, ring in zip(lanes, polys):
        cl = np.asarray(lane.centerline, dtype=np.float64)
        if len(cl) < 2:
            continue
        d = np.linalg.norm(cl - pose[:2], axis=1)
        i = int(d.argmin())
        heading = _headings(cl)[i]
        err = abs(wrap_angle(pose[2] - heading))
        inside = shapely.Polygon(ring).buffer(0).covers(point) if len(ring) >= 3 else False
        key = (0 if inside else 1, err if inside else float(d.min()) + 5.0 * err)
        if best_key is None or key < best_key:
            best, best_key = lane, key
    return best


def _route_centerline(start: MapLane, lanes: Dict[str, MapLane], route_index: Dict[str, int]) -> np.ndarray:
    """Centerline from `start` through successors on the route, choosing the branch that reaches furthest."""
    memo: Dict[str, tuple] = {}

    def best_from(lane_id: str, depth: int) -> tuple:
        if lane_id in memo:
            return memo[lane_id]
        lane = lanes[lane_id]
        here = route_index[lane.roadblock_id]
        result = (here, 0, [lane_id])
        if depth < ROUTE_SEARCH_DEPTH:
            for succ in lane.successors:
                nxt = lanes.get(succ)
                if nxt is None or route_index.get(nxt.roadblock_id, -1) < here:
                    continue
                reach, count, path = best_from(succ, depth + 1)
                if (reach, count + 1) > result[:2]:
                    result = (reach, count + 1, [lane_id] + path)
        memo[lane_id] = result
        return result

    path = best_from(start.id, 0)[2]
    points = [np.asarray(lanes[i].centerline, dtype=np.float64) for i in path]
    out = [points[0]]
    for p in points[1:]:
        out.append(p[1:] if np.linalg.norm(p[0] - out[-1][-1]) < 1e-6 else p)
    return np.concatenate(out)


def _lane_speed_limit(lane: Optional[MapLane], lanes: Dict[str, MapLane]) -> Optional[float]:
    if lane is None:
        return None
    if not lane.is_connector:
        return lane.speed_limit_mps
    around = [lane] + [lanes[i] for i in lane.predecessors + lane.successors if i in lanes]
    limits = [ln.speed_limit_mps for ln in around if ln.speed_limit_mps is not None]
    return max(limits) if limits else CONNECTOR_FALLBACK_SPEED_LIMIT


def build_observation(scene: Scene, config: ScorerConfig = ScorerConfig(), device=None,
                      vehicle: VehicleParameters = VehicleParameters()) -> Observation:
    """The scorer's view of `scene` (see the module docstring)."""
    dev = torch.device(device) if device is not None else torch.device("cpu")
    f64 = dict(dtype=torch.float64, device=dev)
    ego_pose = np.asarray(scene.ego.rear_axle[-1], dtype=np.float64)
    if not np.isfinite(ego_pose).all():
        raise ValueError(f"scene {scene.token!r}: non-finite current ego pose {ego_pose}")
    origin = ego_pose[:2].copy()
    ego_center = origin + vehicle.rear_axle_to_center * np.array([math.cos(ego_pose[2]), math.sin(ego_pose[2])])

    # --- objects --------------------------------------------------------------------------------------------------
    agents = scene.agents
    cur = agents.valid[:, -1] if len(agents) else np.zeros(0, bool)
    a_idx = np.nonzero(cur)[0]
    a_pose = agents.pose[a_idx, -1] if len(a_idx) else np.zeros((0, 3))
    a_vel = agents.velocity[a_idx, -1] if len(a_idx) else np.zeros((0, 2))
    a_size = agents.size[a_idx, -1] if len(a_idx) else np.zeros((0, 2))
    a_type = np.asarray(agents.types)[a_idx] if len(a_idx) else np.zeros(0, np.int64)
    keep = []
    dist = np.linalg.norm(a_pose[:, :2] - ego_center, axis=1) if len(a_idx) else np.zeros(0)
    for agent_type, cap in ((0, config.max_vehicles), (1, config.max_pedestrians), (2, config.max_bicycles)):
        sel = np.nonzero((a_type == agent_type) & (dist <= config.map_radius))[0]
        keep.extend(sel[np.argsort(dist[sel], kind="stable")][:cap].tolist())
    keep = np.array(sorted(keep), dtype=np.int64)
    a_pose, a_vel, a_size = a_pose[keep], a_vel[keep], a_size[keep]
    a_ids = [agents.track_ids[a_idx[i]] for i in keep]
    statics = scene.static_objects
    s_pose = np.asarray(statics.pose, dtype=np.float64).reshape(-1, 3)
    s_size = np.asarray(statics.size, dtype=np.float64).reshape(-1, 2)
    s_dist = np.linalg.norm(s_pose[:, :2] - ego_center, axis=1)
    s_keep = np.nonzero(s_dist <= config.map_radius)[0]
    s_keep = np.sort(s_keep[np.argsort(s_dist[s_keep], kind="stable")][:config.max_static_objects])
    s_pose, s_size = s_pose[s_keep], s_size[s_keep]
    s_ids = [statics.track_ids[i] for i in s_keep]
    for name, arr in (("agent poses", a_pose), ("agent velocities", a_vel), ("agent sizes", a_size),
                      ("static poses", s_pose), ("static sizes", s_size)):
        if not np.isfinite(arr).all():
            raise ValueError(f"scene {scene.token!r}: non-finite {name}")

    n_agents, n_static = len(a_ids), len(s_ids)
    ratios = tuple(config.velocity_ratios)
    speed = np.hypot(a_vel[:, 0], a_vel[:, 1])
    res = max(int(config.observation_resolution_steps), 1)
    max_step = config.horizon_steps + max(config.ttc_offsets, default=0)
    n_samples = max_step // res + 1
    times = torch.arange(n_samples, **f64) * res * config.dt  # [S]
    a_center = torch.as_tensor(a_pose[:, :2] - origin, **f64)
    a_heading = torch.as_tensor(a_pose[:, 2], **f64)
    if config.forecast == "log":
        ratios = (1.0,)  # one polygon per agent: where the log has it
        dyn_centers, dyn_heading = _log_forecast(scene, a_idx[keep], a_pose, origin, res, n_samples, f64)
    else:
        a_dir = torch.stack([torch.cos(a_heading), torch.sin(a_heading)], -1) * torch.as_tensor(speed, **f64)[:, None]
        ratio_t = torch.as_tensor(ratios, **f64)
        # [S, R, A, 2] forecast centres: x + t·ratio·|v|·(cos ψ, sin ψ)
        dyn_centers = a_center + times[:, None, None, None] * ratio_t[None, :, None, None] * a_dir[None, None]
        dyn_centers = dyn_centers.reshape(n_samples, len(ratios) * n_agents, 2)
        dyn_heading = a_heading.repeat(len(ratios))[None].expand(n_samples, -1)
    s_center = torch.as_tensor(s_pose[:, :2] - origin, **f64)[None].expand(n_samples, -1, -1)
    centers = torch.cat([dyn_centers, s_center], 1)  # [S, M, 2]
    heading = torch.cat([a_heading.repeat(len(ratios)), torch.as_tensor(s_pose[:, 2], **f64)])  # at t = 0
    sample_heading = torch.cat([dyn_heading, torch.as_tensor(s_pose[:, 2], **f64)[None].expand(n_samples, -1)], 1)
    # sizes are (width, length)
    length = torch.as_tensor(np.concatenate([np.tile(a_size[:, 1], len(ratios)), s_size[:, 1]]), **f64)
    width = torch.as_tensor(np.concatenate([np.tile(a_size[:, 0], len(ratios)), s_size[:, 0]]), **f64)
    corners = box_corners(centers, sample_heading, length[None], width[None])
    poly_object = torch.cat([torch.arange(n_agents, device=dev).repeat(len(ratios)),
                             n_agents + torch.arange(n_static, device=dev)])
    poly_nominal = torch.cat([torch.arange(len(ratios) * n_agents, device=dev) >= (len(ratios) - 1) * n_agents,
                              torch.ones(n_static, dtype=torch.bool, device=dev)])
    object_ids = a_ids + s_ids
    is_agent = torch.cat([torch.ones(n_agents, dtype=torch.bool), torch.zeros(n_static, dtype=torch.bool)]).to(dev)
    stopped = torch.cat([torch.as_tensor(speed <= config.stopped_speed_threshold),
                         torch.ones(n_static, dtype=torch.bool)]).to(dev)
    obj_heading = torch.cat([a_heading, torch.as_tensor(s_pose[:, 2], **f64)])

    ego_heading_t = torch.tensor(ego_pose[2], **f64)
    ego_center_local = torch.as_tensor(ego_center - origin, **f64)
    ego_box = box_corners(ego_center_local, ego_heading_t, vehicle.length, vehicle.width)  # [4, 2]
    overlap0 = boxes_overlap(ego_box.expand(corners.shape[1], 4, 2), corners[0]) if corners.shape[1] else \
        torch.zeros(0, dtype=torch.bool, device=dev)
    collided = torch.zeros(len(object_ids), dtype=torch.bool, device=dev)
    collided.scatter_(0, poly_object[overlap0], True)

    # --- map ------------------------------------------------------------------------------------------------------
    lanes = scene.map.lanes
    lane_dict = scene.map.lane_by_id()
    route_ids = [str(r) for r in scene.route_roadblock_ids]
    route_index = {rid: i for i, rid in enumerate(route_ids)}
    on_route = [lane.roadblock_id in route_index for lane in lanes]
    polys = [lane_polygon(lane) for lane in lanes]  # global: PolygonIndex caches their triangles across steps
    drivable_polys, drivable_flags = [], []
    # PDM keeps the drivable-area polygons within map_radius of the ego
    reach = config.map_radius + 4.0 * vehicle.length

    def near(ring: np.ndarray) -> bool:
        return len(ring) >= 3 and float(np.abs(np.clip(0.0, ring.min(0), ring.max(0))).max()) <= reach

    for lane, ring, flag in zip(lanes, polys, on_route):
        if (flag or not config.drivable_area_on_route_only) and near(ring - origin):
            drivable_polys.append(ring)
            drivable_flags.append(flag)
    for park in scene.map.car_parks:
        ring = np.asarray(park, dtype=np.float64)
        if near(ring - origin):
            drivable_polys.append(ring)
            drivable_flags.append(False)
    drivable = PolygonIndex(drivable_polys, device=dev, origin=origin)
    red = [(lane.id, ring) for lane, ring, flag in zip(lanes, polys, on_route)
           if flag and lane.is_connector and lane.traffic_light == TrafficLight.RED]
    red_index = PolygonIndex([r for _, r in red], device=dev, origin=origin)
    ego_points0 = torch.cat([ego_box, ego_center_local[None]])
    red_collided = red_index.contains(ego_points0).any(0)
    intersections = PolygonIndex([np.asarray(p, dtype=np.float64) for p in scene.map.intersections], device=dev,
                                 origin=origin)

    route_lanes = [lane for lane, flag in zip(lanes, on_route) if flag and len(lane.centerline) >= 1]
    lane_pts = []
    for lane in route_lanes:
        pts = np.asarray(lane.centerline, dtype=np.float64) - origin
        if len(pts) > 50:
            pts = pts[::5]
        lane_pts.append(pts)
    p_max = max((len(p) for p in lane_pts), default=1)
    lp = np.zeros((len(lane_pts), p_max, 2))
    lh = np.zeros((len(lane_pts), p_max))
    lv = np.zeros((len(lane_pts), p_max), bool)
    for i, pts in enumerate(lane_pts):
        lp[i, :len(pts)], lp[i, len(pts):] = pts, pts[-1]
        lh[i, :len(pts)], lh[i, len(pts):] = _headings(pts), _headings(pts)[-1]
        lv[i, :len(pts)] = True

    route_polys = [ring for ring, flag in zip(polys, on_route) if flag]
    start = _starting_lane([ln for ln, f in zip(lanes, on_route) if f], route_polys, ego_pose)
    speed_limit = _lane_speed_limit(start, lane_dict)
    centerline = nearby = None
    lead = None
    if start is not None:
        cl = _route_centerline(start, lane_dict, route_index) - origin
        if len(cl) >= 2:
            s0 = float(_project(ego_center_local.cpu().numpy()[None], cl)[0])
            length_ahead = max(4.0 * speed_limit, config.progress_min_length) if speed_limit is not None else \
                config.progress_min_length
            nearby_np = _substring(cl, s0, length_ahead)
            centerline = torch.as_tensor(cl, **f64)
            nearby = torch.as_tensor(nearby_np, **f64)
            lead = _lead_agent(nearby, centers, corners, heading, length, width, poly_object, poly_nominal,
                               is_agent, collided, ego_box, vehicle, n_samples)
    return Observation(
        origin=origin, device=dev, object_ids=object_ids, object_is_agent=is_agent, object_is_stopped=stopped,
        object_heading=obj_heading, object_collided=collided, poly_object=poly_object, poly_is_nominal=poly_nominal,
        poly_radius=0.5 * torch.hypot(length, width), poly_corners=corners, poly_centers=centers,
        resolution_steps=res, drivable=drivable, drivable_on_route=torch.as_tensor(drivable_flags, dtype=torch.bool,
                                                                                   device=dev),
        red_lights=red_index, red_light_ids=[i for i, _ in red], red_light_collided=red_collided,
        intersections=intersections, route_lane_points=torch.as_tensor(lp, **f64),
        route_lane_heading=torch.as_tensor(lh, **f64), route_lane_valid=torch.as_tensor(lv, device=dev),
        centerline=centerline, nearby_centerline=nearby, speed_limit=speed_limit, lead_object=lead,
    )


GONE = 1.0e6  # [m] where a log forecast puts an agent at the samples the log no longer has it (never met)


def _log_forecast(scene: Scene, rows: np.ndarray, pose_now: np.ndarray, origin: np.ndarray, res: int, n_samples: int,
                  f64) -> "tuple[torch.Tensor, torch.Tensor]":
    """Centres [S, A, 2] and headings [S, A] of agents `rows` of `scene.agents` at the forecast samples (step s·res,
    0.1 s apart) as the log has them (`scene.agents_future`, sample j at (j + 1)·0.1 s). Sample 0 is now; past the
    log's last future sample the last one is held; where the log has lost an agent it is moved out of reach."""
    future = scene.agents_future
    if future is None:
        raise ValueError(f"scene {scene.token!r}: the log forecast (ScorerConfig.forecast='log') needs the agents' "
                         f"future; build the scene with SceneBuilderConfig(future_samples > 0)")
    steps = np.arange(n_samples) * res
    n = len(rows)
    pose = np.empty((n_samples, n, 3))
    pose[0] = pose_now
    if n_samples > 1:
        gone = np.array([origin[0] + GONE, origin[1] + GONE, 0.0])
        if future.pose.shape[1] == 0 or n == 0:
            pose[1:] = gone
        else:
            j = np.minimum(steps[1:] - 1, future.pose.shape[1] - 1)
            later = np.transpose(future.pose[rows][:, j], (1, 0, 2))  # [S - 1, A, 3]
            seen = np.transpose(future.valid[rows][:, j])  # [S - 1, A]
            pose[1:] = np.where(seen[..., None], later, gone)
    if not np.isfinite(pose).all():
        raise ValueError(f"scene {scene.token!r}: non-finite agent poses in the log's future")
    return torch.as_tensor(pose[..., :2] - origin, **f64), torch.as_tensor(pose[..., 2], **f64)


def _lead_agent(nearby, centers, corners, heading, length, width, poly_object, poly_nominal, is_agent, collided,
                ego_box, vehicle, n_samples) -> Optional[int]:
    """Nearest agent (ratio-1.0 forecast at 0.2 s) whose box touches the ego-width corridor along the nearby
    centerline, with its centre ahead of the ego's projection."""
    sample = min(1, n_samples - 1)
    cand = torch.nonzero(poly_nominal & is_agent[poly_object] & ~collided[poly_object]).flatten()
    if len(cand) == 0:
        return None
    c = centers[sample, cand]
    d = point_box_distance(nearby[:, None, :], c[None], heading[cand][None], length[cand][None], width[cand][None])
    in_corridor = d.amin(0) <= vehicle.half_width
    ego_s = project_on_polyline(ego_box.mean(0)[None], nearby)[0]
    ahead = project_on_polyline(c, nearby) > ego_s
    ok = in_corridor & ahead
    if not ok.any():
        return None
    cand = cand[ok]
    dist = box_distance(ego_box.expand(len(cand), 4, 2), corners[sample, cand])
    return int(poly_object[cand[dist.argmin()]])
