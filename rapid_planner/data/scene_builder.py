"""`Scene` at simulation iteration i of a nuPlan scenario, read from the log DB and the map (no devkit).

The scene is what a devkit planner sees at iteration i of a log-playback simulation (nuplan-devkit v1.2.2
`planning/simulation/simulation.py`, `history/simulation_history_buffer.py`):
- history buffer of `int((2.0 + dt) / dt) + 1` frames (22 at dt = 0.1 s): it is first filled with the log frames
  before iteration 0 (row offsets from `sample_indices_with_time_horizon(size, size * dt, 0.05)`), then iterations
  0..i are appended and the oldest frames dropped; ego states and tracked objects of each buffer frame come from the
  log (timestamps: lidar_pc; angular velocity and steering 0, as the devkit's EgoState from a DB row);
- agents: vehicles, pedestrians and bicycles seen in any buffer frame, ordered by first appearance (within a frame:
  by type, then DB row, the devkit's TrackedObjects order); static objects: those of the current frame;
- traffic lights of iteration i's frame; route: the roadblock ids of the scenario's anchor scene, corrected with the
  current ego pose (`route.correct_route`, as DiffusionPlanner does at every step); goal: the anchor scene's goal;
- map: lanes whose polygon and lane connectors whose line intersect the square of half size `map_half_size_m` around
  the ego (a superset of DiffusionPlanner's ±100 m box), with polygons, boundaries, speed limits, lights and graph.

`ScenarioSceneBuilder` reads each table once per scenario (one query per table for all frames of all iterations)
and slices numpy arrays per iteration; `NuPlanDataset` ties listing, logs, maps and building together.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Iterable, List, Optional, Sequence, Union

import numpy as np

from rapid_planner.data.errors import NuPlanDataError
from rapid_planner.data.nuplan_db import BoxTable, NuPlanLogDB, find_log_files
from rapid_planner.data.nuplan_map import VectorMap, load_map
from rapid_planner.data.route import route_at_pose
from rapid_planner.data.scenarios import (
    DATABASE_ROW_INTERVAL_S,
    ScenarioFilter,
    ScenarioMapping,
    ScenarioRef,
    list_scenarios,
    sample_indices_with_time_horizon,
    scenario_from_token,
    scenario_rows,
)
from rapid_planner.data.scene import (
    Agents,
    AgentType,
    EgoHistory,
    Scene,
    StaticObjects,
    StaticObjectType,
    TrafficLight,
)

# devkit TrackedObjectType value of static objects → `StaticObjectType` (DiffusionPlanner one-hot order)
_STATIC_TYPE = {3: int(StaticObjectType.TRAFFIC_CONE), 4: int(StaticObjectType.BARRIER),
                5: int(StaticObjectType.CZONE_SIGN), 6: int(StaticObjectType.GENERIC_OBJECT)}
_STATIC_LOOKUP = np.array([-1, -1, -1] + [_STATIC_TYPE[k] for k in (3, 4, 5, 6)], dtype=np.int64)
# precedence when a connector has several rows in one frame: red over green over yellow over unknown
_LIGHT_RANK = {int(TrafficLight.RED): 3, int(TrafficLight.GREEN): 2, int(TrafficLight.YELLOW): 1,
               int(TrafficLight.UNKNOWN): 0}


@dataclass
class SceneBuilderConfig:
    """How scenes are cut from a scenario."""

    history_duration_s: float = 2.0  # [s] simulation_history_buffer_duration (buffer: 22 frames at 10 Hz)
    map_half_size_m: float = 120.0  # [m] half side of the map square around the ego (DiffusionPlanner uses 100)
    future_horizon_s: float = 0.0  # [s] expert future to attach (0 = none; DiffusionPlanner training uses 8.0)
    future_samples: int = 0  # number of future samples over the horizon (80 for 8 s at 10 Hz)
    correct_route: bool = True  # apply the official route correction with the current ego pose
    ego_angular_rate_from_log: bool = False  # take yaw rate from ego_pose.angular_rate_z (devkit: 0)
    route_search_depth_backward: int = 15  # BFS depth of the backward route search
    route_search_depth_forward: int = 30  # BFS depth of the forward route search


def history_buffer_size(interval_s: float, duration_s: float = 2.0) -> int:
    """Frames in the devkit's simulation history buffer (22 for 0.1 s and 2 s)."""
    return int((duration_s + interval_s) / interval_s) + 1


class ScenarioSceneBuilder:
    """Scenes of one scenario; reads all frames the iterations need once, then slices per iteration.

    :param db: the scenario's log DB.
    :param scenario: the scenario.
    :param vector_map: the map of the log's location.
    :param config: builder settings.
    :param iterations: iterations that will be built (None = all); limits what is read.
    """

    def __init__(self, db: NuPlanLogDB, scenario: ScenarioRef, vector_map: VectorMap,
                 config: Optional[SceneBuilderConfig] = None, iterations: Optional[Sequence[int]] = None) -> None:
        self.db, self.scenario, self.map = db, scenario, vector_map
        self.config = config or SceneBuilderConfig()
        self.rows, self.interval_s = scenario_rows(db, scenario)
        self.num_iterations = len(self.rows)
        self.buffer_size = history_buffer_size(self.interval_s, self.config.history_duration_s)
        offsets = sample_indices_with_time_horizon(self.buffer_size, self.buffer_size * self.interval_s,
                                                   DATABASE_ROW_INTERVAL_S)
        past = sorted(self.rows[0] - k for k in offsets if self.rows[0] - k >= 0)
        self.num_past = len(past)
        self.timeline = np.array(past + self.rows, dtype=np.int64)  # frames: pre-scenario history, iterations
        if self.config.future_samples > 0:
            self.future_offsets = np.array(sample_indices_with_time_horizon(
                self.config.future_samples, self.config.future_horizon_s, DATABASE_ROW_INTERVAL_S), dtype=np.int64)
        else:
            self.future_offsets = np.zeros(0, np.int64)

        wanted = range(self.num_iterations) if iterations is None else [self._check(i) for i in iterations]
        frames = set()
        for i in wanted:
            hi = self.num_past + i + 1
            frames.update(self.timeline[max(0, hi - self.buffer_size):hi].tolist())
            future = self.rows[i] + self.future_offsets
            frames.update(future[future < db.num_frames].tolist())
        self.boxes: BoxTable = db.boxes(sorted(frames))
        lights = db.traffic_lights([self.rows[i] for i in wanted])
        self._lights: Dict[int, Dict[str, TrafficLight]] = {}
        for frame, connector, status in zip(lights.frame.tolist(), lights.lane_connector_id, lights.status.tolist()):
            per_frame = self._lights.setdefault(frame, {})
            old = per_frame.get(connector)
            if old is None or _LIGHT_RANK[status] > _LIGHT_RANK[int(old)]:
                per_frame[connector] = TrafficLight(status)

        anchor = db.frame_of(scenario.token)
        scene = db.scene_of_frame(anchor)
        if scene is None:
            raise NuPlanDataError(db.path, f"lidar_pc {scenario.token} has no scene (route and goal unknown)")
        self.route_raw: List[str] = list(scene.roadblock_ids)
        self.goal = None if scene.goal is None else scene.goal.copy()
        self.ego = db.ego

    def _check(self, iteration: int) -> int:
        if not 0 <= int(iteration) < self.num_iterations:
            raise NuPlanDataError(self.db.path, f"iteration {iteration} is outside scenario {self.scenario.token} "
                                                f"(0..{self.num_iterations - 1})")
        return int(iteration)

    # ------------------------------------------------------------------------------------------------- pieces
    def _ego_history(self, frames: np.ndarray) -> EgoHistory:
        ego = self.ego
        angular = ego.angular_rate[frames] if self.config.ego_angular_rate_from_log else np.zeros(len(frames))
        return EgoHistory(timestamps_us=self.db.timestamps_us[frames].copy(), rear_axle=ego.rear_axle[frames],
                          velocity=ego.velocity[frames], acceleration=ego.acceleration[frames],
                          angular_velocity=angular, steering_angle=np.zeros(len(frames)))

    def _box_rows(self, frames: np.ndarray) -> np.ndarray:
        """Rows of `self.boxes` in the given (sorted) frames."""
        table = self.boxes.frame
        lo = int(np.searchsorted(table, frames[0], side="left"))
        hi = int(np.searchsorted(table, frames[-1], side="right"))
        rows = np.arange(lo, hi)
        return rows[np.isin(table[lo:hi], frames)]

    def _agents(self, frames: np.ndarray) -> Agents:
        boxes = self.boxes
        rows = self._box_rows(frames)
        rows = rows[boxes.tracked_type[rows] <= int(AgentType.BICYCLE)]
        num_frames = len(frames)
        if len(rows) == 0:
            return Agents.empty(num_frames)
        tracks = boxes.track[rows]
        unique, first, inverse = np.unique(tracks, return_index=True, return_inverse=True)
        order = np.argsort(first, kind="stable")  # agents by first appearance
        rank = np.empty_like(order)
        rank[order] = np.arange(len(order))
        agent = rank[inverse]
        t = np.searchsorted(frames, boxes.frame[rows])
        n = len(unique)
        pose, velocity, size = np.zeros((n, num_frames, 3)), np.zeros((n, num_frames, 2)), np.zeros((n, num_frames, 2))
        valid = np.zeros((n, num_frames), bool)
        pose[agent, t] = boxes.pose[rows]
        velocity[agent, t] = boxes.velocity[rows]
        size[agent, t] = boxes.size[rows]
        valid[agent, t] = True
        first_rows = rows[first[order]]
        return Agents(track_ids=[boxes.track_tokens[k] for k in tracks[first[order]].tolist()],
                      types=boxes.tracked_type[first_rows].copy(), pose=pose, velocity=velocity, size=size,
                      valid=valid)

    def _agents_future(self, agents: Agents, frames: np.ndarray) -> Agents:
        boxes = self.boxes
        n, num_frames = len(agents), len(frames)
        pose, velocity, size = np.zeros((n, num_frames, 3)), np.zeros((n, num_frames, 2)), np.zeros((n, num_frames, 2))
        valid = np.zeros((n, num_frames), bool)
        if n and num_frames:
            rows = self._box_rows(frames)
            index = {token: i for i, token in enumerate(agents.track_ids)}
            code_to_agent = np.array([index.get(token, -1) for token in boxes.track_tokens], dtype=np.int64)
            agent = code_to_agent[boxes.track[rows]]
            keep = agent >= 0
            rows, agent = rows[keep], agent[keep]
            t = np.searchsorted(frames, boxes.frame[rows])
            pose[agent, t] = boxes.pose[rows]
            velocity[agent, t] = boxes.velocity[rows]
            size[agent, t] = boxes.size[rows]
            valid[agent, t] = True
        return Agents(list(agents.track_ids), agents.types.copy(), pose, velocity, size, valid)

    def _static_objects(self, frame: int) -> StaticObjects:
        boxes = self.boxes
        rows = self._box_rows(np.array([frame]))
        rows = rows[boxes.tracked_type[rows] > int(AgentType.BICYCLE)]
        if len(rows) == 0:
            return StaticObjects.empty()
        return StaticObjects(track_ids=[boxes.track_tokens[k] for k in boxes.track[rows].tolist()],
                             types=_STATIC_LOOKUP[boxes.tracked_type[rows]], pose=boxes.pose[rows].copy(),
                             size=boxes.size[rows].copy())

    # -------------------------------------------------------------------------------------------------- build
    def build(self, iteration: int) -> Scene:
        """The scene at an iteration (0-based, `num_iterations` of them)."""
        i = self._check(iteration)
        hi = self.num_past + i + 1
        frames = self.timeline[max(0, hi - self.buffer_size):hi]
        current = int(frames[-1])
        ego = self._ego_history(frames)
        agents = self._agents(frames)
        lights = dict(self._lights.get(current, {}))
        pose = ego.rear_axle[-1]
        route = route_at_pose(self.map, pose, self.route_raw, self.config.correct_route,
                              self.config.route_search_depth_backward, self.config.route_search_depth_forward)
        map_context = self.map.map_context(float(pose[0]), float(pose[1]), self.config.map_half_size_m, lights,
                                           extra_roadblock_ids=route)
        ego_future = agents_future = None
        if len(self.future_offsets):
            future = self.rows[i] + self.future_offsets
            future = future[future < self.db.num_frames]
            ego_future = self._ego_history(future)
            agents_future = self._agents_future(agents, future)
        return Scene(ego=ego, agents=agents, static_objects=self._static_objects(current), map=map_context,
                     route_roadblock_ids=route, mission_goal=None if self.goal is None else self.goal.copy(),
                     map_name=self.db.map_name, log_name=self.db.log_name, token=self.db.frame_tokens[current],
                     iteration=i, scenario_token=self.scenario.token, scenario_type=self.scenario.scenario_type,
                     traffic_lights=lights, route_roadblock_ids_raw=list(self.route_raw), ego_future=ego_future,
                     agents_future=agents_future)


class NuPlanDataset:
    """Scenarios of a nuPlan split and their scenes, read without the devkit.

    :param data_root: the folder holding `nuplan-v1.1/splits/<split>/` (NUPLAN_DATA_ROOT), or with `split=None`
        a folder of `.db` files or one `.db` file.
    :param maps_root: the maps folder (NUPLAN_MAPS_ROOT) with `nuplan-maps-v1.0.json`.
    :param split: split folder name ('mini', 'train', ...), None to use `data_root` directly.
    :param scenario_filter: which scenarios to list (default: all, invalid goals removed).
    :param mapping: extraction per scenario type (default: the devkit's nuplan_scenario_mapping.yaml).
    :param config: scene builder settings.
    """

    def __init__(self, data_root: Union[str, Path], maps_root: Union[str, Path], split: Optional[str] = None,
                 scenario_filter: Optional[ScenarioFilter] = None, mapping: Optional[ScenarioMapping] = None,
                 config: Optional[SceneBuilderConfig] = None) -> None:
        self.maps_root = Path(maps_root)
        self.mapping = mapping or ScenarioMapping.devkit_default()
        self.config = config or SceneBuilderConfig()
        self.log_files = find_log_files(data_root, split)
        self._dbs: Dict[str, NuPlanLogDB] = {}
        self.scenarios: List[ScenarioRef] = list_scenarios(self.log_files, scenario_filter, self.mapping, self._dbs)
        self._by_token = {scenario.token: scenario for scenario in self.scenarios}

    def __len__(self) -> int:
        return len(self.scenarios)

    def __getitem__(self, index: int) -> ScenarioRef:
        return self.scenarios[index]

    def db(self, scenario: Union[ScenarioRef, str]) -> NuPlanLogDB:
        """The (cached) log DB of a scenario or log path."""
        path = scenario.log_path if isinstance(scenario, ScenarioRef) else str(scenario)
        if path not in self._dbs:
            self._dbs[path] = NuPlanLogDB(path)
        return self._dbs[path]

    def map(self, location: str) -> VectorMap:
        """The (process-cached) map of a location."""
        return load_map(self.maps_root, location)

    def scenario(self, token: str) -> ScenarioRef:
        """A listed scenario by token; unlisted tokens are looked up in every log (NuPlanDataError if absent)."""
        if token in self._by_token:
            return self._by_token[token]
        for path in self.log_files:
            db = self.db(str(path))
            if token in db.frame_index:
                return scenario_from_token(db, token, mapping=self.mapping)
        raise NuPlanDataError(self.log_files[0].parent, f"scenario token '{token}' does not exist in any log")

    def builder(self, scenario: Union[ScenarioRef, str],
                iterations: Optional[Sequence[int]] = None) -> ScenarioSceneBuilder:
        """A scene builder for one scenario (reads what `iterations` need, all when None)."""
        ref = self.scenario(scenario) if isinstance(scenario, str) else scenario
        db = self.db(ref)
        return ScenarioSceneBuilder(db, ref, self.map(db.map_name), self.config, iterations)

    def build_scene(self, scenario: Union[ScenarioRef, str], iteration: int = 0) -> Scene:
        """The scene at one iteration of a scenario."""
        return self.builder(scenario, [iteration]).build(iteration)

    def build_scenes(self, scenario: Union[ScenarioRef, str],
                     iterations: Optional[Iterable[int]] = None) -> List[Scene]:
        """Scenes at several iterations of one scenario (all when None), reading each table once."""
        its = None if iterations is None else list(iterations)
        builder = self.builder(scenario, its)
        return [builder.build(i) for i in (range(builder.num_iterations) if its is None else its)]
