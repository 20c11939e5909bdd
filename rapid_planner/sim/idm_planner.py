"""The IDM planner: the devkit's `IDMPlanner` — a breadth-first lane route through the route roadblocks, longitudinal
IDM along its baselines against the nearest object on the expanded path (16 forward-Euler steps of 0.5 s)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Optional

import numpy as np
import shapely

from rapid_planner.data.nuplan_map import VectorMap
from rapid_planner.data.route import lane_roadblock, lane_route_bfs
from rapid_planner.data.scene import Scene, TrafficLight
from rapid_planner.dynamics.vehicle import VehicleParameters
from rapid_planner.geometry.angles import wrap_angle
from rapid_planner.geometry.boxes import box_polygons
from rapid_planner.geometry.interpolation import interpolate_poses
from rapid_planner.geometry.path import Path
from rapid_planner.sim.idm import idm_euler_step
from rapid_planner.sim.planner import Planner, PlannerInitialization
from rapid_planner.timing import plan_times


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


class IDMPlanner(Planner):
    """IDM along a lane route through the route roadblocks (devkit `IDMPlanner` with `idm_planner.yaml`)."""

    includes_current_pose = True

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
        offset = 1 if len(self._blocks) > 1 and lane_roadblock(vm, start) == self._blocks[1] else 0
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
        return center, box_polygons(center[None], self.vehicle.length, self.vehicle.width)[0]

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
            polys.extend(box_polygons(pose, size[:, 1], size[:, 0]))
            speed.extend(np.hypot(vel[:, 0], vel[:, 1]))
            heading.extend(pose[:, 2])
            kind.extend([1] * len(pose))
        if len(statics):
            pose, size = statics.pose, statics.size
            near = np.hypot(pose[:, 0] - center[0], pose[:, 1] - center[1]) < self.config.occupancy_map_radius
            polys.extend(box_polygons(pose[near], size[near, 1], size[near, 0]))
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
                        v_lead = speeds[k] * math.cos(wrap_angle(headings[k] - pose_center[2]))
            ds, velocity_new = idm_euler_step(np.float64(velocity), gap, v_lead, l_rear,
                                              cfg.planned_trajectory_sample_interval, self._target_velocity,
                                              cfg.min_gap_to_lead_agent, cfg.headway_time, cfg.accel_max,
                                              cfg.decel_max)
            progress, velocity = progress + float(ds), float(velocity_new)
            pose_center = path.state_at(progress)
            states.append(pose_center)
            footprint = box_polygons(pose_center[None], self.vehicle.length, self.vehicle.width)[0]
        centers = np.stack(states)
        r = self.vehicle.rear_axle_to_center
        rear = centers.copy()
        rear[:, 0] -= r * np.cos(centers[:, 2])
        rear[:, 1] -= r * np.sin(centers[:, 2])
        times = cfg.planned_trajectory_sample_interval * np.arange(len(rear))
        return interpolate_poses(times, rear, np.concatenate([[0.0], plan_times()]))  # starts on the path
