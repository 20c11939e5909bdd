"""Closed-loop rollout of one scenario: the nuplan-devkit simulation loop without the devkit.

Loop (devkit `Simulation` + `SimulationRunner`, v1.2.2): the scenario's iterations are 0.1 s apart; the history
buffer holds `int((2.0 + dt) / dt) + 1` = 22 frames, first filled with the log before iteration 0. At iterations
0 … N−2 the planner gets the `Scene` of the simulated state (ego history from the simulation, agents from the log or
the IDM agents, that iteration's traffic lights, the route corrected for the simulated ego pose, the map around it),
returns its global plan (F poses at 0.1 s; F from the planner's model), and the ego is propagated by one step of the two-stage controller
(`track_trajectories(state, plan, horizon=1)`: LQR tracker → kinematic bicycle); then the agents advance. The
history the metrics read holds iterations 0 … N−2 (the devkit records no sample for the last iteration), the expert
all N. A modified world (interPlan's scenarios) may end the run earlier, as interPlan's simulation does
(`ScenarioRollout._apply_modifications`).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional

import numpy as np

from rapid_planner.data.route import route_at_pose
from rapid_planner.data.scene import Agents, EgoHistory, Scene
from rapid_planner.dynamics.tracking import ego_state_from_scene, track_trajectories
from rapid_planner.dynamics.vehicle import EgoStateIndex as S
from rapid_planner.sim.agents import IDMAgentsConfig, ObjectFrame, build_agents, log_frame
from rapid_planner.sim.planner import Planner, PlannerInitialization, ScenarioLog


@dataclass
class SimulationConfig:
    """How a scenario is simulated."""

    agents: str = "log"  # "log" (non-reactive log replay) or "idm" (reactive IDM vehicles)
    duration_s: Optional[float] = 15.0  # [s] simulated time, capped at the scenario's length (None: all of it)
    dt: float = 0.1  # [s] simulation step (must equal the scenario's iteration interval)
    idm: IDMAgentsConfig = field(default_factory=IDMAgentsConfig)  # reactive agents' parameters
    keep_scenes: bool = False  # keep every step's Scene in the result (memory heavy)


@dataclass
class StepRecord:
    """One planning step, handed to `on_step`."""

    iteration: int  # iteration index
    scene: Scene  # what the planner saw
    plan: np.ndarray  # [F, 3] the plan (global rear-axle poses at t = 0.1 … F·0.1 s)
    ego_state: np.ndarray  # [11] the ego state at this iteration (EgoStateIndex layout)


@dataclass
class ScenarioResult:
    """A simulated scenario: the ego and object history the metrics read, the expert, timings."""

    scenario_token: str  # scenario token
    scenario_type: str  # scenario type
    log_name: str  # log name
    map_name: str  # map location
    planner_name: str  # planner name
    agents: str  # "log" or "idm"
    timestamps_us: np.ndarray  # [N-1] iteration timestamps of the history
    ego_states: np.ndarray  # [N-1, 11] simulated ego states (EgoStateIndex layout)
    observations: List[ObjectFrame]  # [N-1] boxes at each history iteration
    expert_rear_axle: np.ndarray  # [N, 3] expert rear-axle poses of all iterations (the log, or a modified world's)
    plans: np.ndarray  # [N-1, F, 3] plans (t = 0.1 … F·0.1 s)
    route_roadblock_ids: List[str]  # the scenario's route (as the devkit's PlannerInitialization gives it)
    mission_goal: Optional[np.ndarray]  # [3] goal
    traffic_lights: List[Dict[str, int]]  # [N-1] connector id → status at each history iteration
    step_times_s: np.ndarray  # [N-1] wall time of each step (scene + planner + controller + agents)
    planner_times_s: np.ndarray  # [N-1] wall time of each planner call
    planner_reports: List[Dict[str, float]]  # [N-1] planner.report() after each call
    scenes: Optional[List[Scene]] = None  # every step's Scene when SimulationConfig.keep_scenes
    stage_times_s: Dict[str, np.ndarray] = field(default_factory=dict)  # [N-1] per stage: scene, tracking, agents

    @property
    def num_steps(self) -> int:
        return int(len(self.ego_states))


def _ego_row(state: np.ndarray) -> Dict[str, np.ndarray]:
    return dict(rear_axle=state[[S.X, S.Y, S.HEADING]], velocity=state[[S.VELOCITY_X, S.VELOCITY_Y]],
                acceleration=state[[S.ACCELERATION_X, S.ACCELERATION_Y]], angular=state[S.ANGULAR_VELOCITY],
                steering=state[S.STEERING_ANGLE])


def _agents_from_frames(frames: List[ObjectFrame]) -> Agents:
    """`Agents` over the buffer frames: every dynamic agent seen, ordered by first appearance."""
    num = len(frames)
    index: Dict[str, int] = {}
    types: List[int] = []
    for f in frames:
        for token, kind in zip(f.track_ids, f.types.tolist()):
            if kind <= 2 and token not in index:
                index[token] = len(index)
                types.append(kind)
    n = len(index)
    pose, vel, size = np.zeros((n, num, 3)), np.zeros((n, num, 2)), np.zeros((n, num, 2))
    valid = np.zeros((n, num), bool)
    for t, f in enumerate(frames):
        if not len(f):
            continue
        rows = np.nonzero(f.types <= 2)[0]
        agent = np.array([index[f.track_ids[r]] for r in rows], dtype=np.int64)
        pose[agent, t], vel[agent, t], size[agent, t] = f.pose[rows], f.velocity[rows], f.size[rows]
        valid[agent, t] = True
    return Agents(list(index), np.array(types, dtype=np.int64), pose, vel, size, valid)


class ClosedLoopSceneBuilder:
    """Scenes of a simulated state, from a `ScenarioSceneBuilder`'s tables (log part) and the simulated frames."""

    def __init__(self, builder, agents_kind: str, world=None) -> None:
        """:param world: a modified world (`interplan_objects.SpecialObjects`): its frames replace the log's before
            iteration 0 too, and its `static_objects()` the log's static objects."""
        self.builder = builder
        self.agents_kind = agents_kind
        self.world = world
        b = builder
        past = b.timeline[:b.num_past]
        ego = b.db.ego
        self.past_ego = dict(rear_axle=list(ego.rear_axle[past]), velocity=list(ego.velocity[past]),
                             acceleration=list(ego.acceleration[past]), angular=[0.0] * len(past),
                             steering=[0.0] * len(past), timestamps=list(b.db.timestamps_us[past]))
        self.past_frames: List[ObjectFrame] = [log_frame(b, f) for f in past] if world is None else \
            world.past_frames(len(past))

    def scene(self, iteration: int, ego_states: List[np.ndarray], frames: List[ObjectFrame]) -> Scene:
        """Scene at `iteration` given the simulated ego states / object frames of iterations 0 … iteration."""
        b = self.builder
        size = b.buffer_size
        past_n = b.num_past
        rows = [_ego_row(s) for s in ego_states[max(0, len(ego_states) - size):]]
        keep_past = max(0, size - len(rows))
        p = self.past_ego
        sl = slice(past_n - keep_past, past_n)
        ts = np.array(p["timestamps"][sl] + [int(b.db.timestamps_us[b.rows[i]])
                                             for i in range(iteration + 1 - len(rows), iteration + 1)], np.int64)
        ego = EgoHistory(
            timestamps_us=ts,
            rear_axle=np.array(p["rear_axle"][sl] + [r["rear_axle"] for r in rows]).reshape(-1, 3),
            velocity=np.array(p["velocity"][sl] + [r["velocity"] for r in rows]).reshape(-1, 2),
            acceleration=np.array(p["acceleration"][sl] + [r["acceleration"] for r in rows]).reshape(-1, 2),
            angular_velocity=np.array(p["angular"][sl] + [float(r["angular"]) for r in rows]),
            steering_angle=np.array(p["steering"][sl] + [float(r["steering"]) for r in rows]))
        hi = b.num_past + iteration + 1
        log_frames = b.timeline[max(0, hi - size):hi]
        if self.agents_kind == "log" and self.world is None:
            agents = b._agents(log_frames)
        else:
            sim_frames = frames[max(0, len(frames) - size):]
            agents = _agents_from_frames(self.past_frames[past_n - keep_past:] + sim_frames)
        current = int(b.rows[iteration])
        lights = dict(b._lights.get(current, {}))
        pose = ego.rear_axle[-1]
        route = route_at_pose(b.map, pose, b.route_raw, b.config.correct_route, b.config.route_search_depth_backward,
                              b.config.route_search_depth_forward)
        map_context = b.map.map_context(float(pose[0]), float(pose[1]), b.config.map_half_size_m, lights,
                                        extra_roadblock_ids=route)
        static = b._static_objects(current) if self.world is None else self.world.static_objects()
        return Scene(ego=ego, agents=agents, static_objects=static, map=map_context,
                     route_roadblock_ids=route, mission_goal=None if b.goal is None else b.goal.copy(),
                     map_name=b.db.map_name, log_name=b.db.log_name, token=b.db.frame_tokens[current],
                     iteration=iteration, scenario_token=b.scenario.token, scenario_type=b.scenario.scenario_type,
                     traffic_lights=lights, route_roadblock_ids_raw=list(b.route_raw))


def num_iterations(builder, config: SimulationConfig) -> int:
    """Iterations simulated: the scenario's, capped at `duration_s / dt + 1`."""
    if abs(builder.interval_s - config.dt) > 1e-9:
        raise ValueError(f"scenario {builder.scenario.token}: iteration interval {builder.interval_s} s differs "
                         f"from the simulation dt {config.dt} s")
    n = builder.num_iterations
    if config.duration_s is not None:
        n = min(n, int(round(config.duration_s / config.dt)) + 1)
    if n < 2:
        raise ValueError(f"scenario {builder.scenario.token} has {n} iteration(s); a closed loop needs 2")
    return n


class ScenarioRollout:
    """One scenario's closed loop, advanced a step at a time by whoever calls the planner.

    `run_scenario` drives one rollout with one planner call a step; `lockstep.run_lockstep` drives B of them
    together with one batched planner call a step for all B. Both use exactly this state, tracking and agent update,
    so a scenario's history does not depend on which loop ran it (the planner's plans aside).

        rollout = ScenarioRollout(dataset, scenario, planner, config)
        while not rollout.done:
            scene = rollout.scene()
            rollout.advance(planner.compute_plan(scene), planner_time_s)
        result = rollout.result()
    """

    def __init__(self, dataset, scenario, planner: Planner, config: Optional[SimulationConfig] = None,
                 on_step: Optional[Callable[[StepRecord], None]] = None,
                 world: Optional[Callable[[object, np.ndarray], object]] = None) -> None:
        """:param world: None (the log's objects, `config.agents` moves them), or `world(builder, initial_state)`
            making the objects of a modified scenario (`interplan_objects.SpecialObjects`)."""
        self.config = config = config or SimulationConfig()
        self.planner, self.on_step = planner, on_step
        self.builder = builder = dataset.builder(scenario)
        self.num_iterations = num_iterations(builder, config)
        self.state = ego_state_from_scene(builder.build(0)).numpy()
        self._expert: Optional[np.ndarray] = None  # a modified world's expert (`_apply_modifications`)
        self._goal_reached: Optional[Callable[[np.ndarray], bool]] = None  # a modified world's end condition
        self._stopped = False  # the world's end condition held
        self._agents = build_agents(config.agents, builder, self.state, config.idm) if world is None else \
            world(builder, self.state)
        if world is not None:
            self._apply_modifications(self._agents)
        self._scenes = ClosedLoopSceneBuilder(builder, config.agents, self._agents if world is not None else None)
        self._rows = np.asarray(builder.rows[:self.num_iterations], dtype=np.int64)
        init = PlannerInitialization(route_roadblock_ids=list(builder.route_raw),
                                     mission_goal=None if builder.goal is None else builder.goal.copy(),
                                     map_api=builder.map)
        if planner.requires_scenario:
            init.scenario_log = ScenarioLog(builder.db.timestamps_us, builder.db.ego.rear_axle, self._rows)
        planner.initialize(init)
        self.iteration = 0
        self._ego_states: List[np.ndarray] = [self.state]
        self._frames: List[ObjectFrame] = [self._agents.observation(0)]
        self._plans: List[np.ndarray] = []
        self._step_times: List[float] = []
        self._planner_times: List[float] = []
        self._reports: List[Dict[str, float]] = []
        self._lights: List[Dict[str, int]] = []
        self._kept: List[Scene] = []
        self._stages: Dict[str, List[float]] = {"scene": [], "tracking": [], "agents": []}
        self._scene: Optional[Scene] = None
        self._scene_s = 0.0

    def _apply_modifications(self, world) -> None:
        """What a modified world may change besides the objects (`interplan_traffic.LaneChangeTraffic`): the ego's
        start speed (`ego_speed`, body-frame longitudinal), the route (`route_roadblock_ids`) and the mission goal
        (`mission_goal`) the planner gets, the expert the metrics read (`expert_rear_axle(N)`), and when the run
        ends (`goal_reached(ego_state)`: True stops it after that iteration, as interPlan's simulation does). None
        keeps the log's."""
        speed = getattr(world, "ego_speed", None)
        if speed is not None:
            self.state = self.state.copy()
            self.state[S.VELOCITY_X] = float(speed)
        route = getattr(world, "route_roadblock_ids", None)
        if route is not None:
            self.builder.route_raw = list(route)
        goal = getattr(world, "mission_goal", None)
        if goal is not None:
            self.builder.goal = np.asarray(goal, np.float64).copy()
        expert = getattr(world, "expert_rear_axle", None)
        self._expert = None if expert is None else expert(self.num_iterations)
        self._goal_reached = getattr(world, "goal_reached", None)

    @property
    def done(self) -> bool:
        """True once the planner has planned iterations 0 … N−2 (or a modified world ended the run)."""
        return self._stopped or self.iteration >= self.num_iterations - 1

    def scene(self) -> Scene:
        """The Scene the planner sees at the current iteration."""
        if self.done:
            raise RuntimeError(f"scenario {self.builder.scenario.token}: the rollout has ended")
        t0 = time.perf_counter()
        self._scene = self._scenes.scene(self.iteration, self._ego_states, self._frames)
        self._scene_s = time.perf_counter() - t0
        return self._scene

    @property
    def plan_starts_at_current_pose(self) -> bool:
        """Whether the planner's references start at t = 0 (`Planner.includes_current_pose`)."""
        return bool(self.planner.includes_current_pose)

    def check_plan(self, reference: np.ndarray) -> np.ndarray:
        """The planner's reference as float64 [F, 3], or a ValueError naming the planner and the iteration."""
        reference = np.asarray(reference, dtype=np.float64)
        first = 1 if self.plan_starts_at_current_pose else 0
        if reference.ndim != 2 or reference.shape[1] != 3 or len(reference) < first + 2 \
                or not np.isfinite(reference).all():
            raise ValueError(f"planner {self.planner.name()} returned a plan of shape {reference.shape} (finite: "
                             f"{bool(np.isfinite(reference).all())}) at iteration {self.iteration}; expected finite "
                             f"[F, 3]")
        return reference

    def advance(self, reference: np.ndarray, planner_time_s: float, next_state: Optional[np.ndarray] = None,
                tracking_s: float = 0.0) -> None:
        """Track the planner's `reference` for one step and advance the agents (the devkit's propagate).

        :param next_state: the tracked state, when the caller tracked several scenarios' references in one batched
            `track_trajectories` call (`tracking_s` its share of that call); None: tracked here.
        """
        scene, i = self._scene, self.iteration
        if scene is None:
            raise RuntimeError("ScenarioRollout.advance called before scene()")
        t0 = time.perf_counter()
        reference = self.check_plan(reference)
        first = 1 if self.plan_starts_at_current_pose else 0  # the plan proper starts at t = dt
        plan = reference[first:]
        if self.on_step is not None:
            self.on_step(StepRecord(i, scene, plan, self.state.copy()))
        if self.config.keep_scenes:
            self._kept.append(scene)
        t1 = time.perf_counter()
        if next_state is None:
            next_state = track_trajectories(self.state, reference[None], self.config.dt, horizon=1,
                                            includes_current=bool(first))[0, 1].numpy()
            tracking_s = time.perf_counter() - t1
        new_state = next_state
        t2 = time.perf_counter()
        self._agents.step(i, self.state)
        agents_s = time.perf_counter() - t2
        self._plans.append(plan)
        self._reports.append(self.planner.report())
        self._lights.append({k: int(v) for k, v in scene.traffic_lights.items()})
        self._planner_times.append(planner_time_s)
        self._scene = None
        self._stopped = self._goal_reached is not None and bool(self._goal_reached(self.state))
        if i + 1 < self.num_iterations - 1 and not self._stopped:
            self.state = new_state
            self._ego_states.append(new_state)
            t3 = time.perf_counter()
            self._frames.append(self._agents.observation(i + 1))
            agents_s += time.perf_counter() - t3
        for stage, seconds in (("scene", self._scene_s), ("tracking", tracking_s), ("agents", agents_s)):
            self._stages[stage].append(seconds)
        self._step_times.append(self._scene_s + planner_time_s + tracking_s + time.perf_counter() - t0
                                - (t2 - t1))
        self.iteration += 1

    def result(self) -> ScenarioResult:
        """The simulated scenario (after the last step)."""
        if not self.done:
            raise RuntimeError(f"scenario {self.builder.scenario.token}: result() before the rollout ended "
                               f"(iteration {self.iteration} of {self.num_iterations - 1})")
        b, rows = self.builder, self._rows
        return ScenarioResult(
            scenario_token=b.scenario.token, scenario_type=b.scenario.scenario_type, log_name=b.db.log_name,
            map_name=b.db.map_name, planner_name=self.planner.name(), agents=self.config.agents,
            timestamps_us=b.db.timestamps_us[rows[:len(self._ego_states)]].astype(np.int64),
            ego_states=np.stack(self._ego_states), observations=self._frames,
            expert_rear_axle=b.db.ego.rear_axle[rows].copy() if self._expert is None else self._expert.copy(),
            plans=np.stack(self._plans),
            route_roadblock_ids=list(b.route_raw), mission_goal=None if b.goal is None else b.goal.copy(),
            traffic_lights=self._lights, step_times_s=np.array(self._step_times),
            planner_times_s=np.array(self._planner_times), planner_reports=self._reports,
            scenes=self._kept if self.config.keep_scenes else None,
            stage_times_s={k: np.array(v) for k, v in self._stages.items()})


def run_scenario(dataset, scenario, planner: Planner, config: Optional[SimulationConfig] = None,
                 on_step: Optional[Callable[[StepRecord], None]] = None, world=None) -> ScenarioResult:
    """Simulate one scenario closed loop with `planner` (one planner call a step; `ScenarioRollout`).

    :param dataset: a `NuPlanDataset` (log DBs and maps).
    :param scenario: a `ScenarioRef` of the dataset, or its token.
    :param planner: a fresh (or re-initialisable) `Planner`.
    :param on_step: called after every planning step with a `StepRecord`.
    :param world: a modified scenario's objects (`ScenarioRollout`).
    """
    rollout = ScenarioRollout(dataset, scenario, planner, config, on_step, world)
    while not rollout.done:
        scene = rollout.scene()
        t0 = time.perf_counter()
        reference = planner.compute_plan(scene)
        rollout.advance(reference, time.perf_counter() - t0)
    return rollout.result()
