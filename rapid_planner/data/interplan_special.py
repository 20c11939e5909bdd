"""interPlan's special scenarios placed on a dataset's lanes: where the obstacle of each of its five types goes.

interPlan (`mh0797/interPlan`) turns a nuPlan scenario into a special one with the token `<token>-s<N>`: entry N of
`modification_details_dictionary[<token>]["special_scenario"]` names the type and the objects it adds (its
`AgentsModifier`), and every log vehicle and pedestrian is removed unless the entry's `config` asks for traffic:

- `stopped_vehicle: [[x, y, heading], ...]` stopped vehicles (the ego's own footprint);
- `cones: [[x, y], ...]` traffic cones (0.5 m boxes);
- `pedestrian: [[x0, y0, x1, y1, null], ...]` a pedestrian who walks from (x0, y0) to (x1, y1) once the ego is
  within 50 m of it along its lane, taking 15 s.

Its scenario metric `ego_sorts_<obstacle>` asks the ego to progress along the expert's route beyond the furthest
obstacle (projected on the expert's 30 s path; for a pedestrian, the end of its walk). So every obstacle here is
placed on the lane the expert drives at the first of `OBSTACLE_STATIONS_M` that fits (a jaywalker:
`JAYWALKER_STATIONS_M`) along the expert's own 30 s path, on a straight-enough stretch of lane away from junctions, where the expert's log drives
on past it. What each type asks of the lane (right-hand traffic, so the kerb is on the right):

| type | lane | obstacle |
|---|---|---|
| `nudge_around_parked_vehicle` | the kerb lane (no right neighbour) | a vehicle parked `PARKED_INSET_M` inside the right edge: passing it means crossing the left lane line |
| `overtake_parked_vehicle` | no same-direction lane on the left, an oncoming lane beside it | a vehicle stopped mid-lane: passing it means using the oncoming lane |
| `avoid_crashed_cars` | a same-direction neighbour | two vehicles across the lane at odd angles, 5.5 m apart |
| `approaching_construction_zone` | a same-direction neighbour | cones tapering across the lane from its outer edge to the neighbour's side, then along that edge |
| `jaywalking_pedestrian` | no crosswalk within `CROSSWALK_CLEAR_M` | a pedestrian crossing from the right kerb to beyond the lane's left edge |

`special_candidates` returns, per type, every scenario of a dataset where the type fits and the entry that places it;
`interplan_suite` writes them into the filter. `modified_scene` is the first frame as interPlan makes it: the log's
vehicles, pedestrians and static objects gone, the obstacles in (what the suite's pictures draw).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Dict, List, Optional, Sequence, Tuple

import numpy as np

from rapid_planner.data.scenarios import ScenarioRef

if TYPE_CHECKING:  # shapely and the reader load lazily (`rapid --help` must not need them)
    from rapid_planner.data.scene import MapLane, Scene
    from rapid_planner.data.scene_builder import NuPlanDataset
    from rapid_planner.geometry.path import Path

SCENARIO_S = 30.0  # interPlan simulates every modified scenario for 30 s (its expert path is the log's 30 s)
OBSTACLE_STATIONS_M = (35.0, 30.0, 40.0, 45.0, 25.0)  # [m] stations of the obstacle along the expert's path, in turn
JAYWALKER_STATIONS_M = (60.0, 55.0, 65.0, 70.0)  # [m] the same for a jaywalker: beyond interPlan's 50 m activation
# distance, so that it starts walking after the first step (activated at step 0 it stays on the kerb: interPlan reads
# an activation step of 0 as "not yet")
PASS_MARGIN_M = 25.0  # [m] the expert's log must drive on at least this far past the obstacle
LANE_BEFORE_M = 8.0  # [m] the lane must run at least this far before the obstacle (no junction right before it)
HEADING_TOLERANCE = 0.35  # [rad] the expert's heading against the lane's at the obstacle
PARKED_INSET_M = 0.9  # [m] a kerb-parked vehicle's centre inside the lane's right edge
CRASH_GAP_M = 5.5  # [m] between the two crashed vehicles
CRASH_POSES = ((0.0, 0.3, 0.55), (CRASH_GAP_M, -0.4, -0.9))  # (station, lateral, heading) of each, lane frame
CONE_SPACING_M = 2.5  # [m] between cones
TAPER_M = 10.0  # [m] the cones' taper across the lane
ZONE_M = 20.0  # [m] the cones' run along the lane after the taper
CONE_INSET_M = 0.4  # [m] cones' distance inside the lane edges
CROSSWALK_CLEAR_M = 10.0  # [m] a jaywalker crosses no closer than this to a crosswalk
KERB_M = 1.0  # [m] the pedestrian starts this far beyond the lane's right edge
CROSS_BEYOND_M = 7.0  # [m] the pedestrian walks to this far beyond the lane's left edge
ONCOMING_SEARCH_M = 1.8  # [m] an oncoming lane's centre lies about this far beyond the lane's left edge
SPECIAL_TYPES = ("approaching_construction_zone", "avoid_crashed_cars", "jaywalking_pedestrian",
                 "nudge_around_parked_vehicle", "overtake_parked_vehicle")  # interPlan's special scenario types


@dataclass(frozen=True)
class SpecialScenario:
    """One special scenario: the base scenario, its type and the objects interPlan adds (global coordinates)."""

    ref: ScenarioRef  # the base scenario (its token is interPlan's base token)
    kind: str  # one of SPECIAL_TYPES
    station_m: float  # the obstacle's station along the expert's 30 s path
    stopped_vehicles: Tuple[Tuple[float, float, float], ...] = ()  # (x, y, heading)
    cones: Tuple[Tuple[float, float], ...] = ()  # (x, y)
    pedestrians: Tuple[Tuple[float, float, float, float], ...] = ()  # (x0, y0, x1, y1)

    def entry(self) -> Dict[str, object]:
        """The `special_scenario` entry of interPlan's modification details for this scenario."""
        out: Dict[str, object] = {"type": self.kind}
        if self.stopped_vehicles:
            out["stopped_vehicle"] = [[round(float(v), 3) for v in p] for p in self.stopped_vehicles]
        if self.cones:
            out["cones"] = [[round(float(v), 3) for v in p] for p in self.cones]
        if self.pedestrians:
            out["pedestrian"] = [[*(round(float(v), 3) for v in p), None] for p in self.pedestrians]
        return out


@dataclass(frozen=True)
class LaneSpot:
    """The lane at the obstacle's station: its centreline path, the station on it, the half-widths."""

    lane: "MapLane"
    path: "Path"  # the lane's centreline
    u: float  # [m] the station on `path`
    left_m: float  # [m] centreline to the left boundary
    right_m: float  # [m] centreline to the right boundary

    def pose(self, du: float, lateral: float, dheading: float = 0.0) -> Tuple[float, float, float]:
        """The global pose `du` along the lane from the spot, `lateral` to its left (m), heading + `dheading`."""
        from rapid_planner.geometry.angles import wrap_angle

        x, y, h = self.path.state_at(self.u + du)
        return (float(x - np.sin(h) * lateral), float(y + np.cos(h) * lateral), float(wrap_angle(h + dheading)))


def expert_path(dataset: "NuPlanDataset", ref: ScenarioRef) -> Optional["Path"]:
    """The expert's rear-axle path over the scenario's 30 s (interPlan's expert route), None if it barely moves."""
    from rapid_planner.geometry.path import Path

    db = dataset.db(ref)
    f0 = db.frame_of(ref.token)
    end = int(np.searchsorted(db.timestamps_us, db.timestamps_us[f0] + SCENARIO_S * 1e6, side="right"))
    poses = db.ego.rear_axle[f0:end]
    try:
        return Path(poses)
    except ValueError:
        return None


def _half_widths(lane: "MapLane", xy: np.ndarray) -> Tuple[float, float]:
    import shapely

    point = shapely.Point(*xy)
    return (float(shapely.LineString(lane.left_boundary).distance(point)),
            float(shapely.LineString(lane.right_boundary).distance(point)))


def lane_spot(scene: "Scene", expert: "Path", station: float, length_after: float) -> Tuple[Optional[LaneSpot], str]:
    """The lane the expert drives at `station` along its path, if the obstacle fits there (see module docstring)."""
    import shapely

    from rapid_planner.geometry.angles import wrap_angle
    from rapid_planner.geometry.path import Path

    if expert.length < station + PASS_MARGIN_M:
        return None, "the expert does not drive past the obstacle within 30 s"
    x, y, h = expert.state_at(station)
    holding = scene.map.lanes_at(x, y)
    if not holding:
        return None, "the expert is in a junction (or off the lanes) at the obstacle"
    lane = holding[0]
    path = Path(lane.centerline)
    u = float(path.line.project(shapely.Point(x, y)))
    at = path.state_at(u)
    if abs(float(wrap_angle(at[2] - h))) > HEADING_TOLERANCE:
        return None, "the expert crosses the lane at the obstacle"
    if u < LANE_BEFORE_M or path.length - u < length_after:
        return None, "the lane is too short around the obstacle"
    left, right = _half_widths(lane, at[:2])
    return LaneSpot(lane, path, u, left, right), ""


def _oncoming_lane(scene: "Scene", spot: LaneSpot) -> Optional["MapLane"]:
    """A lane running the other way just beyond the spot's left edge, else None."""
    import shapely

    from rapid_planner.geometry.angles import wrap_angle
    from rapid_planner.geometry.path import Path

    x, y, h = spot.pose(0.0, spot.left_m + ONCOMING_SEARCH_M)
    for lane in scene.map.lanes_at(x, y, margin=0.5):
        other = Path(lane.centerline)
        if np.cos(float(wrap_angle(other.state_at(other.line.project(shapely.Point(x, y)))[2] - h))) < -0.8:
            return lane
    return None


def place(kind: str, scene: "Scene", ref: ScenarioRef, expert: "Path",
          stations: Optional[Sequence[float]] = None) -> Tuple[Optional[SpecialScenario], str]:
    """(the special scenario of type `kind` on this scenario, "") or (None, why it does not fit)."""
    if kind not in SPECIAL_TYPES:
        raise ValueError(f"unknown interPlan special scenario type {kind!r} (expected one of {SPECIAL_TYPES})")
    if stations is None:
        stations = JAYWALKER_STATIONS_M if kind == "jaywalking_pedestrian" else OBSTACLE_STATIONS_M
    after = {"approaching_construction_zone": TAPER_M + ZONE_M, "avoid_crashed_cars": CRASH_GAP_M + 3.0}.get(kind, 3.0)
    why = "no station fits"
    for station in stations:
        spot, why = lane_spot(scene, expert, station, after)
        if spot is None:
            continue
        made, why = _objects(kind, scene, spot)
        if made is not None:
            return SpecialScenario(ref, kind, float(station), **made), ""
    return None, why


def _objects(kind: str, scene: "Scene", spot: LaneSpot) -> Tuple[Optional[Dict[str, tuple]], str]:
    lane = spot.lane
    if kind == "nudge_around_parked_vehicle":
        if lane.right_neighbor is not None:
            return None, "not the kerb lane"
        return {"stopped_vehicles": (spot.pose(0.0, -(spot.right_m - PARKED_INSET_M), 0.03),)}, ""
    if kind == "overtake_parked_vehicle":
        if lane.left_neighbor is not None:
            return None, "a same-direction lane on the left (that is a lane change, not an overtake)"
        if _oncoming_lane(scene, spot) is None:
            return None, "no oncoming lane beside the lane"
        return {"stopped_vehicles": (spot.pose(0.0, 0.0),)}, ""
    if kind == "avoid_crashed_cars":
        if lane.left_neighbor is None and lane.right_neighbor is None:
            return None, "no same-direction neighbour lane"
        return {"stopped_vehicles": tuple(spot.pose(du, lat, dh) for du, lat, dh in CRASH_POSES)}, ""
    if kind == "approaching_construction_zone":
        if lane.left_neighbor is None and lane.right_neighbor is None:
            return None, "no same-direction neighbour lane"
        toward = 1.0 if lane.left_neighbor is not None else -1.0  # +1: the free lane is on the left
        outer = -toward * ((spot.right_m if toward > 0 else spot.left_m) - CONE_INSET_M)
        inner = toward * ((spot.left_m if toward > 0 else spot.right_m) - CONE_INSET_M)
        cones = []
        for du in np.arange(0.0, TAPER_M + ZONE_M + 1e-6, CONE_SPACING_M):
            lateral = outer + (inner - outer) * min(du / TAPER_M, 1.0)
            cones.append(spot.pose(float(du), float(lateral))[:2])
        return {"cones": tuple(cones)}, ""
    if kind == "jaywalking_pedestrian":
        import shapely

        x, y, _ = spot.pose(0.0, 0.0)
        if any(len(c) >= 3 and shapely.Polygon(c).distance(shapely.Point(x, y)) < CROSSWALK_CLEAR_M
               for c in scene.map.crosswalks):
            return None, "a crosswalk nearby (that is not jaywalking)"
        start = spot.pose(0.0, -(spot.right_m + KERB_M))
        end = spot.pose(0.0, spot.left_m + CROSS_BEYOND_M)
        return {"pedestrians": ((start[0], start[1], end[0], end[1]),)}, ""
    raise AssertionError(kind)


def modified_scene(scene: "Scene", item: SpecialScenario, vehicle_size: Optional[Tuple[float, float]] = None,
                   pedestrian_size: Tuple[float, float] = (0.79, 0.90), cone_size: float = 0.5) -> "Scene":
    """The scenario's first frame as interPlan starts it (its `AgentsModifier` at iteration 0): every log vehicle,
    pedestrian and static object removed; the stopped vehicles (the ego's footprint, interPlan's blueprint: width,
    length), the cones and each pedestrian at the start of its walk added, standing, over the whole history."""
    import dataclasses

    from rapid_planner.data.scene import Agents, AgentType, StaticObjects, StaticObjectType
    from rapid_planner.dynamics.vehicle import VehicleParameters

    if vehicle_size is None:
        ego = VehicleParameters()
        vehicle_size = (ego.width, ego.length)
    frames = scene.agents.valid.shape[1] if len(scene.agents) else len(scene.ego.timestamps_us)
    poses = [(*p, AgentType.VEHICLE, vehicle_size) for p in item.stopped_vehicles]
    for x0, y0, x1, y1 in item.pedestrians:
        poses.append((x0, y0, float(np.arctan2(y1 - y0, x1 - x0)), AgentType.PEDESTRIAN, pedestrian_size))
    n = len(poses)
    agents = Agents(
        track_ids=[f"interplan-{i}" for i in range(n)],
        types=np.array([int(p[3]) for p in poses], np.int64),
        pose=np.repeat(np.array([p[:3] for p in poses], np.float64).reshape(n, 1, 3), frames, axis=1),
        velocity=np.zeros((n, frames, 2)),
        size=np.repeat(np.array([p[4] for p in poses], np.float64).reshape(n, 1, 2), frames, axis=1),
        valid=np.ones((n, frames), bool)) if n else Agents.empty(frames)
    cones = np.array([(x, y, 0.0) for x, y in item.cones], np.float64).reshape(-1, 3)
    static = StaticObjects([f"interplan-cone-{i}" for i in range(len(cones))],
                           np.full(len(cones), int(StaticObjectType.TRAFFIC_CONE), np.int64), cones,
                           np.full((len(cones), 2), cone_size)) if len(cones) else StaticObjects.empty()
    return dataclasses.replace(scene, agents=agents, static_objects=static)


def special_candidates(dataset: "NuPlanDataset", refs: Sequence[ScenarioRef],
                       kinds: Sequence[str] = SPECIAL_TYPES) -> Tuple[Dict[str, List[SpecialScenario]],
                                                                       Dict[str, Dict[str, int]]]:
    """({type: scenarios where it fits}, {type: {why not: count}}) over `refs` (each scenario read once)."""
    from collections import Counter

    found: Dict[str, List[SpecialScenario]] = {k: [] for k in kinds}
    skipped: Dict[str, Counter] = {k: Counter() for k in kinds}
    for ref in refs:
        expert = expert_path(dataset, ref)
        if expert is None:
            for k in kinds:
                skipped[k]["the expert stands still"] += 1
            continue
        scene = dataset.builder(ref, (0,)).build(0)
        for k in kinds:
            made, why = place(k, scene, ref, expert)
            if made is None:
                skipped[k][why] += 1
            else:
                found[k].append(made)
    return found, {k: dict(v) for k, v in skipped.items()}


__all__ = ["SpecialScenario", "LaneSpot", "SPECIAL_TYPES", "expert_path", "lane_spot", "place", "modified_scene",
           "special_candidates", "OBSTACLE_STATIONS_M", "JAYWALKER_STATIONS_M"]
