"""The log-replay planner (an oracle): the devkit's `LogFuturePlanner` — the log's ego future, 16 poses over 8 s from
the log's current state, linearly interpolated to 0.1 s."""
from __future__ import annotations

from typing import Optional, Tuple

import numpy as np

from rapid_planner.data.scene import Scene
from rapid_planner.geometry.interpolation import interpolate_poses
from rapid_planner.sim.planner import Planner, PlannerInitialization, ScenarioLog
from rapid_planner.timing import LOG_DT_S, plan_times


class LogReplayPlanner(Planner):
    """The log's ego future from the current iteration (devkit `LogFuturePlanner`, num_poses 16 over 8 s).

    :param num_poses: log poses over the horizon (the devkit default 16: every 0.5 s).
    :param horizon_s: [s] future horizon.
    """

    requires_scenario = True
    includes_current_pose = True

    def __init__(self, num_poses: int = 16, horizon_s: float = 8.0) -> None:
        self.num_poses, self.horizon_s = int(num_poses), float(horizon_s)
        self._log: Optional[ScenarioLog] = None
        self._last: Optional[Tuple[np.ndarray, np.ndarray]] = None  # (timestamps, poses) of the last log future

    def name(self) -> str:
        return "log_replay"

    def initialize(self, initialization: PlannerInitialization) -> None:
        if initialization.scenario_log is None:
            raise ValueError("LogReplayPlanner needs the scenario log (PlannerInitialization.scenario_log)")
        self._log = initialization.scenario_log
        self._last = None

    def compute_plan(self, scene: Scene) -> np.ndarray:
        log = self._log
        if log is None:
            raise RuntimeError("LogReplayPlanner.compute_plan called before initialize")
        if not 0 <= scene.iteration < len(log.iteration_frames):
            raise ValueError(f"iteration {scene.iteration} outside the scenario's {len(log.iteration_frames)}")
        frame = int(log.iteration_frames[scene.iteration])
        step = int(round(self.horizon_s / self.num_poses / LOG_DT_S))  # log rows between poses
        frames = frame + step * np.arange(0, self.num_poses + 1)
        if frames[-1] < len(log.rear_axle):
            self._last = (log.timestamps_us[frames].astype(np.int64), log.rear_axle[frames].copy())
        elif self._last is None:  # the devkit keeps its previous trajectory when the log ends
            raise ValueError(f"the log has no {self.horizon_s} s ego future after iteration {scene.iteration}")
        times_us, poses = self._last
        query = (int(scene.timestamp_us) - int(times_us[0])) * 1e-6 + np.concatenate([[0.0], plan_times()])
        return interpolate_poses((times_us - times_us[0]) * 1e-6, poses, query)  # held at its end
