"""Small hand-built scenes for scorer tests and benchmarks: a straight two-way road with an intersection connector.

Layout (global frame, metres): the route runs along +x through lane "L1" (x ∈ [−60, 30]), connector "C1"
(x ∈ [30, 50], optional traffic light) and lane "L3" (x ∈ [50, 200]), all centred on y = 0, 4 m wide. An oncoming lane
"L2" (heading π) lies at y = 4, off the route. The ego starts at the origin, heading +x.
"""
from __future__ import annotations

from typing import List, Optional, Sequence, Tuple

import numpy as np

from rapid_planner.data.scene import (Agents, AgentType, EgoHistory, MapContext, MapLane, Scene, StaticObjects,
                                      StaticObjectType, TrafficLight)

LANE_WIDTH = 4.0  # [m]
SPEED_LIMIT = 15.0  # [m/s]


def _lane(lane_id: str, roadblock: str, x0: float, x1: float, y: float, forward: bool = True,
          connector: bool = False, light: TrafficLight = TrafficLight.UNKNOWN, speed: Optional[float] = SPEED_LIMIT,
          successors: Sequence[str] = (), predecessors: Sequence[str] = ()) -> MapLane:
    xs = np.linspace(x0, x1, max(int((x1 - x0) / 2.0) + 1, 2))
    if not forward:
        xs = xs[::-1]
    sign = 1.0 if forward else -1.0
    center = np.stack([xs, np.full_like(xs, y)], -1)
    left = center + np.array([0.0, sign * LANE_WIDTH / 2])
    right = center - np.array([0.0, sign * LANE_WIDTH / 2])
    polygon = np.concatenate([left, right[::-1]])
    return MapLane(id=lane_id, is_connector=connector, roadblock_id=roadblock, centerline=center, left_boundary=left,
                   right_boundary=right, speed_limit_mps=speed, traffic_light=light, polygon=polygon,
                   successors=list(successors), predecessors=list(predecessors))


def road_scene(ego_speed: float = 10.0, ego_accel: float = 0.0,
               agents: Sequence[Tuple[float, float, float, float, int]] = (),
               statics: Sequence[Tuple[float, float, float]] = (), light: TrafficLight = TrafficLight.GREEN,
               ego_pose: Tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Scene:
    """The road above with agents (x, y, heading, speed, AgentType) moving along their heading and static objects
    (x, y, heading); all boxes are 2 m × 4.5 m (agents) or 0.5 m × 0.5 m (statics)."""
    lanes = [
        _lane("L1", "RB1", -60.0, 30.0, 0.0, successors=["C1"]),
        _lane("C1", "RBC", 30.0, 50.0, 0.0, connector=True, light=light, speed=None, successors=["L3"],
              predecessors=["L1"]),
        _lane("L3", "RB3", 50.0, 200.0, 0.0, predecessors=["C1"]),
        _lane("L2", "RBO", -60.0, 200.0, LANE_WIDTH, forward=False),
    ]
    frames = 2
    ts = np.array([0, 100_000], np.int64)
    pose = np.array(ego_pose, dtype=np.float64)
    ego = EgoHistory(
        timestamps_us=ts,
        rear_axle=np.stack([pose - np.array([ego_speed * 0.1 * np.cos(pose[2]), ego_speed * 0.1 * np.sin(pose[2]),
                                             0.0]), pose]),
        velocity=np.array([[ego_speed, 0.0]] * frames), acceleration=np.array([[ego_accel, 0.0]] * frames),
        angular_velocity=np.zeros(frames), steering_angle=np.zeros(frames))
    n = len(agents)
    if n:
        a = np.array(agents, dtype=np.float64)
        pose_a = np.repeat(a[:, None, :3], frames, 1)
        vel = np.stack([a[:, 3] * np.cos(a[:, 2]), a[:, 3] * np.sin(a[:, 2])], -1)
        agent_obj = Agents(track_ids=[f"agent{i}" for i in range(n)], types=a[:, 4].astype(np.int64), pose=pose_a,
                           velocity=np.repeat(vel[:, None], frames, 1),
                           size=np.tile(np.array([2.0, 4.5]), (n, frames, 1)), valid=np.ones((n, frames), bool))
    else:
        agent_obj = Agents.empty(frames)
    m = len(statics)
    static_obj = StaticObjects(
        track_ids=[f"static{i}" for i in range(m)],
        types=np.full(m, int(StaticObjectType.TRAFFIC_CONE), np.int64),
        pose=np.array(statics, dtype=np.float64).reshape(m, 3), size=np.full((m, 2), 0.5)) if m else \
        StaticObjects.empty()
    return Scene(ego=ego, agents=agent_obj, static_objects=static_obj, map=MapContext(lanes=lanes),
                 route_roadblock_ids=["RB1", "RBC", "RB3"], mission_goal=np.array([190.0, 0.0, 0.0]),
                 token="synthetic-road")


def busy_scene(num_agents: int = 40, num_statics: int = 20, seed: int = 0) -> Scene:
    """The road with many agents (both lanes, some stopped) and static objects on the shoulders."""
    rng = np.random.default_rng(seed)
    agents: List[Tuple[float, float, float, float, int]] = []
    for i in range(num_agents):
        oncoming = i % 2 == 1
        x = rng.uniform(-40.0, 90.0)
        kind = int(AgentType.VEHICLE) if i % 5 else int(AgentType.PEDESTRIAN)
        agents.append((x, LANE_WIDTH if oncoming else (8.0 if kind else -3.0), np.pi if oncoming else 0.0,
                       rng.uniform(0.0, 12.0), kind))
    statics = [(rng.uniform(-30.0, 90.0), rng.choice([-2.6, 6.6]), 0.0) for _ in range(num_statics)]
    return road_scene(ego_speed=8.0, agents=agents, statics=statics)


def candidate_fan(scene: Scene, k: int, horizon: int = 80, dt: float = 0.1, seed: int = 0) -> np.ndarray:
    """K rear-axle candidates [K, horizon, 3]: speed and lateral-offset variations around the ego lane."""
    rng = np.random.default_rng(seed)
    pose = scene.ego.rear_axle[-1]
    v0 = float(scene.ego.velocity[-1, 0])
    t = np.arange(1, horizon + 1) * dt
    accel = rng.uniform(-2.0, 1.5, k)[:, None]
    lateral = rng.uniform(-2.5, 2.5, k)[:, None]
    speed = np.clip(v0 + accel * t, 0.0, None)
    s = np.cumsum(speed * dt, axis=1)
    y = lateral * (1 - np.cos(np.pi * np.clip(t / 4.0, 0, 1))) / 2
    heading = np.arctan2(np.gradient(y, axis=1), np.maximum(np.gradient(s, axis=1), 1e-3))
    cos, sin = np.cos(pose[2]), np.sin(pose[2])
    return np.stack([pose[0] + s * cos - y * sin, pose[1] + s * sin + y * cos, pose[2] + heading], -1)
