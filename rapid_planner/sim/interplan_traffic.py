"""interPlan's lane-change scenarios in our closed loop: the spawned traffic and its modified IDM agents.

interPlan (`mh0797/interPlan`, commit a85024a) turns a nuPlan scenario into lane-change scenario
`<base>-d<l|m|h>g<l|r|s>o<c|a|m>`: density, goal command, behaviour of the spawned agents. `LaneChangeTraffic` is
that scenario's world for `runner.ScenarioRollout(world=…)`; `sim/interplan_route.py` gives its route, goal and
expert. What interPlan does, and this module with it:

**Spawning** (`AgentsModifier.spawn_agents`, at iteration 0). Python's `random` is seeded with the base token, and
every draw below is taken from one `random.Random(token)` in interPlan's order, so the traffic is the same:
- every log vehicle is deleted (`random.sample` of them all: the deletion order), as are pedestrians and static
  objects, at every iteration;
- on each lane of the ego's roadblock, extended to 50 m behind and ahead of the ego's projection (successors of
  lowest curvature at their start, up to an edge with a traffic light), vehicles are placed from the far end back,
  gaps drawn from `randrange(10, spacing)` (spacing 100 / 50 / 33 m for l / m / h); on the ego's lane a placement
  within 10 m of the ego snaps to the ego, which then starts at that placement's speed;
- the first placement's speed is the speed limit (10 m/s without) when the ego's roadblock has one successor, else
  `sqrt(2/3 · distance to the end · accel_max)`; each next one is IDM's safe speed behind the one before with a
  reaction time `max(gauss(0.25, 0.05), 0.1)`, at most half the gap; all get `gauss(0, 1)` added, then are clipped to
  [0, speed limit];
- each placement takes the box of the next deleted log vehicle (the ego's footprint once they run out, and two
  token draws); it is dropped when its 2 s constant-velocity corridor meets an earlier one's and it lies outside the
  ego's roadblock;
- interPlan gives every spawned vehicle with a non-zero speed the ego's log velocity vector (its code takes the
  ego's `rear_axle_velocity_2d` when the speed is set, and the speed only when it is 0), so they all start at the
  ego's log speed; that is kept.

**The run** ends once the ego passes the mission goal along the modified expert trajectory (`interplan_route`).

**Modified IDM agents** (`IDMAgents` of `idm_modified_agents.py`): the devkit's IDM agents (`sim/agents.py`), built
from the spawned vehicles (those whose snapped box meets the ego or an earlier one are skipped), with one change: the
ego's expanded footprint (its box united with its 3 s constant-velocity path, buffered square by half its width) is
an obstacle too. For an agent whose corridor meets it, it is ignored when the ego is in the agent's lane; when the
ego is in the agent's roadblock, it is ignored if the ego is behind the agent, if the behaviour is ASSERTIVE, or,
MIXED, on a coin flip (`random.randint(0, 1)`); CAUTIOUS agents keep it and yield to the ego's lane change. Outside
the agent's roadblock it is kept unless it already overlaps the agent's box.

Where this differs from interPlan's runner:
- MIXED's coin flips come from the same `random.Random(token)`, continued after spawning; interPlan's come from the
  process-wide generator, whose state depends on every scenario built and run before.
- History before iteration 0: the spawned vehicles moved back along their lane at their velocity's first component
  (`get_past_tracked_objects`), without interPlan's 0.1 m Gaussian noise.
"""
from __future__ import annotations

import math
import random
import re
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import shapely

from rapid_planner.data.nuplan_map import ROADBLOCK_CONNECTORS, ROADBLOCKS, VectorMap
from rapid_planner.data.scene import StaticObjects
from rapid_planner.dynamics.vehicle import EgoStateIndex as S
from rapid_planner.dynamics.vehicle import VehicleParameters
from rapid_planner.geometry.boxes import box_polygons
from rapid_planner.sim.agents import (BARRIER, CZONE_SIGN, GENERIC_OBJECT, TRAFFIC_CONE, VEHICLE, IDMAgents,
                                      IDMAgentsConfig, ObjectFrame, log_frame, nearest_pose_on, starting_segment,
                                      curvature_at_start)
from rapid_planner.sim.interplan_route import (GoalCheck, GoalRoute, expert_centers, expert_lane_sequence, expert_path,
                                              goal_route, route_objects)
from rapid_planner.sim.metrics import ego_centers

DENSITY_SPACING_M = {"l": 100, "m": 50, "h": 33}  # [m] upper bound of the spawn gap (interPlan's int(100 / k))
DENSITY_TYPE = {"l": "low_traffic_density", "m": "medium_traffic_density", "h": "high_traffic_density"}
BEHAVIOURS = {"c": "CAUTIOUS", "a": "ASSERTIVE", "m": "MIXED"}  # interPlan's observation letters
DEFAULT_BEHAVIOUR = "ASSERTIVE"  # `IDM_agents_behavior` of interPlan's observation config
GOAL_COMMANDS = {"l": "left", "r": "right", "s": "straight"}
EXTEND_M = 50.0  # [m] a spawn lane is extended this far behind and ahead of the ego's projection
SNAP_TO_EGO_M = 10.0  # [m] a placement on the ego's lane this close to the ego snaps to it
SPAWN_PATH_S = 2.0  # [s] constant-velocity corridor of a spawned vehicle (its overlap test)
EGO_EXPANDED_S = 3.0  # [s] constant-velocity path of the ego's expanded footprint
OPEN_LOOP_TYPES = (BARRIER, CZONE_SIGN, TRAFFIC_CONE, GENERIC_OBJECT)  # interPlan's open-loop detections
MODIFICATION = re.compile(r"^([0-9a-f]+)-((?:[a-z][a-z0-9])+)$")


@dataclass(frozen=True)
class LaneChangeSpec:
    """One lane-change scenario of an interPlan filter."""

    token: str  # interPlan's token `<base>-d…g…o…`
    base: str  # the nuPlan scenario token it modifies
    density: str  # "l", "m" or "h"
    behaviour: str  # CAUTIOUS, ASSERTIVE or MIXED
    goal_command: Optional[str]  # "left", "right", "straight" (None: no goal modification)
    goal_xy: Optional[Tuple[float, float]]  # the goal location of the filter's details (None: none given)
    accel_max: float = 1.0  # [m/s²] `modifications.accel_max` (the first placement's speed)
    decel_max: float = 2.0  # [m/s²] `modifications.decel_max` (the safe-speed rule)
    spawn_locations: Tuple[Tuple[float, float], ...] = ()  # `roadblock_locations_to_spawn_agents`

    @property
    def scenario_type(self) -> str:
        return DENSITY_TYPE[self.density]


def lane_change_spec(token: str, details: Dict[str, object], modifications: Optional[Dict[str, object]] = None) \
        -> Optional[LaneChangeSpec]:
    """The lane-change scenario a filter token names (None for any other token). A ValueError names the token when
    its modifications are not interPlan's, or interPlan's details entry lacks what the token asks for."""
    match = MODIFICATION.match(str(token))
    if match is None:
        return None
    base, letters = match.groups()
    mods = {letters[k]: letters[k + 1] for k in range(0, len(letters), 2)}
    if "s" in mods or "d" not in mods:
        return None
    unknown = set(mods) - {"d", "g", "o"}
    if unknown:
        raise ValueError(f"{token}: modifications {sorted(unknown)} are not supported (density, goal, observation)")
    if mods["d"] not in DENSITY_SPACING_M:
        raise ValueError(f"{token}: density {mods['d']!r} is not one of l, m, h")
    if mods.get("o", "a") not in BEHAVIOURS:
        raise ValueError(f"{token}: observation {mods['o']!r} is not one of c, a, m")
    entry = (details or {}).get(base) or {}
    command = GOAL_COMMANDS.get(mods["g"]) if "g" in mods else None
    if "g" in mods and command is None:
        raise ValueError(f"{token}: goal {mods['g']!r} is not one of l, r, s")
    goal_xy = None
    if command is not None and (entry.get("goal") or {}).get(command):
        x, y = (float(v) for v in str(entry["goal"][command]).split(","))
        goal_xy = (x, y)
    if command is not None and goal_xy is None:
        raise ValueError(f"{token}: no goal location for {command!r} in modification_details_dictionary[{base}] "
                         f"(interPlan's route by command alone is not supported)")
    if entry.get("extra_agents_to_spawn"):
        raise ValueError(f"{token}: extra_agents_to_spawn is not supported")
    mods_all = modifications or {}
    return LaneChangeSpec(
        token=str(token), base=base, density=mods["d"], behaviour=BEHAVIOURS[mods["o"]] if "o" in mods
        else DEFAULT_BEHAVIOUR, goal_command=command, goal_xy=goal_xy,
        accel_max=float(mods_all.get("accel_max", 1.0)) if "decel_max" in mods_all else 1.0,
        decel_max=float(mods_all.get("decel_max", 2.0)),
        spawn_locations=tuple(tuple(float(v) for v in p[:2]) for p in entry.get("roadblock_locations_to_spawn_agents")
                              or []))


# ------------------------------------------------------------------------------------------------ spawning
def constant_velocity_path(pose: np.ndarray, length: float, velocity: np.ndarray, seconds: float) -> np.ndarray:
    """[Q, 2] interPlan's `get_agent_constant_velocity_path`: the box's back centre, its centre, then its front centre
    every 0.1 s for `seconds` while the centre moves at `velocity` (a body-frame vector, rotated by the heading)."""
    x, y, h = (float(v) for v in pose[:3])
    c, s = math.cos(h), math.sin(h)
    half = length / 2
    vx = velocity[0] * c - velocity[1] * s
    vy = velocity[0] * s + velocity[1] * c
    t = np.arange(0, seconds + 0.1, 0.1)
    front = np.column_stack([x + t * vx + half * c, y + t * vy + half * s])
    back = (x + half * math.cos(h + math.pi), y + half * math.sin(h + math.pi))
    return np.concatenate([[back, (x, y)], front])


def _corridor(pose: np.ndarray, size: np.ndarray, velocity: np.ndarray):
    """A spawned vehicle's 2 s corridor (flat-capped, half its width on each side)."""
    line = shapely.LineString(constant_velocity_path(pose, float(size[1]), velocity, SPAWN_PATH_S))
    return line.buffer(float(size[0]) / 2, cap_style="flat")


def ego_expanded(ego_state: np.ndarray, vehicle: VehicleParameters = VehicleParameters()):
    """interPlan's `get_agent_constant_velocity_geometry` of the ego: its box united with its 3 s constant-velocity
    path (centre velocity, body frame) buffered by half its width with square caps."""
    center = ego_centers(np.asarray(ego_state, np.float64)[None, :3], vehicle)[0]
    r = vehicle.rear_axle_to_center
    velocity = np.array([ego_state[S.VELOCITY_X], ego_state[S.VELOCITY_Y] + r * ego_state[S.ANGULAR_VELOCITY]])
    line = shapely.LineString(constant_velocity_path(center, vehicle.length, velocity, EGO_EXPANDED_S))
    box = box_polygons(center[None], vehicle.length, vehicle.width)[0]
    return shapely.union(line.buffer(vehicle.width / 2, cap_style="square"), box)


def _extend(vm: VectorMap, lane_id: str, ego_xy: np.ndarray, forward: bool) -> List[str]:
    """interPlan's `_extend_current_lane`: lanes before (or after) `lane_id` until 50 m from the ego's projection."""
    line = shapely.LineString(vm.lane(lane_id).centerline)
    along = float(line.project(shapely.Point(*ego_xy)))
    extended = line.length - along if forward else along
    lanes = [lane_id]
    while extended < EXTEND_M:
        edges = vm.lane(lanes[-1]).successors if forward else vm.lane(lanes[0]).predecessors
        chosen = []
        for edge in edges:
            if vm.lane(edge).is_connector and vm.connector_stop_lines(edge):
                break
            chosen.append(edge)
        if not chosen:
            break
        curvature = [abs(curvature_at_start(vm.lane(e).centerline, 2.0)) for e in chosen]
        new = chosen[int(np.argmin(curvature))]
        extended += shapely.LineString(vm.lane(new).centerline).length
        lanes.insert(len(lanes) if forward else 0, new)
    return lanes


def _roadblock_at(vm: VectorMap, x: float, y: float) -> Optional[str]:
    found = vm.contains(ROADBLOCKS, x, y) or vm.contains(ROADBLOCK_CONNECTORS, x, y)
    return found[0] if found else None


@dataclass
class SpawnedTraffic:
    """The vehicles interPlan places at iteration 0."""

    frame: ObjectFrame  # their boxes (centre poses), in spawn order; velocity: interPlan's vector (see module)
    ego_speed: Optional[float]  # [m/s] the ego's new start speed (None: the log's)
    rng: random.Random  # the token's generator after spawning (MIXED's coin flips continue it)


def spawn_traffic(vm: VectorMap, spec: LaneChangeSpec, ego_state: np.ndarray, log_vehicles: ObjectFrame,
                  vehicle: VehicleParameters = VehicleParameters()) -> SpawnedTraffic:
    """interPlan's `spawn_agents` for `spec` (module docstring). `ego_state` [11] is the log's ego at iteration 0,
    `log_vehicles` the log's vehicles then, in the devkit's order."""
    rng = random.Random(spec.base)
    deleted = rng.sample(range(len(log_vehicles)), len(log_vehicles))  # interPlan deletes them all in this order
    ego_state = np.asarray(ego_state, np.float64)
    center = ego_centers(ego_state[None, :3], vehicle)[0]
    lanes_here = route_objects(vm, float(center[0]), float(center[1]))
    if not lanes_here:
        raise ValueError(f"{spec.token}: the ego starts on no lane or lane connector; interPlan spawns traffic from "
                         f"the ego's lane")
    ego_lane = lanes_here[0]
    ego_block = vm.lane(ego_lane).roadblock_id
    spawn_lanes = list(vm.block_interior(ego_block))
    for x, y in spec.spawn_locations:
        block = _roadblock_at(vm, x, y)
        if block is None:
            raise ValueError(f"{spec.token}: roadblock_locations_to_spawn_agents ({x}, {y}) lies in no roadblock")
        spawn_lanes += vm.block_interior(block)
    spacing = DENSITY_SPACING_M[spec.density]
    one_successor = len(vm.block_outgoing(ego_block)) == 1
    placements: List[Tuple[np.ndarray, float]] = []
    ego_speed: Optional[float] = None
    speed = 0.0
    for lane_id in spawn_lanes:
        chain = _extend(vm, lane_id, center[:2], forward=False) + _extend(vm, lane_id, center[:2], forward=True)[1:]
        merged = shapely.line_merge(shapely.MultiLineString([vm.lane(k).centerline for k in chain]))
        ego_along = float(merged.project(shapely.Point(*center[:2])))
        limit = vm.lane(lane_id).speed_limit_mps
        along, position = float(merged.length), 0
        while along > 0:
            gap = rng.randrange(10, spacing)
            along -= gap
            if along < 0:
                continue
            if lane_id == ego_lane and abs(along - ego_along) < SNAP_TO_EGO_M:
                gap += along - ego_along
                along = ego_along
            if position == 0:
                speed = (limit or 10.0) if one_successor else math.sqrt((2 / 3) * abs(merged.length - along)
                                                                        * spec.accel_max)
            else:
                reaction = max(rng.gauss(0.25, 0.05), 0.1)
                alfa = 3 / (2 * spec.decel_max)
                lead = speed
                speed = (-reaction + math.sqrt(reaction ** 2 + 4 * alfa * (alfa * lead ** 2 + gap))) / (2 * alfa)
                speed = min(gap / 2, speed)
            speed = speed + rng.gauss(0, 1)
            if limit:
                speed = min(speed, limit)
            speed = max(speed, 0)
            if along - ego_along == 0:
                ego_speed = speed
            else:
                point = shapely.line_interpolate_point(merged, along)
                pose, _ = nearest_pose_on(merged, np.array([point.x, point.y]))
                placements.append((pose, speed))
            position += 1
    ids, poses, sizes, velocities, corridors = [], [], [], [], []
    ego_velocity = ego_state[[S.VELOCITY_X, S.VELOCITY_Y]]
    for pose, speed in placements:
        if deleted:
            k = deleted.pop(0)
            track, size = log_vehicles.track_ids[k], log_vehicles.size[k]
        else:
            rng.randrange(16 ** 16)
            track = f"{rng.randrange(16 ** 16):=16x}"
            size = np.array([vehicle.width, vehicle.length])
        velocity = ego_velocity.copy() if speed else np.zeros(2)
        corridor = _corridor(pose, size, velocity)
        if corridors and shapely.intersects(corridor, np.array(corridors, dtype=object)).any():
            if _roadblock_at(vm, float(pose[0]), float(pose[1])) != ego_block:
                continue
        ids.append(track)
        poses.append(pose)
        sizes.append(size)
        velocities.append(velocity)
        corridors.append(corridor)
    n = len(ids)
    frame = ObjectFrame(ids, np.full(n, VEHICLE, np.int64), np.array(poses, np.float64).reshape(n, 3),
                        np.array(sizes, np.float64).reshape(n, 2), np.array(velocities, np.float64).reshape(n, 2))
    return SpawnedTraffic(frame, ego_speed, rng)


# ------------------------------------------------------------------------------------------------ the agents
class InterplanIDMAgents(IDMAgents):
    """The devkit's IDM agents built from interPlan's spawned vehicles, with the ego's expanded footprint as an
    obstacle under interPlan's behaviour rules (module docstring). No open-loop objects: interPlan deletes the log's
    static objects and the lane-change scenarios add none."""

    def __init__(self, builder, initial_ego_state: np.ndarray, spawned: ObjectFrame, behaviour: str,
                 rng: random.Random, config: Optional[IDMAgentsConfig] = None,
                 vehicle: VehicleParameters = VehicleParameters()) -> None:
        if behaviour not in BEHAVIOURS.values():
            raise ValueError(f"unknown IDM agents behaviour {behaviour!r} ({', '.join(BEHAVIOURS.values())})")
        self._spawned, self.behaviour, self.rng = spawned, behaviour, rng
        self._lane_polygons: Dict[str, object] = {}
        self._expanded = None
        config = config or IDMAgentsConfig(open_loop_types=OPEN_LOOP_TYPES)
        super().__init__(builder, initial_ego_state, config, vehicle)

    def initial_objects(self) -> ObjectFrame:
        return self._spawned

    def _open_loop(self, iteration: int) -> ObjectFrame:
        return ObjectFrame.empty()

    def _polygon(self, segment: str):
        if segment not in self._lane_polygons:
            self._lane_polygons[segment] = shapely.Polygon(self.map.lane(segment).polygon)
        return self._lane_polygons[segment]

    def extra_ego_obstacles(self, ego_state: np.ndarray) -> list:
        self._ego_center = ego_centers(np.asarray(ego_state, np.float64)[None, :3], self.vehicle)[0]
        self._ego_block = ...  # the ego's roadblock, looked up when a rule first needs it this step
        self._expanded = ego_expanded(ego_state, self.vehicle)
        self._expanded_bounds = np.asarray(shapely.bounds(self._expanded), np.float64)
        return [self._expanded]

    def _ego_roadblock(self) -> Optional[str]:
        if self._ego_block is ...:
            segment, _ = starting_segment(self.map, self._ego_center)
            self._ego_block = None if segment is None else self.map.lane(segment).roadblock_id
        return self._ego_block

    def ignored_ego_obstacles(self, i: int, pose: np.ndarray, corridor_bounds: np.ndarray, corridor) -> Sequence[int]:
        """interPlan's rule for agent i (pose: its box centre now): () keeps the expanded footprint, (0,) drops it."""
        a, b = self._expanded_bounds, corridor_bounds
        if a[0] > b[2] or a[2] < b[0] or a[1] > b[3] or a[3] < b[1]:  # boxes apart: the corridor misses it
            return ()
        if not shapely.intersects(self._expanded, corridor()):
            return ()
        point = shapely.Point(float(pose[0]), float(pose[1]))
        lane = next((seg for seg in self.routes[i] if self._polygon(seg).contains(point)), None)
        if lane is None:  # interPlan's `next(…)` raises here and its runner records the scenario as failed
            raise RuntimeError(f"IDM agent {self.track_ids[i]} lies in no lane of its route {self.routes[i]}")
        ego = shapely.Point(float(self._ego_center[0]), float(self._ego_center[1]))
        if self._polygon(lane).contains(ego):
            return (0,)
        if self._ego_roadblock() == self.map.lane(lane).roadblock_id:
            ahead = (self._ego_center[0] - pose[0]) * math.cos(pose[2]) + \
                (self._ego_center[1] - pose[1]) * math.sin(pose[2])
            if ahead < 0 or self.behaviour == "ASSERTIVE":
                return (0,)
            if self.behaviour == "MIXED" and self.rng.randint(0, 1):
                return (0,)
            return ()
        box = box_polygons(np.asarray(pose)[None], self.length[i], self.width[i])[0]
        return (0,) if shapely.intersects(self._expanded, box) else ()


# ------------------------------------------------------------------------------------------------ the world
class LaneChangeTraffic:
    """One interPlan lane-change scenario's world (module docstring): its IDM agents, its start speed, route, goal and
    expert, for `runner.ScenarioRollout`."""

    reactive = True

    def __init__(self, builder, initial_ego_state: np.ndarray, spec: LaneChangeSpec,
                 vehicle: VehicleParameters = VehicleParameters()) -> None:
        self.builder, self.map, self.spec, self.vehicle = builder, builder.map, spec, vehicle
        frame0 = log_frame(builder, builder.rows[0])
        log_vehicles = frame0.select(frame0.types == VEHICLE)
        state = np.asarray(initial_ego_state, np.float64)
        traffic = spawn_traffic(self.map, spec, state, log_vehicles, vehicle)
        self.spawned = traffic.frame
        self.ego_speed = traffic.ego_speed
        center = ego_centers(state[None, :3], vehicle)[0]
        self.route: Optional[GoalRoute] = None if spec.goal_xy is None else \
            goal_route(self.map, center, spec.goal_xy, spec.token, vehicle)
        self._initial_center = center
        if self.route is not None:
            self._goal = GoalCheck(self.route.expert_path, self.route.mission_goal[:2])
        else:
            expert = builder.db.ego.rear_axle[np.asarray(builder.rows)]
            self._goal = GoalCheck(expert_path(self.map, expert_lane_sequence(self.map, expert), center),
                                   expert[-1, :2])
        self.agents = InterplanIDMAgents(builder, state, self.spawned, spec.behaviour, traffic.rng, vehicle=vehicle)

    # what the rollout takes from a modified world
    @property
    def route_roadblock_ids(self) -> Optional[List[str]]:
        return None if self.route is None else list(self.route.roadblock_ids)

    @property
    def mission_goal(self) -> Optional[np.ndarray]:
        return None if self.route is None else self.route.mission_goal.copy()

    def expert_rear_axle(self, num_iterations: int) -> Optional[np.ndarray]:
        """[N, 3] the modified expert as rear-axle poses (None: the log's)."""
        if self.route is None:
            return None
        centers = expert_centers(self.route.expert_path, num_iterations, self._initial_center)
        r = self.vehicle.rear_axle_to_center
        out = centers.copy()
        out[:, 0] -= r * np.cos(centers[:, 2])
        out[:, 1] -= r * np.sin(centers[:, 2])
        out[0] = self.builder.db.ego.rear_axle[self.builder.rows[0]]
        return out

    def goal_reached(self, ego_state: np.ndarray) -> bool:
        """interPlan ends the run once the ego passes the mission goal along the modified expert trajectory."""
        return self._goal.reached(ego_centers(np.asarray(ego_state, np.float64)[None, :3], self.vehicle)[0])

    # the objects
    def observation(self, iteration: int) -> ObjectFrame:
        return self.agents.observation(iteration)

    def step(self, iteration: int, ego_state: np.ndarray) -> None:
        self.agents.step(iteration, ego_state)

    def past_frames(self, count: int) -> List[ObjectFrame]:
        """The `count` frames before iteration 0 (interPlan's `get_past_tracked_objects`, without its noise): each
        spawned vehicle moved back along its lane by its velocity's first component × 0.05 s × (23 − sample)."""
        f = self.spawned
        segments = [starting_segment(self.map, f.pose[k], (float(f.size[k, 1]), float(f.size[k, 0])))
                    for k in range(len(f))]
        frames = []
        for sample in range(count):
            poses = f.pose.copy()
            for k, (segment, along) in enumerate(segments):
                if segment is None:
                    continue
                s = along - float(f.velocity[k, 0]) * 0.05 * (23 - sample)
                if s < 0:
                    previous = self.map.lane(segment).predecessors
                    if previous:
                        segment = previous[0]
                        s = shapely.LineString(self.map.lane(segment).centerline).length + s
                    else:
                        s = 0.0
                line = self.map.lane(segment).centerline
                point = shapely.LineString(line).interpolate(s)
                poses[k], _ = nearest_pose_on(line, np.array([point.x, point.y]))
            frames.append(ObjectFrame(list(f.track_ids), f.types.copy(), poses, f.size.copy(), f.velocity.copy()))
        return frames

    def static_objects(self) -> StaticObjects:
        return StaticObjects.empty()


__all__ = ["LaneChangeSpec", "lane_change_spec", "spawn_traffic", "SpawnedTraffic", "InterplanIDMAgents",
           "LaneChangeTraffic", "ego_expanded", "constant_velocity_path", "DENSITY_TYPE", "BEHAVIOURS"]
