"""The devkit-free `Scene`: everything one planning step needs, as plain numpy arrays.

Frames and units (everywhere in this module):
- positions in metres in the map's projected CRS (global frame), headings in radians (counter-clockwise from +x),
  timestamps in microseconds;
- ego poses are the *rear axle* (nuPlan convention); ego velocity / acceleration are in the ego *body* frame;
- agent and static-object poses are *box centres*; agent velocities are *global* (map-frame) vectors.

Time axis: `T` frames at 10 Hz, oldest first, the last one is the current frame (nuPlan's history buffer holds 22
frames; DiffusionPlanner features use the last 21).

Both the nuPlan log reader (`rapid_planner.data`) and the devkit adapter (`rapid_planner.nuplan`) build this same
object, so whatever consumes a `Scene` (features, scorer, closed loop) is identical on either path.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum
from typing import Dict, List, Optional

import numpy as np


class AgentType(IntEnum):
    """Dynamic agent categories (nuPlan `TrackedObjectType` values 0-2)."""

    VEHICLE = 0
    PEDESTRIAN = 1
    BICYCLE = 2


class StaticObjectType(IntEnum):
    """Static object categories, in DiffusionPlanner's one-hot order (czone sign, barrier, traffic cone, generic)."""

    CZONE_SIGN = 0
    BARRIER = 1
    TRAFFIC_CONE = 2
    GENERIC_OBJECT = 3


class TrafficLight(IntEnum):
    """Traffic-light status of a lane connector (nuPlan `TrafficLightStatusType` values)."""

    GREEN = 0
    YELLOW = 1
    RED = 2
    UNKNOWN = 3


@dataclass
class EgoHistory:
    """Ego states, oldest first; index -1 is the current state."""

    timestamps_us: np.ndarray  # [T] int64 timestamps (µs)
    rear_axle: np.ndarray  # [T, 3] float64 rear-axle x, y, heading (global)
    velocity: np.ndarray  # [T, 2] float64 rear-axle velocity vx, vy in the body frame (m/s)
    acceleration: np.ndarray  # [T, 2] float64 rear-axle acceleration ax, ay in the body frame (m/s²)
    angular_velocity: np.ndarray  # [T] float64 yaw rate (rad/s)
    steering_angle: np.ndarray  # [T] float64 front-wheel steering angle (rad); 0 where unknown

    @property
    def current(self) -> np.ndarray:
        """Current rear-axle pose [3] (x, y, heading)."""
        return self.rear_axle[-1]


@dataclass
class Agents:
    """Dynamic agents (vehicles, pedestrians, bicycles) over the history window; `valid[i, t]` marks observed frames."""

    track_ids: List[str]  # [N] track tokens (hex strings)
    types: np.ndarray  # [N] int, `AgentType`
    pose: np.ndarray  # [N, T, 3] float64 box-centre x, y, heading (global); undefined where not valid
    velocity: np.ndarray  # [N, T, 2] float64 global velocity vx, vy (m/s)
    size: np.ndarray  # [N, T, 2] float64 box width, length (m)
    valid: np.ndarray  # [N, T] bool, observed at that frame

    def __len__(self) -> int:
        return len(self.track_ids)

    @staticmethod
    def empty(num_frames: int) -> "Agents":
        """No agents, with a time axis of `num_frames`."""
        return Agents([], np.zeros(0, np.int64), np.zeros((0, num_frames, 3)), np.zeros((0, num_frames, 2)),
                      np.zeros((0, num_frames, 2)), np.zeros((0, num_frames), bool))


@dataclass
class StaticObjects:
    """Static objects present in the current frame."""

    track_ids: List[str]  # [M] track tokens
    types: np.ndarray  # [M] int, `StaticObjectType`
    pose: np.ndarray  # [M, 3] float64 box-centre x, y, heading (global)
    size: np.ndarray  # [M, 2] float64 width, length (m)

    def __len__(self) -> int:
        return len(self.track_ids)

    @staticmethod
    def empty() -> "StaticObjects":
        return StaticObjects([], np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 2)))


@dataclass
class MapLane:
    """A lane or lane connector near the ego, with its baseline path and boundaries (global, float64)."""

    id: str  # map object id (GPKG fid as a string)
    is_connector: bool  # True for a lane connector (intersection), False for a lane
    roadblock_id: str  # roadblock (lane group) or roadblock-connector id it belongs to
    centerline: np.ndarray  # [P, 2] baseline path points, in driving direction
    left_boundary: np.ndarray  # [Pl, 2] left boundary points, in driving direction
    right_boundary: np.ndarray  # [Pr, 2] right boundary points, in driving direction
    speed_limit_mps: Optional[float]  # speed limit (m/s), None when the map has none
    traffic_light: TrafficLight = TrafficLight.UNKNOWN  # status at this frame (connectors only; lanes are UNKNOWN)
    polygon: Optional[np.ndarray] = None  # [Q, 2] lane polygon exterior, for drivable-area checks
    successors: List[str] = field(default_factory=list)  # ids of outgoing lanes / connectors
    predecessors: List[str] = field(default_factory=list)  # ids of incoming lanes / connectors
    left_neighbor: Optional[str] = None  # id of the adjacent lane on the left (same direction), if any
    right_neighbor: Optional[str] = None  # id of the adjacent lane on the right (same direction), if any


@dataclass
class MapContext:
    """Map elements around the ego (the query region is the reader's choice, ≥ the features' 100 m box)."""

    lanes: List[MapLane]  # lanes and lane connectors, in map order
    car_parks: List[np.ndarray] = field(default_factory=list)  # [Q, 2] polygon exteriors of car-park areas
    crosswalks: List[np.ndarray] = field(default_factory=list)  # [Q, 2] polygon exteriors of crosswalks
    intersections: List[np.ndarray] = field(default_factory=list)  # [Q, 2] polygon exteriors of intersections
    stop_lines: List[np.ndarray] = field(default_factory=list)  # [Q, 2] polygon exteriors of stop polygons
    roadblock_polygons: Dict[str, np.ndarray] = field(default_factory=dict)  # roadblock(-connector) id → exterior

    def lane_by_id(self) -> Dict[str, MapLane]:
        """Lookup table id → lane."""
        return {lane.id: lane for lane in self.lanes}

    def lanes_at(self, x: float, y: float, margin: float = 0.0) -> List[MapLane]:
        """The lanes (not connectors) whose polygon, grown by `margin` (m), holds the point, in map order."""
        import shapely

        point = shapely.Point(x, y)

        def holds(polygon: np.ndarray) -> bool:
            shape = shapely.Polygon(polygon)
            return (shape.buffer(margin) if margin else shape).contains(point)

        return [lane for lane in self.lanes if not lane.is_connector and lane.polygon is not None
                and len(lane.polygon) >= 3 and len(lane.centerline) >= 2 and holds(lane.polygon)]


@dataclass
class Scene:
    """One planning step: ego history, agents, static objects, nearby map, route and goal."""

    ego: EgoHistory  # ego history (T frames, current last)
    agents: Agents  # dynamic agents over the same T frames
    static_objects: StaticObjects  # static objects at the current frame
    map: MapContext  # map around the ego
    route_roadblock_ids: List[str]  # route roadblock / roadblock-connector ids in driving order (corrected)
    mission_goal: Optional[np.ndarray] = None  # [3] goal pose x, y, heading (global), None if unknown
    map_name: str = ""  # map location, e.g. "us-nv-las-vegas-strip"
    log_name: str = ""  # source log, "" when not from a log
    token: str = ""  # lidar_pc / scenario token of the current frame, "" when unknown
    iteration: int = 0  # simulation iteration index of the current frame
    scenario_token: str = ""  # token of the scenario (its anchor lidar_pc), "" when unknown
    scenario_type: str = ""  # scenario type (nuPlan tag name or 'unknown'), "" when unknown
    traffic_lights: Dict[str, TrafficLight] = field(default_factory=dict)  # every lane connector id with a status
    route_roadblock_ids_raw: List[str] = field(default_factory=list)  # the scenario's route before correction
    ego_future: Optional[EgoHistory] = None  # expert ego states after the current frame (if the builder was asked)
    agents_future: Optional[Agents] = None  # the `agents` (same rows / track ids) after the current frame, if asked

    @property
    def timestamp_us(self) -> int:
        """Timestamp of the current frame (µs)."""
        return int(self.ego.timestamps_us[-1])
