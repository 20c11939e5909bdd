"""interPlan's special scenarios in our closed loop: the objects its `AgentsModifier` adds, as its observation shows them.

interPlan (`mh0797/interPlan`, commit a85024a) turns a nuPlan scenario into special scenario `<token>-s<N>` with entry
N of the filter's `modification_details_dictionary[<token>]["special_scenario"]` (`data/interplan_special.py` writes
them). `SpecialObjects` is that scenario's world for `runner.ScenarioRollout(world=…)`, built to give, iteration by
iteration, the boxes interPlan's runner (`idm_modified_agents_observation`) gives:

- **Removed**: every log vehicle, pedestrian and static object, at every iteration.
- **Stopped vehicles** (`stopped_vehicle: [[x, y, heading], …]`), box centres there, speed 0. interPlan gives the
  k-th the box size of the k-th log vehicle it deleted, in the order `random.sample` draws the vehicles of iteration 0
  with `random` seeded by the scenario token. Once those run out, the ego's footprint is used. Like interPlan's IDM
  agents, a stopped vehicle farther than `radius` from the ego centre is dropped for good.
- **Cones** (`cones: [[x, y], …]`): 0.5 m static boxes. interPlan gives each a random heading from numpy's global
  generator; here they have heading 0, which moves a corner by at most 0.1 m.
- **Jaywalkers** (`pedestrian: [[x0, y0, x1, y1, k], …]`). With `k` given, the pedestrian is in the scene from
  iteration 0 and walks from iteration `k`. With `k` null, it first appears once the ego is within
  `ACTIVATION_M` of it along the ego's current lane, at the iteration `a` when that happens.
  - Nearness is measured from the ego's state of the previous iteration, as interPlan's observation update reads it.
  - From `a` on it walks in a straight line and reaches the end at fraction
    `min(max(0, i − a) / min(a + CROSSING_ITERATIONS, n), 1)`, where `n` is the scenario's number of iterations.
  - It is observed with velocity 0.
  - interPlan reads an activation iteration of 0 as "not yet", so one activated at iteration 0 is tested again
    at iteration 1 and walks from there.
- **History before iteration 0** (what a learned planner's features see): the stopped vehicles only, at their poses.
  For a vehicle in a lane, that pose is snapped onto the lane's baseline, as interPlan's `get_past_tracked_objects`
  does. interPlan also adds Gaussian noise of 0.1 m along the lane; that noise is left out here.
- Order in each frame: vehicles, then cones, then pedestrians (interPlan's: IDM agents, then open-loop objects).
- The run ends early once the ego passes the expert's last pose along the lanes the expert drove, as interPlan's
  simulation ends it (`goal_reached`, `interplan_route.GoalCheck`).

Where the ego is in no lane and no intersection, interPlan's pedestrian update fails, and its runner records the
scenario as failed. Here the pedestrian simply stays inactive that step. `bus` entries (`stopped_bus`) are refused:
the suite writes none.
"""
from __future__ import annotations

import math
import random
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import shapely

from rapid_planner.data.interplan_special import SpecialScenario
from rapid_planner.data.scene import StaticObjects, StaticObjectType
from rapid_planner.dynamics.vehicle import VehicleParameters
from rapid_planner.sim.agents import (PEDESTRIAN, TRAFFIC_CONE, VEHICLE, ObjectFrame, log_frame, nearest_pose_on,
                                      starting_segment)
from rapid_planner.sim.interplan_route import GoalCheck, expert_lane_sequence, expert_path
from rapid_planner.sim.metrics import ego_centers

ACTIVATION_M = 50.0  # [m] a jaywalker activates once the ego is this close along its lane (interPlan's constant)
CROSSING_ITERATIONS = 150  # iterations a jaywalker takes to cross (15 s at 10 Hz; the formula in the docstring)
LANE_END_TOLERANCE_M = 0.1  # [m] a projection this close to the lane's end counts as beyond it
PEDESTRIAN_SIZE = (0.7913900336773054, 0.9000033778444835)  # [m] width, length of interPlan's jaywalker box
CONE_SIZE_M = 0.5  # [m] interPlan's cone box


def special_from_entry(ref, entry: Dict[str, object]) -> SpecialScenario:
    """A filter's `special_scenario` entry read back as a `SpecialScenario` of base scenario `ref`
    (`station_m` is not in the entry: nan). Activation iterations of pedestrians are kept in
    `SpecialObjects.activation` (the entry's fifth value)."""
    if "stopped_bus" in entry:
        raise ValueError(f"special scenario of {ref.token}: 'stopped_bus' entries are not supported")
    unknown = set(entry) - {"type", "stopped_vehicle", "cones", "pedestrian", "config"}
    if unknown:
        raise ValueError(f"special scenario of {ref.token}: unknown keys {sorted(unknown)}")
    if entry.get("config"):
        raise ValueError(f"special scenario of {ref.token}: a 'config' (traffic kept or spawned) is not supported")
    return SpecialScenario(
        ref=ref, kind=str(entry["type"]), station_m=float("nan"),
        stopped_vehicles=tuple(tuple(float(v) for v in p[:3]) for p in entry.get("stopped_vehicle", []) or []),
        cones=tuple(tuple(float(v) for v in p[:2]) for p in entry.get("cones", []) or []),
        pedestrians=tuple(tuple(float(v) for v in p[:4]) for p in entry.get("pedestrian", []) or []))


def pedestrian_activations(entry: Dict[str, object]) -> Tuple[Optional[int], ...]:
    """The fifth value of each of the entry's pedestrians: the iteration it walks from, or None (by distance)."""
    return tuple(None if len(p) < 5 or p[4] is None else int(p[4]) for p in entry.get("pedestrian", []) or [])


def deleted_vehicle_order(token: str, num_vehicles: int) -> List[int]:
    """The order in which interPlan's `AgentsModifier` deletes the log's vehicles of iteration 0:
    `random.sample(vehicles, len(vehicles))` right after `random.seed(token)`."""
    return random.Random(token).sample(range(num_vehicles), num_vehicles)


class SpecialObjects:
    """The objects of one interPlan special scenario, iteration by iteration (module docstring).

    :param builder: the base scenario's `ScenarioSceneBuilder` (its 30 s extraction).
    :param initial_ego_state: [11] ego state at iteration 0.
    :param item: the scenario's objects (`special_from_entry`).
    :param activation: per pedestrian, the iteration it walks from (None: by the ego's distance).
    """

    reactive = True

    def __init__(self, builder, initial_ego_state: np.ndarray, item: SpecialScenario,
                 activation: Sequence[Optional[int]] = (), vehicle: VehicleParameters = VehicleParameters(),
                 radius: float = 100.0) -> None:
        self.builder, self.map, self.item, self.vehicle, self.radius = builder, builder.map, item, vehicle, radius
        self.num_iterations = int(builder.num_iterations)
        frame0 = log_frame(builder, builder.rows[0])
        log_vehicles = np.nonzero(frame0.types == VEHICLE)[0]
        order = deleted_vehicle_order(builder.scenario.token, len(log_vehicles))
        sizes = [frame0.size[log_vehicles[order[k]]] if k < len(order) else (vehicle.width, vehicle.length)
                 for k in range(len(item.stopped_vehicles))]
        n = len(item.stopped_vehicles)
        self._vehicles = ObjectFrame([f"interplan-vehicle-{k}" for k in range(n)], np.full(n, VEHICLE, np.int64),
                                     np.array(item.stopped_vehicles, np.float64).reshape(n, 3),
                                     np.array(sizes, np.float64).reshape(n, 2), np.zeros((n, 2)))
        self._kept = np.ones(n, bool)
        m = len(item.cones)
        self._cones = ObjectFrame([f"interplan-cone-{k}" for k in range(m)], np.full(m, TRAFFIC_CONE, np.int64),
                                  np.array([(x, y, 0.0) for x, y in item.cones], np.float64).reshape(m, 3),
                                  np.full((m, 2), CONE_SIZE_M), np.zeros((m, 2)))
        activation = list(activation) + [None] * (len(item.pedestrians) - len(activation))
        self._activated: List[Optional[int]] = activation[:len(item.pedestrians)]
        self._ego_state = np.asarray(initial_ego_state, np.float64)
        expert = builder.db.ego.rear_axle[np.asarray(builder.rows)]
        path = expert_path(self.map, expert_lane_sequence(self.map, expert), ego_centers(self._ego_state[None, :3],
                                                                                          vehicle)[0])
        self._goal = GoalCheck(path, expert[-1, :2])

    def goal_reached(self, ego_state: np.ndarray) -> bool:
        """interPlan ends the run once the ego passes the expert's last pose along the expert's lanes
        (`interplan_route.GoalCheck`)."""
        return self._goal.reached(ego_centers(np.asarray(ego_state, np.float64)[None, :3], self.vehicle)[0])

    # ------------------------------------------------------------------------------------------- observation
    def observation(self, iteration: int) -> ObjectFrame:
        """The boxes of `iteration` (after `step(iteration − 1, …)`)."""
        parts = [self._vehicles.select(self._kept), self._cones, self._pedestrians(iteration)]
        return ObjectFrame.concat(parts)

    def step(self, iteration: int, ego_state: np.ndarray) -> None:
        """Advance from `iteration` to `iteration + 1` with the ego's state at `iteration` (interPlan's
        `update_observation`): stopped vehicles out of range are dropped; pedestrians test nearness against it."""
        self._ego_state = np.asarray(ego_state, np.float64)
        if len(self._vehicles):
            center = ego_centers(self._ego_state[None, :3], self.vehicle)[0]
            far = np.hypot(self._vehicles.pose[:, 0] - center[0], self._vehicles.pose[:, 1] - center[1]) > self.radius
            self._kept &= ~far

    def _ego_lane_progress(self):
        center = ego_centers(self._ego_state[None, :3], self.vehicle)[0]
        return starting_segment(self.map, center, (self.vehicle.length, self.vehicle.width))

    def _pedestrians(self, iteration: int) -> ObjectFrame:
        rows = []
        lane_id = progress = None
        for k, (x0, y0, x1, y1) in enumerate(self.item.pedestrians):
            start = self._activated[k]
            if not start:  # None, or 0: interPlan tests nearness while its activation iteration is falsy
                if lane_id is None:
                    lane_id, progress = self._ego_lane_progress()
                if lane_id is None or not self._near(lane_id, progress, (x0, y0)):
                    continue
                start = self._activated[k] = iteration
            fraction = min(max(0, iteration - start) / min(start + CROSSING_ITERATIONS, self.num_iterations), 1.0)
            heading = math.atan2(y1 - y0, x1 - x0)
            rows.append((f"interplan-pedestrian-{k}", x0 + fraction * (x1 - x0), y0 + fraction * (y1 - y0), heading))
        n = len(rows)
        return ObjectFrame([r[0] for r in rows], np.full(n, PEDESTRIAN, np.int64),
                           np.array([r[1:] for r in rows], np.float64).reshape(n, 3),
                           np.tile(np.array(PEDESTRIAN_SIZE), (n, 1)), np.zeros((n, 2)))

    def _near(self, lane_id: str, ego_progress: float, start: Tuple[float, float]) -> bool:
        line = self.map.lane(lane_id).centerline
        baseline = shapely.LineString(line)
        point = shapely.Point(*start)
        along = float(baseline.project(point))
        if abs(along - baseline.length) < LANE_END_TOLERANCE_M:
            along += float(np.hypot(start[0] - line[-1, 0], start[1] - line[-1, 1]))
        return abs(along - ego_progress) <= ACTIVATION_M

    # ------------------------------------------------------------------------------------------- the scene
    def past_frames(self, count: int) -> List[ObjectFrame]:
        """The `count` frames before iteration 0: the stopped vehicles, snapped onto their lane's baseline."""
        poses = self._vehicles.pose.copy()
        for k, pose in enumerate(poses):
            lane_id, _ = starting_segment(self.map, pose)
            if lane_id is not None:
                poses[k] = nearest_pose_on(self.map.lane(lane_id).centerline, pose)[0]
        frame = ObjectFrame(list(self._vehicles.track_ids), self._vehicles.types.copy(), poses,
                            self._vehicles.size.copy(), np.zeros_like(self._vehicles.velocity))
        return [frame] * count

    def static_objects(self) -> StaticObjects:
        """The cones as the Scene's static objects (at every iteration)."""
        m = len(self._cones)
        if not m:
            return StaticObjects.empty()
        return StaticObjects(list(self._cones.track_ids), np.full(m, int(StaticObjectType.TRAFFIC_CONE), np.int64),
                             self._cones.pose.copy(), self._cones.size.copy())


__all__ = ["SpecialObjects", "special_from_entry", "pedestrian_activations", "deleted_vehicle_order",
           "ACTIVATION_M", "CROSSING_ITERATIONS"]
