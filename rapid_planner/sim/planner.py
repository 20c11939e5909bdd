"""The planner interface of the closed-loop harness.

The interface mirrors nuplan-devkit's `AbstractPlanner` without the devkit: a planner is initialised once per
scenario with the route, the goal and the map (`PlannerInitialization`), then asked at every 0.1 s step for a plan
from the `Scene` of that step (ego history from the simulation, agents from the log or the IDM agents, that step's
traffic lights). A plan is F rear-axle poses (x, y, heading) in the GLOBAL frame at t = 0.1 … F·0.1 s (F = 80 for
the official DiffusionPlanner); the runner prepends the current pose and tracks it with the two-stage controller, as
the devkit does with an `InterpolatedTrajectory` that starts at the current state. A planner whose trajectory starts
somewhere else (the devkit's log-future and IDM planners start at the log's / the path's pose) sets
`includes_current_pose` and returns F + 1 poses from t = 0; the controller then tracks that reference from the ego's
actual state.

The planners: `log_replay_planner.LogReplayPlanner`, `idm_planner.IDMPlanner`, `learned_planner.TeacherPlanner` /
`RAPiDPlanner`; `planners.build_planner` builds one by name.
"""
from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Dict, Hashable, List, Optional, Sequence

import numpy as np

from rapid_planner.data.nuplan_map import VectorMap
from rapid_planner.data.scene import Scene


@dataclass
class ScenarioLog:
    """What an oracle planner may read of the scenario: the log's ego poses and the frame of each iteration."""

    timestamps_us: np.ndarray  # [F] int64 timestamps of every log frame (20 Hz)
    rear_axle: np.ndarray  # [F, 3] float64 rear-axle x, y, heading of every log frame
    iteration_frames: np.ndarray  # [N] int64 log frame of each scenario iteration


@dataclass
class PlannerInitialization:
    """What a planner gets once per scenario (the devkit's `PlannerInitialization`)."""

    route_roadblock_ids: List[str]  # route in driving order
    mission_goal: Optional[np.ndarray]  # [3] x, y, heading (global) or None
    map_api: VectorMap  # rapid_planner.data.nuplan_map.VectorMap
    scenario_log: Optional[ScenarioLog] = None  # the log, given only to planners with `requires_scenario`


class Planner(abc.ABC):
    """A closed-loop planner: `initialize` once per scenario, then `compute_plan` every step."""

    requires_scenario: bool = False  # True only for oracles (log replay)
    includes_current_pose: bool = False  # True: the plan's first pose is at t = 0 (log replay, IDM), else at t = dt

    def name(self) -> str:
        """Planner name (results are filed under it)."""
        return type(self).__name__

    @abc.abstractmethod
    def initialize(self, initialization: PlannerInitialization) -> None:
        """Prepare for a scenario (load models here, not in `__init__`)."""

    @abc.abstractmethod
    def compute_plan(self, scene: Scene) -> np.ndarray:
        """[F, 3] float64 rear-axle x, y, heading in the GLOBAL frame at t = 0.1 … F·0.1 s ([F + 1, 3] from t = 0
        when `includes_current_pose`)."""

    def report(self) -> Dict[str, float]:
        """Optional timings of the last step (feature_ms, inference_ms, …)."""
        return {}

    def noise_state(self) -> Optional[object]:
        """A copy of the planner's random state (None: it draws no noise); `set_noise_state` puts it back."""
        return None

    def set_noise_state(self, state: Optional[object]) -> None:
        """Restore a state `noise_state` returned."""

    def batch_key(self) -> Optional[Hashable]:
        """Planners (of different scenarios) with the same non-None key can plan in one `plan_batch` call; None: this
        planner plans alone (rule-based planners: batching would only add overhead)."""
        return None

    @classmethod
    def plan_batch(cls, planners: Sequence["Planner"], scenes: Sequence[Scene]) -> List[np.ndarray]:
        """The plans of B planners (one per scenario, the same `batch_key`) for their scenes, as `compute_plan`
        would return them one by one. Learned planners override this with one batched model call."""
        return [p.compute_plan(s) for p, s in zip(planners, scenes)]
