"""The core planner interface of the closed-loop harness, and the learned planners: the teacher and RAPiD.

The interface mirrors nuplan-devkit's `AbstractPlanner` without the devkit: a planner is initialised once per
scenario with the route, the goal and the map (`PlannerInitialization`), then asked at every 0.1 s step for a plan
from the `Scene` of that step (ego history from the simulation, agents from the log or the IDM agents, that step's
traffic lights). A plan is 80 rear-axle poses (x, y, heading) in the GLOBAL frame at t = 0.1 … 8.0 s; the runner
prepends the current pose and tracks it with the two-stage controller, as the devkit does with an
`InterpolatedTrajectory` that starts at the current state. A planner whose trajectory starts somewhere else (the
devkit's log-future and IDM planners start at the log's / the path's pose) may return 81 poses, t = 0 … 8.0 s; the
controller then tracks that reference from the ego's actual state.

- `TeacherPlanner` — the DiffusionPlanner teacher (`rapid_planner.teacher.Teacher`) on `build_features`; one model
  call per step.
- `RAPiDPlanner` — student candidates and critic selection (`rapid_planner.deploy.RAPiDPolicy`).

The rule-based planners live beside: `log_replay_planner.LogReplayPlanner`, `idm_planner.IDMPlanner`.
"""
from __future__ import annotations

import abc
import time
from dataclasses import dataclass
from typing import Dict, List, Optional, Tuple

import numpy as np

from rapid_planner.data.nuplan_map import VectorMap
from rapid_planner.data.scene import Scene
from rapid_planner.geometry.frames import ego_to_global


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

    def name(self) -> str:
        """Planner name (results are filed under it)."""
        return type(self).__name__

    @abc.abstractmethod
    def initialize(self, initialization: PlannerInitialization) -> None:
        """Prepare for a scenario (load models here, not in `__init__`)."""

    @abc.abstractmethod
    def compute_plan(self, scene: Scene) -> np.ndarray:
        """[80, 3] float64 rear-axle x, y, heading in the GLOBAL frame at t = 0.1 … 8.0 s (or [81, 3] from t = 0)."""

    def report(self) -> Dict[str, float]:
        """Optional timings of the last step (feature_ms, inference_ms, …)."""
        return {}


# ------------------------------------------------------------------------------------------------ teacher
class TeacherPlanner(Planner):
    """The DiffusionPlanner teacher: `build_features(scene)` → `Teacher.plan` → global poses; one model call a step.

    :param checkpoint: a teacher checkpoint (official folder / .pth, or ours); ignored when `teacher` is given.
    :param device: torch device ("cuda" when available if None).
    :param teacher: an already loaded `Teacher` (shared between scenarios of a process).
    """

    def __init__(self, checkpoint: Optional[str] = None, device: Optional[str] = None, teacher=None,
                 seed: int = 0) -> None:
        self.checkpoint, self.device, self.seed = checkpoint, device, int(seed)
        self._teacher = teacher
        self._feature_cfg = None
        self._timings: Dict[str, float] = {}

    def name(self) -> str:
        return "teacher"

    def initialize(self, initialization: PlannerInitialization) -> None:
        import torch

        from rapid_planner.features.diffusion_planner_features import FeatureConfig
        from rapid_planner.teacher import Teacher

        if self._teacher is None:
            if self.checkpoint is None:
                raise ValueError("TeacherPlanner needs a checkpoint (or a loaded teacher)")
            device = self.device or ("cuda" if torch.cuda.is_available() else "cpu")
            self._teacher = _cached_teacher(str(self.checkpoint), device)
        self._feature_cfg = FeatureConfig.from_model_config(self._teacher.config)
        self._generator = torch.Generator(device=self._teacher.device).manual_seed(self.seed)

    def compute_plan(self, scene: Scene) -> np.ndarray:
        import torch

        from rapid_planner.features.diffusion_planner_features import build_features, to_torch

        if self._teacher is None:
            raise RuntimeError("TeacherPlanner.compute_plan called before initialize")
        t0 = time.perf_counter()
        raw = build_features(scene, self._feature_cfg)
        inputs = to_torch({k: v[None] for k, v in raw.items()}, self._teacher.device)
        t1 = time.perf_counter()
        with torch.no_grad():
            noise = self._teacher.noise(1, generator=self._generator)
            plan = self._teacher.plan(inputs, noise=noise)[0].double().cpu().numpy()
        if self._teacher.device.type == "cuda":
            torch.cuda.synchronize(self._teacher.device)
        t2 = time.perf_counter()
        self._timings = {"feature_ms": 1e3 * (t1 - t0), "inference_ms": 1e3 * (t2 - t1)}
        return ego_to_global(plan, scene.ego.current)

    def report(self) -> Dict[str, float]:
        return dict(self._timings)


_TEACHERS: Dict[Tuple[str, str], object] = {}


def _cached_teacher(checkpoint: str, device: str):
    """One teacher per (checkpoint, device) per process (planners are re-created per scenario)."""
    from rapid_planner.teacher import Teacher

    key = (checkpoint, device)
    if key not in _TEACHERS:
        _TEACHERS[key] = Teacher.from_checkpoint(checkpoint, device=device)
    return _TEACHERS[key]


class RAPiDPlanner(Planner):
    """RAPiD (`rapid_planner.deploy.RAPiDPolicy`, imported only when this planner is built): student candidates,
    critic selection; one batched policy call per step."""

    def __init__(self, teacher: str, student: str, critic: Optional[str] = None, device: Optional[str] = None,
                 seed: int = 0, **deploy_overrides) -> None:
        self.paths = dict(teacher=teacher, student=student, critic=critic)
        self.device, self.seed, self.overrides = device, int(seed), deploy_overrides
        self._policy = None
        self._feature_cfg = None
        self._timings: Dict[str, float] = {}

    def name(self) -> str:
        return "rapid"

    def initialize(self, initialization: PlannerInitialization) -> None:
        import torch

        from rapid_planner.features.diffusion_planner_features import FeatureConfig

        if self._policy is None:
            device = self.device or ("cuda" if torch.cuda.is_available() else "cpu")
            key = ("rapid", repr(sorted(self.paths.items())), device, repr(sorted(self.overrides.items())))
            if key not in _TEACHERS:
                from rapid_planner.deploy import RAPiDPolicy  # written in parallel: imported only when asked

                _TEACHERS[key] = RAPiDPolicy.from_checkpoints(device=device, **self.paths, **self.overrides)
            self._policy = _TEACHERS[key]
        teacher = getattr(self._policy, "teacher", None)
        config = getattr(teacher, "config", None)
        self._feature_cfg = FeatureConfig.from_model_config(config) if config is not None else FeatureConfig()
        # Own noise per scenario: the same seed replays the same candidates whatever ran before in this process.
        self._generator = torch.Generator(device=getattr(self._policy, "device", "cpu")).manual_seed(self.seed)

    def compute_plan(self, scene: Scene) -> np.ndarray:
        from rapid_planner.features.diffusion_planner_features import build_features, to_torch

        t0 = time.perf_counter()
        raw = build_features(scene, self._feature_cfg)
        device = getattr(self._policy, "device", "cpu")
        inputs = to_torch({k: v[None] for k, v in raw.items()}, device)
        t1 = time.perf_counter()
        out = self._policy.plan(inputs, generator=self._generator)
        plan = out.ego_plan[0].detach().double().cpu().numpy()
        t2 = time.perf_counter()
        self._timings = {"feature_ms": 1e3 * (t1 - t0), "inference_ms": 1e3 * (t2 - t1)}
        self._timings.update({k: float(v) for k, v in (getattr(out, "timings", None) or {}).items()
                              if isinstance(v, (int, float))})
        return ego_to_global(plan, scene.ego.current)

    def report(self) -> Dict[str, float]:
        return dict(self._timings)


def build_planner(kind: str, checkpoint: Optional[str] = None, checkpoints: Optional[Dict[str, str]] = None,
                  device: Optional[str] = None, options: Optional[Dict[str, object]] = None) -> Planner:
    """A fresh planner by name: log_replay | idm | teacher (needs `checkpoint`) | rapid (needs `checkpoints`).

    `options` go to the learned planners: `seed` (both) and the `DeployConfig` fields of RAPiD (num_candidates,
    nfe, selection, ...).
    """
    from rapid_planner.sim.idm_planner import IDMPlanner  # the rule-based planners subclass this module's Planner
    from rapid_planner.sim.log_replay_planner import LogReplayPlanner

    options = dict(options or {})
    if kind == "log_replay":
        return LogReplayPlanner()
    if kind == "idm":
        return IDMPlanner()
    if kind == "teacher":
        return TeacherPlanner(checkpoint=checkpoint, device=device, seed=int(options.get("seed", 0)))
    if kind == "rapid":
        checkpoints = dict(checkpoints or {})
        missing = [k for k in ("teacher", "student") if k not in checkpoints]
        if missing:
            raise ValueError(f"the rapid planner needs checkpoints {missing} (teacher=…, student=…, critic=…)")
        return RAPiDPlanner(device=device, **checkpoints, **options)
    raise ValueError(f"unknown planner {kind!r} (log_replay, idm, teacher, rapid)")
