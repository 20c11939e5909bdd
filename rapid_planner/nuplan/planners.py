"""nuplan-devkit planners: the DiffusionPlanner teacher (baseline) and RAPiD, as `AbstractPlanner`s.

Both wrap the one planning step of `rapid_planner.policy.policy_step` (`compute_planner_trajectory`):
    PlannerInput ─SceneAdapter→ Scene ─PolicyStep.plan→ ego plan [F, 3] (ego frame; F = the model's future_len)
    ─plan_to_ego_states(plan, history.ego_states, F·dt, dt)→ InterpolatedTrajectory (now + F poses; the devkit's
    transform_predictions_to_states, vectorised: `nuplan.trajectory`)
Feature building (adapter + features + host→device copy) and inference (network + device→host copy) are timed per
step and returned in an `MLPlannerReport` (the devkit stores them in `runner_report.parquet`).

Models are loaded in `initialize()`, never in `__init__` (the devkit builds every planner in the main process and
ships it to the workers), and shared by every planner of a process through `policy.model_cache`. Each scenario draws
its noise from its own CPU generator seeded with `seed` at every `initialize` (the convention of `policy_step`), so
a scenario plans the same under the devkit as in the harness, on any worker. Pickling a planner (the devkit's
simulation log does, after the run) keeps its constructor arguments only, never the network or the map.

This module imports nuplan-devkit at import time; `rapid_planner.nuplan` itself does not.
"""
from __future__ import annotations

import time
from typing import Any, Dict, List, Optional, Type

import torch

from nuplan.planning.simulation.observation.observation_type import DetectionsTracks, Observation
from nuplan.planning.simulation.planner.abstract_planner import (
    AbstractPlanner,
    PlannerInitialization,
    PlannerInput,
)
from nuplan.planning.simulation.planner.planner_report import MLPlannerReport, PlannerReport
from nuplan.planning.simulation.trajectory.abstract_trajectory import AbstractTrajectory
from nuplan.planning.simulation.trajectory.interpolated_trajectory import InterpolatedTrajectory

from rapid_planner.policy.deploy_config import CRITIC_SELECTIONS, SELECTIONS, DeployConfig
from rapid_planner.nuplan.scene_adapter import SceneAdapter, SceneAdapterConfig
from rapid_planner.nuplan.trajectory import plan_to_ego_states
from rapid_planner.policy import model_cache
from rapid_planner.policy.bundle import resolve_checkpoints
from rapid_planner.policy.policy_step import PolicyStep, load_rapid_step, load_teacher_step
from rapid_planner.scoring.pdm_selection import scene_selector_for
from rapid_planner.timing import PLAN_DT_S


DEPLOY_DEFAULTS = DeployConfig()  # K, NFE and selection: defined once, in DeployConfig


class _LearnedPlanner(AbstractPlanner):
    """What both planners share: devkit input → Scene → `PolicyStep` → devkit trajectory, with timings.

    Subclasses implement `_load_step() -> PolicyStep`.
    """

    requires_scenario: bool = False

    def __init__(self, device: str = "auto", num_threads: Optional[int] = None,
                 map_half_size_m: float = 120.0, seed: Optional[int] = 0) -> None:
        """
        :param device: torch device, "auto" = cuda when torch sees one (under ray: when the task was given a GPU).
        :param num_threads: torch CPU threads of the worker process (None keeps torch's default).
        :param map_half_size_m: [m] half side of the map square fetched around the ego every step.
        :param seed: seed of each scenario's noise stream, re-seeded at every `initialize` (None: torch's global
            CPU generator).
        """
        self._device_request = device
        self._num_threads = num_threads
        self._map_half_size_m = float(map_half_size_m)
        self._seed = seed
        self._reset_runtime()

    # ------------------------------------------------------------------------------------------ bookkeeping
    def _reset_runtime(self) -> None:
        self._step: Optional[PolicyStep] = None
        self._adapter: Optional[SceneAdapter] = None
        self._generator: Optional[torch.Generator] = None
        self._feature_building_runtimes: List[float] = []
        self._inference_runtimes: List[float] = []
        self.last_timings: Dict[str, float] = {}

    def __getstate__(self) -> Dict[str, Any]:
        """Constructor arguments and runtimes only: no network, map API or generator in a pickled planner."""
        runtime = {"_step", "_adapter", "_generator"}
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
        self._step = self._load_step()
        self._generator = None if self._seed is None else PolicyStep.generator(self._seed)
        self._adapter = SceneAdapter(initialization, SceneAdapterConfig(map_half_size_m=self._map_half_size_m))

    def compute_planner_trajectory(self, current_input: PlannerInput) -> AbstractTrajectory:
        """Inherited, see superclass."""
        if self._adapter is None or self._step is None:
            raise RuntimeError(f"{self.name()}.compute_planner_trajectory called before initialize()")
        start = time.perf_counter()
        scene = self._adapter.build(current_input)
        adapter_s = time.perf_counter() - start
        out = self._step.plan([scene], None if self._generator is None else [self._generator])
        self._feature_building_runtimes.append(adapter_s + 1e-3 * out.timings["feature_ms"])
        self._inference_runtimes.append(1e-3 * out.timings["inference_ms"])
        self.last_timings = dict(out.timings)
        future_len = self._step.future_len
        states = plan_to_ego_states(out.ego_plans[0], current_input.history.ego_states, future_len * PLAN_DT_S,
                                    PLAN_DT_S)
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
    def _load_step(self) -> PolicyStep:
        raise NotImplementedError


class DiffusionPlannerPlanner(_LearnedPlanner):
    """The frozen DiffusionPlanner teacher with its official sampler (DPM-Solver++(2M), 11 DiT calls): the baseline.

    :param checkpoint_path: an official checkpoint folder (args.json + model.pth) or our single-file checkpoint.
    :param device: torch device; "auto" = cuda when available.
    :param num_threads: torch CPU threads (None: torch's default).
    :param seed: seed of each scenario's noise stream, re-seeded at every `initialize` (None: torch's global CPU
        generator).
    :param state_dict_key: weights inside an official model.pth ("ema_state_dict" or "model").
    :param map_half_size_m: [m] half side of the map square around the ego.
    """

    def __init__(self, checkpoint_path: str, device: str = "auto", num_threads: Optional[int] = None,
                 seed: Optional[int] = 0, state_dict_key: str = "ema_state_dict",
                 map_half_size_m: float = 120.0) -> None:
        super().__init__(device=device, num_threads=num_threads, map_half_size_m=map_half_size_m, seed=seed)
        if not checkpoint_path or str(checkpoint_path) == "???":
            raise ValueError("DiffusionPlannerPlanner needs checkpoint_path "
                             "(planner.diffusion_planner.checkpoint_path=<folder or .pt file>)")
        self._checkpoint_path = str(checkpoint_path)
        self._state_dict_key = state_dict_key

    def _load_step(self) -> PolicyStep:
        return load_teacher_step(self._checkpoint_path, model_cache.resolve_device(self._device_request),
                                 self._state_dict_key)


class RAPiDPlanner(_LearnedPlanner):
    """RAPiD: K candidates from the 2-step consistency student in one batched pass, the IQL critic picks one.

    :param teacher_checkpoint: the frozen teacher (its encoder feeds student and critic; its normalisers are used).
    :param student_checkpoint: the distilled consistency student.
    :param critic_checkpoint: the IQL critic (may be null when `selection` is "random", "pdm" or "none").
    :param checkpoint: a RAPiD bundle folder holding teacher.pt, student.pt and critic.pt (`rapid_planner.policy.
        bundle`); each explicit path above takes precedence over the bundle's file of that role.
    :param num_candidates: K, candidates per step.
    :param nfe: student network calls per candidate (1 or 2).
    :param selection: "critic" (argmax Q), "random", "pdm" (argmax of the modified PDM score, scored on the scene at
        run time: `rapid_planner.scoring.pdm_selection`), "cascade" (the critic's `cascade_top` best, re-ranked by
        that score; deploy_overrides.cascade_top), or "none" (the first candidate).
    :param device: torch device; "auto" = cuda when available.
    :param num_threads: torch CPU threads (None: torch's default).
    :param deploy_overrides: further `rapid_planner.deploy.DeployConfig` fields (e.g. clip, skip_noise).
    :param map_half_size_m: [m] half side of the map square around the ego.
    :param seed: seed of each scenario's noise stream, re-seeded at every `initialize`.
    """

    def __init__(self, teacher_checkpoint: Optional[str] = None, student_checkpoint: Optional[str] = None,
                 critic_checkpoint: Optional[str] = None, num_candidates: int = DEPLOY_DEFAULTS.num_candidates,
                 nfe: int = DEPLOY_DEFAULTS.nfe, selection: str = DEPLOY_DEFAULTS.selection, device: str = "auto",
                 num_threads: Optional[int] = None,
                 deploy_overrides: Optional[Dict[str, Any]] = None, map_half_size_m: float = 120.0,
                 checkpoint: Optional[str] = None, seed: int = 0) -> None:
        super().__init__(device=device, num_threads=num_threads, map_half_size_m=map_half_size_m, seed=int(seed))
        if selection not in SELECTIONS:
            raise ValueError(f"RAPiDPlanner selection must be one of {SELECTIONS}, got {selection!r}")
        if int(num_candidates) < 1 or int(nfe) < 1:
            raise ValueError(f"num_candidates and nfe must be >= 1, got {num_candidates}, {nfe}")
        self._teacher_checkpoint, self._student_checkpoint, self._critic_checkpoint = resolve_checkpoints(
            checkpoint, teacher_checkpoint, student_checkpoint, critic_checkpoint,
            critic_required=selection in CRITIC_SELECTIONS)
        self._deploy = dict(deploy_overrides or {})
        if "seed" in self._deploy:
            raise ValueError("RAPiDPlanner: give the noise seed as planner.rapid.seed, not in deploy_overrides")
        self._deploy.update(num_candidates=int(num_candidates), nfe=int(nfe), selection=selection)

    def _load_step(self) -> PolicyStep:
        deploy = DeployConfig(**self._deploy)  # the defaults of the fields not given (pdm_rules), checked
        return load_rapid_step(self._teacher_checkpoint, self._student_checkpoint, self._critic_checkpoint,
                               model_cache.resolve_device(self._device_request),
                               scene_selector=scene_selector_for(deploy.selection, deploy.pdm_rules), **self._deploy)
