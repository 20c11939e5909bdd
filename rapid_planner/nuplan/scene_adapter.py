"""nuplan-devkit `PlannerInput` + `PlannerInitialization` → the same `Scene` the devkit-free reader builds.

Every devkit import is lazy (inside functions), so importing this module never needs nuplan-devkit.

Mapping (devkit v1.2.2 objects → `rapid_planner.data.scene`):
- ego: the history buffer's `EgoState`s (rear axle, body-frame rear-axle velocity / acceleration, yaw rate, tire
  steering angle, time);
- agents: vehicles / pedestrians / bicycles of every buffer observation, ordered by first appearance (within a frame
  in `TrackedObjects` order); boxes are centres, velocities global; static objects: those of the current observation;
- traffic lights: `traffic_light_data` (red over green over yellow when a connector repeats);
- route: `PlannerInitialization.route_roadblock_ids`, corrected with the current ego pose by the same
  `rapid_planner.data.route.correct_route`, run on the devkit map API through `DevkitMapGraph`; goal: `mission_goal`;
- map: the square of half size `map_half_size_m` of `get_proximal_map_objects` for lanes and lane connectors, car
  parks, crosswalks, intersections and stop lines; roadblock polygons of the selected lanes and of the route.
  Centerlines come from `MapBaselines`, read once per map: the devkit's `Lane.baseline_path` /
  `LaneConnector.baseline_path` look their row up by casting a float id column holding NaN to int, which warns
  (`RuntimeWarning: invalid value encountered in cast`) for every lane.

What does not change between steps is converted once (`SceneAdapterConfig.cache`): the square queries (the map's
and the route correction's) are answered by the per-map `MapIndex` (same ids, in the same order, as the devkit's
query), each lane, polygon and roadblock is converted once per map, the roadblock graph's answers once per scenario,
and each ego state / observation of the history buffer once while it is in the buffer (the simulator appends one of
each per step and never modifies them). `cache=False` queries and converts everything every step (the reference the
tests compare the cached build with).
"""
from __future__ import annotations

import threading
import weakref
from dataclasses import dataclass, replace
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
import shapely

from rapid_planner.data.errors import NuPlanDataError
from rapid_planner.data.route import route_at_pose
from rapid_planner.data.scene import (Agents, EgoHistory, MapContext, MapLane, Scene, StaticObjects, StaticObjectType,
                                       TrafficLight)
from rapid_planner.nuplan.map_index import MapIndex

# reader layer names (used by `route.correct_route`) → devkit SemanticMapLayer names
_LAYER_NAMES = {"lane_groups_polygons": "ROADBLOCK", "lane_group_connectors": "ROADBLOCK_CONNECTOR"}
_STATIC_NAMES = {"CZONE_SIGN": StaticObjectType.CZONE_SIGN, "BARRIER": StaticObjectType.BARRIER,
                 "TRAFFIC_CONE": StaticObjectType.TRAFFIC_CONE, "GENERIC_OBJECT": StaticObjectType.GENERIC_OBJECT}
_AGENT_NAMES = {"VEHICLE": 0, "PEDESTRIAN": 1, "BICYCLE": 2}
_LIGHT_RANK = {TrafficLight.RED: 3, TrafficLight.GREEN: 2, TrafficLight.YELLOW: 1, TrafficLight.UNKNOWN: 0}


@dataclass
class SceneAdapterConfig:
    """How the adapter cuts the map and corrects the route (defaults equal the reader's `SceneBuilderConfig`)."""

    map_half_size_m: float = 120.0  # [m] half side of the map square around the ego
    correct_route: bool = True  # apply the official route correction with the current ego pose
    route_search_depth_backward: int = 15  # BFS depth of the backward route search
    route_search_depth_forward: int = 30  # BFS depth of the forward route search
    cache: bool = True  # convert what does not change once (map index, per-frame memo); False: everything per step


def _xy(points) -> np.ndarray:
    array = np.array([[p.x, p.y] for p in points], dtype=np.float64).reshape(-1, 2)
    array.flags.writeable = False
    return array


def _coords(geometry) -> np.ndarray:
    if geometry.geom_type == "Polygon":
        geometry = geometry.exterior
    array = np.array(shapely.get_coordinates(geometry), dtype=np.float64)
    array.flags.writeable = False
    return array


class MapBaselines:
    """The baseline (centerline) coordinates of every lane and lane connector of one devkit map, read once.

    `NuPlanMap` keeps its `baseline_paths` layer as a GeoDataFrame with float `lane_fid` / `lane_connector_fid`
    columns (NaN where a row belongs to the other kind); the devkit's per-object lookup casts them to int, which
    warns on the NaNs. Here the non-NaN ids are converted once. A map API without that layer (another `AbstractMap`
    implementation) falls back to the object's own `baseline_path`.
    """

    _cache: "weakref.WeakKeyDictionary[Any, MapBaselines]" = weakref.WeakKeyDictionary()
    _lock = threading.Lock()

    def __init__(self, map_api: Any) -> None:
        self._paths: Optional[Dict[Tuple[bool, str], np.ndarray]] = None
        get_layer = getattr(map_api, "_get_vector_map_layer", None)
        if get_layer is None:
            return
        from nuplan.common.maps.maps_datatypes import SemanticMapLayer

        frame = get_layer(SemanticMapLayer.BASELINE_PATHS)
        paths: Dict[Tuple[bool, str], np.ndarray] = {}
        for is_connector, column in ((False, "lane_fid"), (True, "lane_connector_fid")):
            ids = frame[column].to_numpy(dtype=np.float64)
            for row in np.flatnonzero(np.isfinite(ids)):
                paths[(is_connector, str(int(ids[row])))] = _coords(frame.geometry.iloc[row])
        self._paths = paths

    @classmethod
    def of(cls, map_api: Any) -> "MapBaselines":
        """The (shared) baselines of `map_api`, built on first use."""
        with cls._lock:
            baselines = cls._cache.get(map_api)
            if baselines is None:
                baselines = cls._cache[map_api] = cls(map_api)
            return baselines

    def get(self, obj: Any, is_connector: bool) -> np.ndarray:
        """The [N, 2] baseline of the lane (connector) `obj`."""
        path = None if self._paths is None else self._paths.get((is_connector, str(obj.id)))
        return _coords(obj.baseline_path.linestring) if path is None else path


class DevkitMapGraph:
    """The roadblock-graph queries `route.correct_route` needs, answered by a devkit `AbstractMap`.

    :param map_api: the devkit map.
    :param index: the map's `MapIndex` for the square queries and a memo of every answer (None: ask the map API
        every time).
    """

    def __init__(self, map_api: Any, index: Optional[MapIndex] = None) -> None:
        from nuplan.common.maps.maps_datatypes import SemanticMapLayer

        self.map_api = map_api
        self.index = index
        self.path = f"<devkit map {getattr(map_api, 'map_name', '?')}>"
        self._layer = SemanticMapLayer
        self._blocks: Dict[str, Any] = {}
        self._answers: Dict[Tuple[str, str, bool], Any] = {}
        self.baselines = MapBaselines.of(map_api)

    def _remember(self, key: Tuple[str, str, bool], make):
        if self.index is None:
            return make()
        if key not in self._answers:
            self._answers[key] = make()
        return self._answers[key]

    def _block(self, block_id: str):
        if block_id not in self._blocks:
            block = self.map_api.get_map_object(block_id, self._layer.ROADBLOCK)
            self._blocks[block_id] = block or self.map_api.get_map_object(block_id, self._layer.ROADBLOCK_CONNECTOR)
        return self._blocks[block_id]

    def has_roadblock(self, block_id: str) -> bool:
        return self._block(block_id) is not None

    def is_roadblock_connector(self, block_id: str) -> bool:
        return self._remember(("connector", block_id, False), lambda: self.map_api.get_map_object(
            block_id, self._layer.ROADBLOCK) is None and self.has_roadblock(block_id))

    def block_polygon(self, block_id: str):
        return self._block(block_id).polygon

    def block_interior(self, block_id: str) -> List[str]:
        return self._remember(("interior", block_id, False),
                              lambda: [edge.id for edge in self._block(block_id).interior_edges])

    def block_outgoing(self, block_id: str) -> List[str]:
        return self._remember(("outgoing", block_id, False),
                              lambda: [edge.id for edge in self._block(block_id).outgoing_edges])

    def block_incoming(self, block_id: str) -> List[str]:
        return self._remember(("incoming", block_id, False),
                              lambda: [edge.id for edge in self._block(block_id).incoming_edges])

    def box_query(self, layer: str, x: float, y: float, half_size: float) -> List[str]:
        from nuplan.common.actor_state.state_representation import Point2D

        semantic = getattr(self._layer, _LAYER_NAMES[layer])
        if self.index is not None:
            return [str(i) for i in self.index.ids(semantic, x, y, half_size)]
        objects = self.map_api.get_proximal_map_objects(Point2D(x, y), half_size, [semantic])[semantic]
        return [obj.id for obj in objects]

    def nearest(self, layer: str, x: float, y: float) -> Tuple[Optional[str], Optional[float]]:
        from nuplan.common.actor_state.state_representation import Point2D

        semantic = getattr(self._layer, _LAYER_NAMES[layer])
        block_id, distance = self.map_api.get_distance_to_nearest_map_object(Point2D(x, y), semantic)
        return (None, None) if block_id is None else (str(block_id), float(distance))

    def baseline(self, lane_id: str, is_connector: bool) -> np.ndarray:
        def read() -> np.ndarray:
            layer = self._layer.LANE_CONNECTOR if is_connector else self._layer.LANE
            return self.baselines.get(self.map_api.get_map_object(lane_id, layer), is_connector)

        return self._remember(("baseline", lane_id, is_connector), read)


def _map_lane(obj: Any, is_connector: bool, baselines: MapBaselines) -> MapLane:
    """The `MapLane` of a devkit lane or lane connector (traffic light UNKNOWN)."""
    left = right = None
    if not is_connector:
        left_edge, right_edge = obj.adjacent_edges
        left = None if left_edge is None else left_edge.id
        right = None if right_edge is None else right_edge.id
    return MapLane(
        id=obj.id, is_connector=is_connector, roadblock_id=str(obj.get_roadblock_id()),
        centerline=baselines.get(obj, is_connector), left_boundary=_xy(obj.left_boundary.discrete_path),
        right_boundary=_xy(obj.right_boundary.discrete_path), speed_limit_mps=obj.speed_limit_mps,
        polygon=_coords(obj.polygon), successors=[e.id for e in obj.outgoing_edges],
        predecessors=[e.id for e in obj.incoming_edges], left_neighbor=left, right_neighbor=right)


def _ego_row(state: Any) -> Tuple[int, Tuple[float, ...]]:
    """(time [µs], (rear-axle x, y, heading, body vx, vy, ax, ay, yaw rate, steering)) of one `EgoState`."""
    car = state.dynamic_car_state
    axle, velocity, acceleration = state.rear_axle, car.rear_axle_velocity_2d, car.rear_axle_acceleration_2d
    return state.time_point.time_us, (axle.x, axle.y, axle.heading, velocity.x, velocity.y, acceleration.x,
                                      acceleration.y, car.angular_velocity, state.tire_steering_angle)


def _frame_agents(observation: Any) -> Tuple[List[str], List[int], np.ndarray]:
    """(track tokens, agent types, [n, 7] centre x, y, heading, vx, vy, width, length) of one observation's
    vehicles / pedestrians / bicycles, in `TrackedObjects` order."""
    tokens: List[str] = []
    kinds: List[int] = []
    values: List[Tuple[float, ...]] = []
    for obj in observation.tracked_objects.tracked_objects:
        kind = _AGENT_NAMES.get(obj.tracked_object_type.name)
        if kind is None:
            continue
        center, velocity, box = obj.center, obj.velocity, obj.box
        tokens.append(obj.metadata.track_token)
        kinds.append(kind)
        values.append((center.x, center.y, center.heading, velocity.x, velocity.y, box.width, box.length))
    return tokens, kinds, np.array(values, dtype=np.float64).reshape(-1, 7)


def _static_objects(observation: Any) -> StaticObjects:
    """The static objects of one observation."""
    objects = [o for o in observation.tracked_objects.tracked_objects if o.tracked_object_type.name in _STATIC_NAMES]
    if not objects:
        return StaticObjects.empty()
    return StaticObjects(
        track_ids=[o.metadata.track_token for o in objects],
        types=np.array([int(_STATIC_NAMES[o.tracked_object_type.name]) for o in objects], dtype=np.int64),
        pose=np.array([[o.center.x, o.center.y, o.center.heading] for o in objects], dtype=np.float64),
        size=np.array([[o.box.width, o.box.length] for o in objects], dtype=np.float64))


class FrameMemo:
    """Values computed once per object of the history buffer, kept while the object is in the buffer.

    Objects are recognised by identity (a kept reference pins each id); `retain` drops the ones that left.
    """

    def __init__(self) -> None:
        self._items: Dict[Tuple[str, int], Tuple[Any, Any]] = {}

    def get(self, kind: str, obj: Any, make) -> Any:
        """`make(obj)`, computed on `obj`'s first call for `kind`."""
        item = self._items.get((kind, id(obj)))
        if item is None or item[0] is not obj:
            item = self._items[(kind, id(obj))] = (obj, make(obj))
        return item[1]

    def retain(self, objects: Sequence[Any]) -> None:
        """Forget every object not in `objects`."""
        live = {id(o) for o in objects}
        for key in [k for k in self._items if k[1] not in live]:
            del self._items[key]


class SceneAdapter:
    """Builds `Scene`s from devkit planner inputs; keeps per-map caches between steps.

    :param initialization: the planner initialization (route, mission goal, map API).
    :param config: map size, route-correction and cache settings.
    """

    def __init__(self, initialization: Any, config: Optional[SceneAdapterConfig] = None) -> None:
        self.initialization = initialization
        self.config = config or SceneAdapterConfig()
        self.map_api = initialization.map_api
        self.index = MapIndex.of(self.map_api) if self.config.cache else None
        self.graph = DevkitMapGraph(self.map_api, self.index)
        self.route_raw: List[str] = [str(i) for i in initialization.route_roadblock_ids]
        goal = initialization.mission_goal
        self.goal = None if goal is None else np.array([goal.x, goal.y, goal.heading], dtype=np.float64)
        self._lanes: Dict[Tuple[bool, str], MapLane] = {}
        self._frames = FrameMemo()

    # --------------------------------------------------------------------------------------------------- map
    def _lane(self, obj: Any, is_connector: bool) -> MapLane:
        lane = self._lanes.get((is_connector, obj.id))
        if lane is None:
            lane = self._lanes[(is_connector, obj.id)] = _map_lane(obj, is_connector, self.graph.baselines)
        return lane

    def _map_objects(self, x: float, y: float) -> Tuple[List[MapLane], List[List[np.ndarray]]]:
        """(lanes then lane connectors, [car parks, crosswalks, intersections, stop lines]) in the square."""
        from nuplan.common.actor_state.state_representation import Point2D
        from nuplan.common.maps.maps_datatypes import SemanticMapLayer as L

        half, areas = self.config.map_half_size_m, [L.CARPARK_AREA, L.CROSSWALK, L.INTERSECTION, L.STOP_LINE]
        index = self.index
        if index is None:
            objects = self.map_api.get_proximal_map_objects(Point2D(x, y), half, [L.LANE, L.LANE_CONNECTOR] + areas)
            lanes = ([self._lane(obj, False) for obj in objects[L.LANE]]
                     + [self._lane(obj, True) for obj in objects[L.LANE_CONNECTOR]])
            return lanes, [[_coords(o.polygon) for o in objects[layer]] for layer in areas]
        def lane(layer: Any, lane_id: str) -> MapLane:
            return _map_lane(self.map_api.get_map_object(lane_id, layer), layer == L.LANE_CONNECTOR,
                             self.graph.baselines)

        lanes = [index.memo((layer, i), lambda: lane(layer, i))
                 for layer in (L.LANE, L.LANE_CONNECTOR) for i in index.ids(layer, x, y, half)]
        polygons = [[index.memo((layer, i), lambda: _coords(self.map_api.get_map_object(i, layer).polygon))
                     for i in index.ids(layer, x, y, half)] for layer in areas]
        return lanes, polygons

    def _block_polygon(self, block_id: str) -> np.ndarray:
        if self.index is None:
            return _coords(self.graph.block_polygon(block_id))
        return self.index.memo(("block", block_id), lambda: _coords(self.graph.block_polygon(block_id)))

    def map_context(self, x: float, y: float, lights: Dict[str, TrafficLight], route: Sequence[str]) -> MapContext:
        """Map elements intersecting the square around (x, y)."""
        lanes, (car_parks, crosswalks, intersections, stop_lines) = self._map_objects(x, y)
        for k, lane in enumerate(lanes):
            status = lights.get(lane.id) if lane.is_connector else None
            if status is not None and status != TrafficLight.UNKNOWN:
                lanes[k] = replace(lane, traffic_light=status)
        blocks = list(dict.fromkeys([lane.roadblock_id for lane in lanes] + list(route)))
        roadblock_polygons = {b: self._block_polygon(b) for b in blocks if self.graph.has_roadblock(b)}
        return MapContext(lanes=lanes, car_parks=car_parks, crosswalks=crosswalks, intersections=intersections,
                          stop_lines=stop_lines, roadblock_polygons=roadblock_polygons)

    # ------------------------------------------------------------------------------------------- history
    def _frame(self, kind: str, obj: Any, make):
        return self._frames.get(kind, obj, make) if self.config.cache else make(obj)

    def _ego(self, states: Sequence[Any]) -> EgoHistory:
        rows = [self._frame("ego", s, _ego_row) for s in states]
        values = np.array([row[1] for row in rows], dtype=np.float64).reshape(-1, 9)
        return EgoHistory(timestamps_us=np.array([row[0] for row in rows], dtype=np.int64),
                          rear_axle=values[:, 0:3].copy(), velocity=values[:, 3:5].copy(),
                          acceleration=values[:, 5:7].copy(), angular_velocity=values[:, 7].copy(),
                          steering_angle=values[:, 8].copy())

    def _agents(self, observations: Sequence[Any]) -> Agents:
        """Vehicles / pedestrians / bicycles of every frame, rows in order of first appearance."""
        frames = [self._frame("agents", o, _frame_agents) for o in observations]
        rows: Dict[str, int] = {}
        types: List[int] = []
        for tokens, kinds, _ in frames:
            for token, kind in zip(tokens, kinds):
                if token not in rows:
                    rows[token] = len(rows)
                    types.append(kind)
        n, num_frames = len(rows), len(observations)
        if n == 0:
            return Agents.empty(num_frames)
        values = np.zeros((n, num_frames, 7))
        valid = np.zeros((n, num_frames), bool)
        for t, (tokens, _, frame_values) in enumerate(frames):
            if tokens:
                index = np.fromiter((rows[token] for token in tokens), dtype=np.int64, count=len(tokens))
                values[index, t] = frame_values
                valid[index, t] = True
        return Agents(list(rows), np.array(types, dtype=np.int64), values[..., 0:3].copy(), values[..., 3:5].copy(),
                      values[..., 5:7].copy(), valid)

    # ------------------------------------------------------------------------------------------------- build
    def build(self, current_input: Any) -> Scene:
        """The `Scene` of one planner input."""
        history = current_input.history
        states = list(history.ego_states)
        observations = list(history.observations)
        if not states:
            raise NuPlanDataError("<PlannerInput>", "history buffer is empty")
        if not all(hasattr(o, "tracked_objects") for o in observations):
            raise NuPlanDataError("<PlannerInput>", "observations are not DetectionsTracks (sensor input unsupported)")
        if self.config.cache:
            self._frames.retain(states + observations)
        ego = self._ego(states)
        lights: Dict[str, TrafficLight] = {}
        for data in current_input.traffic_light_data or []:
            status = TrafficLight(int(data.status.value))
            key = str(data.lane_connector_id)
            if key not in lights or _LIGHT_RANK[status] > _LIGHT_RANK[lights[key]]:
                lights[key] = status
        pose = ego.rear_axle[-1]
        route = route_at_pose(self.graph, pose, self.route_raw, self.config.correct_route,
                              self.config.route_search_depth_backward, self.config.route_search_depth_forward)
        return Scene(ego=ego, agents=self._agents(observations), static_objects=_static_objects(observations[-1]),
                     map=self.map_context(float(pose[0]), float(pose[1]), lights, route), route_roadblock_ids=route,
                     mission_goal=None if self.goal is None else self.goal.copy(),
                     map_name=str(getattr(self.map_api, "map_name", "")), iteration=int(current_input.iteration.index),
                     traffic_lights=lights, route_roadblock_ids_raw=list(self.route_raw))
