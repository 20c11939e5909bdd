"""nuplan-devkit planners: the DiffusionPlanner teacher (baseline) and RAPiD, as `AbstractPlanner`s.

One planning step (both planners, `compute_planner_trajectory`):
    PlannerInput ─SceneAdapter→ Scene ─build_features→ raw tensors [1, ...] ─model→ ego plan [80, 3] (ego frame)
    ─transform_predictions_to_states(plan, history.ego_states, 8.0, 0.1)→ InterpolatedTrajectory (now + 80 poses)
Feature building (adapter + features + host→device copy) and inference (network + device→host copy) are timed per
step and returned in an `MLPlannerReport` (the devkit stores them in `runner_report.parquet`).

Models are loaded in `initialize()`, never in `__init__` (the devkit builds every planner in the main process and
ships it to the workers), and shared by every planner of a process through `model_cache`. Pickling a planner (the
devkit's simulation log does, after the run) keeps its constructor arguments only, never the network or the map.

This module imports nuplan-devkit at import time; `rapid_planner.nuplan` itself does not.
"""
from __future__ import annotations

import time
from typing import Any, Dict, List, Optional, Type

import numpy as np
import torch

from nuplan.planning.simulation.observation.observation_type import DetectionsTracks, Observation
from nuplan.planning.simulation.planner.abstract_planner import (
    AbstractPlanner,
    PlannerInitialization,
    PlannerInput,
)
from nuplan.planning.simulation.planner.ml_planner.transform_utils import transform_predictions_to_states
from nuplan.planning.simulation.planner.planner_report import MLPlannerReport, PlannerReport
from nuplan.planning.simulation.trajectory.abstract_trajectory import AbstractTrajectory
from nuplan.planning.simulation.trajectory.interpolated_trajectory import InterpolatedTrajectory

from rapid_planner.features.diffusion_planner_features import FeatureConfig, build_features_batch, to_torch
from rapid_planner.policy import model_cache
from rapid_planner.policy.bundle import resolve_checkpoints
from rapid_planner.nuplan.scene_adapter import SceneAdapter, SceneAdapterConfig

STEP_INTERVAL_S = 0.1  # [s] spacing of the planned poses (the DiffusionPlanner output rate)


class _LearnedPlanner(AbstractPlanner):
    """What both planners share: devkit input → features → `_infer` → devkit trajectory, with timings.

    Subclasses set `self._feature_config` and `self._future_len` in `_load` and implement `_infer(raw) -> [80, 3]`.
    """

    requires_scenario: bool = False

    def __init__(self, device: str = "auto", num_threads: Optional[int] = None,
                 map_half_size_m: float = 120.0) -> None:
        """
        :param device: torch device, "auto" = cuda when torch sees one (under ray: when the task was given a GPU).
        :param num_threads: torch CPU threads of the worker process (None keeps torch's default).
        :param map_half_size_m: [m] half side of the map square fetched around the ego every step.
        """
        self._device_request = device
        self._num_threads = num_threads
        self._map_half_size_m = float(map_half_size_m)
        self._reset_runtime()

    # ------------------------------------------------------------------------------------------ bookkeeping
    def _reset_runtime(self) -> None:
        self._device: Optional[str] = None
        self._adapter: Optional[SceneAdapter] = None
        self._feature_config: Optional[FeatureConfig] = None
        self._future_len: int = 80
        self._feature_building_runtimes: List[float] = []
        self._inference_runtimes: List[float] = []

    def __getstate__(self) -> Dict[str, Any]:
        """Constructor arguments and runtimes only: no network, map API or generator in a pickled planner."""
        runtime = {"_device", "_adapter", "_feature_config", "_model", "_generator"}
        return {k: v for k, v in self.__dict__.items() if k not in runtime}

    def __setstate__(self, state: Dict[str, Any]) -> None:
        self._reset_runtime()
        self.__dict__.update(state)

    # --------------------------------------------------------------------------------------- devkit interface
    def name(self) -> str:
        """Inherited, see superclass."""
        return self.__class__.__name__

    def observation_type(self) -> Type[Observation]:
        """Inherited, see superclass."""
        return DetectionsTracks  # type: ignore[return-value]

    def initialize(self, initialization: PlannerInitialization) -> None:
        """Inherited, see superclass. Loads (or reuses) the model and starts a new map cache for the scenario."""
        if self._num_threads is not None:
            torch.set_num_threads(int(self._num_threads))
        self._device = model_cache.resolve_device(self._device_request)
        self._load()
        self._adapter = SceneAdapter(initialization, SceneAdapterConfig(map_half_size_m=self._map_half_size_m))

    def compute_planner_trajectory(self, current_input: PlannerInput) -> AbstractTrajectory:
        """Inherited, see superclass."""
        if self._adapter is None:
            raise RuntimeError(f"{self.name()}.compute_planner_trajectory called before initialize()")
        start = time.perf_counter()
        scene = self._adapter.build(current_input)
        raw = to_torch(build_features_batch([scene], self._feature_config), self._device)
        self._feature_building_runtimes.append(time.perf_counter() - start)

        start = time.perf_counter()
        with torch.no_grad():
            plan = self._infer(raw)
        plan = np.asarray(plan.detach().to("cpu", torch.float64).numpy()[0])
        self._inference_runtimes.append(time.perf_counter() - start)

        if plan.shape != (self._future_len, 3) or not np.all(np.isfinite(plan)):
            raise RuntimeError(f"{self.name()}: the model returned a plan of shape {plan.shape} "
                               f"(expected ({self._future_len}, 3)) or with non-finite values")
        states = transform_predictions_to_states(plan, current_input.history.ego_states,
                                                 self._future_len * STEP_INTERVAL_S, STEP_INTERVAL_S)
        return InterpolatedTrajectory(states)

    def generate_planner_report(self, clear_stats: bool = True) -> PlannerReport:
        """Inherited, see superclass: total, feature-building and inference runtimes per step [s]."""
        report = MLPlannerReport(compute_trajectory_runtimes=list(self._compute_trajectory_runtimes),
                                 feature_building_runtimes=list(self._feature_building_runtimes),
                                 inference_runtimes=list(self._inference_runtimes))
        if clear_stats:
            self._compute_trajectory_runtimes = []
            self._feature_building_runtimes = []
            self._inference_runtimes = []
        return report

    # ------------------------------------------------------------------------------------------ subclass API
    def _load(self) -> None:
        raise NotImplementedError

    def _infer(self, raw: Dict[str, torch.Tensor]) -> torch.Tensor:
        raise NotImplementedError


class DiffusionPlannerPlanner(_LearnedPlanner):
    """The frozen DiffusionPlanner teacher with its official sampler (DPM-Solver++(2M), 11 DiT calls): the baseline.

    :param checkpoint_path: an official checkpoint folder (args.json + model.pth) or our single-file checkpoint.
    :param device: torch device; "auto" = cuda when available.
    :param num_threads: torch CPU threads (None: torch's default).
    :param seed: seed of the sampling noise, re-seeded at every `initialize` (None: torch's global generator).
    :param state_dict_key: weights inside an official model.pth ("ema_state_dict" or "model").
    :param map_half_size_m: [m] half side of the map square around the ego.
    """

    def __init__(self, checkpoint_path: str, device: str = "auto", num_threads: Optional[int] = None,
                 seed: Optional[int] = 0, state_dict_key: str = "ema_state_dict",
                 map_half_size_m: float = 120.0) -> None:
        super().__init__(device=device, num_threads=num_threads, map_half_size_m=map_half_size_m)
        if not checkpoint_path or str(checkpoint_path) == "???":
            raise ValueError("DiffusionPlannerPlanner needs checkpoint_path "
                             "(planner.diffusion_planner.checkpoint_path=<folder or .pt file>)")
        self._checkpoint_path = str(checkpoint_path)
        self._seed = seed
        self._state_dict_key = state_dict_key

    def _load(self) -> None:
        from rapid_planner.teacher import Teacher

        key = ("teacher", model_cache.path_key(self._checkpoint_path), self._state_dict_key, self._device)
        self._model = model_cache.cached(key, lambda: Teacher.from_checkpoint(
            self._checkpoint_path, device=self._device, state_dict_key=self._state_dict_key))
        self._feature_config = FeatureConfig.from_model_config(self._model.config)
        self._future_len = int(self._model.config.future_len)
        self._generator = None
        if self._seed is not None:
            self._generator = torch.Generator(device="cpu").manual_seed(int(self._seed))

    def _infer(self, raw: Dict[str, torch.Tensor]) -> torch.Tensor:
        return self._model.plan(raw, generator=self._generator)


class RAPiDPlanner(_LearnedPlanner):
    """RAPiD: K candidates from the 2-step consistency student in one batched pass, the IQL critic picks one.

    :param teacher_checkpoint: the frozen teacher (its encoder feeds student and critic; its normalisers are used).
    :param student_checkpoint: the distilled consistency student.
    :param critic_checkpoint: the IQL critic (may be null when `selection` is "random" or "none").
    :param checkpoint: a RAPiD bundle folder holding teacher.pt, student.pt and critic.pt (`rapid_planner.nuplan.
        bundle`); each explicit path above takes precedence over the bundle's file of that role.
    :param num_candidates: K, candidates per step.
    :param nfe: student network calls per candidate (1 or 2).
    :param selection: "critic" (argmax Q), "random", or "none" (the first candidate).
    :param device: torch device; "auto" = cuda when available.
    :param num_threads: torch CPU threads (None: torch's default).
    :param deploy_overrides: further `rapid_planner.deploy.DeployConfig` fields (e.g. clip, seed).
    :param map_half_size_m: [m] half side of the map square around the ego.
    """

    def __init__(self, teacher_checkpoint: Optional[str] = None, student_checkpoint: Optional[str] = None,
                 critic_checkpoint: Optional[str] = None, num_candidates: int = 32, nfe: int = 2,
                 selection: str = "critic", device: str = "auto", num_threads: Optional[int] = None,
                 deploy_overrides: Optional[Dict[str, Any]] = None, map_half_size_m: float = 120.0,
                 checkpoint: Optional[str] = None) -> None:
        super().__init__(device=device, num_threads=num_threads, map_half_size_m=map_half_size_m)
        if selection not in ("critic", "random", "none"):
            raise ValueError(f"RAPiDPlanner selection must be 'critic', 'random' or 'none', got {selection!r}")
        if int(num_candidates) < 1 or int(nfe) < 1:
            raise ValueError(f"num_candidates and nfe must be >= 1, got {num_candidates}, {nfe}")
        self._teacher_checkpoint, self._student_checkpoint, self._critic_checkpoint = resolve_checkpoints(
            checkpoint, teacher_checkpoint, student_checkpoint, critic_checkpoint,
            critic_required=selection == "critic")
        self._deploy = dict(deploy_overrides or {})
        self._deploy.update(num_candidates=int(num_candidates), nfe=int(nfe), selection=selection)

    def _load(self) -> None:
        from rapid_planner.deploy import RAPiDPolicy

        paths = tuple(None if p is None else model_cache.path_key(p)
                      for p in (self._teacher_checkpoint, self._student_checkpoint, self._critic_checkpoint))
        key = ("rapid", paths, tuple(sorted(self._deploy.items())), self._device)
        self._model = model_cache.cached(key, lambda: RAPiDPolicy.from_checkpoints(
            teacher=self._teacher_checkpoint, student=self._student_checkpoint, critic=self._critic_checkpoint,
            device=self._device, **self._deploy))
        config = self._model.teacher.config
        self._feature_config = FeatureConfig.from_model_config(config)
        self._future_len = int(config.future_len)
        # The policy is shared by the planners of a process: each scenario draws its noise from its own generator,
        # seeded with the deploy seed at every `initialize` (so a scenario replays identically on any worker).
        self._generator = torch.Generator(device=self._model.device).manual_seed(int(self._model.config.seed))
        self.last_timings: Dict[str, float] = {}

    def _infer(self, raw: Dict[str, torch.Tensor]) -> torch.Tensor:
        out = self._model.plan(raw, generator=self._generator)
        self.last_timings = dict(out.timings or {})  # ms per stage: normalize, encoder, sampler, critic, total
        return out.ego_plan
