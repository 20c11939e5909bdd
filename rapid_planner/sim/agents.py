"""Agents of the closed loop: non-reactive log replay, and reactive IDM vehicles along lanes.

Both produce, per iteration, an `ObjectFrame`: every box the devkit's observation holds at that iteration
(`DetectionsTracks`): the metrics score against it and the scene builder turns its agents into the `Scene`'s history.

- `LogAgents` — nuplan-devkit `TracksObservation` (`box_observation`): the log's boxes at each iteration.
- `IDMAgents` — nuplan-devkit `IDMAgents` (`idm_agents_observation.yaml`): the vehicles of iteration 0 that lie in a
  lane (or, inside an intersection, a lane connector) are snapped onto its baseline (skipped when the snapped box
  hits an open-loop object, the ego or an earlier agent) and driven along their lane route by IDM; the route grows by
  the outgoing lane / connector of lowest curvature (not red; with a light only when green) whenever less than
  `minimum_path_length + v0·T` is left. Each step an agent's lead is the object nearest to its projected footprint
  among those its path corridor (path to go, buffered by half its width) touches: the ego, the open-loop objects
  (pedestrians and static objects, from the log), the other agents' projected footprints (box + the path ahead of it
  up to v·T) and the stop lines of red connectors on its route. Agents farther than `radius` from the ego are dropped
  for good. Bicycles are not simulated and not observed (as in the devkit).

Agents are updated one after another in the devkit's order (the order they were built in): an agent's lead is
taken from the footprints of the agents before it as they are after their update this step, of the agents after it as
they were before, exactly as the devkit's occupancy map holds them, so that closed-loop runs of the two agree.

The lead search (`_LeadSearch`) gives `_nearest_lead`'s answers without its two trees per agent: geometries whose
boxes miss the boxes of the corridor's pieces are dropped in numpy, the corridor test and the distances run as
vectorised shapely calls over the rest, and corridors and projected footprints are built only when a test needs them
(with the same shapely calls, so the same geometry). Where the nearest is not unique (distances within `_TIE_M`) the
devkit's trees are built over every geometry (`_nearest_lead`), so ties resolve as the devkit resolves them.
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import shapely
import shapely.ops

from rapid_planner.data.nuplan_map import INTERSECTIONS, LANE_CONNECTORS, LANES, STOP_LINES
from rapid_planner.data.scene import TrafficLight
from rapid_planner.dynamics.vehicle import EgoStateIndex as S
from rapid_planner.dynamics.vehicle import VehicleParameters
from rapid_planner.geometry.angles import wrap_angle
from rapid_planner.geometry.boxes import box_corners, box_polygons
from rapid_planner.geometry.polylines import vertex_headings
from rapid_planner.sim.idm import idm_euler_step

# devkit TrackedObjectType values
VEHICLE, PEDESTRIAN, BICYCLE = 0, 1, 2
TRAFFIC_CONE, BARRIER, CZONE_SIGN, GENERIC_OBJECT = 3, 4, 5, 6
VRU_TYPES = (PEDESTRIAN, BICYCLE)
OBJECT_TYPES = (TRAFFIC_CONE, BARRIER, CZONE_SIGN, GENERIC_OBJECT)
_TIE_M = 1e-9  # [m] nearest distances closer than this are a tie, resolved by the devkit's trees
_BOUNDS_MARGIN_M = 1e-6  # [m] slack of the conservative bounding boxes (rounding of buffer / box vertices)
# relative allowance for a buffer's outline beyond the exact offset (GEOS simplifies a buffer's input line by up to
# 1 % of the distance before offsetting it)
_BUFFER_SLACK = 0.05


@dataclass
class ObjectFrame:
    """The boxes observed at one iteration (the devkit's `DetectionsTracks`), in observation order."""

    track_ids: List[str]  # [M] track tokens
    types: np.ndarray  # [M] int64 devkit TrackedObjectType (0 vehicle, 1 pedestrian, 2 bicycle, 3-6 static)
    pose: np.ndarray  # [M, 3] float64 box-centre x, y, heading (global)
    size: np.ndarray  # [M, 2] float64 width, length
    velocity: np.ndarray  # [M, 2] float64 global vx, vy (0 for static objects)

    def __len__(self) -> int:
        return len(self.track_ids)

    @property
    def is_agent(self) -> np.ndarray:
        """[M] bool, a dynamic agent (vehicle, pedestrian, bicycle)."""
        return self.types <= BICYCLE

    def select(self, mask: np.ndarray) -> "ObjectFrame":
        idx = np.nonzero(mask)[0]
        return ObjectFrame([self.track_ids[i] for i in idx], self.types[idx], self.pose[idx], self.size[idx],
                           self.velocity[idx])

    @staticmethod
    def concat(frames: Sequence["ObjectFrame"]) -> "ObjectFrame":
        return ObjectFrame([t for f in frames for t in f.track_ids], np.concatenate([f.types for f in frames]),
                           np.concatenate([f.pose for f in frames]), np.concatenate([f.size for f in frames]),
                           np.concatenate([f.velocity for f in frames]))

    @staticmethod
    def empty() -> "ObjectFrame":
        return ObjectFrame([], np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 2)), np.zeros((0, 2)))


def log_frame(builder, frame: int) -> ObjectFrame:
    """All boxes of a log frame, in the devkit's TrackedObjects order (type, then DB row)."""
    boxes = builder.boxes
    rows = builder._box_rows(np.array([int(frame)]))
    return ObjectFrame([boxes.track_tokens[k] for k in boxes.track[rows].tolist()], boxes.tracked_type[rows].copy(),
                       boxes.pose[rows].copy(), boxes.size[rows].copy(), boxes.velocity[rows].copy())


class LogAgents:
    """Non-reactive agents: the log's boxes at every iteration (devkit `TracksObservation`)."""

    reactive = False

    def __init__(self, builder) -> None:
        self.builder = builder

    def observation(self, iteration: int) -> ObjectFrame:
        return log_frame(self.builder, self.builder.rows[iteration])

    def step(self, iteration: int, ego_state: np.ndarray) -> None:
        """Advance from `iteration` to `iteration + 1` (nothing to do for log replay)."""


@dataclass
class IDMAgentsConfig:
    """The devkit's `idm_agents_observation.yaml`."""

    target_velocity: float = 10.0  # [m/s] desired velocity in free traffic (when the lane has no speed limit)
    min_gap_to_lead_agent: float = 1.0  # [m] minimum relative distance to the lead
    headway_time: float = 1.5  # [s] desired time headway
    accel_max: float = 1.0  # [m/s²] maximum acceleration
    decel_max: float = 2.0  # [m/s²] maximum deceleration (positive)
    open_loop_types: tuple = (PEDESTRIAN, BARRIER, CZONE_SIGN, TRAFFIC_CONE, GENERIC_OBJECT)  # replayed from the log
    minimum_path_length: float = 20.0  # [m] path kept ahead of each agent
    radius: float = 100.0  # [m] agents farther from the ego centre are removed
    max_route_len: int = 5  # route segments remembered per agent
    curvature_distance: float = 2.0  # [m] point spacing of the curvature estimate at a segment's start


@dataclass
class _AgentPath:
    """An agent's path as the devkit's IDM agent holds it: `create_path_from_se2` into an `InterpolatedPath`.

    Like the devkit, building drops every vertex followed by a repeated one and, because it zips the states with
    their successor differences, the last vertex; the arc lengths stay those of the full polyline.
    """

    points: np.ndarray  # [P, 2] the kept vertices
    progress: np.ndarray  # [P] arc length of each
    heading: np.ndarray  # [P] heading of each, as given (principal or not)

    def __post_init__(self) -> None:
        self._unwrapped = np.unwrap(self.heading)  # what `state` interpolates (the path does not change)
        # the same as Python lists, for `state`'s scalar interpolation
        self._table = (self.progress.tolist(), self.points[:, 0].tolist(), self.points[:, 1].tolist(),
                       self._unwrapped.tolist())

    @staticmethod
    def build(points: np.ndarray, heading: np.ndarray) -> "_AgentPath":
        pts = np.asarray(points, dtype=np.float64)[:, :2]
        heading = np.asarray(heading, dtype=np.float64)
        progress = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        keep = np.nonzero(~np.isclose(np.diff(progress), 0.0))[0]
        if len(keep) < 2:  # the devkit refuses a path of < 2 states; keep the polyline's two ends instead
            keep = np.array([0, len(pts) - 1])
        return _AgentPath(pts[keep], progress[keep], heading[keep])

    @property
    def start(self) -> float:
        return float(self.progress[0])

    @property
    def length(self) -> float:
        """End progress (the devkit's `get_end_progress`)."""
        return float(self.progress[-1])

    def clamp(self, s: float) -> float:
        return max(self.start, min(s, self.length))

    def state(self, s: float) -> np.ndarray:
        """x, y, heading at progress `s` (clamped): linear in x, y and in the unwrapped heading."""
        s = float(self.clamp(s))
        progress, x, y, heading = self._table
        return np.array([_interp(s, progress, x), _interp(s, progress, y),
                         float(wrap_angle(np.float64(_interp(s, progress, heading))))])

    def to_go(self, s: float) -> tuple:
        """(points [Q, 2], headings [Q]) from progress `s` on (devkit `trim_path_up_to_progress`: the state at `s`,
        then the vertices beyond it; at the path's end its last two vertices)."""
        s = self.clamp(s)
        beyond = bisect.bisect_right(self._table[0], s)  # the first vertex beyond s
        if beyond == len(self.progress):
            return self.points[-2:], self.heading[-2:]
        first = self.state(s)
        return (np.concatenate([first[None, :2], self.points[beyond:]]),
                np.concatenate([[first[2]], self.heading[beyond:]]))

    def between(self, start: float, end: float) -> np.ndarray:
        """Points [Q, 2] from progress `start` to `end`, both clamped (devkit `trim_path`)."""
        start, end = self.clamp(start), self.clamp(end)
        after = bisect.bisect_right(self._table[0], start)  # the first vertex beyond start
        before = bisect.bisect_left(self._table[0], end) - 1  # the last vertex before end
        if after == len(self.progress):
            return self.points[-2:]
        if before < 0:
            return self.points[:2]
        return np.concatenate([self.state(start)[None, :2], self.points[after:before + 1], self.state(end)[None, :2]])


def _interp(x: float, xp: List[float], fp: List[float]) -> float:
    """`np.interp(x, xp, fp)` at one point, with numpy's arithmetic and its cases, bit for bit (xp increasing, at
    least two points): fp's ends outside xp, fp[j] at a knot, else slope·(x − xp[j]) + fp[j]."""
    if x != x:  # NaN
        return x
    if x > xp[-1]:
        return fp[-1]
    if x < xp[0]:
        return fp[0]
    j = bisect.bisect_right(xp, x) - 1
    if j == len(xp) - 1 or xp[j] == x:
        return fp[j]
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    value = slope * (x - xp[j]) + fp[j]
    if value != value:  # NaN one way: the other way, as numpy
        value = slope * (x - xp[j + 1]) + fp[j + 1]
        if value != value and fp[j] == fp[j + 1]:
            value = fp[j]
    return value


def curvature_at_start(line: np.ndarray, d: float) -> float:
    """Curvature at a baseline's start from three points d apart (devkit `estimate_curvature_along_path` and
    `compute_curvature`: Heron's formula, 0 for nearly aligned points)."""
    ls = shapely.LineString(line)
    length = ls.length
    s = (0.0, length / 2, length) if length < 2 * d else (0.0, d, 2 * d)
    p1, p2, p3 = (ls.interpolate(v) for v in s)
    a, b, c = p1.distance(p2), p2.distance(p3), p3.distance(p1)
    surface_2 = (a + (b + c)) * (c - (a - b)) * (c + (a - b)) * (a + (b - c))
    if surface_2 < 1e-6:
        return 0.0
    den = a * b * c
    curvature = 4 * (np.sqrt(surface_2) / 4) / den if not np.isclose(den, 0.0) else 0.0
    side = np.sign((p2.x - p1.x) * (p3.y - p1.y) - (p2.y - p1.y) * (p3.x - p1.x))
    return float(side * curvature)


def nearest_pose_on(line, point: np.ndarray, heading_delta: float = 0.5):
    """(pose on the polyline nearest to the point, its arc length) (devkit `get_nearest_pose_from_position`).
    `line`: [P, 2] points, or a shapely line (a merged chain of baselines)."""
    ls = line if isinstance(line, shapely.Geometry) else shapely.LineString(line)
    s = float(ls.project(shapely.Point(float(point[0]), float(point[1]))))
    p1 = ls.interpolate(s)
    p2 = ls.interpolate(s + heading_delta)
    if p1.equals(p2):
        p0 = ls.interpolate(s - heading_delta)
        heading = math.atan2(p1.y - p0.y, p1.x - p0.x)
    else:
        heading = math.atan2(p2.y - p1.y, p2.x - p1.x)
    return np.array([p1.x, p1.y, heading]), s


def segments_containing(vector_map, x: float, y: float, layer: str) -> List[str]:
    """Ids (layer order) of the lanes (`layer` LANES) or lane connectors (LANE_CONNECTORS, their polygons) that contain
    the point (devkit `get_all_map_objects`)."""
    if layer == LANES:
        return vector_map.contains(LANES, x, y)
    point = shapely.Point(x, y)
    return [c for c in vector_map.radius_query(LANE_CONNECTORS, x, y, 50.0)
            if shapely.Polygon(vector_map.lane(c).polygon).contains(point)]


def starting_segment(vector_map, center: np.ndarray, box: Optional[Tuple[float, float]] = None):
    """(lane or connector id the pose lies on, arc length along its baseline), or (None, None) (devkit
    `idm_agents_builder.get_starting_segment`): the lanes containing the point, or inside an intersection the lane
    connectors containing it; the one whose baseline heading at the nearest point is closest to the pose's (plain
    difference, not wrapped, as the devkit's). interPlan's copy also tries the corners of the box (length, width)
    centred at the pose when the centre lies in no segment of the layer."""
    vm = vector_map
    x, y = float(center[0]), float(center[1])
    if vm.contains(LANES, x, y):
        layer = LANES
    elif vm.contains(INTERSECTIONS, x, y):
        layer = LANE_CONNECTORS
    else:
        return None, None
    segments = segments_containing(vm, x, y, layer)
    if not segments and box is not None:
        for corner in box_corners(np.asarray(center[:2], np.float64), float(center[2]), *box):
            segments = segments_containing(vm, float(corner[0]), float(corner[1]), layer)
            if segments:
                break
    if not segments:
        return None, None
    diffs = [abs(nearest_pose_on(vm.lane(seg).centerline, center)[0][2] - center[2]) for seg in segments]
    best = segments[int(np.argmin(diffs))]
    return best, nearest_pose_on(vm.lane(best).centerline, center)[1]


class IDMAgents:
    """Reactive IDM vehicles along lanes (devkit `IDMAgents`), updated for all agents at once.

    :param builder: the scenario's `ScenarioSceneBuilder` (log boxes, traffic lights, map).
    :param initial_ego_state: [11] ego state at iteration 0.
    """

    reactive = True

    def __init__(self, builder, initial_ego_state: np.ndarray, config: Optional[IDMAgentsConfig] = None,
                 vehicle: VehicleParameters = VehicleParameters()) -> None:
        self.builder, self.map = builder, builder.map
        self.config = config or IDMAgentsConfig()
        self.vehicle = vehicle
        self.iteration = 0
        self._build(np.asarray(initial_ego_state, dtype=np.float64))

    # -------------------------------------------------------------------------------------- construction
    def _ego_box(self, ego_state: np.ndarray):
        r = self.vehicle.rear_axle_to_center
        x, y, h = ego_state[S.X], ego_state[S.Y], ego_state[S.HEADING]
        center = np.array([[x + r * math.cos(h), y + r * math.sin(h), h]])
        return center[0], box_polygons(center, self.vehicle.length, self.vehicle.width)[0]

    def initial_objects(self) -> ObjectFrame:
        """The objects of iteration 0 the agents are built from (the log's; a modified world gives its own)."""
        return log_frame(self.builder, self.builder.rows[0])

    def extra_ego_obstacles(self, ego_state: np.ndarray) -> list:
        """Geometries besides the ego's box that the agents treat as the ego this step (the devkit: none)."""
        return []

    def ignored_ego_obstacles(self, i: int, pose: np.ndarray, corridor_bounds: np.ndarray, corridor) -> Sequence[int]:
        """Which of `extra_ego_obstacles` agent i (box centre `pose`) ignores this step; `corridor_bounds` [4] is a
        box containing its path corridor, `corridor()` builds the corridor itself."""
        return ()

    def _build(self, ego_state: np.ndarray) -> None:
        cfg, vm = self.config, self.map
        frame0 = self.initial_objects()
        open_loop = frame0.select(np.isin(frame0.types, cfg.open_loop_types))
        _, ego_poly = self._ego_box(ego_state)
        occupied = list(box_polygons(open_loop.pose, open_loop.size[:, 1], open_loop.size[:, 0])) + [ego_poly]
        ids, types, widths, lengths, routes, paths, progress, velocity, v0 = [], [], [], [], [], [], [], [], []
        snapped_boxes = []
        ego_speed = float(np.hypot(ego_state[S.VELOCITY_X], ego_state[S.VELOCITY_Y]))
        for k in np.nonzero(frame0.types == VEHICLE)[0]:
            token = frame0.track_ids[k]
            if token in ids:
                continue
            segment, s0 = starting_segment(vm, frame0.pose[k])
            if segment is None:
                continue
            lane = vm.lane(segment)
            snapped, _ = nearest_pose_on(lane.centerline, frame0.pose[k])
            width, length = frame0.size[k]
            box = box_polygons(snapped[None], length, width)[0]
            if len(occupied) and shapely.intersects(box, np.array(occupied, dtype=object)).any():
                continue
            occupied.append(box)
            vel = frame0.velocity[k]
            speed = ego_speed if np.isnan(vel).any() else float(np.hypot(vel[0], vel[1]))
            ids.append(token)
            types.append(int(frame0.types[k]))
            widths.append(float(width))
            lengths.append(float(length))
            routes.append([segment])
            paths.append(_AgentPath.build(lane.centerline, vertex_headings(lane.centerline)))
            snapped_boxes.append(box)
            progress.append(float(s0))
            velocity.append(speed)
            v0.append(lane.speed_limit_mps or cfg.target_velocity)
        self.track_ids: List[str] = ids
        self.types = np.array(types, dtype=np.int64)
        self.width, self.length = np.array(widths), np.array(lengths)
        self.routes: List[List[str]] = routes
        self.paths: List[_AgentPath] = paths
        self.progress, self.velocity = np.array(progress, dtype=np.float64), np.array(velocity, dtype=np.float64)
        self.target_velocity = np.array(v0, dtype=np.float64)
        self.alive = np.ones(len(ids), bool)
        self._poses, self._pose_valid = np.zeros((len(ids), 3)), np.zeros(len(ids), bool)  # `_pose`'s cache
        # occupancy geometry of each agent: its box snapped onto the baseline until it has moved once, then its
        # projected footprint; None while a footprint is pending (built from `_footprint_inputs` when first needed)
        self.footprint = np.empty(len(ids), dtype=object)
        self.footprint[:] = snapped_boxes
        # (path points, box, pieces) of a pending footprint (`_set_pending_footprint`)
        self._footprint_inputs: List[Optional[tuple]] = [None] * len(ids)
        # [n, 4] bounding box (xmin, ymin, xmax, ymax) of each footprint: exact when built, conservative when pending
        self._footprint_bounds = shapely.bounds(self.footprint).reshape(len(ids), 4)
        self._connector_stop_lines: Dict[str, list] = {}  # connector → its (id, polygon, bounds) stop lines
        self._open_loop_frame: tuple = (None, None)  # (log row, its open-loop objects), `_open_loop`'s cache

    # -------------------------------------------------------------------------------------- state
    def _bounded(self, i: int) -> float:
        return self.paths[i].clamp(self.progress[i])

    def _pose(self, i: int) -> np.ndarray:
        """Agent i's box-centre pose [3] (kept until its path or progress changes: read it, do not write it)."""
        if not self._pose_valid[i]:
            self._poses[i] = self.paths[i].state(self._bounded(i))
            self._pose_valid[i] = True
        return self._poses[i]

    def observation(self, iteration: int) -> ObjectFrame:
        """Active IDM vehicles, then the open-loop objects of the log at `iteration`."""
        alive = np.nonzero(self.alive)[0]
        pose = np.stack([self._pose(i) for i in alive]) if len(alive) else np.zeros((0, 3))
        vel = self.velocity[alive, None] * np.stack([np.cos(pose[:, 2]), np.sin(pose[:, 2])], -1)
        agents = ObjectFrame([self.track_ids[i] for i in alive], self.types[alive], pose,
                             np.stack([self.width[alive], self.length[alive]], -1), vel)
        return ObjectFrame.concat([agents, self._open_loop(iteration)])

    def _open_loop(self, iteration: int) -> ObjectFrame:
        """The open-loop objects of the log at `iteration` (the last iteration's kept: `step` and `observation` of
        the next iteration both read them)."""
        row = int(self.builder.rows[iteration])
        if self._open_loop_frame[0] != row:
            frame = log_frame(self.builder, row)
            self._open_loop_frame = (row, frame.select(np.isin(frame.types, self.config.open_loop_types)))
        return self._open_loop_frame[1]

    # -------------------------------------------------------------------------------------- route planning
    def _lights(self, iteration: int) -> Dict[str, TrafficLight]:
        return self.builder._lights.get(int(self.builder.rows[iteration]), {})

    def _extend_routes(self, lights: Dict[str, TrafficLight]) -> None:
        cfg, vm = self.config, self.map
        to_go = np.array([p.length for p in self.paths]) - self.progress
        need = self.alive & (to_go < cfg.minimum_path_length + self.target_velocity * cfg.headway_time)
        for i in np.nonzero(need)[0]:
            while self.paths[i].length - self.progress[i] < (cfg.minimum_path_length
                                                             + self.target_velocity[i] * cfg.headway_time):
                end = self.routes[i][-1]
                outgoing = vm.lane_successors.get(end) if end in vm.lane_successors else (
                    [vm.connector_entry[end]] if vm.connector_entry.get(end) else [])
                allowed = []
                for edge in outgoing or []:
                    status = lights.get(edge)
                    if edge in vm.connector_entry and vm.connector_stop_lines(edge):
                        if status == TrafficLight.GREEN:
                            allowed.append(edge)
                    elif status != TrafficLight.RED:
                        allowed.append(edge)
                if not allowed:
                    break
                curvature = [abs(curvature_at_start(vm.lane(e).centerline, cfg.curvature_distance)) for e in allowed]
                new = allowed[int(np.argmin(curvature))]
                self.routes[i] = (self.routes[i] + [new])[-cfg.max_route_len:]
                points, heading = self.paths[i].to_go(self.progress[i])
                line = vm.lane(new).centerline
                self.paths[i] = _AgentPath.build(np.concatenate([points, line[:, :2]]),
                                                 np.concatenate([heading, vertex_headings(line)]))
                self.progress[i] = 0.0
                self._pose_valid[i] = False

    def _stop_lines(self, lights: Dict[str, TrafficLight]) -> Dict[str, list]:
        """Stop lines ((id, polygon, bounds) lists) of the red connectors: those crossing the connector's baseline, else
        the one nearest to its start (devkit `NuPlanLaneConnector.stop_lines`)."""
        out = {}
        for connector, status in lights.items():
            if status != TrafficLight.RED or connector not in self.map.connector_entry:
                continue
            if connector not in self._connector_stop_lines:
                self._connector_stop_lines[connector] = self._connector_stop_lines_of(connector)
            if self._connector_stop_lines[connector]:
                out[connector] = self._connector_stop_lines[connector]
        return out

    def _connector_stop_lines_of(self, connector: str) -> list:
        vm = self.map
        layer = vm.layers[STOP_LINES]
        centerline = vm.lane(connector).centerline
        baseline = shapely.LineString(centerline)
        candidates = [(f"stop_line_{sid}", layer.geometries[layer.index[sid]])
                      for sid in vm.connector_stop_lines(connector) if sid in layer.index]
        crossing = [c for c in candidates if c[1].intersects(baseline)]
        if not crossing and candidates:  # none crosses the baseline: the one nearest to its start (as the devkit)
            start = shapely.Point(float(centerline[0, 0]), float(centerline[0, 1]))
            crossing = [candidates[int(np.argmin([start.distance(g) for _, g in candidates]))]]
        return [(sid, polygon, np.asarray(shapely.bounds(polygon), dtype=np.float64)) for sid, polygon in crossing]

    # -------------------------------------------------------------------------------------- propagation
    def step(self, iteration: int, ego_state: np.ndarray) -> None:
        """Advance every agent from `iteration` to `iteration + 1`, reacting to the ego state at `iteration`."""
        cfg = self.config
        nxt = iteration + 1
        dt = float(self.builder.interval_s)
        ego_state = np.asarray(ego_state, dtype=np.float64)
        ego_center, ego_poly = self._ego_box(ego_state)
        self.iteration = nxt
        n = len(self.track_ids)
        if n == 0:
            return
        # agents out of range are removed for good
        alive = np.nonzero(self.alive)[0]
        if len(alive) == 0:
            return
        centers = np.stack([self._pose(i) for i in alive])
        far = np.hypot(centers[:, 0] - ego_center[0], centers[:, 1] - ego_center[1]) > cfg.radius
        self.alive[alive[far]] = False
        lights = self._lights(nxt)
        self._extend_routes(lights)
        alive = np.nonzero(self.alive)[0]
        if len(alive) == 0:
            return
        open_loop = self._open_loop(nxt)
        # The devkit's occupancy map, in its insertion order: the agents (build order), the ego, the open-loop
        # objects; each agent adds the stop lines of the red connectors on its route while it is updated.
        extra = self.extra_ego_obstacles(ego_state)
        others = np.empty(1 + len(extra) + len(open_loop), dtype=object)
        others[:] = [ego_poly] + list(extra) + list(box_polygons(open_loop.pose, open_loop.size[:, 1],
                                                                 open_loop.size[:, 0]))
        others_bounds = shapely.bounds(others).reshape(len(others), 4)
        other_is_ego = np.zeros(len(others), bool)
        other_is_ego[:1 + len(extra)] = True
        stop_lines = self._stop_lines(lights)
        to_go = [self.paths[i].to_go(self.progress[i])[0] for i in alive]
        lead_search = _LeadSearch(self, alive, others, others_bounds, to_go)
        # target velocity: the speed limit of the route's last segment when it has one
        for i in alive:
            limit = self.map.lane(self.routes[i][-1]).speed_limit_mps
            if limit is not None and limit > 0.0:
                self.target_velocity[i] = limit
        ego_speed = float(np.hypot(ego_state[S.VELOCITY_X], ego_state[S.VELOCITY_Y]))
        pose = np.stack([self._pose(i) for i in alive])  # each agent's pose, updated as the agent is
        # IDM's progress this step is dt·v whatever the lead (`idm_euler_step`), so every agent's box after its
        # update is known now and built in one call (checked against the update below)
        progress_next = self.progress[alive] + dt * self.velocity[alive]
        pose_next = np.stack([self.paths[i].state(s) for i, s in zip(alive, progress_next)])
        boxes_next = box_polygons(pose_next, self.length[alive], self.width[alive])
        boxes_next_bounds = shapely.bounds(boxes_next).reshape(len(alive), 4)
        for k, i in enumerate(alive):
            seen = {}  # stop lines of this agent, once each (the devkit keys them by id), in route order
            for c in self.routes[i]:
                for sid, polygon, bounds in stop_lines.get(c, []):
                    seen.setdefault(sid, (polygon, bounds))
            ignored = self.ignored_ego_obstacles(i, pose[k], lead_search.corridor_bounds[k],
                                                 lambda: lead_search.corridor(k)) if extra else ()
            if ignored:
                lead = lead_search.lead(k, list(seen.values()), [len(alive) + 1 + j for j in ignored])
            else:
                lead = lead_search.lead(k, list(seen.values()))
            heading = pose[k, 2]
            if lead is None:  # free road: the end of the path
                gap, v_lead, l_rear = self.paths[i].length - self.progress[i], 0.0, self.length[i] / 2
            else:
                index, gap = lead
                l_rear = 0.0
                if index < len(alive):  # another agent (already updated this step when it comes earlier)
                    j = alive[index]
                    v_lead = self.velocity[j] * math.cos(wrap_angle(pose[index, 2] - heading))
                elif index < len(alive) + len(others) and other_is_ego[index - len(alive)]:
                    v_lead = ego_speed * math.cos(wrap_angle(ego_state[S.HEADING] - heading))
                else:  # open-loop object or stop line
                    v_lead = 0.0
            ds, v_new = idm_euler_step(self.velocity[i], gap, v_lead, l_rear, dt, self.target_velocity[i],
                                       cfg.min_gap_to_lead_agent, cfg.headway_time, cfg.accel_max, cfg.decel_max)
            self.progress[i] += float(ds)
            self.velocity[i] = float(v_new)
            if self.progress[i] == progress_next[k]:
                self._poses[i], self._pose_valid[i] = pose_next[k], True
                box, box_bounds = boxes_next[k], boxes_next_bounds[k]
            else:
                self._pose_valid[i] = False
                box = box_polygons(self._pose(i), self.length[i], self.width[i])[0]
                box_bounds = shapely.bounds(box)
            pose[k] = self._pose(i)
            self._set_pending_footprint(i, box, box_bounds)

    @staticmethod
    def _nearest_lead(k: int, geoms: List, corridor) -> Optional[tuple]:
        """(index into `geoms`, distance) of the lead of the agent whose footprint is `geoms[k]`: the geometry nearest
        to its footprint among those its path corridor intersects (devkit `STRTreeOccupancyMap.intersects` then
        `get_nearest_entry_to`, with the same trees, so ties resolve the same way); None on a free road."""
        tree = shapely.STRtree(geoms)
        hits = [int(h) for h in tree.query(corridor) if geoms[int(h)].intersects(corridor)]
        hits = [h for h in hits if h != k]
        if not hits:
            return None
        nearest = hits[int(shapely.STRtree([geoms[h] for h in hits]).nearest(geoms[k]))]
        p1, p2 = shapely.ops.nearest_points(geoms[k], geoms[nearest])
        return nearest, float(p1.distance(p2))

    def _set_pending_footprint(self, i: int, box, box_bounds: np.ndarray) -> None:
        """Record agent i's projected footprint at its current state (its box and path piece), to be built when first
        needed, with boxes whose union contains it (`_segment_boxes` of the path piece grown by half the width and
        the buffer's slack, and the box's bounds) and their bounding box."""
        headway = self.config.headway_time
        line = self.paths[i].between(self.progress[i] - self.length[i] / 2,
                                     self.progress[i] + self.length[i] / 2 + self.velocity[i] * headway)
        grow = self.width[i] / 2 * (1.0 + _BUFFER_SLACK) + _BOUNDS_MARGIN_M
        pieces = np.concatenate([_segment_boxes(line, grow), box_bounds[None]])
        self.footprint[i] = None
        self._footprint_inputs[i] = (line, box, pieces)
        self._footprint_bounds[i] = np.concatenate([pieces[:, :2].min(0), pieces[:, 2:].max(0)])

    def _build_footprints(self, agents: np.ndarray) -> None:
        """Build the pending footprints of `agents` in one call."""
        pending = [i for i in agents if self.footprint[i] is None]
        if not pending:
            return
        lines, boxes, _ = zip(*(self._footprint_inputs[i] for i in pending))
        self.footprint[pending] = shapely.union(
            shapely.buffer(_lines(list(lines)), self.width[pending] / 2, cap_style="flat"), _object_arrays(boxes)[0])
        self._footprint_bounds[pending] = shapely.bounds(self.footprint[pending])
        for i in pending:
            self._footprint_inputs[i] = None

    def _footprint(self, i: int):
        """Agent i's occupancy geometry, building a pending projected footprint."""
        if self.footprint[i] is None:
            line, box, _ = self._footprint_inputs[i]
            self.footprint[i] = shapely.union(
                shapely.buffer(shapely.linestrings(line), self.width[i] / 2, cap_style="flat"), box)
            self._footprint_inputs[i] = None
            self._footprint_bounds[i] = shapely.bounds(self.footprint[i])
        return self.footprint[i]


class _LeadSearch:
    """The lead search of one step (`IDMAgents._nearest_lead`'s answers, without its trees where the nearest is unique).

    Geometry index space as `_nearest_lead`'s `geoms`: the alive agents' footprints, the ego and open-loop boxes, the
    agent's stop lines. A geometry is tested against an agent's corridor only when its bounding box (a pending
    footprint: its pieces) meets a piece of the corridor (`_segment_boxes` of the path to go grown by half the width
    and the buffer's slack); corridors and footprints are built only for such tests, those that look needed at the
    step's start in one call.
    """

    def __init__(self, agents: "IDMAgents", alive: np.ndarray, others: np.ndarray, others_bounds: np.ndarray,
                 to_go: List[np.ndarray]) -> None:
        self.agents, self.alive, self.others, self.others_bounds = agents, alive, others, others_bounds
        self.to_go = to_go
        self.corridor_pieces = [_segment_boxes(p, w / 2 * (1.0 + _BUFFER_SLACK) + _BOUNDS_MARGIN_M)
                                for p, w in zip(to_go, agents.width[alive])]
        self.corridor_bounds = np.stack([np.concatenate([p[:, :2].min(0), p[:, 2:].max(0)])
                                         for p in self.corridor_pieces])  # [A, 4] boxes that contain the corridors
        # what the step will likely test: geometries whose box meets another agent's corridor box, and those agents
        meets = _box_overlaps(self.corridor_bounds, np.concatenate([agents._footprint_bounds[alive], others_bounds]))
        meets[np.arange(len(alive)), np.arange(len(alive))] = False
        has_candidates = meets.any(1)
        agents._build_footprints(alive[has_candidates | meets[:, :len(alive)].any(0)])
        self.corridors = np.empty(len(alive), dtype=object)  # each path to go buffered by half the width, flat caps
        if has_candidates.any():
            self.corridors[has_candidates] = shapely.buffer(_lines([p for p, c in zip(to_go, has_candidates) if c]),
                                                            agents.width[alive[has_candidates]] / 2, cap_style="flat")

    def corridor(self, k: int):
        """The k-th alive agent's path to go buffered by half its width (flat caps)."""
        if self.corridors[k] is None:
            self.corridors[k] = shapely.buffer(shapely.linestrings(self.to_go[k]), self.agents.width[self.alive[k]] / 2,
                                               cap_style="flat")
        return self.corridors[k]

    def _geometry(self, index: int, stop_lines: list):
        n_agents, n_others = len(self.alive), len(self.others)
        if index < n_agents:
            return self.agents._footprint(self.alive[index])
        if index < n_agents + n_others:
            return self.others[index - n_agents]
        return stop_lines[index - n_agents - n_others][0]

    def lead(self, k: int, stop_lines: list, exclude: Sequence[int] = ()) -> Optional[tuple]:
        """`IDMAgents._nearest_lead` of the k-th alive agent with `stop_lines` ((polygon, bounds) list) appended,
        the geometries at indices `exclude` left out."""
        bounds = [self.agents._footprint_bounds[self.alive], self.others_bounds]
        if stop_lines:
            bounds.append(np.stack([b for _, b in stop_lines]))
        bounds = np.concatenate(bounds)
        maybe = _box_overlaps(self.corridor_bounds[k][None], bounds)[0]
        maybe[k] = False
        maybe[list(exclude)] = False
        candidates = np.nonzero(maybe)[0]
        if len(candidates) == 0:
            return None
        # keep what meets a piece of the corridor: a built geometry by its bounding box, a pending footprint by its
        # pieces (those that miss are not built)
        n_agents, footprint, inputs = len(self.alive), self.agents.footprint, self.agents._footprint_inputs
        pieces = self.corridor_pieces[k]
        keep = _box_overlaps(bounds[candidates], pieces).any(1)
        for n, c in enumerate(candidates):
            if keep[n] and c < n_agents and footprint[self.alive[c]] is None:
                keep[n] = _box_overlaps(inputs[self.alive[c]][2], pieces).any()
        candidates = candidates[keep]
        if len(candidates) == 0:
            return None
        corridor = self.corridor(k)
        geoms = np.empty(len(candidates), dtype=object)
        geoms[:] = [self._geometry(int(c), stop_lines) for c in candidates]
        hit = shapely.intersects(geoms, corridor)
        if not hit.any():
            return None
        candidates, geoms = candidates[hit], geoms[hit]
        own = self.agents._footprint(self.alive[k])
        distance = shapely.distance(own, geoms)
        order = np.argsort(distance, kind="stable")
        if len(order) > 1 and distance[order[1]] - distance[order[0]] <= _TIE_M:  # the devkit's trees break ties
            every = [shapely.Polygon() if g in exclude else self._geometry(g, stop_lines) for g in range(len(bounds))]
            return IDMAgents._nearest_lead(k, every, corridor)
        p1, p2 = shapely.ops.nearest_points(own, geoms[order[0]])
        return int(candidates[order[0]]), float(p1.distance(p2))


def _segment_boxes(points: np.ndarray, grow: float) -> np.ndarray:
    """[Q − 1, 4] bounding boxes (xmin, ymin, xmax, ymax) of a polyline's segments grown by `grow`: together they
    contain every point within `grow` of the polyline (so its buffer by `grow`)."""
    a, b = points[:-1], points[1:]
    return np.concatenate([np.minimum(a, b) - grow, np.maximum(a, b) + grow], 1)


def _box_overlaps(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[N, M] bool: box a[n] overlaps (or touches) box b[m]; boxes as (xmin, ymin, xmax, ymax) rows."""
    return ((a[:, None, 0] <= b[None, :, 2]) & (a[:, None, 2] >= b[None, :, 0]) & (a[:, None, 1] <= b[None, :, 3])
            & (a[:, None, 3] >= b[None, :, 1]))


def _object_arrays(*sequences) -> tuple:
    """Each sequence of shapely geometries as a 1-d object array."""
    out = []
    for seq in sequences:
        arr = np.empty(len(seq), dtype=object)
        arr[:] = list(seq)
        out.append(arr)
    return tuple(out)


def _lines(point_lists: List[np.ndarray]) -> np.ndarray:
    """An object array of shapely LineStrings (ragged point lists)."""
    counts = [len(p) for p in point_lists]
    return shapely.linestrings(np.concatenate(point_lists), indices=np.repeat(np.arange(len(counts)), counts))


def build_agents(kind: str, builder, initial_ego_state: np.ndarray, idm: Optional[IDMAgentsConfig] = None):
    """`LogAgents` ("log") or `IDMAgents` ("idm") for a scenario."""
    if kind == "log":
        return LogAgents(builder)
    if kind == "idm":
        return IDMAgents(builder, initial_ego_state, idm)
    raise ValueError(f"unknown agents {kind!r} (log, idm)")
