"""The core planner interface of the closed-loop harness, and three planners: log replay, IDM and the teacher.

The interface mirrors nuplan-devkit's `AbstractPlanner` without the devkit: a planner is initialised once per
scenario with the route, the goal and the map (`PlannerInitialization`), then asked at every 0.1 s step for a plan
from the `Scene` of that step (ego history from the simulation, agents from the log or the IDM agents, that step's
traffic lights). A plan is 80 rear-axle poses (x, y, heading) in the GLOBAL frame at t = 0.1 … 8.0 s; the runner
prepends the current pose and tracks it with the two-stage controller, as the devkit does with an
`InterpolatedTrajectory` that starts at the current state. A planner whose trajectory starts somewhere else (the
devkit's log-future and IDM planners start at the log's / the path's pose) may return 81 poses, t = 0 … 8.0 s; the
controller then tracks that reference from the ego's actual state.

- `LogReplayPlanner` — the devkit's `LogFuturePlanner` (an oracle): the log's ego future, 16 poses over 8 s from the
  log's current state, linearly interpolated to 0.1 s.
- `IDMPlanner` — the devkit's `IDMPlanner`: a breadth-first lane route through the route roadblocks, longitudinal
  IDM along its baselines against the nearest object on the expanded path (16 forward-Euler steps of 0.5 s).
- `TeacherPlanner` — the DiffusionPlanner teacher (`rapid_planner.teacher.Teacher`) on `build_features`; one model
  call per step.
"""
from __future__ import annotations

import abc
import math
import time
from collections import deque
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import shapely

from rapid_planner.data.nuplan_map import VectorMap
from rapid_planner.data.scene import Scene, TrafficLight
from rapid_planner.sim.vehicle import VehicleParameters
from rapid_planner.timing import plan_times



@dataclass
class ScenarioLog:
    """What an oracle planner may read of the scenario: the log's ego poses and the frame of each iteration."""

    timestamps_us: np.ndarray  # [F] int64 timestamps of every log frame (20 Hz)
    rear_axle: np.ndarray  # [F, 3] float64 rear-axle x, y, heading of every log frame
    iteration_frames: np.ndarray  # [N] int64 log frame of each scenario iteration


@dataclass
class PlannerInitialization:
    """What a planner gets once per scenario (the devkit's `PlannerInitialization`)."""

    route_roadblock_ids: List[str]  # route in driving order
    mission_goal: Optional[np.ndarray]  # [3] x, y, heading (global) or None
    map_api: VectorMap  # rapid_planner.data.nuplan_map.VectorMap
    scenario_log: Optional[ScenarioLog] = None  # the log, given only to planners with `requires_scenario`


class Planner(abc.ABC):
    """A closed-loop planner: `initialize` once per scenario, then `compute_plan` every step."""

    requires_scenario: bool = False  # True only for oracles (log replay)

    def name(self) -> str:
        """Planner name (results are filed under it)."""
        return type(self).__name__

    @abc.abstractmethod
    def initialize(self, initialization: PlannerInitialization) -> None:
        """Prepare for a scenario (load models here, not in `__init__`)."""

    @abc.abstractmethod
    def compute_plan(self, scene: Scene) -> np.ndarray:
        """[80, 3] float64 rear-axle x, y, heading in the GLOBAL frame at t = 0.1 … 8.0 s (or [81, 3] from t = 0)."""

    def report(self) -> Dict[str, float]:
        """Optional timings of the last step (feature_ms, inference_ms, …)."""
        return {}


# ------------------------------------------------------------------------------------------------ frame helpers
def ego_to_global(plan_ego: np.ndarray, ego_pose: np.ndarray) -> np.ndarray:
    """Poses [..., 3] (x, y, heading) in the frame of `ego_pose` [3] → global frame."""
    plan = np.asarray(plan_ego, dtype=np.float64)
    x0, y0, h0 = (float(v) for v in np.asarray(ego_pose, dtype=np.float64)[:3])
    c, s = math.cos(h0), math.sin(h0)
    out = np.empty(plan.shape[:-1] + (3,), dtype=np.float64)
    out[..., 0] = x0 + c * plan[..., 0] - s * plan[..., 1]
    out[..., 1] = y0 + s * plan[..., 0] + c * plan[..., 1]
    out[..., 2] = _wrap(h0 + plan[..., 2])
    return out


def global_to_ego(poses: np.ndarray, ego_pose: np.ndarray) -> np.ndarray:
    """Global poses [..., 3] → the frame of `ego_pose` [3] (inverse of `ego_to_global`)."""
    poses = np.asarray(poses, dtype=np.float64)
    x0, y0, h0 = (float(v) for v in np.asarray(ego_pose, dtype=np.float64)[:3])
    c, s = math.cos(h0), math.sin(h0)
    dx, dy = poses[..., 0] - x0, poses[..., 1] - y0
    return np.stack([c * dx + s * dy, -s * dx + c * dy, _wrap(poses[..., 2] - h0)], -1)


def _wrap(angle):
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def interpolate_poses(times: np.ndarray, poses: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Linear interpolation of poses [T, 3] at `times` [T] to `query` [Q] (heading unwrapped, then re-wrapped);
    queries past the last time hold the last pose."""
    poses = np.asarray(poses, dtype=np.float64)
    heading = np.unwrap(poses[:, 2])
    out = np.stack([np.interp(query, times, poses[:, 0]), np.interp(query, times, poses[:, 1]),
                    np.interp(query, times, heading)], -1)
    out[:, 2] = _wrap(out[:, 2])
    return out


# ------------------------------------------------------------------------------------------------ log replay
class LogReplayPlanner(Planner):
    """The log's ego future from the current iteration (devkit `LogFuturePlanner`, num_poses 16 over 8 s).

    :param num_poses: log poses over the horizon (the devkit default 16: every 0.5 s).
    :param horizon_s: [s] future horizon.
    """

    requires_scenario = True

    def __init__(self, num_poses: int = 16, horizon_s: float = 8.0) -> None:
        self.num_poses, self.horizon_s = int(num_poses), float(horizon_s)
        self._log: Optional[ScenarioLog] = None
        self._last: Optional[Tuple[np.ndarray, np.ndarray]] = None  # (timestamps, poses) of the last log future

    def name(self) -> str:
        return "log_replay"

    def initialize(self, initialization: PlannerInitialization) -> None:
        if initialization.scenario_log is None:
            raise ValueError("LogReplayPlanner needs the scenario log (PlannerInitialization.scenario_log)")
        self._log = initialization.scenario_log
        self._last = None

    def compute_plan(self, scene: Scene) -> np.ndarray:
        log = self._log
        if log is None:
            raise RuntimeError("LogReplayPlanner.compute_plan called before initialize")
        if not 0 <= scene.iteration < len(log.iteration_frames):
            raise ValueError(f"iteration {scene.iteration} outside the scenario's {len(log.iteration_frames)}")
        frame = int(log.iteration_frames[scene.iteration])
        step = int(round(self.horizon_s / self.num_poses / 0.05))  # log rows between poses (20 Hz log)
        frames = frame + step * np.arange(0, self.num_poses + 1)
        if frames[-1] < len(log.rear_axle):
            self._last = (log.timestamps_us[frames].astype(np.int64), log.rear_axle[frames].copy())
        elif self._last is None:  # the devkit keeps its previous trajectory when the log ends
            raise ValueError(f"the log has no {self.horizon_s} s ego future after iteration {scene.iteration}")
        times_us, poses = self._last
        query = (int(scene.timestamp_us) - int(times_us[0])) * 1e-6 + np.concatenate([[0.0], plan_times()])
        return interpolate_poses((times_us - times_us[0]) * 1e-6, poses, query)  # held at its end


# ------------------------------------------------------------------------------------------------ IDM planner
@dataclass
class IDMPlannerConfig:
    """The devkit's `idm_planner.yaml`."""

    target_velocity: float = 10.0  # [m/s] desired velocity in free traffic
    min_gap_to_lead_agent: float = 1.0  # [m] minimum relative distance to the lead vehicle
    headway_time: float = 1.5  # [s] desired time headway
    accel_max: float = 1.0  # [m/s²] maximum acceleration
    decel_max: float = 3.0  # [m/s²] maximum deceleration (positive)
    planned_trajectory_samples: int = 16  # IDM steps of the plan
    planned_trajectory_sample_interval: float = 0.5  # [s] IDM step (forward Euler)
    occupancy_map_radius: float = 40.0  # [m] objects farther from the ego centre are ignored


def idm_acceleration(v: np.ndarray, gap: np.ndarray, v_lead: np.ndarray, length_rear: np.ndarray,
                     target_velocity, min_gap, headway, accel_max, decel_max) -> np.ndarray:
    """IDM acceleration (devkit `IDMPolicy.idm_model`, exponent 4), unclipped; broadcasts over agents.

    s* = s0 + v·T + v·(v − v_lead) / (2·√(a·b)),  s = max(gap − l_r, s0),  dv/dt = a·(1 − (v/v0)⁴ − (s*/s)²).
    """
    s_star = min_gap + v * headway + v * (v - v_lead) / (2.0 * np.sqrt(accel_max * decel_max))
    s_alpha = np.maximum(gap - length_rear, min_gap)
    return accel_max * (1.0 - (v / target_velocity) ** 4 - (s_star / s_alpha) ** 2)


def idm_euler_step(v: np.ndarray, gap, v_lead, length_rear, dt: float, target_velocity, min_gap, headway,
                   accel_max, decel_max) -> Tuple[np.ndarray, np.ndarray]:
    """One forward-Euler IDM step from progress 0: (progress made, new velocity ≥ 0) (devkit
    `solve_forward_euler_idm_policy` followed by the agents' / planner's `max(v, 0)`)."""
    acc = idm_acceleration(v, gap, v_lead, length_rear, target_velocity, min_gap, headway, accel_max, decel_max)
    acc = np.clip(acc, -decel_max, accel_max)
    return dt * v, np.maximum(v + dt * acc, 0.0)


class Path:
    """A polyline with arc length (the devkit's `InterpolatedPath` of a list of poses; repeated points dropped)."""

    def __init__(self, points: np.ndarray) -> None:
        pts = np.asarray(points, dtype=np.float64)[:, :2]
        if len(pts) >= 2:
            keep = np.ones(len(pts), bool)
            keep[1:] = ~np.isclose(np.hypot(*np.diff(pts, axis=0).T), 0.0)
            pts = pts[keep]
        if len(pts) < 2:
            raise ValueError("a path needs at least two distinct points")
        self.points = pts
        seg = np.diff(pts, axis=0)
        self.progress = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
        heading = np.arctan2(seg[:, 1], seg[:, 0])
        self.heading = np.unwrap(np.concatenate([heading, heading[-1:]]))
        self.line = shapely.LineString(pts)

    @property
    def length(self) -> float:
        return float(self.progress[-1])

    def state_at(self, s) -> np.ndarray:
        """Poses [..., 3] at arc lengths `s` (clamped to the path)."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        out = np.stack([np.interp(s, self.progress, self.points[:, 0]), np.interp(s, self.progress, self.points[:, 1]),
                        np.interp(s, self.progress, self.heading)], -1)
        out[..., 2] = _wrap(out[..., 2])
        return out

    def trimmed_line(self, start: float, end: float):
        """The sub-line between arc lengths `start` and `end` (shapely), a point when they coincide."""
        start, end = max(0.0, min(start, self.length)), max(0.0, min(end, self.length))
        if end - start < 1e-9:
            return shapely.Point(*self.state_at(start)[:2])
        inside = (self.progress > start) & (self.progress < end)
        pts = np.concatenate([self.state_at(start)[None, :2], self.points[inside], self.state_at(end)[None, :2]])
        return shapely.LineString(pts)


def _box_polygons(pose: np.ndarray, length, width) -> np.ndarray:
    """shapely polygons of oriented boxes (centre pose [M, 3], length / width [M] or scalar)."""
    pose = np.atleast_2d(pose)
    c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    hl = np.broadcast_to(np.asarray(length, dtype=np.float64) / 2, c.shape)
    hw = np.broadcast_to(np.asarray(width, dtype=np.float64) / 2, c.shape)
    signs = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=np.float64)
    dl, dw = signs[:, 0] * hl[:, None], signs[:, 1] * hw[:, None]
    x = pose[:, 0, None] + dl * c[:, None] - dw * s[:, None]
    y = pose[:, 1, None] + dl * s[:, None] + dw * c[:, None]
    return shapely.polygons(np.stack([x, y], -1))


def lane_route_bfs(vector_map: VectorMap, start: str, candidates: Sequence[str], target_block: str,
                   target_depth: int) -> Tuple[List[str], bool]:
    """Breadth-first search over lanes / connectors of the route (devkit `BreadthFirstSearch.search`)."""
    candidate_set = set(candidates)
    queue = deque([start, None])
    parent: Dict[str, Optional[str]] = {f"{start}_1": None}
    end_edge, end_depth, depth, found = start, 1, 1, False
    while queue:
        current = queue.popleft()
        if depth > target_depth:
            break
        if current is None:
            depth += 1
            queue.append(None)
            if queue[0] is None:
                break
            continue
        if _lane_block(vector_map, current) == target_block and depth == target_depth:
            end_edge, end_depth, found = current, depth, True
            break
        for nxt in _outgoing(vector_map, current):
            if nxt in candidate_set:
                queue.append(nxt)
                parent[f"{nxt}_{depth + 1}"] = current
                end_edge, end_depth = nxt, depth + 1
    path = [end_edge]
    while parent.get(f"{end_edge}_{end_depth}") is not None:
        end_edge = parent[f"{end_edge}_{end_depth}"]
        end_depth -= 1
        path.append(end_edge)
    return path[::-1], found


def _outgoing(vector_map: VectorMap, lane_id: str) -> List[str]:
    if lane_id in vector_map.lane_successors:
        return list(vector_map.lane_successors[lane_id])
    entry = vector_map.connector_entry.get(lane_id)
    return [entry] if entry else []


def _lane_block(vector_map: VectorMap, lane_id: str) -> str:
    return vector_map.lane_roadblock.get(lane_id) or vector_map.connector_roadblock.get(lane_id, "")


class IDMPlanner(Planner):
    """IDM along a lane route through the route roadblocks (devkit `IDMPlanner` with `idm_planner.yaml`)."""

    def __init__(self, config: Optional[IDMPlannerConfig] = None,
                 vehicle: VehicleParameters = VehicleParameters()) -> None:
        self.config = config or IDMPlannerConfig()
        self.vehicle = vehicle
        self._map: Optional[VectorMap] = None
        self._blocks: List[str] = []
        self._candidates: List[str] = []
        self._path: Optional[Path] = None
        self._target_velocity = self.config.target_velocity

    def name(self) -> str:
        return "idm"

    def initialize(self, initialization: PlannerInitialization) -> None:
        vm = initialization.map_api
        self._map = vm
        self._blocks = [b for b in initialization.route_roadblock_ids if vm.has_roadblock(b)]
        if not self._blocks:
            raise ValueError("IDMPlanner: none of the route roadblocks exists in the map")
        self._candidates = [lane for b in self._blocks for lane in vm.block_interior(b)]
        self._path = None
        self._target_velocity = self.config.target_velocity

    # -------------------------------------------------------------------------------------------- route
    def _start_edge(self, center: np.ndarray, footprint) -> str:
        vm = self._map
        blocks = self._blocks[:2]
        best, best_distance = None, math.inf
        point = shapely.Point(float(center[0]), float(center[1]))
        for block in blocks:
            for lane in vm.block_interior(block):
                polygon = shapely.Polygon(vm.lane(lane).polygon)
                if polygon.contains(point):
                    return lane
                distance = polygon.distance(footprint)
                if distance < best_distance:
                    best, best_distance = lane, distance
        if best is None:
            raise ValueError("IDMPlanner: no starting lane in the first two route roadblocks")
        return best

    def _init_path(self, scene: Scene) -> None:
        vm = self._map
        center, footprint = self._center_and_footprint(scene.ego.current)
        start = self._start_edge(center, footprint)
        offset = 1 if len(self._blocks) > 1 and _lane_block(vm, start) == self._blocks[1] else 0
        route, _ = lane_route_bfs(vm, start, self._candidates, self._blocks[-1], len(self._blocks[offset:]))
        speed = float(np.hypot(*scene.ego.velocity[-1]))
        limit = vm.lane(route[0]).speed_limit_mps or self.config.target_velocity
        self._target_velocity = limit if limit > speed else speed
        points = np.concatenate([vm.lane(lane).centerline for lane in route])
        self._path = Path(points)

    def _center_and_footprint(self, rear_axle: np.ndarray):
        r = self.vehicle.rear_axle_to_center
        center = np.array([rear_axle[0] + r * math.cos(rear_axle[2]), rear_axle[1] + r * math.sin(rear_axle[2]),
                           rear_axle[2]])
        return center, _box_polygons(center[None], self.vehicle.length, self.vehicle.width)[0]

    # -------------------------------------------------------------------------------------------- objects
    def _objects(self, scene: Scene, center: np.ndarray):
        """(polygons, speed along own heading, heading, is_agent) of objects within the occupancy radius, plus red
        route connectors (as polygons with `is_red`)."""
        agents, statics = scene.agents, scene.static_objects
        polys, speed, heading, kind = [], [], [], []
        if len(agents):
            valid = agents.valid[:, -1]
            pose, size, vel = agents.pose[valid, -1], agents.size[valid, -1], agents.velocity[valid, -1]
            near = np.hypot(pose[:, 0] - center[0], pose[:, 1] - center[1]) < self.config.occupancy_map_radius
            pose, size, vel = pose[near], size[near], vel[near]
            polys.extend(_box_polygons(pose, size[:, 1], size[:, 0]))
            speed.extend(np.hypot(vel[:, 0], vel[:, 1]))
            heading.extend(pose[:, 2])
            kind.extend([1] * len(pose))
        if len(statics):
            pose, size = statics.pose, statics.size
            near = np.hypot(pose[:, 0] - center[0], pose[:, 1] - center[1]) < self.config.occupancy_map_radius
            polys.extend(_box_polygons(pose[near], size[near, 1], size[near, 0]))
            speed.extend([0.0] * int(near.sum()))
            heading.extend(pose[near, 2])
            kind.extend([0] * int(near.sum()))
        candidate_set = set(self._candidates)
        for connector, status in scene.traffic_lights.items():
            if status == TrafficLight.RED and connector in candidate_set:
                polys.append(shapely.Polygon(self._map.lane(connector).polygon))
                speed.append(0.0)
                heading.append(0.0)
                kind.append(2)
        return (np.array(polys, dtype=object), np.array(speed, dtype=np.float64), np.array(heading, np.float64),
                np.array(kind, dtype=np.int64))

    def compute_plan(self, scene: Scene) -> np.ndarray:
        if self._map is None:
            raise RuntimeError("IDMPlanner.compute_plan called before initialize")
        if self._path is None:
            self._init_path(scene)
        cfg, path = self.config, self._path
        center, footprint = self._center_and_footprint(scene.ego.current)
        polys, speeds, headings, kinds = self._objects(scene, center)
        tree = shapely.STRtree(polys) if len(polys) else None
        progress = float(path.line.project(shapely.Point(center[0], center[1])))
        body_v = scene.ego.velocity[-1]
        velocity = float(body_v[0])  # the centre's longitudinal velocity equals the rear axle's
        horizon = cfg.planned_trajectory_samples * cfg.planned_trajectory_sample_interval
        states = [path.state_at(progress)]
        pose_center = states[0]
        for _ in range(cfg.planned_trajectory_samples):
            gap, v_lead, l_rear = path.length - progress, 0.0, self.vehicle.length / 2
            if tree is not None:
                lo = max(0.0, min(progress, path.length))
                hi = max(0.0, min(progress + abs(self._target_velocity) * horizon, path.length))
                corridor = path.trimmed_line(lo, hi).buffer(self.vehicle.width / 2, cap_style="square")
                expanded = shapely.union(corridor, footprint)
                hits = tree.query(expanded, predicate="intersects")
                if len(hits):
                    distances = shapely.distance(footprint, polys[hits])
                    k = int(hits[int(np.argmin(distances))])
                    gap, l_rear = float(np.min(distances)), 0.0
                    if kinds[k] == 1:
                        v_lead = speeds[k] * math.cos(_wrap(headings[k] - pose_center[2]))
            ds, velocity_new = idm_euler_step(np.float64(velocity), gap, v_lead, l_rear,
                                              cfg.planned_trajectory_sample_interval, self._target_velocity,
                                              cfg.min_gap_to_lead_agent, cfg.headway_time, cfg.accel_max,
                                              cfg.decel_max)
            progress, velocity = progress + float(ds), float(velocity_new)
            pose_center = path.state_at(progress)
            states.append(pose_center)
            footprint = _box_polygons(pose_center[None], self.vehicle.length, self.vehicle.width)[0]
        centers = np.stack(states)
        r = self.vehicle.rear_axle_to_center
        rear = centers.copy()
        rear[:, 0] -= r * np.cos(centers[:, 2])
        rear[:, 1] -= r * np.sin(centers[:, 2])
        times = cfg.planned_trajectory_sample_interval * np.arange(len(rear))
        return interpolate_poses(times, rear, np.concatenate([[0.0], plan_times()]))  # starts on the path


# ------------------------------------------------------------------------------------------------ teacher
class TeacherPlanner(Planner):
    """The DiffusionPlanner teacher: `build_features(scene)` → `Teacher.plan` → global poses; one model call a step.

    :param checkpoint: a teacher checkpoint (official folder / .pth, or ours); ignored when `teacher` is given.
    :param device: torch device ("cuda" when available if None).
    :param teacher: an already loaded `Teacher` (shared between scenarios of a process).
    """

    def __init__(self, checkpoint: Optional[str] = None, device: Optional[str] = None, teacher=None,
                 seed: int = 0) -> None:
        self.checkpoint, self.device, self.seed = checkpoint, device, int(seed)
        self._teacher = teacher
        self._feature_cfg = None
        self._timings: Dict[str, float] = {}

    def name(self) -> str:
        return "teacher"

    def initialize(self, initialization: PlannerInitialization) -> None:
        import torch

        from rapid_planner.features.diffusion_planner_features import FeatureConfig
        from rapid_planner.teacher import Teacher

        if self._teacher is None:
            if self.checkpoint is None:
                raise ValueError("TeacherPlanner needs a checkpoint (or a loaded teacher)")
            device = self.device or ("cuda" if torch.cuda.is_available() else "cpu")
            self._teacher = _cached_teacher(str(self.checkpoint), device)
        self._feature_cfg = FeatureConfig.from_model_config(self._teacher.config)
        self._generator = torch.Generator(device=self._teacher.device).manual_seed(self.seed)

    def compute_plan(self, scene: Scene) -> np.ndarray:
        import torch

        from rapid_planner.features.diffusion_planner_features import build_features, to_torch

        if self._teacher is None:
            raise RuntimeError("TeacherPlanner.compute_plan called before initialize")
        t0 = time.perf_counter()
        raw = build_features(scene, self._feature_cfg)
        inputs = to_torch({k: v[None] for k, v in raw.items()}, self._teacher.device)
        t1 = time.perf_counter()
        with torch.no_grad():
            noise = self._teacher.noise(1, generator=self._generator)
            plan = self._teacher.plan(inputs, noise=noise)[0].double().cpu().numpy()
        if self._teacher.device.type == "cuda":
            torch.cuda.synchronize(self._teacher.device)
        t2 = time.perf_counter()
        self._timings = {"feature_ms": 1e3 * (t1 - t0), "inference_ms": 1e3 * (t2 - t1)}
        return ego_to_global(plan, scene.ego.current)

    def report(self) -> Dict[str, float]:
        return dict(self._timings)


_TEACHERS: Dict[Tuple[str, str], object] = {}


def _cached_teacher(checkpoint: str, device: str):
    """One teacher per (checkpoint, device) per process (planners are re-created per scenario)."""
    from rapid_planner.teacher import Teacher

    key = (checkpoint, device)
    if key not in _TEACHERS:
        _TEACHERS[key] = Teacher.from_checkpoint(checkpoint, device=device)
    return _TEACHERS[key]


class RAPiDPlanner(Planner):
    """RAPiD (`rapid_planner.deploy.RAPiDPolicy`, imported only when this planner is built): student candidates,
    critic selection; one batched policy call per step."""

    def __init__(self, teacher: str, student: str, critic: Optional[str] = None, device: Optional[str] = None,
                 seed: int = 0, **deploy_overrides) -> None:
        self.paths = dict(teacher=teacher, student=student, critic=critic)
        self.device, self.seed, self.overrides = device, int(seed), deploy_overrides
        self._policy = None
        self._feature_cfg = None
        self._timings: Dict[str, float] = {}

    def name(self) -> str:
        return "rapid"

    def initialize(self, initialization: PlannerInitialization) -> None:
        import torch

        from rapid_planner.features.diffusion_planner_features import FeatureConfig

        if self._policy is None:
            device = self.device or ("cuda" if torch.cuda.is_available() else "cpu")
            key = ("rapid", repr(sorted(self.paths.items())), device, repr(sorted(self.overrides.items())))
            if key not in _TEACHERS:
                from rapid_planner.deploy import RAPiDPolicy

                _TEACHERS[key] = RAPiDPolicy.from_checkpoints(device=device, **self.paths, **self.overrides)
            self._policy = _TEACHERS[key]
        teacher = getattr(self._policy, "teacher", None)
        config = getattr(teacher, "config", None)
        self._feature_cfg = FeatureConfig.from_model_config(config) if config is not None else FeatureConfig()
        # Own noise per scenario: the same seed replays the same candidates whatever ran before in this process.
        self._generator = torch.Generator(device=getattr(self._policy, "device", "cpu")).manual_seed(self.seed)

    def compute_plan(self, scene: Scene) -> np.ndarray:
        from rapid_planner.features.diffusion_planner_features import build_features, to_torch

        t0 = time.perf_counter()
        raw = build_features(scene, self._feature_cfg)
        device = getattr(self._policy, "device", "cpu")
        inputs = to_torch({k: v[None] for k, v in raw.items()}, device)
        t1 = time.perf_counter()
        out = self._policy.plan(inputs, generator=self._generator)
        plan = out.ego_plan[0].detach().double().cpu().numpy()
        t2 = time.perf_counter()
        self._timings = {"feature_ms": 1e3 * (t1 - t0), "inference_ms": 1e3 * (t2 - t1)}
        self._timings.update({k: float(v) for k, v in (getattr(out, "timings", None) or {}).items()
                              if isinstance(v, (int, float))})
        return ego_to_global(plan, scene.ego.current)

    def report(self) -> Dict[str, float]:
        return dict(self._timings)


def build_planner(kind: str, checkpoint: Optional[str] = None, checkpoints: Optional[Dict[str, str]] = None,
                  device: Optional[str] = None, options: Optional[Dict[str, object]] = None) -> Planner:
    """A fresh planner by name: log_replay | idm | teacher (needs `checkpoint`) | rapid (needs `checkpoints`).

    `options` go to the learned planners: `seed` (both) and the `DeployConfig` fields of RAPiD (num_candidates,
    nfe, selection, ...).
    """
    options = dict(options or {})
    if kind == "log_replay":
        return LogReplayPlanner()
    if kind == "idm":
        return IDMPlanner()
    if kind == "teacher":
        return TeacherPlanner(checkpoint=checkpoint, device=device, seed=int(options.get("seed", 0)))
    if kind == "rapid":
        checkpoints = dict(checkpoints or {})
        missing = [k for k in ("teacher", "student") if k not in checkpoints]
        if missing:
            raise ValueError(f"the rapid planner needs checkpoints {missing} (teacher=…, student=…, critic=…)")
        return RAPiDPlanner(device=device, **checkpoints, **options)
    raise ValueError(f"unknown planner {kind!r} (log_replay, idm, teacher, rapid)")
